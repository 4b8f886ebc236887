"""Tests of vibrojax.classify against independent values: closed-form periodic orbits and
multipliers, published Lyapunov exponents, invariants (log|det J|), central finite
differences, the mpmath reference map (tests/reference.py), and exact basin fractions."""

import math

import jax
import jax.numpy as jnp
import mpmath as mp
import numpy as np
import pytest
import reference as R
from helpers import (
    HENON_A,
    HENON_B,
    SEED_Z0,
    UNIT,
    henon,
    henon_np,
    henon_orbit,
    henon_with,
    logistic,
)

import vibrojax as vj
from vibrojax import classify as C
from vibrojax.boxes import MonteCarlo

#: Largest Lyapunov exponent of the Hénon map (a, b) = (1.4, 0.3), per iteration
#: (J. C. Sprott, Chaos and Time-Series Analysis, Oxford 2003, Appendix A: 0.41922).
HENON_LAMBDA = 0.41922


def henon_period_two(a, b):
    """Closed form of the Hénon map's period-2 orbit: x0 + x1 = (1 − b)/a and
    x0 x1 = ((1 − b)² − a)/a² (from x1 = 1 − a x0² + b x1 and the same with 0 ↔ 1), so
    x = ((1 − b) ± sqrt(4a − 3(1 − b)²)) / (2a), y_i = b x_{1−i}. Monodromy
    J(x1) J(x0) with J(x) = [[−2ax, 1], [b, 0]]: trace 4((1 − b)² − a) + 2b, det b²."""
    r = math.sqrt(4 * a - 3 * (1 - b) ** 2)
    x0, x1 = ((1 - b) + r) / (2 * a), ((1 - b) - r) / (2 * a)
    tr = 4 * ((1 - b) ** 2 - a) + 2 * b
    lam = np.roots([1.0, -tr, b * b])
    return np.array([[x0, b * x1], [x1, b * x0]]), lam[np.argsort(-np.abs(lam))]


def fd_monodromy(fk, z, h):
    """Central differences of a numpy map fk at z with steps h (one per coordinate)."""
    cols = [(fk(z + hi * e) - fk(z - hi * e)) / (2 * hi) for hi, e in zip(h, np.eye(len(z)))]
    return np.stack(cols, axis=1)


def same_multipliers(a, b, rtol):
    a = np.sort_complex(np.asarray(a, complex))
    b = np.sort_complex(np.asarray(b, complex))
    return np.allclose(a, b, rtol=rtol, atol=rtol * np.abs(b).max())


# ----------------------------------------------------------------------- Lyapunov exponents


def test_henon_lyapunov_spectrum_published_value_and_determinant_invariant():
    z0 = np.array([[0.1, 0.1], [0.2, 0.0], [-0.3, 0.1], [0.5, 0.1]])
    ly = C.lyapunov_spectrum(henon, z0, 20_000, discard=1000)
    mean, ci = C.mean_confidence_interval(ly.largest)
    assert abs(mean - HENON_LAMBDA) < 0.005
    assert ci < 0.01
    # |R_11 R_22| = |det J| = b at every step: the spectrum sums to log b exactly
    np.testing.assert_allclose(ly.logs.sum(axis=-1), math.log(HENON_B), atol=1e-12)
    np.testing.assert_allclose(ly.exponents.sum(axis=-1), math.log(HENON_B), atol=1e-12)
    assert np.all(ly.exponents[:, 0] > ly.exponents[:, 1])


def test_logistic_map_exponent_is_ln2():
    z0 = np.random.default_rng(0).uniform(0.1, 0.9, (8, 1))
    ly = C.lyapunov_exponent(logistic, z0, 20_000)
    np.testing.assert_allclose(ly.largest, math.log(2.0), atol=1e-3)


