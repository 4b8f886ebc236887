"""The four-dimensional free-mass drill of the seed (Sec. 2) and its impact map.

A free ball of mass m bounces between the plunger (tip of a piezoelectric
oscillator of mass M = μm vibrating as ū = u0 cos Ωt about its centre x) above
it and a fixed deflector (the drill stem) at height 0 below it. The map goes from
one ball–plunger contact to the next; its state is z = (φ, x, ẋ⁺, ẏ⁺) with the
phase φ = Ωt mod 2π replacing the impact time (the system is 2π/Ω-periodic).

The exact rules for every contact case (multiple plunger impacts, deflector
bounces, Zeno rest, the pinch, stack contact, chatter and sticking, grazing) are
in ``docs/contact_rules.md``; the corrections of physics.md are cited as
"physics.md (n)". All computations are dimensionless (time Ωt, lengths ℓ,
velocities ℓΩ with ℓ = u0 + (g + |F_A/M|)/Ω²).
"""

from __future__ import annotations

import enum
import functools
import math
from functools import partial
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from ..events import (
    contact_step,
    implicit_root,
    materialize,
    parabola_cosine,
    safe_step,
    shift_trig,
    taylor_shift,
    trig,
)

__all__ = [
    "CHATTER_MARGIN",
    "PINCH_RULES",
    "STICK_TIME",
    "FreeMassDrill",
    "ImpactInfo",
    "Leg",
    "LegEnd",
    "PinchOutcome",
    "Status",
    "impact_map",
    "pinch_chatter_bound",
    "pinch_outcome",
    "simultaneous_pinch",
]

TWO_PI = 2.0 * math.pi
STICK_TIME = 1e-6  # T_c: chatter lasting at most this (in 1/Ω) is closed as sticking
CHATTER_MARGIN = 2.0  # safety factor of the sequential pinch's chatter bound (pinch_chatter_bound)
GRAZE_FACTOR = 8.0  # a contact with |relative velocity| ≤ 8·sqrt(eps) (in ℓΩ) is grazing
PINCH_ITERS = 4096  # explicit sub-impacts of the pinch sequence (once per model)
SQUEEZE_ITERS = 256  # explicit sub-impacts of a per-lane pinch (squeezed ball)
SQUEEZE_HEIGHT = 1e-8  # ball height (in ℓ) below which a ball moving down is squeezed
PINCH_RULES = ("sequential", "simultaneous")  # values of FreeMassDrill.pinch_rule



class Leg(enum.IntEnum):
    """The kind of motion a lane of the root finder is following (its gap function)."""

    FLIGHT = 0  #: ball in free flight towards the deflector or the plunger (gap: tip − ball)
    REST = 1  #: ball resting on the deflector, the tip coming down on it (gap: tip height)
    CARRY = 2  #: ball sticking to the tip, carried until the tip's acceleration releases it


class LegEnd(enum.IntEnum):
    """How a lane's search ended (turned into a `Status` by ``_finish``)."""

    NONE = 0  #: not finished (within the budget)
    PLUNGER = 1  #: an ordinary ball–plunger impact
    PINCH = 2  #: the tip landed on the resting ball (a pinch between tip and deflector)
    CARRY_PINCH = 3  #: the carried ball reached the deflector (a pinch)
    RELEASE = 4  #: the carried ball was released (the tip accelerates away)
    SQUEEZE = 5  #: the state was already a pinch (ball squeezed, moving into the deflector)


class Status(enum.IntEnum):
    """Outcome of one map step (``info.status``)."""

    OK = 0  #: ordinary ball–plunger impact (after any number of deflector impacts)
    GRAZING = 1  #: contact at relative speed ≤ 8√eps ℓΩ: within rounding of a tangency
    STICKING = 2  #: impact left the ball stuck to the plunger (chatter closed); next step carries
    CARRIED = 3  #: the ball was carried by the plunger and released with zero relative velocity
    PINCH = 4  #: plunger landed on the resting ball; the sub-impact sequence separated
    LANDED = 5  #: pinch ended plastically; stack contact until release (output = release state)
    STUCK = 6  #: stack never releases ((g + F_A/M) ≥ u0Ω²): absorbing state, flight time 0
    BUDGET = 7  #: iteration budget exhausted: input state returned, retry with a larger budget
    INVALID = 8  #: input violates the contact conditions or is not finite: returned unchanged


def _check(name: str, value: float, ok: bool, allowed: str) -> None:
    if not (isinstance(value, (int, float)) and math.isfinite(value) and ok):
        raise ValueError(f"FreeMassDrill.{name} = {value!r} is invalid: allowed {allowed}")


class FreeMassDrill(eqx.Module):
    """Parameters of the free-mass drill in SI units (defaults: the seed's example).

    Attributes:
        u0: plunger vibration amplitude (m), ≥ 0.
        frequency: excitation frequency f (Hz), Ω = 2πf, > 0.
        mass_ratio: μ = M/m, oscillator mass over free-mass mass, > 0.
        alpha1: restitution coefficient ball–plunger (Eq. 21), in [0, 1].
        alpha2: restitution coefficient ball–deflector (Eq. 16), in [0, 1].
        preload: F_A/M (m/s²), > −gravity (physics.md (1): the text's "F_A · M").
        gravity: g (m/s²), > 0.
        pinch_rule: how a pinch (plunger landing on the resting ball, carried ball
            reaching the deflector) is resolved, one of `PINCH_RULES`: "sequential"
            (default; the two impact laws in turn, `pinch_outcome`) or "simultaneous"
            (both contacts at once, `simultaneous_pinch`). Static: part of the
            pytree structure, so jit compiles once per rule. docs/contact_rules.md.
    """

    u0: float = 10e-6
    frequency: float = 20e3
    mass_ratio: float = 200.0
    alpha1: float = 0.9
    alpha2: float = 0.7
    preload: float = 10.0
    gravity: float = 9.81
    pinch_rule: str = eqx.field(static=True, default="sequential")

    def __check_init__(self):
        if not (isinstance(self.pinch_rule, str) and self.pinch_rule in PINCH_RULES):
            raise ValueError(f"FreeMassDrill.pinch_rule = {self.pinch_rule!r} is invalid: "
                             f"allowed one of {PINCH_RULES}")
        # Only validate concrete Python numbers (traced values pass through for grad/vmap).
        vals = {k: getattr(self, k) for k in
                ("u0", "frequency", "mass_ratio", "alpha1", "alpha2", "preload", "gravity")}
        if not all(isinstance(v, (int, float)) for v in vals.values()):
            return
        _check("u0", vals["u0"], vals["u0"] >= 0, "u0 >= 0 (m)")
        _check("frequency", vals["frequency"], vals["frequency"] > 0, "frequency > 0 (Hz)")
        _check("mass_ratio", vals["mass_ratio"], vals["mass_ratio"] > 0, "mass_ratio > 0")
        _check("alpha1", vals["alpha1"], 0 <= vals["alpha1"] <= 1, "0 <= alpha1 <= 1")
        _check("alpha2", vals["alpha2"], 0 <= vals["alpha2"] <= 1, "0 <= alpha2 <= 1")
        _check("gravity", vals["gravity"], vals["gravity"] > 0, "gravity > 0 (m/s^2)")
        _check("preload", vals["preload"], vals["preload"] > -vals["gravity"],
               f"preload > -gravity = {-vals['gravity']} (m/s^2)")

    # ---- derived, dimensionless quantities -------------------------------------------------
    @property
    def omega(self):
        return 2.0 * math.pi * self.frequency

    @property
    def length_scale(self):
        """ℓ = u0 + (g + |F_A/M|)/Ω² (m)."""
        return self.u0 + (self.gravity + jnp.abs(self.preload)) / self.omega**2

    def scales(self):
        """(ℓ, Ω, ℓΩ): length, rate and velocity units of the dimensionless map."""
        ell = self.length_scale
        return ell, self.omega, ell * self.omega

    def dimensionless(self):
        """(A, ε, a) = (u0/ℓ, g/(ℓΩ²), (F_A/M)/(ℓΩ²))."""
        ell = self.length_scale
        acc = ell * self.omega**2
        return self.u0 / ell, self.gravity / acc, self.preload / acc

    def to_dict(self) -> dict:
        """The parameters as plain Python values; ``FreeMassDrill(**d)`` rebuilds the model.

        ``pinch_rule`` appears only when it is not the default "sequential", so that
        default models keep the dict (and the result tags, saved files) they had before
        the rule was selectable.
        """
        d = {k: float(getattr(self, k)) for k in
             ("u0", "frequency", "mass_ratio", "alpha1", "alpha2", "preload", "gravity")}
        if self.pinch_rule != "sequential":
            d["pinch_rule"] = self.pinch_rule
        return d


class ImpactInfo(NamedTuple):
    """What happened during one map step (SI units, per unit ball mass)."""

    flight_time: jax.Array  #: time to the next ball–plunger contact state (s)
    deflector_hits: jax.Array  #: deflector impacts resolved explicitly (Zeno tails not counted)
    deflector_impulse: jax.Array  #: Σ (1+α2)|v_in| + support impulses while resting (m/s)
    deflector_energy: jax.Array  #: Σ ½(1−α2²) v_in² over deflector impacts (J/kg)
    status: jax.Array  #: a `Status` code
    impact_speed: jax.Array  #: relative approach speed at the final contact (m/s)
    rest_time: jax.Array  #: time into the step at which the ball came to rest (s; inf: never)
    pinch_time: jax.Array  #: time of the pinch (s; inf: none); flight_time − pinch_time is stack
    carry_time: jax.Array  #: duration of the carry phase at the start of the step (s)
    iterations: jax.Array  #: root-finder iterations used


# ---------------------------------------------------------------------------------------------
# The pinch: sequential sub-impacts, computed once per model for a unit direction.
# ---------------------------------------------------------------------------------------------
class PinchOutcome(NamedTuple):
    """The end of a pinch sequence (dimensionless, per unit ball mass)."""

    v: jax.Array  #: the ball's velocity after the sequence
    q: jax.Array  #: the tip's velocity after it
    impulse: jax.Array  #: deflector impulse
    energy: jax.Array  #: kinetic energy lost at the deflector
    hits: jax.Array  #: explicit deflector sub-impacts
    separated: jax.Array  #: both contacts open at the end (else a plastic landing)
    resolved: jax.Array  #: separated, or the tail was summed in closed form


class _SubImpacts(NamedTuple):
    """Loop state of `pinch_outcome`: velocities scaled by the power of two ``scale``."""

    v: jax.Array  #: ball velocity / scale
    q: jax.Array  #: tip velocity / scale
    imp: jax.Array  #: deflector impulse so far (unscaled)
    eng: jax.Array  #: deflector energy so far (unscaled)
    n: jax.Array  #: deflector sub-impacts so far
    done: jax.Array  #: the contacts have separated
    last_pb: jax.Array  #: the last sub-impact was at the plunger
    scale: jax.Array  #: a power of two keeping max(|v|, |q|) in [1/2, 1)


