"""The one-degree-of-freedom impact oscillator: a ball between a plunger held at a fixed
stand-off and the deflector (the earlier model cited in the seed's introduction, Sec. 1).

The oscillator of the free-mass drill (seed Sec. 2) is replaced by a support of infinite
mass: its centre stays at the stand-off d, so the plunger tip moves as

    u(t) = d − u0 cos Ωt                                   (Eq. 1 with x(t) = d)

and the ball (ÿ = −g between impacts, Eq. 5) bounces between the tip above it and the
deflector at height 0 below it. Because d > u0 the tip never reaches the deflector: there
is no pinch, no stack contact, and a ball that comes to rest on the deflector stays there
for ever. The map goes from one ball–plunger contact to the next; its state is two-
dimensional, z = (φ, ẏ⁺), with φ = Ωt mod 2π the phase of the contact (the ball is then at
the tip height d − u0 cos φ) and ẏ⁺ ≤ u0Ω sin φ the ball's velocity just after it.

Contact rules: those of the free-mass drill (docs/contact_rules.md) in the limit μ → ∞,
preload balancing gravity:

* plunger impact (Eqs. 21–25, physics.md (2)): r⁺ = −α1 r⁻ for the relative velocity
  r = p − ẏ with the tip velocity p = u0Ω sin φ; the tip's velocity does not change;
* deflector impacts (Eqs. 16–17, 28): ẏ → −α2 ẏ, impulse (1 + α2)|ẏ|, energy
  ½(1 − α2²)ẏ² per unit ball mass;
* Zeno rest at the deflector: after a bounce at upward speed w the remaining bounces end
  with the ball at rest after T_rest = 2w/(g(1 − α2)) and stay below h_w = w²/(2g). When
  the tip stays above h_w for that time (certified: d − u0 ≥ h_w, or a certified lower
  bound of `vibrojax.events.safe_step` on the tip height), the tail is summed in closed
  form (impulse (1 + α2)w/(1 − α2), energy ½w²) and the step ends with status STUCK:
  the ball rests on the deflector for ever. There is no next contact state: the step
  returns its input, ``flight_time = inf`` and ``rest_time`` the (finite) time into the
  step at which the ball came to rest; the impulse counts the impacts up to then (the
  support impulse g per unit time that follows is not counted: it is unbounded);
* chatter and sticking at the plunger (docs/contact_rules.md, "Sticking"): the gap's
  curvature at a contact is κ = (u0Ω² cos φ + g)/(ℓΩ²); the ball sticks when κ < 0 (the
  tip accelerates downward faster than g) and the chatter would last at most T_c. A stuck
  ball is carried (ÿ = ü, contact force m(−g − u0Ω² cos Ωt) ≥ 0: physics.md's carry with
  μ → ∞, preload −g) until u0Ω² cos φ rises through −g, at φ_rel = 2π − arccos(−g/(u0Ω²));
  the carried ball cannot reach the deflector (d > u0), so the carry is closed form
  (status CARRIED, output (φ_rel, u0Ω sin φ_rel), no root finding);
* grazing, budget and invalid inputs: as for the free-mass drill (GRAZING when the
  approach speed is at most 8√eps ℓΩ; BUDGET and INVALID return the input unchanged).

Statuses are those of `vibrojax.models.free_mass.Status`; PINCH and LANDED cannot occur
(the tip never comes down onto the deflector), STUCK means "rests on the deflector for
ever" as above.

Units inside the map: time in 1/Ω, lengths in ℓ = u0 + g/Ω² (so u0 = 0 is allowed),
velocities in ℓΩ; then A = u0/ℓ, ε = g/(ℓΩ²) and A + ε = 1, the Lipschitz constant of the
gap's slope. The gap between tip and ball on a flight segment is exactly the form of
`vibrojax.events`:

    G(σ) = U(σ) − Y(σ) = c0 + c1 σ + (ε/2) σ² − A cos(φ + σ),     G(0) = 0, G'(0) = r,

so the root finder, its certified steps and its exact Taylor shifts are reused unchanged.
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
from jax import lax

from ..boxes import BoxGrid
from ..events import contact_step, materialize, safe_step, shift_trig, taylor_shift
from ..setoriented import Map
from .free_mass import STICK_TIME, Status

__all__ = [
    "DEFAULT_STANDOFF",
    "OBSERVABLES",
    "FixedImpactInfo",
    "FixedOscillator",
    "admissible",
    "box_map",
    "default_grid",
    "impact_map",
    "speed_bound",
]

TWO_PI = 2.0 * math.pi
GRAZE_FACTOR = 8.0  # a contact with |relative velocity| ≤ 8·sqrt(eps) (in ℓΩ) is grazing
DEFAULT_RETRY = ((16, 1 / 8), (64, 1 / 64), (2048, 1 / 1024))
#: Default stand-off d (m): 100 µm, ten amplitudes of the seed's example (u0 = 10 µm). There
#: the map has a stable motion with one impact on each side per period, the ball's rest on
#: the deflector as a second (absorbing) outcome, and a chaotic saddle between their basins
#: (experiments/fixed_oscillator.py); at 60 µm a period-2 motion attracts almost everything.
DEFAULT_STANDOFF = 100e-6


def _check(name: str, value: float, ok: bool, allowed: str) -> None:
    if not (isinstance(value, (int, float)) and math.isfinite(value) and ok):
        raise ValueError(f"FixedOscillator.{name} = {value!r} is invalid: allowed {allowed}")


class FixedOscillator(eqx.Module):
    """The impact oscillator with the plunger at a fixed stand-off (SI units; defaults:
    the seed's example with the oscillator held at d = `DEFAULT_STANDOFF`).

    Attributes:
        u0: plunger vibration amplitude (m), ≥ 0.
        frequency: excitation frequency f (Hz), Ω = 2πf, > 0.
        standoff: d (m), the height of the oscillator's centre above the deflector; the tip
            is at d − u0 cos Ωt. d > u0: the tip never reaches the deflector (a rigid support
            of infinite mass cannot pinch the ball).
        alpha1: restitution coefficient ball–plunger (Eq. 21), in [0, 1].
        alpha2: restitution coefficient ball–deflector (Eq. 16), in [0, 1].
        gravity: g (m/s²), > 0.
    """

    u0: float = 10e-6
    frequency: float = 20e3
    standoff: float = DEFAULT_STANDOFF
    alpha1: float = 0.9
    alpha2: float = 0.7
    gravity: float = 9.81

    def __check_init__(self):
        # Only validate concrete Python numbers (traced values pass through for grad/vmap).
        vals = {k: getattr(self, k) for k in
                ("u0", "frequency", "standoff", "alpha1", "alpha2", "gravity")}
        if not all(isinstance(v, (int, float)) for v in vals.values()):
            return
        _check("u0", vals["u0"], vals["u0"] >= 0, "u0 >= 0 (m)")
        _check("frequency", vals["frequency"], vals["frequency"] > 0, "frequency > 0 (Hz)")
        _check("standoff", vals["standoff"], vals["standoff"] > vals["u0"],
               f"standoff > u0 = {vals['u0']!r} (m): the tip must not reach the deflector")
        _check("alpha1", vals["alpha1"], 0 <= vals["alpha1"] <= 1, "0 <= alpha1 <= 1")
        _check("alpha2", vals["alpha2"], 0 <= vals["alpha2"] <= 1, "0 <= alpha2 <= 1")
        _check("gravity", vals["gravity"], vals["gravity"] > 0, "gravity > 0 (m/s^2)")

    @property
    def omega(self):
        return 2.0 * math.pi * self.frequency

    @property
    def length_scale(self):
        """ℓ = u0 + g/Ω² (m)."""
        return self.u0 + self.gravity / self.omega**2

    def scales(self):
        """(ℓ, Ω, ℓΩ): length, rate and velocity units of the dimensionless map."""
        ell = self.length_scale
        return ell, self.omega, ell * self.omega

    def dimensionless(self):
        """(A, ε, D) = (u0/ℓ, g/(ℓΩ²), d/ℓ); A + ε = 1."""
        ell = self.length_scale
        return self.u0 / ell, self.gravity / (ell * self.omega**2), self.standoff / ell

    def to_dict(self) -> dict:
        """The parameters as plain Python values; ``FixedOscillator(**d)`` rebuilds it."""
        return {k: float(getattr(self, k)) for k in
                ("u0", "frequency", "standoff", "alpha1", "alpha2", "gravity")}


class FixedImpactInfo(NamedTuple):
    """What happened during one step of `impact_map` (SI units, per unit ball mass).

    The fields of `vibrojax.ImpactInfo` that make sense here, plus the plunger's impulse;
    ``pinch_time`` and ``carry_time`` are dropped (no pinch; a carry is a step of its own,
    status CARRIED, whose flight time is the carry). Per step the ball's momentum balance
    ``deflector_impulse + plunger_impulse − g·flight_time = ẏ_next − ẏ`` holds exactly
    (steps with status OK, GRAZING, STICKING, CARRIED).
    """

    flight_time: jax.Array  #: time to the next ball–plunger contact state (s; inf: STUCK)
    deflector_hits: jax.Array  #: deflector impacts resolved explicitly (Zeno tails not counted)
    deflector_impulse: jax.Array  #: Σ (1+α2)|v_in| over deflector impacts, Zeno tail included (m/s)
    deflector_energy: jax.Array  #: Σ ½(1−α2²) v_in² over deflector impacts (J/kg)
    plunger_impulse: jax.Array  #: impulse of the plunger on the ball in the step (≤ 0 but for
    #: the rounding-level plastic closure of a chatter; the carry's push included) (m/s)
    status: jax.Array  #: a `Status` code (OK, GRAZING, STICKING, CARRIED, STUCK, BUDGET, INVALID)
    impact_speed: jax.Array  #: relative approach speed at the final contact (m/s; 0: none)
    rest_time: jax.Array  #: time into the step at which the ball came to rest (s; inf: never)
    iterations: jax.Array  #: root-finder iterations used


class _Consts(NamedTuple):
    """The model in the map's units (length ℓ, time 1/Ω)."""

    A: jax.Array  #: plunger amplitude u0/ℓ
    eps_g: jax.Array  #: gravity g/(ℓΩ²)
    D: jax.Array  #: stand-off d/ℓ
    a1: jax.Array  #: restitution ball–plunger α1
    a2: jax.Array  #: restitution ball–deflector α2
    c2: jax.Array  #: quadratic coefficient of the gap tip − ball, ε/2
    kappa_tol: jax.Array  #: rounding level of the sticking curvature κ
    eps: float  #: machine epsilon of the dtype


def _constants(model: FixedOscillator, dt) -> _Consts:
    A, eg, D = (jnp.asarray(v, dt) for v in model.dimensionless())
    eps = float(jnp.finfo(dt).eps)
    return _Consts(A, eg, D, jnp.asarray(model.alpha1, dt), jnp.asarray(model.alpha2, dt),
                   0.5 * eg, 64.0 * eps * (A + eg), eps)


def _stick(k: _Consts, r, kappa, sphi):
    """The sticking predicate (docs/contact_rules.md): κ < 0 and the chatter that r starts,
    2r/(|κ|(1 − α1)), lasts at most T_c; at rounding level (|κ| ≤ κ_tol) the sign of
    dκ/dφ = −A sin φ decides."""
    pulls = (kappa < -k.kappa_tol) | ((kappa <= k.kappa_tol) & (sphi > 0))
    return pulls & (r <= 0.5 * (1.0 - k.a1) * jnp.abs(kappa) * STICK_TIME)


def _release(k: _Consts, ph):
    """(φ_rel, time from ph to it) of a carried ball: cos φ rises through −ε/A there,
    φ_rel = 2π − arccos(−ε/A); time inf when A ≤ ε (the tip never pulls away)."""
    ratio = -k.eps_g / jnp.where(k.A > 0, k.A, 1.0)
    can = (k.A > 0) & (ratio > -1.0)
    ph_rel = TWO_PI - jnp.arccos(jnp.where(can, ratio, 0.0))
    return ph_rel, jnp.where(can, jnp.mod(ph_rel - ph, TWO_PI), jnp.inf)


class _Flight(NamedTuple):
    """The root finder's state, one entry per lane (dimensionless; see vibrojax.events)."""

    g0: jax.Array  #: gap tip − ball at the current point
    g1: jax.Array  #: its rate (the relative velocity)
    cph: jax.Array  #: cos of the current phase (rotated along with each step)
    sph: jax.Array  #: sin of the current phase
    s: jax.Array  #: time since the start of the step
    rem: jax.Array  #: time left to the next deflector impact of this flight segment
    vin: jax.Array  #: the ball's speed at that impact
    zeno: jax.Array  #: a step certified in advance (a leg's first step; 0: none)
    hits: jax.Array  #: deflector impacts so far (int32)
    imp: jax.Array  #: deflector impulse so far
    eng: jax.Array  #: deflector energy so far
    rest_at: jax.Array  #: time at which the ball comes to rest for ever (inf: not)
    done: jax.Array  #: the lane has finished: plunger contact found, or at rest (bool)
    iters: jax.Array  #: root-finder iterations used (int32)


class _Start(NamedTuple):
    """The step's starting quantities (dimensionless)."""

    ph: jax.Array  #: phase in [0, 2π)
    V: jax.Array  #: ball velocity (after the plastic fix of a slightly closing contact)
    valid: jax.Array  #: finite and not moving into the plunger (within rounding)
    carry: jax.Array  #: the ball sticks to the tip: a carry (closed form) follows


def _opaque_one(x):
    """The int 1 computed from data (as in free_mass: keeps `materialize`'s stages apart)."""
    x0 = x.reshape(-1)[0]
    if jnp.issubdtype(x0.dtype, jnp.integer):
        return 1 + jnp.minimum(x0, 0).astype(jnp.int32)
    return 1 + jnp.minimum(jnp.isnan(x0).astype(jnp.int32), 0)


def _start(k: _Consts, z) -> tuple[_Start, _Flight]:
    """Contact conditions at the start of the step and the first certified step."""
    ph = jnp.mod(z[:, 0], TWO_PI)
    V = z[:, 1]
    one = _opaque_one(z)
    cph, sph = materialize(lambda p: (jnp.cos(p), jnp.sin(p)), (ph,), one)
    p = k.A * sph
    r = p - V
    tol_r = 1e-9 + 8 * k.eps * (1 + jnp.abs(V))
    valid = jnp.all(jnp.isfinite(z), axis=-1) & (r >= -tol_r)
    # A slightly closing contact is made plastic: the ball takes the tip's velocity.
    V = jnp.minimum(V, p)
    r = jnp.maximum(r, 0.0)
    carry = valid & _stick(k, r, k.A * cph + k.eps_g, sph)
    # Flight to the deflector from the height Y = D − A cos φ > 0 (Eq. 28, stable form).
    Y = k.D - k.A * cph
    Din = jnp.sqrt(V * V + 2.0 * k.eps_g * Y)
    sw = jnp.where(V > 0, (V + Din) / k.eps_g, 2.0 * Y / jnp.where(Din - V > 0, Din - V, 1.0))
    zero = jnp.zeros_like(ph)
    h0 = materialize(contact_step, (zero, r, k.c2, k.A, cph, sph, k.kappa_tol), one)
    f = _Flight(g0=zero, g1=r, cph=cph, sph=sph, s=zero, rem=sw, vin=Din, zeno=h0,
                hits=jnp.zeros(ph.shape, jnp.int32), imp=zero, eng=zero,
                rest_at=jnp.full_like(ph, jnp.inf), done=~valid | carry,
                iters=jnp.zeros(ph.shape, jnp.int32))
    return _Start(ph, V, valid, carry), f


def _iterate(k: _Consts, c: _Flight) -> _Flight:
    """One certified step of every unfinished lane (see vibrojax.events)."""
    act = ~c.done
    one = _opaque_one(c.iters)

    def step(g0, g1, cph, sph, zeno, s, rem):
        h = safe_step(g0, g1, k.c2, k.A, cph, sph)
        forced = zeno > 0  # a step certified earlier (the first step of the step's leg)
        converged = (h <= 16.0 * k.eps * s) & ~forced
        h = jnp.where(forced, zeno, h)
        at_end = h >= rem
        # Near a simple root the quadratic step is Newton's from below: the root lies
        # within L h²/|g1| beyond the new point (L = 2c2 + A); below the tolerance the lane
        # is done after this move.
        lip = 2.0 * k.c2 + k.A
        near = (~forced & ~converged & ~at_end & (g1 < 0)
                & (lip * h * h <= -g1 * 16.0 * k.eps * (s + h)))
        return jnp.where(converged, 0.0, jnp.minimum(h, rem)), converged | near, at_end

    h, converged, at_end = materialize(
        step, (c.g0, c.g1, c.cph, c.sph, c.zeno, c.s, c.rem), one)
    g0, g1, cph, sph = materialize(
        lambda *a: taylor_shift(*a, shift_trig(a[-1])), (c.g0, c.g1, k.c2, k.A, c.cph, c.sph, h),
        one)
    s = c.s + h
    rem = c.rem - h

    # Deflector impact at the end of a flight segment (Eqs. 16-17): the gap is the tip height.
    bounce = at_end & ~converged
    vin = c.vin
    w = k.a2 * vin
    U0, U1 = g0, g1 - vin  # tip height and velocity at the impact
    hw = w * w / (2.0 * k.eps_g)
    elastic = k.a2 >= 1.0
    t_rest = jnp.where(elastic, jnp.inf, 2.0 * w / (k.eps_g * jnp.where(elastic, 1.0, 1.0 - k.a2)))
    # Zeno closure: the tip stays above every later bounce until the ball rests.
    close = materialize(
        lambda U0, U1, cph, sph, bounce: bounce & (
            (w <= 0) | (~elastic & (k.D - k.A >= hw))
            | ((U0 - hw >= 0) & (safe_step(U0 - hw, U1, 0.0 * k.c2, k.A, cph, sph) >= t_rest))),
        (U0, U1, cph, sph, bounce), one)
    hits = c.hits + bounce.astype(jnp.int32)
    imp = c.imp + jnp.where(bounce, (1.0 + k.a2) * vin, 0.0)
    eng = c.eng + jnp.where(bounce, 0.5 * (1.0 - k.a2 * k.a2) * vin * vin, 0.0)
    tail = jnp.where(elastic, 0.0, (1.0 + k.a2) * w / jnp.where(elastic, 1.0, 1.0 - k.a2))
    imp = imp + jnp.where(close, tail, 0.0)
    eng = eng + jnp.where(close, 0.5 * w * w, 0.0)
    g1 = jnp.where(bounce, U1 - w, g1)
    rem = jnp.where(bounce, 2.0 * w / k.eps_g, rem)
    vin = jnp.where(bounce, w, vin)
    rest_at = jnp.where(close, s + jnp.where(w > 0, t_rest, 0.0), c.rest_at)
    zero = jnp.zeros_like(h)
    new = _Flight(g0, g1, cph, sph, s, rem, vin, zero, hits, imp, eng, rest_at,
                  converged | close, c.iters + 1)
    return jax.tree_util.tree_map(lambda n, o: jnp.where(act, n, o), new, c)


def _run(k: _Consts, c: _Flight, n: int) -> _Flight:
    """At most n iterations; stops early once every lane is done."""
    def cond(state):
        i, cc = state
        return (i < n) & jnp.any(~cc.done)

    return lax.while_loop(cond, lambda st: (st[0] + 1, _iterate(k, st[1])), (0, c))[1]


def _retry(k: _Consts, c: _Flight, extra: int, m: int) -> _Flight:
    """Give every unfinished lane up to ``extra`` more iterations, m lanes at a time
    (gathered into a buffer, as in the free-mass map)."""
    n = c.done.shape[0]

    def body(state):
        r, c, tried = state
        pending = ~c.done & ~tried
        idx = jnp.nonzero(pending, size=m, fill_value=0)[0]
        real = pending[idx]
        sub = _run(k, jax.tree_util.tree_map(lambda x: x[idx], c), extra)
        c = jax.tree_util.tree_map(
            lambda full, part: full.at[idx].set(jnp.where(real, part, full[idx])), c, sub)
        return r + 1, c, tried.at[idx].set(tried[idx] | real)

    def cond(state):
        r, c, tried = state
        return (r < -(-n // m)) & jnp.any(~c.done & ~tried)

    return lax.while_loop(cond, body, (0, c, jnp.zeros(n, bool)))[1]


def _finish(k: _Consts, z, st: _Start, c: _Flight):
    """The next state and the info (dimensionless) from the final loop state."""
    ph = jnp.mod(st.ph + c.s, TWO_PI)
    cph, sph = jnp.cos(ph), jnp.sin(ph)
    rested = c.rest_at < jnp.inf

    # (1) plunger impact (Eqs. 21-25 with an immovable tip, physics.md (2)).
    gin = jnp.minimum(c.g1, 0.0)  # approach rate (a grazing non-approach transfers nothing)
    vb = -c.vin + k.eps_g * c.rem  # the ball's velocity at the contact
    p = k.A * sph
    rplus = -k.a1 * gin
    v_p = p - rplus
    stick = _stick(k, rplus, k.A * cph + k.eps_g, sph)
    graze = -gin <= GRAZE_FACTOR * math.sqrt(k.eps)
    st_p = jnp.where(stick, Status.STICKING, jnp.where(graze, Status.GRAZING, Status.OK))

    # (2) carry (closed form): the ball follows the tip until φ_rel.
    ph_rel, t_rel = _release(k, st.ph)
    v_rel = k.A * jnp.sin(ph_rel)
    j_carry = v_rel - st.V + k.eps_g * t_rel  # ball momentum: Δẏ = −ε t + J

    carry = st.carry
    out_ph = jnp.where(carry, ph_rel, ph)
    out_v = jnp.where(carry, v_rel, v_p)
    status = jnp.where(carry, Status.CARRIED, jnp.where(rested, Status.STUCK, st_p))
    finished = c.done & st.valid
    status = jnp.where(~st.valid, Status.INVALID, jnp.where(finished, status, Status.BUDGET))
    keep = ~finished | (rested & ~carry)  # input returned: BUDGET, INVALID, STUCK
    zero = jnp.zeros_like(c.s)
    flight = jnp.where(carry, t_rel, jnp.where(rested, jnp.inf, c.s))
    ok = finished & ~rested
    pl_imp = jnp.where(carry, j_carry, v_p - vb)
    info = FixedImpactInfo(  # dimensionless here; impact_map converts to SI units
        flight_time=jnp.where(finished, flight, zero),
        deflector_hits=jnp.where(finished, c.hits, 0),
        deflector_impulse=jnp.where(finished, c.imp, zero),
        deflector_energy=jnp.where(finished, c.eng, zero),
        plunger_impulse=jnp.where(ok, pl_imp, zero),
        status=status.astype(jnp.int32),
        impact_speed=jnp.where(ok & ~carry, -gin, zero),
        rest_time=jnp.where(finished & rested, c.rest_at, jnp.inf),
        iterations=c.iters)
    zn = jnp.stack([jnp.where(keep, z[:, 0], out_ph), jnp.where(keep, z[:, 1], out_v)], axis=-1)
    return zn, info


@functools.partial(jax.jit, static_argnames=("budget", "retry"))
def impact_map(model: FixedOscillator, z, *, budget: int = 8, retry: tuple = DEFAULT_RETRY):
    """One step of the impact map of the fixed-stand-off oscillator (see the module doc).

    Args:
        model: the parameters.
        z: array (..., 2) of (φ [rad], ẏ⁺ [m/s]) just after a ball–plunger contact (the
            ball at the tip height d − u0 cos φ, ẏ⁺ ≤ u0Ω sin φ). float32 or float64; the
            result has the same dtype.
        budget: certified root-finder iterations for every lane.
        retry: tiers ((iterations, fraction), ...): after the budget, every unfinished lane
            gets that many more iterations, gathered ceil(fraction · N) lanes at a time, so
            that the others do not pay. Lanes still unfinished return status BUDGET.

    Returns:
        (z_next, info): z_next like z, info a `FixedImpactInfo` of arrays z.shape[:-1].
        BUDGET, INVALID and STUCK lanes return their input bit for bit.

    Guarantee: as for `vibrojax.impact_map`, every root-finder step is bounded by a
    certified lower bound on the distance to the first zero of the gap, so no earlier
    contact is skipped. Pure and jitted; one compilation serves all parameter values of a
    shape and dtype.
    """
    z = jnp.asarray(z)
    if z.shape[-1:] != (2,):
        raise ValueError(f"fixed_oscillator.impact_map: z must have shape (..., 2), got {z.shape}")
    if not jnp.issubdtype(z.dtype, jnp.floating):
        z = z.astype(jnp.result_type(float))
    dt = z.dtype
    batch = z.shape[:-1]
    zf = z.reshape(-1, 2)
    _, _, vel = (jnp.asarray(v, dt) for v in model.scales())
    zd = jnp.stack([zf[:, 0], zf[:, 1] / vel], axis=-1)
    k = _constants(model, dt)
    st, c = _start(k, zd)
    c = _run(k, c, budget)
    for extra, frac in retry:
        c = _retry(k, c, extra, max(1, math.ceil(frac * zf.shape[0])))
    zn, info = _finish(k, zd, st, c)
    tscale = jnp.asarray(1.0 / model.omega, dt)
    zn = jnp.stack([zn[:, 0], zn[:, 1] * vel], axis=-1)
    returned = ((info.status == Status.BUDGET) | (info.status == Status.INVALID)
                | (info.status == Status.STUCK))
    zn = jnp.where(returned[:, None], zf, zn)  # bit-exact input, not a rescaled copy
    out = info._replace(
        flight_time=info.flight_time * tscale, deflector_impulse=info.deflector_impulse * vel,
        deflector_energy=info.deflector_energy * vel * vel,
        plunger_impulse=info.plunger_impulse * vel, impact_speed=info.impact_speed * vel,
        rest_time=info.rest_time * tscale)
    return zn.reshape(batch + (2,)), FixedImpactInfo(*(x.reshape(batch) for x in out))


# ---------------------------------------------------------------------------------------------
# The set-oriented view: a batched Map on a (φ, ẏ) grid.
# ---------------------------------------------------------------------------------------------
#: Per-step quantities returned by :func:`box_map` (per unit ball mass, SI units).
OBSERVABLES = (
    "flight_time",  # s
    "deflector_impulse",  # m/s
    "deflector_energy",  # J/kg
    "deflector_hits",  # explicitly resolved deflector impacts
    "plunger_impulse",  # m/s (≤ 0)
    "momentum_in",  # ẏ of the state (m/s)
    "momentum_out",  # ẏ of the image (m/s)
)


def speed_bound(model: FixedOscillator) -> float:
    """A speed s* (m/s) such that the states with ẏ⁺ ≥ −s* form an absorbing region of the map.

    After a plunger impact ẏ⁺ = (1 + α1)p − α1 ẏ⁻ with |p| ≤ u0Ω and ẏ⁻ ≥ p the ball's
    arrival velocity. A ball arriving downwards (ẏ⁻ ≤ 0) is caught by a tip moving down
    faster, |ẏ⁻| ≤ |p|, so −ẏ⁺ ≤ (1 + α1)u0Ω; one arriving upwards without a deflector
    impact left the tip upwards, ẏ⁻ ≤ u0Ω; one arriving upwards after a deflector impact
    has ẏ⁻ ≤ α2 (s² + 2g(d + u0))^½ when it left the tip at speed s (energy; more bounces
    only take energy away). Hence s' ≤ c + max(α1 u0Ω, β (s² + h)^½) with
    c = (1 + α1)u0Ω, β = α1α2, h = 2g(d + u0), whose fixed point is

        s* = max((1 + 2α1) u0Ω, [c + β (c² + (1 − β²) h)^½] / (1 − β²)),

    and s ≤ s* implies s' ≤ s*. Infinite when α1 = α2 = 1.
    """
    w = float(model.u0) * float(model.omega)
    a1, a2 = float(model.alpha1), float(model.alpha2)
    c = (1.0 + a1) * w
    beta = a1 * a2
    h = 2.0 * float(model.gravity) * (float(model.standoff) + float(model.u0))
    if beta >= 1.0:
        return math.inf
    s = (c + beta * math.sqrt(c * c + (1.0 - beta * beta) * h)) / (1.0 - beta * beta)
    return max((1.0 + 2.0 * a1) * w, s)


def default_grid(model: FixedOscillator, margin: float = 0.05) -> BoxGrid:
    """The box grid [0, 2π) × [−(1 + margin) s*, (1 + margin) u0Ω) of (φ, ẏ⁺), phase periodic.

    s* = `speed_bound` (the region ẏ⁺ ≥ −s* is absorbing, so it holds the global
    attractor); ẏ⁺ ≤ u0Ω sin φ ≤ u0Ω for every post-contact state. ValueError when the
    bound is infinite (α1 = α2 = 1): give the grid yourself then.
    """
    s = speed_bound(model)
    if not math.isfinite(s):
        raise ValueError("default_grid: no speed bound for alpha1 = alpha2 = 1; build the "
                         "BoxGrid yourself")
    if not margin >= 0:
        raise ValueError(f"default_grid: margin must be >= 0, got {margin!r}")
    w = float(model.u0) * float(model.omega)
    top = (1.0 + margin) * w if w > 0 else margin * s + 1e-12
    return BoxGrid([0.0, -(1.0 + margin) * s], [TWO_PI, top], periodic=[True, False])


def admissible(model: FixedOscillator):
    """Batched predicate ``(B, 2) -> (B,)``: ẏ⁺ ≤ u0Ω sin φ (the ball does not move into the
    tip; the map's own test adds a rounding tolerance)."""
    w = float(model.u0) * float(model.omega)

    def ok(z: jax.Array) -> jax.Array:
        return z[:, 1] <= w * jnp.sin(z[:, 0])

    return ok


def box_map(model: FixedOscillator, *, observables: bool = True, budget: int | None = None,
            retry: tuple | None = None) -> Map:
    """The impact map as a batched box map ``(B, 2) -> (B, 2)`` for the set-oriented engine.

    Lanes that do not give a next contact state map to NaN, so the engine drops them:
    BUDGET, INVALID, and STUCK (the ball rests on the deflector for ever: an escape to an
    absorbing state outside the state space). With ``observables`` the map returns
    ``(images, values)``, values ``(B, 7)`` as in :data:`OBSERVABLES`. ``budget`` and
    ``retry`` go to :func:`impact_map`.
    """
    bad_codes = jnp.asarray([int(Status.BUDGET), int(Status.INVALID), int(Status.STUCK)])
    opts = {}
    if budget is not None:
        opts["budget"] = int(budget)
    if retry is not None:
        opts["retry"] = tuple(retry)

    def f(z: jax.Array):
        zn, info = impact_map(model, z, **opts)
        bad = jnp.isin(info.status, bad_codes)
        images = jnp.where(bad[:, None], jnp.nan, zn)
        if not observables:
            return images
        values = jnp.stack([info.flight_time, info.deflector_impulse, info.deflector_energy,
                            info.deflector_hits.astype(z.dtype), info.plunger_impulse,
                            z[:, 1], zn[:, 1]], axis=-1)
        return images, jnp.where(bad[:, None], jnp.nan, values)

    return Map(f, batched=True, admissible=admissible(model),
               observables=OBSERVABLES if observables else ())
