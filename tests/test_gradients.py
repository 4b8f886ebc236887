"""Derivatives of the impact map (issue 8, part 1): the custom JVP that replays the contact
sequence in closed form, with root times by the implicit function theorem.

References independent of the rule: central finite differences of the map itself (the
certified root finder, which the replay never calls), forward against reverse mode, and
the momentum identity differentiated (it holds for every parameter value, so its
derivative must hold for every derivative the map returns).
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import SEED_Z0

import vibrojax as vj
from vibrojax import Status

FIELDS = ("u0", "frequency", "mass_ratio", "alpha1", "alpha2", "preload", "gravity")


def _outputs(model, z):
    """The map's differentiable outputs per lane, the phase through (sin, cos)."""
    zn, info = vj.impact_map(model, z)
    return jnp.concatenate([
        jnp.stack([jnp.sin(zn[..., 0]), jnp.cos(zn[..., 0])], -1), zn[..., 1:],
        jnp.stack([info.flight_time, info.deflector_impulse, info.deflector_energy,
                   info.impact_speed], -1)], -1)


LANES = 96  # every scenario has this many lanes: the map and its JVP compile once per rule


def _pick(z, status):
    """LANES states of ``z``: those whose step is not an ordinary impact first (the rare
    cases a scenario is for), then the others, repeated cyclically to fill."""
    order = np.argsort(np.asarray(status) == Status.OK, kind="stable")
    return jnp.asarray(np.asarray(z)[np.resize(order, LANES)])


def _orbit(model, n):
    o = vj.simulate(model, SEED_Z0, n=n)
    return o.states[:-1], o.info.status


def _scenario(name):
    """(model, LANES states) exercising one family of contact cases (on orbits)."""
    if name == "seed":  # bounces and plunger impacts (OK)
        m = vj.FreeMassDrill()
        z, st = _orbit(m, 160)
        z, st = z[64:], st[64:]
    elif name == "carry":  # chatter closed as sticking, carry and release
        m = vj.FreeMassDrill(alpha1=0.5)
        z, st = _orbit(m, 300)
    elif name == "rest":  # Zeno rest from a flight, the tip landing, stack contact
        m = vj.FreeMassDrill(preload=0.0, alpha2=0.5)
        # an ensemble: of each orbit, the state whose step ends the flight in a Zeno rest
        z = np.tile(np.asarray(SEED_Z0), (LANES, 1))
        z[:, 0] = np.linspace(0.0, 2 * np.pi, LANES, endpoint=False)
        z[:, 1] *= np.linspace(0.5, 1.5, LANES)
        found = np.zeros(LANES, bool)
        pick = z.copy()
        for _ in range(200):
            zn, info = vj.impact_map(m, jnp.asarray(z))
            hit = ~found & (np.asarray(info.rest_time) > 0) & np.isfinite(np.asarray(info.rest_time))
            pick[hit], found = z[hit], found | hit
            z = np.asarray(zn)
        assert found.sum() >= 4, found.sum()  # (rare: 7 of 96 orbits within 200 steps)
        z, st = pick[found], np.ones(int(found.sum()), int)
    elif name == "pinch":  # μ = 1: the tip lands on the resting ball and the pinch separates
        m = vj.FreeMassDrill(mass_ratio=1.0)
        z, st = _orbit(m, 120)
    elif name in ("hopping", "hopping_simultaneous"):  # stack releases, hops, pinches
        rule = "simultaneous" if name.endswith("simultaneous") else "sequential"
        m = vj.FreeMassDrill(pinch_rule=rule)
        z0 = vj.drill_analysis.release_states(m, np.linspace(0.0, 2 * np.pi, 48, endpoint=False))
        z1, _ = vj.impact_map(m, z0)
        z, st = np.concatenate([np.asarray(z0), np.asarray(z1)]), np.ones(96, int)
    elif name == "squeeze":  # the ball already pinched, moving into the deflector
        m = vj.FreeMassDrill()
        u0, om = float(m.u0), float(m.omega)
        ph = np.linspace(0.1, 2 * np.pi - 0.1, LANES)
        vy = -u0 * om * np.linspace(0.05, 0.5, LANES)
        z = np.stack([ph, u0 * np.cos(ph), -u0 * om * np.sin(ph) + 0.3 * vy, vy], -1)
        st = np.ones(LANES, int)
    else:
        raise KeyError(name)
    return m, _pick(z, st)