def pinch_outcome(mu, alpha1, alpha2, v0, q0, iters: int = PINCH_ITERS,
                  early_exit: bool = False) -> PinchOutcome:
    """Resolve the pinch sequence from ball/plunger velocities (v0, q0) (dimensionless).

    While the plunger approaches the ball (q − v < 0) apply the plunger–ball law
    (α1, momentum v + μq conserved); else while the ball moves into the deflector
    (v < 0) reflect it with α2; else stop (both contacts separate). The laws are
    linear and homogeneous, so the outcome for λ(v0, q0), λ > 0, is λ times this one.

    After ``iters`` explicit sub-impacts a sequence that has not separated is in
    its geometric regime (real eigenvalues of the pair map A = BD∘PB): its tail is
    summed in closed form, velocities → 0, impulse = remaining momentum, energy a
    discrete Lyapunov sum Σ (cᵀAᵏz)² (c: the ball row of PB).

    Returns a `PinchOutcome` (v_f, q_f, impulse, energy, n_deflector_subimpacts,
    separated, resolved); ``resolved`` is false when the sequence neither separated nor is geometric
    (complex eigenvalues: it would separate after more than ``iters`` sub-impacts).

    ``early_exit`` (static) stops the loop once (all lanes of a batched call) separated:
    the same result (a separated sequence's state is frozen), much faster under ``vmap``,
    but a ``while_loop``, which reverse mode cannot differentiate.
    """
    dt = jnp.result_type(v0, float)
    mu = jnp.asarray(mu, dt)
    a1 = jnp.asarray(alpha1, dt)
    a2 = jnp.asarray(alpha2, dt)

    def pb(v, q):
        vn = ((1.0 - mu * a1) * v + mu * (1.0 + a1) * q) / (1.0 + mu)
        qn = ((1.0 + a1) * v + (mu - a1) * q) / (1.0 + mu)
        return vn, qn

    def body(_, c):
        # (v, q) are the velocities divided by the power of two ``scale``: the laws are
        # homogeneous, so which contact acts does not depend on the scale, and keeping
        # max(|v|, |q|) in [1/2, 1) stops the geometric decay of a plastic sequence from
        # underflowing (in float32 after ~1800 sub-impacts, which then looked separated).
        # Scaling by powers of two is exact (float64 results agree with unscaled ones to
        # rounding: the compiler may contract the scaled arithmetic differently).
        v, q, scale = c.v, c.q, c.scale
        approach_p = q - v < 0
        approach_d = (~approach_p) & (v < 0)
        vp, qp = pb(v, q)
        vn = jnp.where(approach_p, vp, jnp.where(approach_d, -a2 * v, v))
        qn = jnp.where(approach_p, qp, q)
        imp = c.imp + jnp.where(approach_d, (1.0 + a2) * (-v) * scale, 0.0)
        eng = c.eng + jnp.where(approach_d, 0.5 * (1.0 - a2 * a2) * v * v * scale * scale, 0.0)
        n = c.n + approach_d.astype(c.n.dtype)
        done_n = c.done | ~(approach_p | approach_d)
        big = jnp.maximum(jnp.abs(vn), jnp.abs(qn))
        e = jnp.where((big > 0) & jnp.isfinite(big), jnp.frexp(big)[1], 0)
        vn, qn, scale_n = jnp.ldexp(vn, -e), jnp.ldexp(qn, -e), jnp.ldexp(scale, e)
        new = _SubImpacts(vn, qn, imp, eng, n, done_n, approach_p, scale_n)
        return jax.tree_util.tree_map(lambda old, nw: jnp.where(c.done, old, nw), c, new)

    z = jnp.zeros((), dt)
    init = _SubImpacts(jnp.asarray(v0, dt), jnp.asarray(q0, dt), z, z, jnp.zeros((), jnp.int32),
                       jnp.zeros((), bool), jnp.zeros((), bool), jnp.ones((), dt))
    if early_exit:
        _, out = lax.while_loop(lambda st: (st[0] < iters) & ~jnp.all(st[1].done),
                                lambda st: (st[0] + 1, body(st[0], st[1])), (0, init))
    else:
        out = lax.fori_loop(0, iters, body, init)
    v, q, imp, eng, n, done, last_pb, scale = out
    v, q = v * scale, q * scale  # the velocities themselves (they may underflow now)

    # Closed-form tail (only used when not separated): bring the state to "before PB".
    vin = jnp.where(last_pb & (v < 0), v, 0.0)
    imp_t = (1.0 + a2) * (-vin)
    eng_t = 0.5 * (1.0 - a2 * a2) * vin * vin
    v_b = jnp.where(last_pb & (v < 0), -a2 * v, v)
    # Pair map A = BD·PB on (v, q); c = ball row of PB.
    p11, p12 = (1.0 - mu * a1) / (1.0 + mu), mu * (1.0 + a1) / (1.0 + mu)
    p21, p22 = (1.0 + a1) / (1.0 + mu), (mu - a1) / (1.0 + mu)
    m11, m12, m21, m22 = -a2 * p11, -a2 * p12, p21, p22
    # S = c cᵀ + Aᵀ S A for symmetric S = [[s, t], [t, u]]: a 3×3 linear system.
    lhs = jnp.array([
        [1.0 - m11 * m11, -2.0 * m11 * m21, -m21 * m21],
        [-m11 * m12, 1.0 - (m11 * m22 + m12 * m21), -m21 * m22],
        [-m12 * m12, -2.0 * m12 * m22, 1.0 - m22 * m22],
    ], dtype=dt)
    rhs = jnp.array([p11 * p11, p11 * p12, p12 * p12], dtype=dt)
    s, t, u = jnp.linalg.solve(lhs, rhs)
    eng_tail = 0.5 * (1.0 - a2 * a2) * (s * v_b * v_b + 2.0 * t * v_b * q + u * q * q)
    imp_tail = -(v_b + mu * q)  # momentum → 0
    imp = jnp.where(done, imp, imp + imp_t + imp_tail)
    eng = jnp.where(done, eng, eng + eng_t + eng_tail)
    v = jnp.where(done, v, 0.0)
    q = jnp.where(done, q, 0.0)
    tr, det = m11 + m22, m11 * m22 - m12 * m21
    geometric = tr * tr - 4.0 * det >= 0  # real eigenvalues: no late separation
    return PinchOutcome(v, q, imp, eng, n, done, done | geometric)


# ---------------------------------------------------------------------------------------------
# The pinch: simultaneous rule (generalized Newton law), closed form.
# ---------------------------------------------------------------------------------------------
def simultaneous_pinch(mu, alpha1, alpha2, v0, q0):
    """Both contacts of a pinch resolved at once (``pinch_rule="simultaneous"``; dimensionless).

    Unknowns: the impulses P1 (plunger–ball) and P2 (ball–deflector) per unit ball mass,
    P1, P2 ≥ 0; v' = v0 + P2 − P1 (ball, mass 1), q' = q0 + P1/μ (plunger, mass μ).
    Contact rates γ1 = q − v, γ2 = v; each closed contact obeys Newton's law with
    complementarity on its approach rate γ̂_i = min(γ_i, 0):

        ξ_i = γ_i' + α_i γ̂_i ≥ 0,   P_i ≥ 0,   ξ_i P_i = 0,

    an LCP ξ = W P + γ + α γ̂ with the Delassus matrix W = [[(1+μ)/μ, −1], [−1, 1]]
    (positive definite: one solution). For a pinch both contacts close or rest
    (v0 ≤ 0, q0 − v0 ≤ 0); then W⁻¹ = μ[[1, 1], [1, (1+μ)/μ]] has positive entries,
    so both contacts are active and

        P1 = −μ[(1+α1)γ1 + (1+α2)γ2],   P2 = −μ(1+α1)γ1 − (1+μ)(1+α2)γ2,
        v' = −α2 v0,   q' − v' = −α1 (q0 − v0).

    Ball at rest (0, q0 < 0): v' = 0, q' = −α1 q0, P2 = −μ(1+α1) q0. Carried ball
    (q0 = v0 < 0): v' = q' = −α2 v0, P2 = −(1+μ)(1+α2) v0. The deflector energy of the
    rule is the kinetic energy lost, ½Σ(1−α_i) P_i |γ_i| (docs/contact_rules.md).

    Only valid for v0 ≤ 0, q0 − v0 ≤ 0 (not checked: pure array code).
    Returns (v', q', P1, P2, energy).
    """
    dt = jnp.result_type(v0, q0, float)
    mu, a1, a2, v0, q0 = (jnp.asarray(x, dt) for x in (mu, alpha1, alpha2, v0, q0))
    g = q0 - v0
    b1, b2 = (1.0 + a1) * g, (1.0 + a2) * v0
    p1 = -mu * (b1 + b2)
    p2 = -mu * b1 - (1.0 + mu) * b2
    v = -a2 * v0
    q = v - a1 * g
    energy = 0.5 * ((1.0 - a1) * p1 * (-g) + (1.0 - a2) * p2 * (-v0))
    return v, q, p1, p2, energy


# ---------------------------------------------------------------------------------------------
# Zeno closure after a separating sequential pinch.
# ---------------------------------------------------------------------------------------------
def pinch_chatter_bound(mu, alpha1, alpha2, kappa_s, v, q):
    """Bound on the duration of the chatter that a separating sequential pinch starts
    (dimensionless: time in 1/Ω; docs/contact_rules.md, "Zeno closure of the sequential
    rule").

    After the pinch the ball leaves the deflector at v ≥ 0 and the tip at q ≥ v, with
    outgoing momentum P = v + μq (per unit ball mass). Where the stack condition holds,
    κ_s = A cos φ − ε − a < 0 (the tip decelerates towards the deflector; physics.md,
    "Oscillator resting on the stack"), the phase is frozen on the chatter's time scale
    and the motion is homogeneous: velocities scale with P, times with P/(μ|κ_s|). The
    oscillator's weight in that frame, μ|κ_s| (the stack force N_s/m), brings the centre
    of mass back to the deflector within 2P/(μ|κ_s|); every later cycle (the pair
    carried back onto the deflector, the ball bouncing under the tip, the tip hopping
    on the ball) returns at most the fraction α̂ = max(α1, α2) of the momentum. The
    geometric series and the safety factor m = `CHATTER_MARGIN` give

        T_z = 2m (v + μ q) / (μ (1 − α̂) |κ_s|).

    The cycle estimate (m = 1) is not a theorem; checked against chatter resolved step
    by step (tests/test_pinch_rule.py), the durations reach 0.35 of it at α = (0.9, 0.7)
    (μ from 0.2 to 50) and 0.92 at α1 = α2 = 0.1–0.3 (μ = 0.3–3), hence m = 2.

    T_z = 0 when P ≤ 0 (nothing leaves: a plastic landing); +inf when κ_s ≥ 0 (the tip
    is not pressed back) or α̂ = 1 (no guaranteed decrease). With v = 0 and m = 1 the
    closure T_z ≤ T_c would read q ≤ ½(1 − α̂)|κ_s| T_c, the simultaneous rule's tip
    criterion.
    """
    dt = jnp.result_type(v, q, kappa_s, float)
    mu, a1, a2, ks, v, q = (jnp.asarray(x, dt) for x in (mu, alpha1, alpha2, kappa_s, v, q))
    p = v + mu * q
    rate = mu * (1.0 - jnp.maximum(a1, a2)) * (-ks)
    finite = rate > 0
    return jnp.where(p <= 0, 0.0, jnp.where(
        finite, 2.0 * CHATTER_MARGIN * p / jnp.where(finite, rate, 1.0), jnp.inf))