@pytest.mark.parametrize("jacobian", ["ad", "fd"])
def test_exponents_on_a_stable_cycle_are_log_multipliers_over_period(jacobian):
    # a = 0.6: the period-2 orbit is stable with complex multipliers of modulus b, so both
    # exponents per step are (1/2) log b
    a = 0.6
    pts, lam = henon_period_two(a, HENON_B)
    ly = C.lyapunov_spectrum(henon_with(a, HENON_B), pts[0] + 0.01, 4000, discard=200,
                             jacobian=jacobian)
    np.testing.assert_allclose(np.abs(lam), HENON_B, rtol=1e-12)
    np.testing.assert_allclose(ly.exponents, 0.5 * math.log(HENON_B), atol=2e-3)


# ----------------------------------------------------------------------- periodic orbits


@pytest.mark.parametrize("a", [1.4, 0.6])
@pytest.mark.parametrize("jacobian", ["ad", "fd"])
def test_henon_period_two_orbit_against_closed_form(a, jacobian):
    b = HENON_B
    pts, lam = henon_period_two(a, b)
    po = C.periodic_orbit(henon_with(a, b), pts[0] + np.array([0.02, -0.01]), 2, jacobian=jacobian)
    assert po.converged and po.residual <= 1e-12
    start = int(np.argmin(np.abs(po.orbit[:, 0] - pts[0, 0])))
    np.testing.assert_allclose(np.roll(po.orbit, -start, axis=0), pts, atol=1e-10)
    assert same_multipliers(po.multipliers, lam, 1e-9)

    def twice(z):
        return henon_np(henon_np(z, a, b), a, b)

    M = fd_monodromy(twice, po.state, [1e-6, 1e-6])
    assert same_multipliers(po.multipliers, np.linalg.eigvals(M), 1e-7)
    assert po.stable == bool(np.all(np.abs(lam) < 1))  # saddle at 1.4, attracting at 0.6


def test_period_three_orbit_on_a_circle_needs_the_phase_wrap():
    # θ' = θ + 2π/3 + c sin 3θ (mod 2π), r' = r/2 + cos 3θ: θ = 0 has sin 3θ = 0 on its
    # whole orbit (0, 2π/3, 4π/3), so it is period 3 with r = 2 (r0/8 + 7/4 = r0) and,
    # the Jacobian being diagonal there, multipliers (1 + 3c)³ and 1/8
    c = -0.2

    def circ(z):
        th = jnp.mod(z[0] + 2 * jnp.pi / 3 + c * jnp.sin(3 * z[0]), 2 * jnp.pi)
        return jnp.array([th, 0.5 * z[1] + jnp.cos(3 * z[0])])

    po = C.periodic_orbit(circ, [2 * math.pi - 0.05, 1.9], 3, periodic_dims=(0,))
    assert po.converged
    assert abs(math.remainder(po.state[0], 2 * math.pi)) < 1e-12
    assert abs(po.state[1] - 2.0) < 1e-12
    assert same_multipliers(po.multipliers, [(1 + 3 * c) ** 3, 1 / 8], 1e-10)

    # the unwrapped map advances θ by 2π every 3 steps: periodic only modulo 2π
    def unwrapped(z):
        return np.array([z[0] + 2 * np.pi / 3 + c * np.sin(3 * z[0]),
                         0.5 * z[1] + np.cos(3 * z[0])])

    z, tail = np.array([0.3, 0.0]), []
    for _ in range(200):
        z = unwrapped(z)
        tail.append(z)
    assert C.find_period(np.array(tail), 10, 1e-9, periodic_dims=(0,)) == 3
    assert C.find_period(np.array(tail), 10, 1e-9) is None


def test_find_period_on_a_stable_cycle_and_on_chaos():
    for a, expected in ((0.6, 2), (HENON_A, None)):
        tail = henon_orbit(2000, transient=0, a=a)  # from (0.1, 0.1)
        assert C.find_period(tail, 16, 1e-9) == expected