def _direction(model, z, seed):
    """A random tangent in every state component and every model field at once, kept on
    the constraints a state lies on (tip on the deflector, ball at rest, zero relative
    velocity: otherwise the perturbed state is not admissible, INVALID)."""
    rng = np.random.default_rng(seed)
    u0, om = float(model.u0), float(model.omega)
    ell = float(model.length_scale)
    dm = jax.tree_util.tree_map(lambda v: 0.0 * v, model)
    t = {}
    for f in FIELDS:
        t[f] = float(rng.standard_normal()) * max(abs(float(getattr(model, f))), 0.1)
        dm = eqx.tree_at(lambda q, f=f: getattr(q, f), dm, t[f])
    zz = np.asarray(z)
    ph, x, xd, yd = zz.T
    d = rng.standard_normal(zz.shape) * np.array([1.0, u0, u0 * om, u0 * om])
    dph = d[:, 0]
    dvel = t["u0"] * om + u0 * 2 * np.pi * t["frequency"]  # d(u0 Ω)
    # (within 1e-4 of a constraint, since a step of 1e-6 along a free direction could cross it)
    floor = x - u0 * np.cos(ph) <= 1e-4 * ell
    rest = floor & (np.abs(yd) <= 1e-4 * ell * om)
    closing = xd + u0 * om * np.sin(ph) - yd <= 1e-4 * ell * om
    d[:, 1] = np.where(floor, t["u0"] * np.cos(ph) - u0 * np.sin(ph) * dph, d[:, 1])
    d[:, 3] = np.where(rest, 0.0, d[:, 3])
    d[:, 2] = np.where(closing, d[:, 3] - dvel * np.sin(ph) - u0 * om * np.cos(ph) * dph,
                       d[:, 2])
    return jnp.asarray(d), dm


def _release_lanes(model, z):
    """Lanes holding a stack-release state (tip at rest on the resting ball): there the map
    jumps with the sign of the tip's velocity, so shifted states are rebuilt exactly on
    that manifold (`release_states`) instead of z + h dz."""
    u0, om = float(model.u0), float(model.omega)
    ell = float(model.length_scale)
    ph, x, xd, yd = np.asarray(z).T
    return ((x - u0 * np.cos(ph) <= 1e-9 * ell) & (np.abs(yd) <= 1e-9 * ell * om)
            & (np.abs(xd + u0 * om * np.sin(ph)) <= 1e-9 * ell * om))


def _shifted(model, z, dz, dm, h):
    m = jax.tree_util.tree_map(lambda p, t: p + h * t, model, dm)
    zs = z + h * dz
    rel = _release_lanes(model, z)
    if rel.any():
        zs = jnp.where(rel[:, None], vj.drill_analysis.release_states(m, zs[:, 0]), zs)
    return m, zs


def _fd_check(model, z, seed=0, h=1e-6):
    """(ad, fd, keep, status): the JVP along a random direction; central differences along
    it, Richardson-extrapolated from steps h and h/2 (error O(h⁴)); and the lanes where
    differences are meaningful: the same outcome at ±h and ±h/2 (status; deflector hits
    for plunger impacts), no near-grazing arrival (impact speed 0, or above 1e-3 ℓΩ: a
    plunger impact, a tip or a carried pair landing only just reaching), and differences
    that converge (steps h and h/2 agree to 1e-4: no jump crossed)."""
    dz, dm = _direction(model, z, seed)
    _, ad = jax.jvp(lambda m, x: _outputs(m, x), (model, z), (dm, dz))

    def central(h):
        return (_outputs(*_shifted(model, z, dz, dm, h))
                - _outputs(*_shifted(model, z, dz, dm, -h))) / (2 * h)

    c1, c2 = np.asarray(central(h)), np.asarray(central(h / 2))
    fd = (4.0 * c2 - c1) / 3.0
    _, i0 = vj.impact_map(model, z)
    st, hits = np.asarray(i0.status), np.asarray(i0.deflector_hits)
    plunger = np.isin(st, [Status.OK, Status.GRAZING, Status.STICKING])
    keep = np.ones(st.shape, bool)
    for hh in (h, -h, h / 2, -h / 2):
        _, i1 = vj.impact_map(*_shifted(model, z, dz, dm, hh))
        keep &= (np.asarray(i1.status) == st)
        keep &= ~plunger | (np.asarray(i1.deflector_hits) == hits)
    speed = np.asarray(i0.impact_speed) / float(model.scales()[2])
    keep &= (speed > 1e-3) | (speed == 0.0)
    keep &= st != Status.GRAZING
    col = np.max(np.abs(c2[keep]), axis=0) + 1e-300 if keep.any() else 1.0
    keep &= np.all(np.abs(c1 - c2) <= 1e-4 * (np.abs(c2) + 1e-6 * col), axis=1)
    return np.asarray(ad), fd, keep, st