# ---------------------------------------------------------------------------------------------
# The impact map
# ---------------------------------------------------------------------------------------------
class _Consts(NamedTuple):
    """The model in the map's units (length ℓ, time 1/Ω; docs/contact_rules.md)."""

    A: jax.Array  #: oscillator amplitude u0/ℓ
    eps_g: jax.Array  #: gravity g/(ℓΩ²)
    a: jax.Array  #: preload acceleration (F_A/M)/(ℓΩ²)
    mu: jax.Array  #: mass ratio M/m
    a1: jax.Array  #: restitution ball–plunger α1
    a2: jax.Array  #: restitution ball–deflector α2
    c2: tuple  #: per `Leg`: quadratic coefficient of the leg's gap function
    amp: tuple  #: per `Leg`: amplitude of the gap function's oscillating (cos φ) term
    kappa_tol: jax.Array  #: rounding level of the sticking acceleration κ
    eps: float  #: machine epsilon of the dtype


def map_constants(model: FreeMassDrill, dt) -> _Consts:
    A, eg, a = (jnp.asarray(v, dt) for v in model.dimensionless())
    mu = jnp.asarray(model.mass_ratio, dt)
    c2 = (-0.5 * a, -0.5 * (eg + a), -0.5 * (eg + a * mu / (1.0 + mu)))
    amp = (A, A, A * mu / (1.0 + mu))
    eps = float(jnp.finfo(dt).eps)
    return _Consts(A, eg, a, mu, jnp.asarray(model.alpha1, dt), jnp.asarray(model.alpha2, dt),
                   c2, amp, 64.0 * eps * (A + jnp.abs(a)), eps)


def _by_kind(kind, values):
    return jnp.where(kind == Leg.REST, values[1],
                     jnp.where(kind == Leg.CARRY, values[2], values[0]))


def _stick(k: _Consts, r, kappa, sphi):
    """The sticking predicate of docs/contact_rules.md (chatter shorter than T_c).

    κ < 0 (the plunger pulls away downward faster than gravity) and the chatter
    that r would start lasts at most T_c; at rounding level (|κ| ≤ κ_tol) the
    sign of dκ/dφ = −A sin φ decides.
    """
    pulls = (kappa < -k.kappa_tol) | ((kappa <= k.kappa_tol) & (sphi > 0))
    return pulls & (r <= 0.5 * (1.0 - k.a1) * jnp.abs(kappa) * STICK_TIME)


class _Carry(NamedTuple):
    """The root finder's state, one entry per lane (dimensionless; see vibrojax.events)."""

    kind: jax.Array  #: the `Leg` being followed (int32)
    g0: jax.Array  #: gap of the leg at the current point
    g1: jax.Array  #: its rate (a relative velocity)
    cph: jax.Array  #: cos of the current phase (rotated along with each step, not recomputed)
    sph: jax.Array  #: sin of the current phase
    ph: jax.Array  #: current phase in [0, 2π)
    s: jax.Array  #: time since the start of the step
    rem: jax.Array  #: time left in the leg (to the deflector, the release; inf: none)
    vin: jax.Array  #: the ball's speed at the next deflector impact of this flight
    zeno: jax.Array  #: a step certified in advance (a leg's first step, a Zeno tail; 0: none)
    rest_at: jax.Array  #: time at which the ball came to rest (inf: not yet)
    hits: jax.Array  #: deflector impacts so far (int32)
    imp: jax.Array  #: deflector impulse so far
    eng: jax.Array  #: deflector energy so far
    done: jax.Array  #: the lane has finished (bool)
    outcome: jax.Array  #: how it finished, a `LegEnd` (int32)
    iters: jax.Array  #: root-finder iterations used (int32)


def _opaque_one(x):
    """The int 1, computed from data so that the compiler cannot see it (materialize).

    From a float: 1 + min(isnan(x0), 0); from a non-negative int (an iteration count):
    1 + min(x0, 0). (isnan of an int folds to a constant, which would let XLA remove
    the conditionals and fuse again.)
    """
    x0 = x.reshape(-1)[0]
    if jnp.issubdtype(x0.dtype, jnp.integer):
        return 1 + jnp.minimum(x0, 0).astype(jnp.int32)
    return 1 + jnp.minimum(jnp.isnan(x0).astype(jnp.int32), 0)


class _Start(NamedTuple):
    """The step's starting quantities (dimensionless), shared by the root finder and the
    differentiable replay (`_replay`)."""

    ph: jax.Array  #: phase in [0, 2π)
    cph: jax.Array  #: cos φ
    sph: jax.Array  #: sin φ
    X: jax.Array  #: oscillator centre
    Vx: jax.Array  #: its velocity (after the plastic fix of a slightly closing contact)
    Vy: jax.Array  #: the ball's velocity (likewise)
    U: jax.Array  #: tip height = ball height, clipped at 0
    p: jax.Array  #: tip velocity Vx + A sin φ
    r: jax.Array  #: opening relative velocity p − Vy, clipped at 0
    valid: jax.Array  #: finite and within the contact conditions
    carry: jax.Array  #: the ball sticks to the tip (a carry leg starts)
    squeeze: jax.Array  #: the state is already a pinch
    resting: jax.Array  #: the ball lies on the deflector (a rest leg starts)
    D: jax.Array  #: the ball's speed at its first deflector impact (Eq. 28)
    sw: jax.Array  #: time to that impact
    pc: jax.Array  #: velocity of the carried pair (plastic contact)
    t_rel: jax.Array  #: time to the carry's release (inf: never)
    vtiny: jax.Array  #: rounding level of the velocities


def _sqrt_pos(x):
    """sqrt(x) for x ≥ 0 whose derivative is finite (zero) at x = 0, so that a lane that
    does not use the root cannot put 0·∞ into a reverse-mode gradient."""
    pos = x > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, x, 1.0)), 0.0)


def _start_state(k: _Consts, z, cph, sph) -> _Start:
    """The contact conditions and closed-form times at the start of a step (pure
    elementwise code, differentiable; ``cph, sph`` = cos, sin of the phase)."""
    ph = jnp.mod(z[..., 0], TWO_PI)
    X, Vx, Vy = z[..., 1], z[..., 2], z[..., 3]
    U = X - k.A * cph
    p = Vx + k.A * sph
    r = p - Vy
    tol_u = 1e-9 + 8 * k.eps * (1 + jnp.abs(X))
    tol_r = 1e-9 + 8 * k.eps * (1 + jnp.abs(Vx) + jnp.abs(Vy))
    finite = jnp.all(jnp.isfinite(z), axis=-1)
    valid = finite & (U >= -tol_u) & (r >= -tol_r)
    U = jnp.maximum(U, 0.0)
    # A slightly closing contact (r < 0 within tolerance) is made plastic, conserving
    # Vy + μVx, so that the momentum identity stays exact.
    d = jnp.maximum(-r, 0.0)
    Vx = Vx + d / (1.0 + k.mu)
    Vy = Vy - k.mu * d / (1.0 + k.mu)
    p = Vx + k.A * sph
    r = jnp.maximum(r, 0.0)
    kappa = k.A * cph - k.a
    carry = _stick(k, r, kappa, sph)
    # Ball squeezed between plunger and deflector and moving into the deflector: an
    # instantaneous pinch from the current velocities (resolved per lane later).
    vtiny = 8 * k.eps * (1 + jnp.abs(Vx) + jnp.abs(Vy))
    squeeze = valid & ~carry & (U <= SQUEEZE_HEIGHT) & (Vy < -vtiny)
    # A ball lying on the deflector (U = 0, Vy = 0: a stack release) starts at rest.
    resting = ~carry & ~squeeze & (U <= tol_u) & (jnp.abs(Vy) <= vtiny)
    # In flight: deflector time (Eq. 28, stable form) and incoming speed.
    D = _sqrt_pos(Vy * Vy + 2.0 * k.eps_g * U)
    sw = jnp.where(Vy > 0, (Vy + D) / k.eps_g, 2.0 * U / jnp.where(D - Vy > 0, D - Vy, 1.0))
    # Carried: plastic contact, then release where A cos φ rises through a.
    pc = (Vy + k.mu * p) / (1.0 + k.mu)
    ratio = k.a / jnp.where(k.A > 0, k.A, 1.0)
    inside = jnp.abs(ratio) < 1.0  # (arccos clipped without an infinite derivative)
    acos = jnp.where(inside, jnp.arccos(jnp.where(inside, ratio, 0.0)),
                     jnp.where(ratio <= -1.0, math.pi, 0.0))
    t_rel = jnp.where((k.A > 0) & (ratio < 1.0), jnp.mod(TWO_PI - acos - ph, TWO_PI), jnp.inf)
    return _Start(ph, cph, sph, X, Vx, Vy, U, p, r, valid, carry, squeeze, resting, D, sw, pc,
                  t_rel, vtiny)