def test_bad_input_raises():
    f = henon
    with pytest.raises(ValueError, match="period"):
        C.periodic_orbit(f, [0.0, 0.0], 0)
    with pytest.raises(ValueError, match="jacobian"):
        C.periodic_orbit(f, [0.0, 0.0], 1, jacobian="cd")
    with pytest.raises(ValueError, match="periodic_dims"):
        C.periodic_orbit(f, [0.0, 0.0], 1, periodic_dims=(2,))
    with pytest.raises(ValueError, match="finite"):
        C.periodic_orbit(f, [np.nan, 0.0], 1)
    with pytest.raises(ValueError, match="scale"):
        C.periodic_orbit(f, [0.0, 0.0], 1, scale=[1.0, 0.0])
    with pytest.raises(ValueError, match="m = 3"):
        C.lyapunov_spectrum(f, [0.0, 0.0], 10, m=3)
    with pytest.raises(ValueError, match="more than max_period"):
        C.find_period(np.zeros((3, 2)), 5)
    boxes = UNIT.full(3)
    with pytest.raises(ValueError, match="overlaps"):
        C.merge_touching(boxes, [np.array([1, 2]), np.array([2])])
    with pytest.raises(ValueError, match="non-empty"):
        C.merge_touching(boxes, [np.array([], dtype=int)])


# ----------------------------------------------------------------------- the touching rule

C_SINE = 0.1  # f(x) = x + c sin 2πx with c < 1/(2π): monotone approach to ±1/2


def sine_map(z):
    return z + C_SINE * jnp.sin(2 * jnp.pi * z)


@pytest.mark.parametrize("depth", [3, 5, 8])
def test_attractors_on_box_boundaries_are_merged(depth):
    # stable fixed points ±1/2 (f' = 1 − 2πc), unstable 0 and ±1; [−α, β) with
    # 1/2 < α, β ≤ 1 is invariant and splits at 0, so the basin fractions are
    # α/(α + β) and β/(α + β). On [−1, 1) the stable points are dyadic box boundaries.
    for (lo, hi), raw in (((-1.0, 1.0), 4), ((-0.9, 0.95), None)):
        boxes = vj.BoxGrid([lo], [hi]).full(depth)
        T = vj.transition_matrix(sine_map, boxes, MonteCarlo(16), progress=False)
        atts = vj.attractors(T)
        if raw is not None:
            assert len(atts) == raw  # two closed classes, one on each side, per point
        merged = C.merge_touching(boxes, atts)
        assert len(merged) == 2
        width = (hi - lo) / 2**depth
        exact = np.array([-lo, hi]) / (hi - lo)
        np.testing.assert_allclose(vj.basin_fractions(vj.basins(T, merged), boxes), exact,
                                   atol=width)
        found = C.classify_attractors(T, atts, lambda z: sine_map(z), prob=vj.basins(T, atts))
        assert [a.kind for a in found] == ["periodic", "periodic"]
        assert [a.period for a in found] == [1, 1]
        np.testing.assert_allclose([a.state[0] for a in found], [-0.5, 0.5], atol=1e-12)
        for a in found:
            np.testing.assert_allclose(a.orbit.multipliers, 1 - 2 * math.pi * C_SINE, rtol=1e-9)
        np.testing.assert_allclose([a.basin_fraction for a in found], exact, atol=width)


def test_touching_wraps_the_periodic_coordinates():
    def classes(periodic):
        grid = vj.BoxGrid([0.0, 0.0], [1.0, 1.0], periodic=periodic)
        boxes = grid.full(6)  # 8 x 8 cells

        def at(i, j):
            return boxes.index_of(np.array([(i << 3) | j]))

        return boxes, [at(0, 3), at(7, 4), at(3, 3), at(5, 3)]

    boxes, atts = classes([True, False])
    # (0,3)-(7,4) touch across the periodic edge at a corner; (3,3) and (5,3) are two apart
    assert C.touching_groups(boxes, atts) == [[0, 1], [2], [3]]
    boxes, atts = classes([False, False])
    assert C.touching_groups(boxes, atts) == [[0], [1], [2], [3]]
    assert C.touching_groups(boxes, atts, periodic_dims=(0,)) == [[0, 1], [2], [3]]
    assert len(C.merge_touching(boxes, atts, periodic_dims=(0,))) == 3