@pytest.mark.parametrize("name", ["seed"] + [
    pytest.param(k, marks=pytest.mark.slow)  # each case compiles its own batch shapes
    for k in ("carry", "rest", "hopping", "hopping_simultaneous", "pinch", "squeeze")])
def test_jvp_matches_central_differences(name):
    """Directional derivatives in state and all seven model fields at once agree with
    central differences of the root finder on every lane whose contact sequence is stable
    under the perturbation, and each scenario reaches the contact cases it is named for."""
    model, z = _scenario(name)
    ad, fd, keep, st = _fd_check(model, z)
    col = np.max(np.abs(fd[keep]), axis=0) + 1e-300
    err = np.abs(ad - fd) / (np.abs(fd) + 1e-6 * col)
    assert keep.sum() >= 8, keep.sum()
    worst = np.max(err[keep])
    assert worst < 1e-5, (name, worst, np.bincount(st[keep], minlength=9))
    covered = set(np.unique(st[keep]).tolist())
    # (sticking follows a chatter: its impact is near-grazing by nature, not checked here)
    need = {"seed": {Status.OK}, "carry": {Status.CARRIED},
            "rest": {Status.LANDED}, "hopping": {Status.LANDED},
            "hopping_simultaneous": {Status.PINCH}, "pinch": {Status.PINCH},
            "squeeze": {Status.LANDED}}[name]
    assert need <= covered, (name, covered)


def test_derivative_of_the_momentum_identity():
    """imp = ((1+μ)g + μa)T + Δ(ẏ + μẋ) holds exactly for every parameter value and state
    (physics.md), so the tangents must satisfy its derivative to rounding: a test of the
    tangents of the impulse, the flight time and the states together, on every case."""
    for name in ("seed", "carry", "rest", "hopping"):
        model, z = _scenario(name)
        dz, dm = _direction(model, z, 1)

        def pieces(m, x):
            zn, info = vj.impact_map(m, x)
            ok = (info.status != Status.BUDGET) & (info.status != Status.INVALID)
            rate = (1 + m.mass_ratio) * m.gravity + m.mass_ratio * m.preload
            mom = lambda q: q[..., 3] + m.mass_ratio * q[..., 2]
            parts = jnp.stack([info.deflector_impulse, -rate * info.flight_time, -mom(zn),
                               mom(x)], -1)
            return jnp.where(ok[:, None], parts, 0.0)

        _, dparts = jax.jvp(pieces, (model, z), (dm, dz))
        dparts = np.asarray(dparts)
        dr = dparts.sum(-1)
        # a tangent is ±inf/NaN only at an (almost) exact tangency: arrivals at rounding speed
        _, info = vj.impact_map(model, z)
        speed = np.asarray(info.impact_speed) / float(model.scales()[2])
        finite = np.all(np.isfinite(dparts), -1)
        assert np.all(finite | (speed < 1e-6)), (name, speed[~finite])
        assert finite.mean() > 0.8, (name, finite.mean())
        # per lane, against the size of the terms that cancel; arrivals at near-grazing
        # speed (0 < speed ≤ 1e-3 ℓΩ) have tangents ~1/speed whose rounding is checked loosely
        scale = np.abs(dparts).sum(-1) + 1e-12 * np.max(np.abs(dparts[finite]))
        rel = np.abs(dr[finite]) / scale[finite]
        clear = ((speed > 1e-3) | (speed == 0.0))[finite]
        assert clear.sum() >= 8 and np.all(rel[clear] < 1e-8), (name, np.max(rel[clear]))
        assert np.all(rel < 1e-3), (name, np.max(rel))