def start_legs(k: _Consts, z):
    one = _opaque_one(z)
    cph, sph = _cos_sin(jnp.mod(z[..., 0], TWO_PI), one)
    st = _start_state(k, z, cph, sph)
    ph, U, Vy, p, r, carry, squeeze, resting = st.ph, st.U, st.Vy, st.p, st.r, st.carry, \
        st.squeeze, st.resting
    vtiny, valid, D, sw, pc, t_rel = st.vtiny, st.valid, st.D, st.sw, st.pc, st.t_rel
    zero = jnp.zeros_like(ph)
    kind = jnp.where(carry, Leg.CARRY, jnp.where(resting, Leg.REST, Leg.FLIGHT)).astype(jnp.int32)
    g0 = jnp.where(carry, U, zero)
    # (a plunger at rest on the ball to rounding, as after a landing, is at rest)
    p_rest = jnp.where(jnp.abs(p) <= vtiny, 0.0, p)
    g1 = jnp.where(carry, pc, jnp.where(resting, p_rest, r))
    # The first step leaves the contact with the cubic/quartic bounds (events.contact_step);
    # it is stored as the pending certified step of the loop.
    h0 = materialize(contact_step, (g0, g1, _by_kind(kind, k.c2), _by_kind(kind, k.amp), cph, sph,
                                    k.kappa_tol), one)
    c = _Carry(
        kind=kind, g0=g0, g1=g1, cph=cph, sph=sph, ph=ph, s=zero,
        rem=jnp.where(carry, t_rel, jnp.where(resting, jnp.inf, sw)), vin=D, zeno=h0,
        rest_at=jnp.where(resting, zero, jnp.inf),
        hits=jnp.zeros(ph.shape, jnp.int32), imp=zero, eng=zero,
        done=~valid | squeeze,
        outcome=jnp.where(squeeze, LegEnd.SQUEEZE, LegEnd.NONE).astype(jnp.int32),
        iters=jnp.zeros(ph.shape, jnp.int32))
    zc = jnp.stack([z[..., 0], st.X, st.Vx, Vy], axis=-1)
    return c, valid, carry, squeeze, p, zc


def _mod_2pi(x):
    """``jnp.mod(x, TWO_PI)``, bit for bit, without its library call (a scalar ``fmod``
    per element on CPU, ~13 ns in float64) for 0 ≤ x < 4π, where the loops' phases
    ``φ + h`` lie: x itself below 2π, else x − 2π, which is exact there (Sterbenz)."""
    low = (x >= 0) & (x < TWO_PI)
    mid = (x >= TWO_PI) & (x < 2.0 * TWO_PI)
    return jnp.where(low, x, jnp.where(mid, x - TWO_PI, jnp.mod(jnp.where(low | mid, 0.0, x), TWO_PI)))


def _iterate(k: _Consts, c: _Carry, cap=None) -> _Carry:
    """One certified step of every unfinished lane (see vibrojax.events) whose iteration
    count is below ``cap`` (None: no cap)."""
    act = ~c.done if cap is None else ~c.done & (c.iters < cap)
    c2 = _by_kind(c.kind, k.c2)
    amp = _by_kind(c.kind, k.amp)
    one = _opaque_one(c.iters)

    def step(g0, g1, c2, amp, cph, sph, zeno, s, rem):
        h = safe_step(g0, g1, c2, amp, cph, sph)
        # ``zeno`` holds a step certified earlier: a leg's first step, or a Zeno tail.
        forced = zeno > 0
        converged = (h <= 16.0 * k.eps * s) & ~forced
        h = jnp.where(forced, zeno, h)
        at_end = h >= rem
        # Near a simple root the quadratic step is Newton's from below: the root lies
        # within L h²/|g1| beyond the new point. When that is below the tolerance the
        # lane is done after this move (saves the confirming iteration).
        lip = 2.0 * jnp.abs(c2) + amp
        near = (~forced & ~converged & ~at_end & (g1 < 0)
                & (lip * h * h <= -g1 * 16.0 * k.eps * (s + h)))
        return jnp.where(converged, 0.0, jnp.minimum(h, rem)), converged | near, at_end, forced

    # Each stage is computed once into buffers (see events.materialize): XLA's CPU
    # fusion would otherwise recompute it inside each of the carry's outputs.
    h, converged, at_end, forced = materialize(
        step, (c.g0, c.g1, c2, amp, c.cph, c.sph, c.zeno, c.s, c.rem), one)
    g0, g1, cph, sph = materialize(
        taylor_shift, (c.g0, c.g1, c2, amp, c.cph, c.sph, h, materialize(shift_trig, (h,), one)),
        one)
    ph = _mod_2pi(c.ph + h)
    s = c.s + h
    rem = c.rem - h
    tail_step = forced & (c.s > 0)  # a Zeno tail (the ball still bouncing), not a first step
    imp = c.imp + jnp.where((c.kind == Leg.REST) & ~tail_step, k.eps_g * h, 0.0)
    rest_at = jnp.where(tail_step & (c.kind == Leg.REST), s, c.rest_at)

    # Deflector impact at the end of a flight segment.
    bounce = at_end & (c.kind == Leg.FLIGHT) & ~converged
    vin = c.vin
    U1 = g1 - vin
    close, w = materialize(lambda *a: _rest_test(k, *a), (g0, g1, vin, cph, sph, bounce), one)
    t_rest = jnp.where(k.a2 < 1.0, 2.0 * w / (k.eps_g * jnp.where(k.a2 < 1.0, 1.0 - k.a2, 1.0)),
                       jnp.inf)
    hits = c.hits + bounce.astype(jnp.int32)
    imp = imp + jnp.where(bounce, (1.0 + k.a2) * vin, 0.0)
    eng = c.eng + jnp.where(bounce, _bounce_energy(k, vin), 0.0)
    tail = jnp.where(k.a2 < 1.0, (1.0 + k.a2) * w / jnp.where(k.a2 < 1.0, 1.0 - k.a2, 1.0), 0.0)
    imp = imp + jnp.where(close, tail, 0.0)
    eng = eng + jnp.where(close, 0.5 * w * w, 0.0)

    kind = jnp.where(close, Leg.REST, c.kind)
    g1 = jnp.where(close, U1, jnp.where(bounce, U1 - w, g1))
    rem = jnp.where(close, jnp.inf, jnp.where(bounce, 2.0 * w / k.eps_g, rem))
    zeno = jnp.where(close, jnp.where(w > 0, t_rest, 0.0), 0.0)
    rest_at = jnp.where(close & (w <= 0), s, rest_at)
    vin = jnp.where(bounce, w, vin)

    # Lane finished: a contact found, or the carry phase ended (release).
    release = at_end & (c.kind == Leg.CARRY) & ~converged
    found = jnp.where(c.kind == Leg.FLIGHT, LegEnd.PLUNGER,
                      jnp.where(c.kind == Leg.REST, LegEnd.PINCH, LegEnd.CARRY_PINCH))
    outcome = jnp.where(converged, found, jnp.where(release, LegEnd.RELEASE, LegEnd.NONE))
    done = converged | release
    new = _Carry(kind, g0, g1, cph, sph, ph, s, rem, vin, zeno, rest_at, hits, imp, eng,
                 done, outcome, c.iters + 1)
    return jax.tree_util.tree_map(lambda n, o: jnp.where(act, n, o), new, c)


def run_legs(k: _Consts, c: _Carry, n: int, cap=None) -> _Carry:
    """At most n iterations of the general leg machine (every leg kind), each lane up to
    ``cap`` iterations in all (None: no cap); stops early once every lane is done or
    capped (cheap for small batches, as in `simulate`, and for gathered buffers)."""
    def cond(state):
        i, cc = state
        live = ~cc.done if cap is None else ~cc.done & (cc.iters < cap)
        return (i < n) & jnp.any(live)

    return lax.while_loop(cond, lambda st: (st[0] + 1, _iterate(k, st[1], cap)), (0, c))[1]


# ---------------------------------------------------------------------------------------------
# The hot loop: free flight with deflector bounces, the common case, on few arrays.
# ---------------------------------------------------------------------------------------------
class _Flight(NamedTuple):
    """The flight loop's state: `_Carry`'s flight fields (impulse and energy are rebuilt
    at the end, `_from_flight`)."""

    g0: jax.Array
    g1: jax.Array
    cph: jax.Array
    sph: jax.Array
    ph: jax.Array
    s: jax.Array
    rem: jax.Array
    vin: jax.Array
    zeno: jax.Array  #: a leg's pending first step (taken as it is; 0: none)
    hits: jax.Array
    done: jax.Array  #: found the plunger contact
    park: jax.Array  #: a bounce starts a Zeno rest: handed to the general machine
    iters: jax.Array


def _flight_iterate(k: _Consts, f: _Flight, cap) -> _Flight:
    """One certified step of every flight lane that is not done, parked or capped: the
    same step, shift, bounce and rest test as `_iterate`'s FLIGHT branch, on 13 arrays
    instead of 17 and without the other legs' cases. A bounce after which the ball comes
    to rest before the plunger arrives (`_iterate`'s ``close``) parks the lane just before
    the bounce."""
    act = ~f.done & ~f.park & (f.iters < cap)
    c2, amp = k.c2[Leg.FLIGHT], k.amp[Leg.FLIGHT]
    one = _opaque_one(f.iters)

    def step(g0, g1, cph, sph, s, rem, zeno):
        h = safe_step(g0, g1, c2, amp, cph, sph)
        # a pending first step is taken as it is, without the convergence test
        forced = zeno > 0
        converged = (h <= 16.0 * k.eps * s) & ~forced
        h = jnp.where(forced, zeno, h)
        at_end = h >= rem
        lip = 2.0 * jnp.abs(c2) + amp
        near = (~forced & ~converged & ~at_end & (g1 < 0)
                & (lip * h * h <= -g1 * 16.0 * k.eps * (s + h)))
        return jnp.where(converged, 0.0, jnp.minimum(h, rem)), converged | near, at_end & ~converged

    h, found, bounce = materialize(step, (f.g0, f.g1, f.cph, f.sph, f.s, f.rem, f.zeno), one)
    g0, g1, cph, sph = materialize(
        taylor_shift, (f.g0, f.g1, c2, amp, f.cph, f.sph, h, materialize(shift_trig, (h,), one)),
        one)
    close, w = materialize(lambda *a: _rest_test(k, *a), (g0, g1, f.vin, cph, sph, bounce), one)
    hop = bounce & ~close
    new = _Flight(g0=g0, g1=jnp.where(hop, g1 - f.vin - w, g1), cph=cph, sph=sph,
                  ph=_mod_2pi(f.ph + h), s=f.s + h,
                  rem=jnp.where(hop, 2.0 * w / k.eps_g, f.rem - h), vin=jnp.where(hop, w, f.vin),
                  zeno=jnp.zeros_like(f.zeno), hits=f.hits + hop.astype(jnp.int32), done=found, park=close,
                  iters=f.iters + 1)
    return jax.tree_util.tree_map(lambda n, o: jnp.where(act, n, o), new, f)


def _bounce_energy(k: _Consts, vin):
    """Kinetic energy (per unit ball mass) lost at a deflector impact at speed vin (Eq. 16:
    the ball leaves at α2·vin)."""
    return 0.5 * (1.0 - k.a2 * k.a2) * vin * vin