def test_artefacts_are_set_aside_before_merging():
    # stable fixed points 0.2 and 0.34 with a slow drift between them: with one test point
    # per box the drift box maps into itself, so it is a closed class touching both
    # attractors' boxes; probing shows its orbits leave it (they go to 0.34)
    def g(z):
        x = z[0]
        right = jnp.where(x < 0.3125, x + 1e-3, 0.34 + 0.5 * (x - 0.34))
        return jnp.array([jnp.where(x < 0.25, 0.2 + 0.5 * (x - 0.2), right)])

    boxes = UNIT.full(4)  # boxes of 1/16: 0.25 and 0.3125 are edges
    T = vj.transition_matrix(g, boxes, MonteCarlo(1), progress=False)
    atts = vj.attractors(T)
    drift = boxes.index_of(np.array([4]))[0]
    assert any(list(a) == [drift] for a in atts)
    assert len(C.merge_touching(boxes, atts)) == 1  # raw merging would join everything
    found = C.classify_attractors(T, atts, g)
    kinds = sorted((a.kind, round(float(a.state[0]), 9)) for a in found
                   if a.kind != "artefact")
    assert kinds == [("periodic", 0.2), ("periodic", 0.34)]
    art = [a for a in found if a.kind == "artefact"]
    # the drift box, and any box whose one point happens to map into itself (the box
    # [0.125, 0.1875) below the fixed point 0.2, say: its orbits converge outside it)
    assert [drift] in [list(a.boxes) for a in art]
    assert all(len(a.boxes) == 1 for a in art)


# ----------------------------------------------------------------------- the drill

MODEL = vj.FreeMassDrill()
SCALE = C.drill_scale(MODEL)


def map8(model, states):
    """The batched impact map on up to 8 states (one compiled batch shape for the file)."""
    states = np.asarray(states, dtype=np.float64)
    pad = np.repeat(states[:1], 8 - len(states), axis=0)
    zn, info = vj.impact_map(model, jnp.asarray(np.concatenate([states, pad])))
    k = len(states)
    return np.asarray(zn)[:k], jax.tree_util.tree_map(lambda a: np.asarray(a)[:k], info)


def wrapped(d):
    d = np.array(d, dtype=np.float64)
    d[..., 0] = np.mod(d[..., 0] + np.pi, 2 * np.pi) - np.pi
    return d


def drill_fd_jacobian(model, z, h):
    """Central differences of the impact map at z in the units (1, ℓ, ℓΩ, ℓΩ)."""
    S = C.drill_scale(model)
    E = np.eye(4) * h * S
    zn, _ = map8(model, np.concatenate([z + E, z - E]))
    return wrapped(zn[:4] - zn[4:]).T / (2 * h) / S[:, None]


@pytest.fixture(scope="module")
def bouncing():
    """The QR estimate along 300 steps of the seed's chaotic bouncing (its orbit too)."""
    return C.drill_lyapunov(MODEL, SEED_Z0, 300)


@pytest.mark.slow
def test_drill_jacobian_through_the_root_finder_matches_richardson_differences(bouncing):
    for z in bouncing.states[40:300:40]:
        J = C.drill_periodic_orbit(MODEL, z, 1, max_iter=0).monodromy  # D f at z, SI
        Js = J * SCALE[None, :] / SCALE[:, None]
        D1, D2 = drill_fd_jacobian(MODEL, z, 4e-6), drill_fd_jacobian(MODEL, z, 2e-6)
        rich = (4 * D2 - D1) / 3
        scale = np.abs(rich).max()
        assert np.abs(rich - D2).max() < 1e-5 * scale  # the differences are smooth here
        assert np.abs(Js - rich).max() < 1e-6 * scale  # measured: ≤ 2e-8 on 140 states