@pytest.mark.slow
def test_reverse_mode_equals_forward_mode():
    """jax.jacrev and jax.grad (reverse mode through the custom JVP) equal jax.jacfwd."""
    model, z = _scenario("pinch")
    z = z[::8]
    jf = jax.jacfwd(lambda x: _outputs(model, x))(z)
    jr = jax.jacrev(lambda x: _outputs(model, x))(z)
    np.testing.assert_allclose(jr, jf, rtol=1e-8, atol=1e-12 * np.max(np.abs(jf)))

    def rate(m):
        _, info = vj.impact_map(m, z)
        return jnp.sum(info.deflector_impulse) / jnp.sum(info.flight_time)

    model, z = _scenario("rest")  # (no rounding-level arrivals: their tangents are huge)
    g = jax.jit(jax.grad(rate))(model)
    gf = jax.jacfwd(rate)(model)
    big = max(abs(float(getattr(gf, f))) for f in FIELDS)
    for f in FIELDS:
        a, b = float(getattr(g, f)), float(getattr(gf, f))
        assert np.isfinite(a) and abs(a - b) <= 1e-8 * (abs(b) + 1e-6 * big), (f, a, b)


@pytest.mark.slow
def test_returned_states_have_identity_derivative():
    """BUDGET and INVALID steps return their input: derivative identity in z, zero in the
    model; integer info fields carry no tangent."""
    model = vj.FreeMassDrill()
    z = jnp.asarray([[0.3, -1.0, 0.0, 0.0],  # the tip below the deflector: INVALID
                     [0.0, 1e-3, 0.0, -1e-3]])  # the seed's start: far more than 1 iteration
    step = lambda m, x: vj.impact_map(m, x, budget=1, retry=())
    _, info = step(model, z)
    assert list(np.asarray(info.status)) == [Status.INVALID, Status.BUDGET]
    dz, dm = _direction(model, z, 2)
    _, (dzn, dinfo) = jax.jvp(step, (model, z), (dm, dz))
    np.testing.assert_array_equal(np.asarray(dzn), np.asarray(dz))
    assert dinfo.status.dtype == jax.dtypes.float0


@pytest.mark.slow
def test_derivative_growth_near_grazing_is_inverse_square_root():
    """Approaching a grazing contact the derivative grows like d^(−1/2), d the distance to
    it. The ball leaves the tip (100 µm above the deflector, phase 0.5) at relative speed
    r: below a threshold r* the tip's next downswing catches it within a period, above it
    the ball escapes that dip (the flight jumps to ~58 periods). At r* the contact is a
    tangency, the impact speed g' ∝ √(r* − r) and the implicit function theorem gives
    |dT/dr| = |∂g/∂r| / g' ∝ (r* − r)^(−1/2): the log-log slope must be −1/2 ± 0.05."""
    model = vj.FreeMassDrill()
    u0, om = float(model.u0), float(model.omega)
    ph, period = 0.5, 2 * np.pi / om

    def flight(r):  # r in units of u0 Ω
        p = u0 * om * np.sin(ph)
        z = jnp.stack([jnp.asarray(ph), jnp.asarray(u0 * np.cos(ph) + 1e-4), jnp.asarray(0.0),
                       p - r * u0 * om])
        return vj.impact_map(model, z[None])[1].flight_time[0]

    lo, hi = 0.45, 0.55
    assert float(flight(lo)) < period < float(flight(hi))
    for _ in range(45):  # bisection for the tangency r*
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if float(flight(mid)) < period else (lo, mid)
    ds = np.logspace(-9, -5, 5)
    grads = np.array([abs(float(jax.grad(flight)(lo - d))) for d in ds])
    slope = np.polyfit(np.log(ds), np.log(grads), 1)[0]
    assert abs(slope + 0.5) < 0.05, (slope, grads)