def _rest_test(k: _Consts, U0, g1, vin, cph, sph, bounce):
    """At a deflector bounce (ball at height U0 = the gap, relative rate g1, arriving at
    vin): does the ball come to rest (Zeno) before the plunger arrives? Returns (close,
    w = α2·vin, the rebound speed). `_iterate` and `_flight_iterate` share it."""
    w = k.a2 * vin
    U1 = g1 - vin
    hw = w * w / (2.0 * k.eps_g)
    t_rest = jnp.where(k.a2 < 1.0, 2.0 * w / (k.eps_g * jnp.where(k.a2 < 1.0, 1.0 - k.a2, 1.0)),
                       jnp.inf)
    close = bounce & (U0 - hw >= 0) & (
        (safe_step(U0 - hw, U1, k.c2[Leg.REST], k.A, cph, sph) >= t_rest) | (w <= 0))
    return close, w


def flight_legs(k: _Consts, c: _Carry, cap, n: int) -> _Carry:
    """Run the flight lanes of ``c`` (FLIGHT legs, not done, below ``cap`` iterations) in
    the lean loop for at most n iterations, then hand every lane back as a `_Carry`
    (`_from_flight`). Lanes on other legs are untouched."""
    fly = (c.kind == Leg.FLIGHT) & ~c.done
    f = _Flight(c.g0, c.g1, c.cph, c.sph, c.ph, c.s, c.rem, c.vin, c.zeno, c.hits, ~fly,
                jnp.zeros_like(fly), c.iters)

    def cond(st):
        i, f = st
        return (i < n) & jnp.any(~f.done & ~f.park & (f.iters < cap))

    f = lax.while_loop(cond, lambda st: (st[0] + 1, _flight_iterate(k, st[1], cap)), (0, f))[1]
    return _from_flight(k, c, f, fly)


def _from_flight(k: _Consts, c: _Carry, f: _Flight, fly) -> _Carry:
    """The general machine's state after the flight loop: the explicit bounces' impulse
    and energy summed in the order `_iterate` sums them, the plunger contacts marked
    found, and the parked lanes' bounce and Zeno rest applied exactly as `_iterate`
    applies them (they go on in the REST leg)."""
    nh = jnp.where(fly, f.hits - c.hits, 0)

    def sums(st):
        j, imp, eng, v = st
        on = j < nh
        imp = imp + jnp.where(on, (1.0 + k.a2) * v, 0.0)
        eng = eng + jnp.where(on, _bounce_energy(k, v), 0.0)
        return j + 1, imp, eng, jnp.where(on, k.a2 * v, v)

    _, imp, eng, _ = lax.while_loop(lambda st: st[0] < jnp.max(nh, initial=0), sums,
                                    (0, c.imp, c.eng, c.vin))
    # parked lanes: the bounce that starts the rest (as `_iterate` with close)
    park = f.park
    w = k.a2 * f.vin
    t_rest = jnp.where(k.a2 < 1.0, 2.0 * w / (k.eps_g * jnp.where(k.a2 < 1.0, 1.0 - k.a2, 1.0)),
                       jnp.inf)
    tail = jnp.where(k.a2 < 1.0, (1.0 + k.a2) * w / jnp.where(k.a2 < 1.0, 1.0 - k.a2, 1.0), 0.0)
    imp = imp + jnp.where(park, (1.0 + k.a2) * f.vin, 0.0)
    eng = eng + jnp.where(park, _bounce_energy(k, f.vin), 0.0)
    imp = imp + jnp.where(park, tail, 0.0)
    eng = eng + jnp.where(park, 0.5 * w * w, 0.0)
    found = fly & f.done
    return c._replace(
        kind=jnp.where(park, Leg.REST, c.kind).astype(jnp.int32),
        g0=f.g0, g1=jnp.where(park, f.g1 - f.vin, f.g1), cph=f.cph, sph=f.sph, ph=f.ph, s=f.s,
        rem=jnp.where(park, jnp.inf, f.rem), vin=jnp.where(park, w, f.vin),
        zeno=jnp.where(park, jnp.where(w > 0, t_rest, 0.0), f.zeno),
        rest_at=jnp.where(park & (w <= 0), f.s, c.rest_at),
        hits=f.hits + park.astype(jnp.int32), imp=imp, eng=eng,
        done=jnp.where(fly, found, c.done),
        outcome=jnp.where(found, LegEnd.PLUNGER, c.outcome).astype(jnp.int32), iters=f.iters)


def _cos_sin(x, once=None):
    """(cos x, sin x). With ``once`` (`_opaque_one`), the root finder's path: from the
    vectorizable polynomial `events.trig` (XLA's float64 cos and sin are scalar library
    calls on CPU, ~6x its cost), computed once into buffers (`materialize`), since XLA's
    CPU fusion would evaluate them again in each output fusion of the finish that uses
    them. The start, the finish and the map's next start all take them from here, so a
    landing state's gap X − A cos φ is as exact as before. Without ``once`` (the replay,
    whose primal values are never returned: only its derivatives are used) XLA's cos and
    sin, as in the replay's other formulas."""
    if once is None:
        return jnp.cos(x), jnp.sin(x)
    return materialize(lambda p: trig(p)[1::-1], (x,), once)


def _finish(k: _Consts, z, c: _Carry, valid, carry, pinch, once=None):
    """Turn the final loop state into the next map state and the info (dimensionless)."""
    X0, Vx0, Vy0 = z[..., 1], z[..., 2], z[..., 3]
    ph, s = c.ph, c.s
    cph, sph = _cos_sin(ph, once)
    A, mu, eg, a = k.A, k.mu, k.eps_g, k.a

    # (1) ordinary plunger impact: Eqs. (24)-(26) with physics.md (2).
    V = Vx0 - (eg + a) * s
    Xp = X0 + s * (Vx0 - 0.5 * (eg + a) * s)
    vb = -c.vin + eg * c.rem
    P = vb + mu * V
    gin = jnp.minimum(c.g1, 0.0)
    rplus = -k.a1 * gin
    Vp = (P - A * sph + rplus) / (1.0 + mu)
    vbp = Vp + A * sph - rplus
    stick = _stick(k, rplus, A * cph - a, sph)
    st_p = jnp.where(stick, Status.STICKING, jnp.where(-gin <= GRAZE_FACTOR * math.sqrt(k.eps), Status.GRAZING,
                                                       Status.OK))

    # (2) pinch outcomes per lane (see _pinches).
    from_carry = c.outcome == LegEnd.CARRY_PINCH
    v_f, q_f, p_imp, p_eng, p_hits, sep, lam = pinch
    # Plastic landing: stack contact until A cos φ rises through ε + a.
    cth = (eg + a) / jnp.where(A > 0, A, 1.0)
    stuck = (A <= 0) | (cth >= 1.0)
    ph_r = TWO_PI - jnp.arccos(jnp.clip(cth, -1.0, 1.0))
    holds = cph <= cth
    dstack = jnp.where(holds & ~stuck, jnp.maximum(ph_r - ph, 0.0), 0.0)
    ph_land = jnp.mod(ph + dstack, TWO_PI)
    c_l, s_l = _cos_sin(ph_land, once)
    imp_stack = (eg + mu * (eg + a)) * dstack - mu * A * (s_l - sph)
    # In a carried pinch the ball momentum at arrival is v = q = −lam: impulse per unit
    # direction already includes it (direction (−1, −1)); from rest the direction is (0, −1).

    is_p = c.outcome == LegEnd.PLUNGER
    is_k = (c.outcome == LegEnd.PINCH) | from_carry | (c.outcome == LegEnd.SQUEEZE)
    is_r = c.outcome == LegEnd.RELEASE
    land = is_k & ~sep
    out_ph = jnp.where(land, ph_land, ph)
    out_X = jnp.where(is_p, Xp, jnp.where(is_k, jnp.where(sep, A * cph, A * c_l),
                                          c.g0 + A * cph))
    out_Vx = jnp.where(is_p, Vp, jnp.where(is_k, jnp.where(sep, q_f - A * sph, -A * s_l),
                                           c.g1 - A * sph))
    out_Vy = jnp.where(is_p, vbp, jnp.where(is_k, jnp.where(sep, v_f, 0.0), c.g1))
    status = jnp.where(is_p, st_p, jnp.where(is_k, jnp.where(sep, Status.PINCH,
                                                             jnp.where(stuck, Status.STUCK,
                                                                       Status.LANDED)),
                                            Status.CARRIED))
    imp = c.imp + jnp.where(is_k, p_imp + jnp.where(sep, 0.0, imp_stack), 0.0)
    eng = c.eng + jnp.where(is_k, p_eng, 0.0)
    hits = c.hits + jnp.where(is_k, p_hits, 0)
    flight = s + jnp.where(land, dstack, 0.0)
    speed = jnp.where(is_p, -gin, jnp.where(is_k, lam, 0.0))
    pinch_t = jnp.where(is_k, s, jnp.inf)
    carry_t = jnp.where(carry, jnp.where(is_r, s, jnp.where(from_carry, s, 0.0)), 0.0)

    finished = c.done & valid & (c.outcome != LegEnd.NONE)
    status = jnp.where(~valid, Status.INVALID, jnp.where(finished, status, Status.BUDGET))
    keep = ~finished
    zn = jnp.stack([jnp.where(keep, z[..., 0], out_ph), jnp.where(keep, X0, out_X),
                    jnp.where(keep, Vx0, out_Vx), jnp.where(keep, Vy0, out_Vy)], axis=-1)
    f0 = jnp.zeros_like(s)
    info = ImpactInfo(  # dimensionless here; impact_map converts to SI units
        flight_time=jnp.where(keep, f0, flight), deflector_hits=jnp.where(keep, 0, hits),
        deflector_impulse=jnp.where(keep, f0, imp), deflector_energy=jnp.where(keep, f0, eng),
        status=status.astype(jnp.int32), impact_speed=jnp.where(keep, f0, speed),
        rest_time=jnp.where(keep, jnp.inf, c.rest_at), pinch_time=jnp.where(keep, jnp.inf, pinch_t),
        carry_time=jnp.where(keep, f0, carry_t), iterations=c.iters)
    return zn, info