def symmetric_orbits(p, n, grid=2000):
    """Period-1 motions with one ball–plunger and one ball–deflector impact per n
    excitation periods T = n/f, from the impact laws alone (mpmath, 40 digits).

    Oscillator: x and ẋ return after T under ẍ = −(g + a), so ẋ⁺ = V = (g + a)T/2 and
    ẋ⁻ = −V. Ball: momentum (Eqs. 24–25, physics.md (2)) ẏ⁻ = ẏ⁺ + 2μV; restitution
    ẏ⁺ − ẋ⁺ − s = −α1 (ẏ⁻ − ẋ⁻ − s) with s = u0Ω sin φ gives
    ẏ⁺ = s + V (1 − α1 (1 + 2μ)) / (1 + α1). Falling from the plunger height h with ẏ⁺ < 0
    it meets the deflector at speed D = sqrt(ẏ⁺² + 2gh), leaves with α2 D and must reach
    h again with ẏ⁻ > 0: h = (α2² ẏ⁺² − ẏ⁻²) / (2g (1 − α2²)), and the flight lasts
    2h/(D − ẏ⁺) + 2h/(α2 D + ẏ⁻) = T, one equation for φ. Returns every root as a state
    (φ, x = h + u0 cos φ, V, ẏ⁺); whether the gap stays open in between is not imposed.
    """
    with mp.workdps(40):
        u0, f, mu, a1, a2, a, g = (mp.mpf(p[k]) for k in (
            "u0", "frequency", "mass_ratio", "alpha1", "alpha2", "preload", "gravity"))
        T = n / f
        V = (g + a) * T / 2

        def parts(phi):
            yp = u0 * 2 * mp.pi * f * mp.sin(phi) + V * (1 - a1 * (1 + 2 * mu)) / (1 + a1)
            ym = yp + 2 * mu * V
            return yp, ym, (a2**2 * yp**2 - ym**2) / (2 * g * (1 - a2**2))

        def G(phi):
            yp, ym, h = parts(phi)
            if h <= 0 or yp >= 0 or ym <= 0:
                return None
            D = mp.sqrt(yp**2 + 2 * g * h)
            return 2 * h / (D - yp) + 2 * h / (a2 * D + ym) - T

        phis = [2 * mp.pi * i / grid for i in range(grid + 1)]
        vals = [G(x) for x in phis]
        out = []
        for i in range(grid):
            if vals[i] is not None and vals[i + 1] is not None and vals[i] * vals[i + 1] <= 0:
                phi = mp.findroot(G, (phis[i], phis[i + 1]), solver="illinois")
                yp, _, h = parts(phi)
                out.append(np.array([float(phi), float(h + u0 * mp.cos(phi)), float(V),
                                     float(yp)]))
        return out


@pytest.mark.slow
def test_drill_symmetric_period_one_orbit():
    p = MODEL.to_dict()
    n = 10
    verified = []
    for z in symmetric_orbits(p, n):
        ref = R.reference_step(tuple(z), **p)
        back = np.abs(wrapped(np.array(ref["z"]) - z) / SCALE).max()
        if ref["status"] == "OK" and ref["events"] == "DP" and back < 1e-9:
            verified.append(z)
    # one of the roots is a real orbit (the other is overtaken by an earlier contact)
    assert len(verified) == 1
    z = verified[0]
    guess = z * np.array([1 + 1e-3, 1 + 1e-2, 1 + 1e-2, 1 + 1e-2])
    po = C.drill_periodic_orbit(MODEL, guess, 1)
    assert po.converged
    assert np.abs(wrapped(po.state - z) / SCALE).max() < 1e-9
    assert list(po.statuses) == [int(vj.Status.OK)] and list(po.deflector_hits) == [1]
    assert abs(po.period_time * p["frequency"] - n) < 1e-9
    # multipliers against central differences of the fast map, in scaled coordinates
    M = drill_fd_jacobian(MODEL, po.state, 1e-6)
    assert same_multipliers(po.multipliers, np.linalg.eigvals(M), 1e-5)
    assert not po.stable and abs(po.multipliers[0]) > 10  # a saddle: not seen in orbits
    # the mpmath reference map takes the refined state back to itself
    ref = R.reference_step(tuple(po.state), **p)
    assert ref["status"] == "OK"
    assert np.abs(wrapped(np.array(ref["z"]) - po.state) / SCALE).max() < 1e-9