def _simultaneous_lanes(k: _Consts, ph, from_carry, lam):
    """Per-lane outcomes of the simultaneous rule for the two fixed pinch directions.

    Plunger on the resting ball, (v, q) = λ(0, −1): the ball stays, the tip rebounds at
    α1λ; a carried ball, λ(−1, −1): both rebound together at α2λ (`simultaneous_pinch`).
    The rebound starts a Zeno sequence of such pinches when the relative acceleration
    presses the bodies back: on the resting ball κ_s = A cos φ − ε − a (the tip relative
    to the supported ball), for the carried pair ÿ_c = −ε − μ(a − A cos φ)/(1 + μ). As
    for sticking at the plunger, a sequence lasting 2w/((1 − α)|κ|) ≤ T_c is closed at
    once as a plastic landing (momentum and all kinetic energy to the deflector); the
    stack contact follows (LANDED/STUCK). A pinch that is not closed separates (PINCH,
    one deflector impact).
    """
    dt = lam.dtype
    one = jnp.ones((), dt)
    rest = simultaneous_pinch(k.mu, k.a1, k.a2, 0.0 * one, -one)
    carr = simultaneous_pinch(k.mu, k.a1, k.a2, -one, -one)
    v_u, q_u, _p1, imp_u, eng_u = (jnp.where(from_carry, b, a) for a, b in zip(rest, carr))
    v_f, q_f = v_u * lam, q_u * lam
    cph = jnp.cos(ph)
    kap_s = k.A * cph - k.eps_g - k.a
    close_rest = (kap_s <= 0) & (q_f <= 0.5 * (1.0 - k.a1) * (-kap_s) * STICK_TIME)
    acc = -k.eps_g - k.mu * (k.a - k.A * cph) / (1.0 + k.mu)
    close_pair = (acc < 0) & (v_f <= 0.5 * (1.0 - k.a2) * (-acc) * STICK_TIME)
    close = jnp.where(v_f > 0, close_pair, close_rest)
    # plastic landing: momentum −(v + μq) and kinetic energy ½(v² + μq²) of the arrival
    m_u = jnp.where(from_carry, 1.0 + k.mu, k.mu)
    imp = jnp.where(close, m_u * lam, imp_u * lam)
    eng = jnp.where(close, 0.5 * m_u * lam * lam, eng_u * lam * lam)
    zero = jnp.zeros_like(lam)
    sep = ~close
    hits = sep.astype(jnp.int32)
    return PinchOutcome(jnp.where(sep, v_f, zero), jnp.where(sep, q_f, zero), imp, eng, hits,
                        sep, jnp.ones(lam.shape, bool))


def _sequential_closes(k: _Consts, cph, v_f, q_f):
    """Lanes whose separating sequential pinch at phase φ (cph = cos φ) starts a chatter
    that ends within T_c (`pinch_chatter_bound` ≤ STICK_TIME)."""
    kap_s = k.A * cph - k.eps_g - k.a
    return pinch_chatter_bound(k.mu, k.a1, k.a2, kap_s, v_f, q_f) <= STICK_TIME


def _close_plastic(k: _Consts, close, imp, eng, v_f, q_f):
    """Close the chatter after a separating pinch as a plastic landing at once: the
    bodies end at rest, so the outgoing momentum v + μq is taken out through the
    deflector (its impulse becomes P_out − P_in − P_out = −P_in, all the arrival
    momentum, and the momentum identity stays exact), and the outgoing kinetic energy
    ½(v² + μq²), dissipated in the chatter, is counted as deflector energy."""
    p_out = v_f + k.mu * q_f
    e_out = 0.5 * (v_f * v_f + k.mu * q_f * q_f)
    zero = jnp.zeros_like(v_f)
    return (jnp.where(close, imp - p_out, imp), jnp.where(close, eng + e_out, eng),
            jnp.where(close, zero, v_f), jnp.where(close, zero, q_f))


class _LanePinch(NamedTuple):
    """Per-lane pinch outcomes (dimensionless; zeros in lanes without a pinch)."""

    v: jax.Array  #: ball velocity after the pinch
    q: jax.Array  #: tip velocity after it
    impulse: jax.Array  #: deflector impulse of the pinch (a closed chatter included)
    energy: jax.Array  #: deflector energy of the pinch
    hits: jax.Array  #: deflector sub-impacts (0 for a plastic landing)
    separated: jax.Array  #: the contacts separate (else a plastic landing)
    speed: jax.Array  #: the arrival speed |q0| of a tip or carried ball (0 for a squeeze)


def _lane_sequences(k: _Consts, need, from_carry, m: int) -> PinchOutcome:
    """Per-lane models: each lane in ``need``'s unit pinch sequence (from (0, −1) or, where
    ``from_carry``, (−1, −1)), gathered ``m`` lanes at a time; the other lanes get a
    separated, resolved placeholder (their pinch columns are not used)."""
    n = need.shape[0]
    dt = k.mu.dtype
    zero = jnp.zeros(n, dt)
    yes = jnp.ones(n, bool)
    init = PinchOutcome(zero, zero, zero, zero, jnp.zeros(n, jnp.int32), yes, yes)

    def body(state):
        out, todo = state
        idx = jnp.nonzero(todo, size=m, fill_value=0)[0]
        dest = jnp.where(todo[idx], idx, n)  # padding slots write nowhere
        v0 = jnp.where(from_carry[idx], -1.0, 0.0).astype(dt)
        seq = jax.vmap(partial(pinch_outcome, early_exit=True))(
            k.mu[idx], k.a1[idx], k.a2[idx], v0, -jnp.ones(m, dt))
        out = PinchOutcome(*(full.at[dest].set(part, mode="drop") for full, part in zip(out, seq)))
        return out, todo.at[dest].set(False, mode="drop")

    return lax.while_loop(lambda st: jnp.any(st[1]), body, (init, need))[0]


def _pinches(k: _Consts, c: _Carry, squeeze, vy0, p0, m: int, rule: str = "sequential",
             search: bool = False):
    """Per-lane pinch outcomes (a `_LanePinch`) and whether each was resolved.

    A plunger landing on the resting ball and a carried ball reaching the deflector
    start from fixed directions, (0, −1) and (−1, −1): by homogeneity one sequence
    per model serves all lanes ("sequential"), or the closed form of
    `_simultaneous_lanes` ("simultaneous"; ``rule`` is static). A squeezed ball starts
    from its own (v, q) and is resolved by the sequential sequence under both rules
    (it is the zero-gap limit of the binary impacts that led to it; see
    docs/contact_rules.md), so those lanes are gathered, m per round, and resolved
    individually (every one: a lane's outcome never depends on the rest of the batch);
    a squeezed lane whose sequence neither separates nor reaches its geometric regime
    is left unfinished (BUDGET).
    Every separation of the sequential sequence whose chatter is bounded by T_c
    (`pinch_chatter_bound`) is closed as a plastic landing (`_close_plastic`).

    ``search`` (static; the root finder's path, never differentiated) runs the squeezed
    lanes' rounds as a while loop, each sequence with early exit, the replay a fixed
    number of rounds: the same results, but under a vmap over designs a fixed round is
    computed for every design whether or not it has squeezed lanes (the bench's sweep of
    1000 designs took 75.7 s against 32.7). The unit sequences depend on the model only:
    a fixed loop, which XLA hoists out of the scan over an orbit's steps.
    """
    dt = c.g0.dtype
    one = jnp.ones((), dt)
    from_carry = c.outcome == LegEnd.CARRY_PINCH
    lam = -jnp.minimum(c.g1, 0.0)
    if rule == "sequential":
        if jnp.ndim(k.mu):  # a model per lane: the sequences of the lanes that pinch
            need = (c.outcome == LegEnd.PINCH) | (c.outcome == LegEnd.CARRY_PINCH)
            unit = _lane_sequences(k, need, from_carry, _buffer(need.shape[0], 1 / 8))
        else:
            rest = pinch_outcome(k.mu, k.a1, k.a2, 0.0 * one, -one)
            carr = pinch_outcome(k.mu, k.a1, k.a2, -one, -one)
            unit = PinchOutcome(*(jnp.where(from_carry, b, a) for a, b in zip(rest, carr)))
        # homogeneity: velocities and impulse scale with the arrival speed, energy with its square
        cols = unit._replace(v=unit.v * lam, q=unit.q * lam, impulse=unit.impulse * lam,
                             energy=unit.energy * lam * lam)
    else:
        cols = _simultaneous_lanes(k, c.ph, from_carry, lam)

    n = squeeze.shape[0]

    def gather(state):  # one round: up to m squeezed lanes, each with its own sequence
        cols, todo = state
        idx = jnp.nonzero(todo, size=m, fill_value=0)[0]
        dest = jnp.where(todo[idx], idx, n)  # padding slots write nowhere
        ks = _take(k, idx)
        sq = jax.vmap(lambda mu, a1, a2, v, q: pinch_outcome(mu, a1, a2, v, q, SQUEEZE_ITERS,
                                                             early_exit=search),
                      in_axes=tuple(0 if jnp.ndim(x) else None for x in (ks.mu, ks.a1, ks.a2))
                      + (0, 0))(ks.mu, ks.a1, ks.a2, vy0[idx], p0[idx])
        cols = PinchOutcome(*(full.at[dest].set(part, mode="drop") for full, part in zip(cols, sq)))
        return cols, todo.at[dest].set(False, mode="drop")

    # the replay: a static number of rounds, each skipped once every squeezed lane is
    # done, since reverse mode differentiates it and a while loop it could not
    if search:
        out = lax.while_loop(lambda st: jnp.any(st[1]), gather, (cols, squeeze))[0]
    else:
        rounds = -(-n // m)
        out = lax.fori_loop(0, rounds, lambda _, st: lax.cond(jnp.any(st[1]), gather,
                                                              lambda st: st, st),
                            (cols, squeeze))[0]
    v_f, q_f, imp, eng, hits, sep, ok = out
    # Zeno closure of the sequential sequence (both rules for a squeezed ball): a
    # separation whose chatter ends within T_c is a plastic landing.
    seq = squeeze if rule != "sequential" else jnp.ones_like(squeeze)
    close = seq & sep & _sequential_closes(k, c.cph, v_f, q_f)
    imp, eng, v_f, q_f = _close_plastic(k, close, imp, eng, v_f, q_f)
    sep = sep & ~close
    # A plastic landing has infinitely many sub-impacts: like Zeno tails, not counted.
    hits = jnp.where(sep, hits, 0)
    return _LanePinch(v_f, q_f, imp, eng, hits, sep, jnp.where(squeeze, 0.0, lam)), ok


#: The retry tiers: (extra iterations, buffer fraction). Each gathered buffer runs until
#: its slowest lane is done, so short first tiers hand the few long lanes on to smaller
#: buffers early: (4, 12, 64, 2048) in buffers of 1/8 ... 1/1024 ran 5-21 % faster than
#: (16, 64, 2048) in 1/8, 1/64, 1/1024, with the same 2136 iterations in all and every
#: result bit for bit the same (benchmarks/bench.py's states, μ = 200 and 2).
DEFAULT_RETRY = ((4, 1 / 8), (12, 1 / 32), (64, 1 / 128), (2048, 1 / 1024))


def _buffer(n: int, frac: float) -> int:
    """Lanes per gathered round: ceil(frac · n), at least 2. (A buffer of one lane is a
    size-1 axis, which XLA compiles away; the code it then generates can round
    differently from the same lane's in a larger buffer, and a lane's result would depend
    on how many others its batch sends to the same round.)"""
    return max(2, math.ceil(frac * n))


def _gathered(k: _Consts, c: _Carry, todo, m: int, fn, *lane_args) -> _Carry:
    """``fn(constants, carry, *lane_args)`` applied to the lanes in ``todo``, gathered m at
    a time into a buffer, so that a batch whose such lanes are few (the usual case) pays
    one small round and one with many takes as many rounds as it needs; each lane once.
    ``fn`` must leave lanes it has nothing to do for unchanged (done or capped lanes)."""
    n = todo.shape[0]
    if m >= n:
        return fn(k, c, *lane_args)

    def body(state):
        c, todo = state
        idx = jnp.nonzero(todo, size=m, fill_value=0)[0]
        dest = jnp.where(todo[idx], idx, n)  # padding slots (lane 0 again) write nowhere
        sub = fn(_take(k, idx), jax.tree_util.tree_map(lambda x: x[idx], c),
                 *(a[idx] for a in lane_args))
        c = jax.tree_util.tree_map(lambda full, part: full.at[dest].set(part, mode="drop"),
                                   c, sub)
        return c, todo.at[dest].set(False, mode="drop")

    return lax.while_loop(lambda st: jnp.any(st[1]), body, (c, todo))[0]


def _retry(k: _Consts, c: _Carry, extra: int, m: int, cap=None) -> _Carry:
    """Give every unfinished lane up to ``extra`` more iterations in the general machine,
    m lanes at a time (`_gathered`; each lane is tried once per tier); with ``cap``,
    instead up to ``cap`` iterations in all."""
    def more(kk, cc):
        return run_legs(kk, cc, extra, cc.iters + extra if cap is None else cap)

    return _gathered(k, c, ~c.done, m, more)


def legs(k: _Consts, c: _Carry, budget: int, retry: tuple) -> _Carry:
    """The root finder's loops: every lane's flights in the lean loop up to ``budget``
    iterations; the lanes on other legs (rest, carry, from the start or parked by the
    flight loop) then get the rest of their budget in the general machine, gathered as
    the retry tiers are, and every lane still unfinished the tiers' extra iterations.
    The first tier and the in-budget general pass share one loop (their lanes' caps:
    budget + extra), so that the map compiles the general machine once per tier."""
    n = c.done.shape[0]
    c = flight_legs(k, c, budget, budget)
    if not retry:
        return _retry(k, c, budget, _buffer(n, 1 / 8), cap=budget)
    (extra, frac), *rest = retry
    c = _retry(k, c, budget + extra, _buffer(n, frac), cap=budget + extra)
    for extra, frac in rest:
        c = _retry(k, c, extra, _buffer(n, frac))
    return c


@functools.partial(jax.jit, static_argnames=("budget", "retry"))
def impact_map(model: FreeMassDrill, z, *, budget: int = 8,
               retry: tuple = DEFAULT_RETRY):
    """One step of the impact map (Eq. 27): the state after the next ball–plunger contact.

    Args:
        model: the drill's parameters. Its float fields may be arrays broadcastable to
            ``z.shape[:-1]``: one parameter set per state, in the same batched call
            (the randomized gradient of `vibrojax.linear_response` uses this).
        z: array (..., 4) of (φ [rad], x [m], ẋ⁺ [m/s], ẏ⁺ [m/s]) just after a
            ball–plunger contact. float32 or float64; the result has the same dtype.
        budget: certified root-finder iterations for every lane (flights and their
            deflector bounces in a lean loop over the whole batch; the lanes that rest
            on the deflector or ride the plunger spend the rest of theirs in the general
            leg machine, gathered as the retry tiers are).
        retry: tiers ((iterations, fraction), ...): after the budget, every
            unfinished lane gets that many more iterations, gathered ceil(fraction · N)
            lanes at a time (at least two) so that the others do not pay. The
            fraction of the first tier also sets how many squeezed-ball pinches are
            resolved per round. Lanes still unfinished return status BUDGET with
            their input state.

    Returns:
        (z_next, info): z_next like z, info an `ImpactInfo` of arrays of shape z.shape[:-1].

    Guarantee: every root-finder step is bounded by a certified lower bound on the
    distance to the first zero of the gap function (vibrojax.events), so no earlier
    contact can be skipped; the only inexactness is floating-point rounding in the
    bounds (relative size eps). Pure and jitted (the model is a pytree argument,
    so one compilation serves all parameter values of a shape and dtype); works
    under jit, vmap and grad. A ``jax.vmap`` over states with a shared model runs as
    one batched call (a custom_vmap rule folds the mapped axis into the batch: the
    same cost and the same results, bit for bit); a vmap over designs (model fields
    mapped) is batched lane by lane, where every lane pays the retry budgets (pass a
    model whose fields are arrays instead, one parameter set per state, to batch it).
    """
    return _impact_map(model, z, budget, retry)


def _states(z):
    """``z`` as a float array of states (..., 4), or a clear error."""
    z = jnp.asarray(z)
    if z.shape[-1:] != (4,):
        raise ValueError(f"impact_map: z must have shape (..., 4), got {z.shape}")
    if not jnp.issubdtype(z.dtype, jnp.floating):
        z = z.astype(jnp.result_type(float))
    return z


def _flatten_input(model: FreeMassDrill, z):
    z = _states(z)
    dt = z.dtype
    zf = z.reshape(-1, 4)
    # Rescale to dimensionless (φ, X, Vx, Vy).
    ell, _, vel = (jnp.asarray(v, dt) for v in model.scales())
    zd = jnp.stack([zf[:, 0], zf[:, 1] / ell, zf[:, 2] / vel, zf[:, 3] / vel], axis=-1)
    return zf, zd, map_constants(model, dt), z.shape[:-1]


_FLOAT_FIELDS = ("u0", "frequency", "mass_ratio", "alpha1", "alpha2", "preload", "gravity")


def _lane_model(model: FreeMassDrill, z) -> FreeMassDrill:
    """The model with one parameter set per lane, shape (N,) (N states in ``z``), when any
    float field is an array (broadcast to ``z.shape[:-1]``); else the model unchanged."""
    vals = [getattr(model, f) for f in _FLOAT_FIELDS]
    if all(jnp.ndim(v) == 0 for v in vals):
        return model
    batch = jnp.shape(z)[:-1]
    flat = [jnp.broadcast_to(jnp.asarray(v), batch).reshape(-1) for v in vals]
    return eqx.tree_at(lambda m: [getattr(m, f) for f in _FLOAT_FIELDS], model, flat)


def _take(k: _Consts, idx) -> _Consts:
    """The constants of lanes ``idx`` (per-lane models; scalars are shared)."""
    return jax.tree_util.tree_map(lambda a: a[idx] if jnp.ndim(a) else a, k)


def _squeeze_buffer(retry: tuple, n: int) -> int:
    return _buffer(n, retry[0][1] if retry else 0.0)


def _output(model: FreeMassDrill, k: _Consts, zf, zd, c: _Carry, valid, carry, pinch, batch,
            once=None):
    """The next state and info in SI units, shaped like the input (shared by the root
    finder's path and the replay)."""
    dt = zf.dtype
    ell, _, vel = (jnp.asarray(v, dt) for v in model.scales())
    zn, info = _finish(k, zd, c, valid, carry, pinch, once)
    tscale = 1.0 / model.omega
    zn = jnp.stack([zn[:, 0], zn[:, 1] * ell, zn[:, 2] * vel, zn[:, 3] * vel], axis=-1)
    returned = (info.status == Status.BUDGET) | (info.status == Status.INVALID)
    zn = jnp.where(returned[:, None], zf, zn)  # bit-exact input, not a rescaled copy
    out = info._replace(
        flight_time=info.flight_time * tscale, deflector_impulse=info.deflector_impulse * vel,
        deflector_energy=info.deflector_energy * vel * vel, impact_speed=info.impact_speed * vel,
        rest_time=info.rest_time * tscale, pinch_time=info.pinch_time * tscale,
        carry_time=info.carry_time * tscale)
    zn = zn.reshape(batch + (4,))
    out = ImpactInfo(*(x.reshape(batch) for x in out))
    return zn, out


class _Record(NamedTuple):
    """What the replay needs from the root finder: the step's discrete history (per lane)."""

    valid: jax.Array  #: the input satisfied the contact conditions
    carry: jax.Array  #: the step started with a carry leg
    squeeze: jax.Array  #: the step started as a pinch
    kind0: jax.Array  #: the `Leg` the step started with
    outcome: jax.Array  #: how the search ended (`LegEnd`)
    hits: jax.Array  #: deflector impacts resolved explicitly
    s: jax.Array  #: the time at which the search ended (the root, dimensionless)
    done: jax.Array  #: the step finished (else BUDGET/INVALID: input returned)


#: Lanes per chunk of a batch: a batch of more lanes runs in chunks of this many, one
#: after the other. A chunk's loop state (17 arrays of 4096 lanes, ~0.6 MB in float64)
#: stays in a core's cache across its iterations, and each chunk stops once its own lanes
#: are done; over the whole batch at once every iteration streams the state through memory
#: and runs until the slowest lane of the batch is done. (On one device XLA spreads a
#: large batch's work over the cores and a chunk's over about one: the two come out even;
#: with one JAX device per core, `vibrojax.distributed.use_cores`, the chunked map runs ~2.3x
#: as fast on two cores, benchmarks/bench.py.) A multiple of the vector width, so that no
#: lane is computed in a vector loop's scalar remainder.
CHUNK = 4096


def _search(model: FreeMassDrill, z, budget: int, retry: tuple):
    """The certified root finder: (z_next, info, record); a batch of more than `CHUNK`
    lanes in chunks of `CHUNK` (the last padded with copies of the first lane)."""
    z = _states(z)
    model = _lane_model(model, z)
    batch = z.shape[:-1]
    zf = z.reshape(-1, 4)
    n = zf.shape[0]
    if n <= CHUNK:
        zn, info, rec = _search_flat(model, zf, budget, retry)
    else:
        pad = -n % CHUNK

        def chunks(x):
            x = jnp.concatenate([x, jnp.broadcast_to(x[:1], (pad,) + x.shape[1:])]) if pad else x
            return x.reshape((-1, CHUNK) + x.shape[1:])

        lanes = [f for f in _FLOAT_FIELDS if jnp.ndim(getattr(model, f)) > 0]  # per-lane model

        def one(args):
            fields, zc = args
            m = eqx.tree_at(lambda m: [getattr(m, f) for f in lanes], model, fields) if lanes else model
            return _search_flat(m, zc, budget, retry)

        out = lax.map(one, ([chunks(getattr(model, f)) for f in lanes], chunks(zf)))
        zn, info, rec = jax.tree_util.tree_map(lambda x: x.reshape((-1,) + x.shape[2:])[:n], out)
    return zn.reshape(batch + (4,)), ImpactInfo(*(x.reshape(batch) for x in info)), rec


def _search_flat(model: FreeMassDrill, z, budget: int, retry: tuple):
    """`_search` on one flat batch (n, 4), the model's per-lane fields of shape (n,)."""
    zf, zd, k, batch = _flatten_input(model, z)
    c, valid, carry, squeeze, p0, zd = start_legs(k, zd)
    kind0 = c.kind
    c = legs(k, c, budget, retry)
    m = _squeeze_buffer(retry, zf.shape[0])
    pinch, ok = _pinches(k, c, squeeze, zd[:, 3], p0, m, model.pinch_rule, search=True)
    c = c._replace(done=c.done & ok)
    zn, info = _output(model, k, zf, zd, c, valid, carry, pinch, batch, _opaque_one(c.iters))
    return zn, info, _Record(valid, carry, squeeze, kind0, c.outcome, c.hits, c.s, c.done)


def _geometric(a2, n):
    """(α2ⁿ, Σ_{j<n} α2ʲ) for integer n ≥ 0, with finite derivatives in α2 (also at α2 = 0
    and α2 = 1, where the sum is n)."""
    nf = n.astype(a2.dtype)
    pos = n > 0
    power = jnp.where(pos, jnp.where(pos, a2, 1.0) ** nf, 1.0)
    below = a2 < 1.0
    return power, jnp.where(below, (1.0 - power) / jnp.where(below, 1.0 - a2, 1.0), nf)


def _replayed_legs(k: _Consts, st: _Start, rec: _Record) -> _Carry:
    """The root finder's final state rebuilt in closed form from the record: differentiable
    in the start state and the model (docs/contact_rules.md, leg by leg).

    Flight with n explicit deflector bounces (Eq. 28): first impact at t₁ = sw with speed
    D, the j-th outgoing speed α2ʲD, so t_n = t₁ + (2D/ε)Σ_{1≤j<n} α2ʲ, impulse
    (1+α2)DΣ_{j<n}α2ʲ, energy ½D²(1 − α2²ⁿ). A Zeno rest (then the tip lands on the
    ball: PINCH) takes all of the ball's momentum and energy: impulse εs − Vy (momentum
    balance of the ball up to the pinch at s), energy ½D², rest at t₁ + 2α2D/(ε(1−α2)).
    A carried pair moves as c0 + c1σ + c2σ² − amp cos(φ + σ) with the CARRY leg's
    coefficients until the release (closed-form phase) or the deflector (a root).
    Each root (plunger impact, tip landing, carried pair landing) is `implicit_root` of
    its gap function at the time the root finder found.
    """
    out, eg, D = rec.outcome, k.eps_g, st.D
    n = jnp.where(out == LegEnd.PLUNGER, rec.hits, 0)
    power, geo = _geometric(k.a2, n)
    bounced = n > 0
    t_n = st.sw + 2.0 * D / eg * (geo - 1.0)  # the n-th bounce (n ≥ 1)
    w_n = power * D  # the ball's speed after it
    # ball: y(s) = b0 + b1 s − ½ε s² (before the first bounce: the start state)
    b0 = jnp.where(bounced, -w_n * t_n - 0.5 * eg * t_n * t_n, st.U)
    b1 = jnp.where(bounced, w_n + eg * t_n, st.Vy)
    ampc, c2c = k.amp[Leg.CARRY], k.c2[Leg.CARRY]
    pair = (st.U + ampc * st.cph, st.pc - ampc * st.sph, c2c, ampc)
    flight = (st.X - b0, st.Vx - b1, k.c2[Leg.FLIGHT], k.A)
    tip = (st.X, st.Vx, k.c2[Leg.REST], k.A)
    is_p, is_k = out == LegEnd.PLUNGER, out == LegEnd.PINCH
    is_c, is_r = out == LegEnd.CARRY_PINCH, out == LegEnd.RELEASE
    benign = (0.0, -1.0, 0.0, 0.0)
    coef = [jnp.where(is_p, f, jnp.where(is_k, t, jnp.where(is_c | is_r, q, b)))
            for f, t, q, b in zip(flight, tip, pair, benign)]
    # (a landing at s = 0, the stack holding from the start, is no root: s stays 0)
    rooted = (is_p | is_k | is_c) & (rec.s > 0)
    phi0 = st.ph
    s_root = implicit_root(jnp.where(rooted, lax.stop_gradient(rec.s), 0.0), *coef, phi0)
    s = jnp.where(rooted, s_root, jnp.where(is_r, st.t_rel, 0.0))
    s = jnp.where(is_r & ~jnp.isfinite(st.t_rel), 0.0, s)
    g0 = parabola_cosine(s, *coef, phi0)
    g1 = coef[1] + 2.0 * coef[2] * s + coef[3] * jnp.sin(phi0 + s)
    ph = jnp.mod(st.ph + s, TWO_PI)
    from_flight = rec.kind0 == Leg.FLIGHT
    imp = jnp.where(is_p, (1.0 + k.a2) * D * geo,
                    jnp.where(is_k, eg * s - jnp.where(from_flight, st.Vy, 0.0), 0.0))
    eng = jnp.where(is_p, 0.5 * D * D * (1.0 - power * power),
                    jnp.where(is_k & from_flight, 0.5 * D * D, 0.0))
    below = k.a2 < 1.0
    t_zeno = 2.0 * k.a2 * D / (eg * jnp.where(below, 1.0 - k.a2, 1.0))
    rest_at = jnp.where(is_k, jnp.where(from_flight, st.sw + t_zeno, 0.0), jnp.inf)
    zero = jnp.zeros_like(s)
    return _Carry(
        kind=rec.kind0, g0=g0, g1=g1, cph=jnp.cos(st.ph + s), sph=jnp.sin(st.ph + s), ph=ph,
        s=s, rem=jnp.where(bounced, t_n + 2.0 * w_n / eg, st.sw) - s,
        vin=jnp.where(bounced, w_n, D), zeno=zero, rest_at=rest_at, hits=rec.hits, imp=imp,
        eng=eng, done=rec.done, outcome=out, iters=jnp.zeros_like(rec.hits))


def _replay(model: FreeMassDrill, z, rec: _Record, retry: tuple):
    """The step as a differentiable function of (model, z), given its discrete history."""
    model = _lane_model(model, z)
    zf, zd, k, batch = _flatten_input(model, z)
    st = _start_state(k, zd, jnp.cos(jnp.mod(zd[:, 0], TWO_PI)), jnp.sin(jnp.mod(zd[:, 0], TWO_PI)))
    zd = jnp.stack([zd[:, 0], st.X, st.Vx, st.Vy], axis=-1)
    c = _replayed_legs(k, st, rec)
    m = _squeeze_buffer(retry, zf.shape[0])
    pinch, _ = _pinches(k, c, rec.squeeze, st.Vy, st.p, m, model.pinch_rule)
    return _output(model, k, zf, zd, c, rec.valid, rec.carry, pinch, batch)


def _model_axes(model_batched):
    """vmap's in_axes for a model from custom_vmap's per-leaf batched flags."""
    return jax.tree_util.tree_map(lambda b: 0 if b else None, model_batched)


@functools.cache
def _batched_search(budget: int, retry: tuple):
    """`_search` at this budget as a ``custom_vmap`` function of (model, z).

    Under a ``jax.vmap`` over states (the model shared) the step runs once on the whole
    batch instead of lane by lane: the mapped axis is folded into the states, so a vmap
    over single states costs what one batched call costs, and each lane's retries stay in
    the gathered tiers instead of every lane paying the largest budget. Nested vmaps fold
    one axis at a time (the rule calls the function again). A vmap over designs (a model
    field mapped) is batched as vmap batches any function (per-lane models in one batch
    would be faster but make a design's rounding depend on the rest of the batch).
    Never differentiated itself: the custom JVP of `_impact_map` only uses its primal
    outputs.
    """

    @jax.custom_batching.custom_vmap
    def search(model, z):
        return _search(model, z, budget, retry)

    @search.def_vmap
    def _fold(axis_size, in_batched, model, z):
        model_batched, z_batched = in_batched
        if any(jax.tree_util.tree_leaves(model_batched)):
            # designs mapped: lane by lane as vmap batches any function, so that a design's
            # result never depends on the other designs in the call (a sweep split over
            # processes gives the one-process result; per-lane models in one batch would
            # share the retry and pinch buffers, whose sizes follow the whole batch)
            out = jax.vmap(lambda m, x: _search(m, x, budget, retry),
                           in_axes=(_model_axes(model_batched), 0 if z_batched else None)
                           )(model, z)
            return out, jax.tree_util.tree_map(lambda _: True, out)
        if not z_batched:
            z = jnp.broadcast_to(z, (axis_size,) + jnp.shape(z))
        lead = jnp.ndim(z) - 1  # batch axes of the states, the mapped one first

        def per_lane(leaf, batched):
            # a mapped field (axis_size,) + s, s broadcastable to the states' batch axes
            # after the first: right-aligned broadcasting needs ones after the mapped axis
            if not batched:
                return leaf
            shape = jnp.shape(leaf)
            return jnp.reshape(leaf, shape[:1] + (1,) * (lead - len(shape)) + shape[1:])

        model = jax.tree_util.tree_map(per_lane, model, model_batched)
        zn, info, rec = search(model, z)
        # the record is per flattened lane: (axis_size · n,) -> (axis_size, n)
        rec = jax.tree_util.tree_map(lambda x: x.reshape(axis_size, -1), rec)
        out = (zn, info, rec)
        return out, jax.tree_util.tree_map(lambda _: True, out)

    return search


@functools.partial(jax.custom_jvp, nondiff_argnums=(2, 3))
def _impact_map(model: FreeMassDrill, z, budget: int, retry: tuple):
    return _batched_search(budget, retry)(model, z)[:2]


@_impact_map.defjvp
def _impact_map_jvp(budget, retry, primals, tangents):
    model, z = primals
    dmodel, dz = tangents
    zn, info, rec = _batched_search(budget, retry)(model, z)
    rec = jax.tree_util.tree_map(lax.stop_gradient, rec)

    def real(t, p):  # integer leaves get float0 tangents: zeros of the float dtype
        if t.dtype == jax.dtypes.float0:
            return jnp.zeros(jnp.shape(p), jnp.result_type(p, float))
        return t

    as_float = lambda x: jnp.asarray(x, jnp.result_type(x, float))
    model_f = jax.tree_util.tree_map(as_float, model)
    dmodel = jax.tree_util.tree_map(real, dmodel, model_f)
    z_f = as_float(z)
    dz = real(dz, z_f)
    _, (dzn, dinfo) = jax.jvp(lambda m, x: _replay(m, x, rec, retry), (model_f, z_f),
                              (dmodel, dz.astype(z_f.dtype)))
    dinfo = ImpactInfo(*(
        d if jnp.issubdtype(p.dtype, jnp.floating) else np.zeros(p.shape, jax.dtypes.float0)
        for d, p in zip(dinfo, info)))
    return (zn, info), (dzn.astype(zn.dtype), dinfo)