@pytest.mark.slow
def test_drill_lyapunov_matches_a_renormalised_two_orbit_estimate(bouncing):
    assert bouncing.steps == 300 and not bouncing.nonfinite
    # along the same orbit, propagate a tiny separation d0 with the map itself and
    # renormalise each step (Benettin's two-orbit method); same initial direction (φ)
    d0 = 1e-8
    delta = np.array([d0, 0.0, 0.0, 0.0])
    logs, flight = [], []
    for z in bouncing.states:
        zn, info = map8(MODEL, [z, z + SCALE * delta])
        assert info.status[0] == info.status[1]
        assert info.deflector_hits[0] == info.deflector_hits[1]
        d = wrapped(zn[1] - zn[0]) / SCALE
        logs.append(math.log(np.linalg.norm(d) / d0))
        delta = d * (d0 / np.linalg.norm(d))
        flight.append(info.flight_time[0])
    logs = np.array(logs)
    # measured: median 2e-7, max 1.1e-3 at one step of 300 (a 4 µs re-impact, where the
    # second-order term of the two-orbit separation is largest; the map's Jacobian
    # there matches Richardson differences to 5e-9, and the one test above checks that)
    assert np.abs(logs - bouncing.logs[:, 0]).max() < 3e-3
    assert np.median(np.abs(logs - bouncing.logs[:, 0])) < 1e-5
    # the means differ by the per-step differences' mean: one re-impact step of 1e-3 in
    # 300 moves it by ~4e-6 (which steps are re-impacts depends on the orbit's rounding)
    np.testing.assert_allclose(bouncing.per_step[0], logs.mean(), rtol=1e-5)
    np.testing.assert_allclose(bouncing.per_second[0], logs.sum() / np.sum(flight), rtol=1e-5)
    assert bouncing.per_step[0] > 1.0  # chaotic: a single orbit's value, not a result


@pytest.mark.slow
def test_drill_covering_single_box_classes_are_chatter_artefacts():
    """At depth 12 the covering's closed classes are the main class and single boxes of
    one admissible test point each; the main class holds the seed example's absorbing
    period-4 hop cycle, which the reference map confirms."""
    from vibrojax import drill_analysis as da

    f = da.box_map(MODEL)
    boxes = vj.relative_attractor(f, da.drill_grid(), 12, MonteCarlo(32), progress=False)
    T = vj.transition_matrix(f, boxes, MonteCarlo(32), progress=False)
    atts = vj.attractors(T, max_escape=0.01)
    found = C.classify_attractors(T, atts, C.drill_point_map(MODEL), prob=vj.basins(T, atts),
                                  scale=SCALE, transient=1500)
    real = [a for a in found if a.kind != "artefact"]
    art = [a for a in found if a.kind == "artefact"]
    assert len(real) == 1 and real[0].kind == "periodic" and real[0].period == 4
    assert art and all(len(a.boxes) == 1 and a.test_points <= 4 for a in art)
    cycle = real[0].orbit.orbit
    for k in range(4):
        ref = R.reference_step(tuple(cycle[k]), **MODEL.to_dict())
        assert ref["status"] == "LANDED"
        # hops last ~10^3–10^4 rad: the map's timing is exact to ~1e-10 of a flight
        tol = 1e-10 * ref["flight_time"] * MODEL.omega + 1e-12
        err = np.abs(wrapped(np.array(ref["z"]) - cycle[(k + 1) % 4]) / SCALE).max()
        assert err < tol
