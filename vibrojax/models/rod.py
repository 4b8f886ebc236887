"""The drill stem as an elastic rod with unilateral contacts at both ends (issue 10, part 2).

The seed (abstract, Sec. 1) models the stem as a rod "to account for longitudinal wave
propagation", with complementarity contacts between the free mass and the stem and between
the stem and the rock; its Sec. 2 then replaces the stem by a rigid deflector. This module
supplies the rod.

**The rod.** A uniform bar of length L, cross-section A, Young's modulus E and density ρ
carries longitudinal waves at c = √(E/ρ) without change of shape. With x down the stem (top
x = 0, bit x = L) and velocities and displacements positive towards the rock, the particle
velocity and the compressive force are

    v(x, t) = d(t − x/c) + e(t + x/c),     P(x, t) = Z (d − e),     Z = ρcA       (1)

(d down-going, e up-going; d'Alembert). A cell of length cτ carrying (d, e) stores the energy
Zτ(d² + e²) (kinetic ½ρAcτ(d+e)², strain ½ρAcτ(d−e)²; no cross term).

**Method: d'Alembert on N cells, boundaries solved exactly.** The rod is cut into N cells of
travel time τ = L/(cN); each holds the mean of d and of e over its length. One time step τ
moves every wave exactly one cell (no numerical dispersion: a front stays sharp, the travel
time L/c = Nτ and the echo time 2L/c are exact). During a step the wave arriving at each end
is therefore constant, and each end is a linear first-order ODE with constant input, solved
in closed form (exponentials):

* top, ball of mass m in contact (velocity V = top velocity, e the arriving wave):
  m V̇ = −P = −Z(V − 2e), so V(t) = 2e + (V0 − 2e) e^(−Zt/m) and the emitted wave is V − e.
  With the rod at rest this is P = Z v0 e^(−Zt/m) until the first echo at 2L/c;
* top free (ball away): P = 0, v_top = 2e; with a prescribed force F(t) (`drive`):
  d = e + F/Z;
* bit in contact with the rock (d the arriving wave): v_bit = 2d − F/Z and the rock force F
  follows F' = κ(2Zd − F), κ = k/Z on the loading (virgin) line and γk/Z on the unloading
  line, so F(t) = 2Zd + (F0 − 2Zd) e^(−κt); the emitted wave is d − F/Z;
* bit free: v_bit = 2d, no force.

**Events.** Within a step each contact quantity is a single exponential or linear in t, so it
is monotone and its roots are in closed form: the ball–top force Z(V0 − 2e)e^(−Zt/m) keeps its
sign (the contact can only open at the start of a step, when the arriving wave changes); the
ball–top gap is linear (closing time gap/(V − 2e)); the bit velocity keeps its sign within a
step (loading turns into unloading only at a step boundary); the rock force reaches its
previous maximum (reloading onto the virgin line) or zero (the bit leaves) at
t = log1p(·)/κ; the free bit reaches the rock surface at a linear root. No step-size control
and no iterative root finding are needed (the parabola-against-cosine finder of
``vibrojax.events`` is for the free-mass map's gap functions; none of those arise here). A
case is decided by the flag "the root exists and lies before the end of the step", never by
comparing a clipped time with its bound (design.md). At most three sub-steps per step occur
at the bit (e.g. loading → unloading → free; a fixed loop of three, the later ones skipped
once the step is used up) and two at the top.

**Blocks.** Whatever arrives at one end during the next N steps was emitted by the other end
at least N steps before, so the rod advances in blocks of N steps: each block is one scan of
the two ends over the two wave buffers (ring buffers of N cells), read in arrival order. On
this machine's CPU a step costs about 3–5 µs (scalar XLA work), so a millisecond of motion at
N = 200 and L = 0.2 m (τ ≈ 0.19 µs) takes about 20 ms. float32 works; for a strike at N = 200
its results differ from float64 by ~5·10⁻⁷ (fraction) and ~3·10⁻⁶ (restitution).

**What is approximated, and where the energy goes.** The boundary solution is exact for the
piecewise-constant arriving wave; what the end emits during a step (an exponential) is
stored as its mean over the step, which keeps momentum exactly. The energy that this
projection discards, Z[∫w² − (∫w)²/τ] per step (w the emitted wave), is computed in closed form
and booked as ``discretization``; it is O(τ²) (tested), so the balance

    work done on the top = Δ(rod energy) + work done on the rock + discretization        (2)

holds to rounding for every N, and the discretization term vanishes as N grows. Gravity and
the preload act on the time scale of the flights (ms), not of the waves (µs), and are left out
of the rod model; the stem's own weight is neglected.

**Contacts (complementarity).** Ball–top: gap ≥ 0, P ≥ 0, gap·P = 0. The rod itself decides
the contact force (a rigid mass on a wave-bearing rod): there is no coefficient of restitution
at the ball–stem contact. The contact opens when P would become tensile, the ball then flies
at constant velocity, and it closes again when the gap does (P then jumps to Z times the
closing speed, which the rod's impedance allows). The energy the ball keeps is decided by the
waves and the rock: the rigid deflector's α2 is an output here (see below). The contact is
rigid (no Hertz compliance), so a ball much lighter than the stem hands its momentum to the
wave within a few m/Z and keeps only what the echoes give back. The stem carries no static
load: after a blow it may leave the rock and drift until a later blow brings it back.

Bit–rock (a bilinear force–penetration law, Lundberg 1973 / Karlsson et al. 1989): loading
on the virgin line with stiffness k; unloading and reloading on a line of stiffness γk
(``unloading_ratio`` γ ≥ 1) through the deepest point reached, so the rock returns the
fraction 1/γ of the energy stored at the maximum (γ = 1: elastic; γ = inf: nothing returned,
the bit stays where it is until the force vanishes). The surface u_s is where that line meets
F = 0; the bit is in contact iff u ≥ u_s, with F ≥ 0, (u_s − u)·F = 0. With ``reindex=True``
(default) the rock is indexed when the bit leaves it: the crushed zone is taken as cleared, and
the next contact loads fresh rock from the current surface along the virgin line (so repeated
blows drill, as in percussive-drilling models); with ``reindex=False`` the rock keeps its
memory (reloading along the unloading line up to the previous maximum).

**The rigid deflector as a limit.** A short stiff stem (rod mass ≪ m, EA/L ≫ k, 2L/c much
shorter than the contact) is a massless link: the ball loads the rock with k and is pushed
back along γk, so it leaves with the speed ratio 1/√γ. The free-mass drill's deflector with
restitution α2 is this limit with γ = 1/α2²; the rock then takes the impulse m(1 + α2)v and
dissipates ½m(1 − α2²)v², exactly the ``deflector_impulse`` and ``deflector_energy`` the map
books (tested).

**Coupling to the free-mass drill.** One-way (`drive`): the deflector impacts of a rigid-
deflector orbit enter the top as prescribed force pulses F(t) = (I/θ)e^(−t/θ);
θ = (m/Z)(1 + α2)/(1 − α2) (`rigid_pulse_decay`) is the one decay of this family that puts into
a quiescent rod exactly the impulse m(1 + α2)v and the energy ½m(1 − α2²)v² of the rigid
impact. A prescribed force does work on whatever motion the top has, so on a ringing stem the
one-way input is not bounded by the ball's energy. Two-way (`coupled_simulate`): at every
deflector impact of a single-bounce leg the ball strikes the rod in its current state (the
waves left by earlier blows included); the ball's speed after the strike replaces α2 for that
leg of the impact map
(the ball's flight during the strike window ignores the plunger; `Coupled.late` counts the
blows where the plunger came back within it).

All functions take and return SI units.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from .free_mass import FreeMassDrill, Status, impact_map

__all__ = [
    "BIT_FREE",
    "BIT_LOADING",
    "BIT_UNLOADING",
    "Coupled",
    "DeflectorImpacts",
    "Drive",
    "RodDrill",
    "RodState",
    "Strike",
    "coupled_simulate",
    "default_window",
    "deflector_impacts",
    "drive",
    "exponential_pulses",
    "lundberg_fraction",
    "rectangular_pulses",
    "rest_state",
    "rigid_pulse_decay",
    "rock_stored_energy",
    "rock_surface",
    "rod_energy",
    "strike",
]

#: Bit modes: off the rock; on the unloading/reloading line (stiffness γk); on the virgin
#: loading line (stiffness k).
BIT_FREE, BIT_UNLOADING, BIT_LOADING = 0, 1, 2

_SMALL = 1e-4  # below this κt, (1 − e^(−κt))/κ is taken from its Taylor series


def _check(name: str, value, ok: bool, allowed: str) -> None:
    if not (isinstance(value, (int, float)) and not math.isnan(value) and ok):
        raise ValueError(f"RodDrill.{name} = {value!r} is invalid: allowed {allowed}")


class RodDrill(eqx.Module):
    """A uniform elastic drill stem struck at its top and pressing on rock at its bit (SI).

    The defaults are an illustrative steel stem of the seed's scale (the seed gives no stem
    data): 0.2 m long, 6 mm in diameter, a 3 g free mass ("a mass of a few grams", Sec. 1),
    a rock contact stiffness of 2·10⁸ N/m and γ = 10.

    Attributes:
        length: L (m), > 0.
        area: cross-section A (m²), > 0.
        young: Young's modulus E (Pa), > 0.
        density: ρ (kg/m³), > 0.
        ball_mass: the free mass m (kg), > 0 (used by `strike` and the couplings).
        rock_stiffness: k, the rock's loading stiffness (N/m), > 0.
        unloading_ratio: γ = (unloading stiffness)/k ≥ 1; inf means no energy returned.
        n_cells: N, the number of cells (static), ≥ 1; τ = L/(cN).
        reindex: fresh rock at every new contact after the bit has left it (static).
    """

    length: float = 0.2
    area: float = math.pi * 3e-3**2
    young: float = 210e9
    density: float = 7850.0
    ball_mass: float = 3e-3
    rock_stiffness: float = 2e8
    unloading_ratio: float = 10.0
    n_cells: int = eqx.field(static=True, default=400)
    reindex: bool = eqx.field(static=True, default=True)

    def __check_init__(self):
        if not (isinstance(self.n_cells, int) and not isinstance(self.n_cells, bool)
                and self.n_cells >= 1):
            raise ValueError(f"RodDrill.n_cells = {self.n_cells!r} is invalid: allowed an int >= 1")
        if not isinstance(self.reindex, bool):
            raise ValueError(f"RodDrill.reindex = {self.reindex!r} is invalid: allowed True/False")
        vals = {k: getattr(self, k) for k in ("length", "area", "young", "density", "ball_mass",
                                              "rock_stiffness", "unloading_ratio")}
        if not all(isinstance(v, (int, float)) for v in vals.values()):
            return  # traced values (vmap/grad) pass through
        for k in ("length", "area", "young", "density", "ball_mass", "rock_stiffness"):
            _check(k, vals[k], math.isfinite(vals[k]) and vals[k] > 0, "a finite value > 0")
        _check("unloading_ratio", vals["unloading_ratio"], vals["unloading_ratio"] >= 1,
               "a value >= 1 (inf: no energy returned)")

    @property
    def wave_speed(self):
        """c = √(E/ρ) (m/s)."""
        return (self.young / self.density) ** 0.5

    @property
    def impedance(self):
        """Z = ρcA = A√(Eρ) (kg/s)."""
        return self.area * (self.young * self.density) ** 0.5

    @property
    def transit_time(self):
        """L/c (s): the travel time of a wave from one end to the other."""
        return self.length / self.wave_speed

    @property
    def cell_time(self):
        """τ = L/(cN) (s): the time step, a wave's travel time through one cell."""
        return self.transit_time / self.n_cells

    @property
    def rod_mass(self):
        """ρAL (kg)."""
        return self.density * self.area * self.length

    def to_dict(self) -> dict:
        """The parameters as plain Python values; ``RodDrill(**d)`` rebuilds the model."""
        d = {k: float(getattr(self, k)) for k in ("length", "area", "young", "density",
                                                  "ball_mass", "rock_stiffness",
                                                  "unloading_ratio")}
        d["n_cells"] = int(self.n_cells)
        d["reindex"] = bool(self.reindex)
        return d


class RodState(NamedTuple):
    """The rod, the ball at its top and the rock at its bit, at the start of a step (SI)."""

    step: jax.Array  #: steps of τ taken so far (time = step·τ from the start)
    down: jax.Array  #: (N,) ring buffer of down-going waves d (m/s); slot step mod N is next
    up: jax.Array  #: (N,) ring buffer of up-going waves e (m/s), same slot convention
    ball_on: jax.Array  #: a ball is at the top (else the top is free or force-driven)
    contact: jax.Array  #: the ball touches the top
    gap: jax.Array  #: ball–top gap (m), ≥ 0
    ball_v: jax.Array  #: ball velocity (m/s, positive towards the rock)
    bit_mode: jax.Array  #: BIT_FREE, BIT_UNLOADING or BIT_LOADING
    bit_u: jax.Array  #: bit displacement (m, into the rock)
    bit_force: jax.Array  #: rock force on the bit (N), ≥ 0
    surface: jax.Array  #: where the unloading line meets F = 0 (m): contact iff bit_u ≥ surface
    u_max: jax.Array  #: deepest point of the current indentation (m)
    f_max: jax.Array  #: rock force at u_max (N)
    top_work: jax.Array  #: work done on the rod's top so far (J)
    top_impulse: jax.Array  #: impulse given to the top so far (N s)
    rock_work: jax.Array  #: work done on the rock so far (J): dissipated + stored
    rock_impulse: jax.Array  #: impulse given to the rock so far (N s)
    discretization: jax.Array  #: energy discarded by the cell projection so far (J), O(τ²)
    contact_time: jax.Array  #: time the ball has touched the top so far (s)
    leftover: jax.Array  #: largest time a step could not resolve (s); 0 unless a bug


def rest_state(rod: RodDrill) -> RodState:
    """The rod at rest and unstressed, the bit touching fresh rock at zero force, no ball."""
    n = rod.n_cells
    z = jnp.zeros((), dtype=jnp.result_type(float))
    return RodState(step=jnp.zeros((), jnp.int64 if jax.config.jax_enable_x64 else jnp.int32),
                    down=jnp.zeros(n, z.dtype), up=jnp.zeros(n, z.dtype),
                    ball_on=jnp.array(False), contact=jnp.array(False), gap=z, ball_v=z,
                    bit_mode=jnp.array(BIT_FREE), bit_u=z, bit_force=z, surface=z, u_max=z,
                    f_max=z, top_work=z, top_impulse=z, rock_work=z, rock_impulse=z,
                    discretization=z, contact_time=z, leftover=z)


def rod_energy(rod: RodDrill, state: RodState):
    """Energy stored in the rod's waves, Zτ Σ (d² + e²) (J), module docstring (1)."""
    return rod.impedance * rod.cell_time * (jnp.sum(state.down**2) + jnp.sum(state.up**2))


def rock_stored_energy(rod: RodDrill, state: RodState):
    """Elastic energy the rock would return on unloading, F²/(2γk) (J); 0 for γ = inf."""
    return state.bit_force**2 / (2.0 * rod.unloading_ratio * rod.rock_stiffness)


def rock_surface(rod: RodDrill, state: RodState):
    """Where the rock would be left if the bit were pulled off now (m): u_max − F_max/(γk) while
    it is on the rock (the surface field is only updated when it turns to unloading), the
    stored surface while it is off. Its advance is the bit's permanent penetration."""
    on = state.bit_mode != BIT_FREE
    back = jnp.where(jnp.isinf(rod.unloading_ratio), 0.0,
                     state.f_max / (rod.unloading_ratio * rod.rock_stiffness))
    return jnp.where(on, state.u_max - back, state.surface)


# ------------------------------------------------------------------------------------------
# One step of τ: closed-form boundary solutions.
# ------------------------------------------------------------------------------------------
def _phi(kappa, t):
    """∫₀ᵗ e^(−κs) ds = (1 − e^(−κt))/κ, = t at κ = 0, without cancellation for small κt."""
    x = kappa * t
    small = x < _SMALL
    safe = jnp.where(small, 1.0, kappa)
    return jnp.where(small, t * (1.0 - x / 2.0 + x * x / 6.0), -jnp.expm1(-x) / safe)


def _exp_phase(f_inf, f0, kappa, t):
    """F(s) = F∞ + (F0 − F∞)e^(−κs) on [0, t]: (F(t), ∫F, ∫F²)."""
    dd = f0 - f_inf
    p1 = _phi(kappa, t)
    p2 = _phi(2.0 * kappa, t)
    f1 = f_inf + dd * jnp.exp(-kappa * t)
    i1 = f_inf * t + dd * p1
    i2 = f_inf * f_inf * t + 2.0 * f_inf * dd * p1 + dd * dd * p2
    return f1, i1, i2


class _Bit(NamedTuple):
    """Bit state inside a step (loop carry of the sub-steps)."""

    r: jax.Array  #: time left in the step
    mode: jax.Array
    u: jax.Array
    force: jax.Array
    surface: jax.Array
    u_max: jax.Array
    f_max: jax.Array
    i1: jax.Array  #: ∫F over the step so far
    i2: jax.Array  #: ∫F² over the step so far
    work: jax.Array  #: ∫F du over the step so far


def _bit_free(rod: RodDrill, d, b: _Bit) -> _Bit:
    """Off the rock: v_bit = 2d; the surface is reached at (surface − u)/(2d) if d > 0."""
    r = b.r
    app = d > 0
    t_hit = jnp.where(app, (b.surface - b.u) / jnp.where(app, 2.0 * d, 1.0), jnp.inf)
    hit = app & (t_hit < r)
    dt = jnp.where(hit, jnp.maximum(t_hit, 0.0), r)
    return b._replace(r=r - dt, mode=jnp.where(hit, BIT_UNLOADING, BIT_FREE),
                      u=jnp.where(hit, b.surface, b.u + 2.0 * d * dt),
                      force=jnp.zeros_like(r))


def _bit_loading(rod: RodDrill, d, b: _Bit) -> _Bit:
    """On the virgin line (stiffness k): F' = (k/Z)(2Zd − F) while 2Zd > F, else unload."""
    Z, k, gam = rod.impedance, rod.rock_stiffness, rod.unloading_ratio
    rigid = jnp.isinf(gam)
    gk = jnp.where(rigid, 1.0, gam * k)
    f_inf = 2.0 * Z * d
    r = b.r
    load = f_inf > b.force
    f1, j1, j2 = _exp_phase(f_inf, b.force, k / Z, r)
    u1 = b.u + (f_inf * r - j1) / Z
    turn = jnp.where(rigid, b.u, b.u - b.force / gk)  # surface of the unloading line
    return b._replace(
        r=jnp.where(load, 0.0, r), mode=jnp.where(load, BIT_LOADING, BIT_UNLOADING),
        u=jnp.where(load, u1, b.u), force=jnp.where(load, f1, b.force),
        surface=jnp.where(load, b.surface, turn), u_max=jnp.where(load, u1, b.u),
        f_max=jnp.where(load, f1, b.force), i1=b.i1 + jnp.where(load, j1, 0.0),
        i2=b.i2 + jnp.where(load, j2, 0.0),
        work=b.work + jnp.where(load, (f1 * f1 - b.force * b.force) / (2.0 * k), 0.0))


def _bit_unloading(rod: RodDrill, d, b: _Bit) -> _Bit:
    """On the unloading/reloading line (stiffness γk): F(s) = 2Zd + (F0 − 2Zd)e^(−μs),
    μ = γk/Z, until F reaches F_max (back onto the virgin line) or 0 (the bit leaves); for
    γ = inf the bit is locked at u_max with F = 2Zd while 0 ≤ 2Zd ≤ F_max."""
    Z, k, gam = rod.impedance, rod.rock_stiffness, rod.unloading_ratio
    rigid = jnp.isinf(gam)
    gk = jnp.where(rigid, 1.0, gam * k)  # finite stand-in where γ = inf (branch unused)
    f_inf = 2.0 * Z * d
    r = b.r
    mu = gk / Z
    up_ok = (f_inf > b.force) & (f_inf > b.f_max)
    t_top = jnp.where(up_ok, jnp.log1p((b.f_max - b.force) / jnp.where(up_ok, f_inf - b.f_max,
                                                                         1.0)) / mu, jnp.inf)
    to_load = up_ok & (t_top < r)
    dn_ok = (f_inf < b.force) & (f_inf < 0)
    t_zero = jnp.where(dn_ok, jnp.log1p(b.force / jnp.where(dn_ok, -f_inf, 1.0)) / mu, jnp.inf)
    to_free = dn_ok & (t_zero < r)
    dt = jnp.where(to_load, jnp.maximum(t_top, 0.0),
                   jnp.where(to_free, jnp.maximum(t_zero, 0.0), r))
    g1, h1, h2 = _exp_phase(f_inf, b.force, mu, dt)
    g1 = jnp.where(to_load, b.f_max, jnp.where(to_free, 0.0, jnp.clip(g1, 0.0, b.f_max)))
    ug = jnp.where(to_load, b.u_max, b.surface + g1 / gk)
    # γ = inf: locked; the force follows the arriving wave, no work is done.
    lk_load = f_inf > b.f_max
    lk_free = f_inf < 0
    lk_dt = jnp.where(lk_load | lk_free, 0.0, r)
    lk_f = jnp.where(lk_load, b.f_max, jnp.where(lk_free, 0.0, f_inf))
    to_load = jnp.where(rigid, lk_load, to_load)
    to_free = jnp.where(rigid, lk_free, to_free)
    dt = jnp.where(rigid, lk_dt, dt)
    g1 = jnp.where(rigid, lk_f, g1)
    ug = jnp.where(rigid, b.u, ug)
    h1 = jnp.where(rigid, lk_f * lk_dt, h1)
    h2 = jnp.where(rigid, lk_f * lk_f * lk_dt, h2)
    wg = jnp.where(rigid, 0.0, (g1 * g1 - b.force * b.force) / (2.0 * gk))
    # Leaving the rock: with reindexing the next contact meets fresh rock at the surface.
    reset = to_free & rod.reindex
    return b._replace(
        r=r - dt, mode=jnp.where(to_load, BIT_LOADING, jnp.where(to_free, BIT_FREE,
                                                                  BIT_UNLOADING)),
        u=jnp.where(to_free, b.surface, ug), force=g1,
        u_max=jnp.where(reset, b.surface, b.u_max), f_max=jnp.where(reset, 0.0, b.f_max),
        i1=b.i1 + h1, i2=b.i2 + h2, work=b.work + wg)


def _bit_substep(rod: RodDrill, d, b: _Bit) -> _Bit:
    """Advance the bit from its current mode to the next event or the end of the step."""
    return lax.switch(b.mode, (_bit_free, _bit_unloading, _bit_loading), rod, d, b)


def _ends(rod: RodDrill, s: RodState, e, d, p1, p2, forced: bool):
    """One step of τ at both ends, given the arriving waves e (at the top) and d (at the bit).

    ``p1``, ``p2``: ∫F, ∫F² of a prescribed top force over the step (used when ``forced``; the
    ball is then absent). Returns the new end states (``s`` without its buffers), the emitted
    waves (down at the top, up at the bit) and the step's record.
    """
    Z, m, tau = rod.impedance, rod.ball_mass, rod.cell_time
    inf = jnp.asarray(jnp.inf, s.gap.dtype)

    # ---- top.
    if forced:
        w1 = p1 / Z  # emitted d = e + F/Z: w = F/Z
        w2 = p2 / (Z * Z)
        top_work = 2.0 * e * p1 + p2 / Z
        top_imp = p1
        contact, gap, v, t_contact = s.contact, s.gap, s.ball_v, jnp.zeros_like(tau)
    else:
        a0 = s.ball_v - 2.0 * e  # closing speed against the free top (top velocity 2e)
        on = s.ball_on & s.contact & (a0 > 0)  # an open-at-start contact needs P > 0
        closing = s.ball_on & ~on & (a0 > 0)
        t_c = jnp.where(closing, s.gap / jnp.where(closing, a0, 1.0), inf)
        hit = closing & (t_c < tau)
        contact = on | hit
        t_contact = jnp.where(on, tau, jnp.where(hit, tau - jnp.maximum(t_c, 0.0), 0.0))
        lam = Z / m
        ex = jnp.exp(-lam * t_contact)
        v = jnp.where(contact, 2.0 * e + a0 * ex, s.ball_v)
        w1 = jnp.where(contact, a0 * _phi(lam, t_contact), 0.0)
        w2 = jnp.where(contact, a0 * a0 * _phi(2.0 * lam, t_contact), 0.0)
        top_imp = Z * w1
        # ½m(V0² − V1²) with V0 − V1 = a0 (1 − e^(−λt)) = λ a0 φ(λ, t).
        top_work = 0.5 * m * (s.ball_v - v) * (s.ball_v + v)
        gap = jnp.where(contact, 0.0, jnp.maximum(s.gap - a0 * tau, 0.0))
        gap = jnp.where(s.ball_on, gap, s.gap)
    emit_d = e + w1 / tau
    disc_top = Z * (w2 - w1 * w1 / tau)

    # ---- bit.
    b = _Bit(jnp.asarray(tau, s.gap.dtype), s.bit_mode, s.bit_u, s.bit_force, s.surface,
             s.u_max, s.f_max, jnp.zeros_like(s.gap), jnp.zeros_like(s.gap),
             jnp.zeros_like(s.gap))
    # At most three sub-steps (module docstring); the later ones only where an event cut the
    # step. A loop, not unrolled, so that the bit's code is compiled once.
    b = lax.fori_loop(0, 3, lambda i, x: lax.cond((i == 0) | (x.r > 0),
                                                  lambda y: _bit_substep(rod, d, y),
                                                  lambda y: y, x), b)
    # emitted e = d − F/Z: w = −F/Z.
    emit_u = d - b.i1 / (Z * tau)
    disc_bit = (b.i2 - b.i1 * b.i1 / tau) / Z

    new = s._replace(
        step=s.step + 1, ball_on=s.ball_on, contact=contact, gap=gap, ball_v=v,
        bit_mode=b.mode, bit_u=b.u,
        bit_force=b.force, surface=b.surface, u_max=b.u_max, f_max=b.f_max,
        top_work=s.top_work + top_work, top_impulse=s.top_impulse + top_imp,
        rock_work=s.rock_work + b.work, rock_impulse=s.rock_impulse + b.i1,
        discretization=s.discretization + disc_top + disc_bit,
        contact_time=s.contact_time + t_contact, leftover=jnp.maximum(s.leftover, b.r))
    # Recorded per step: mean top force, mean bit force (N), work on the top, on the rock (J).
    out = (top_imp / tau, b.i1 / tau, top_work, b.work)
    return new, emit_d, emit_u, out


def _block(rod: RodDrill, s: RodState, p1, p2, count, forced: bool, record: bool = True):
    """Up to N = n_cells steps (the first ``count``, traced) from any ring position.

    Within N steps every arriving wave is already in the buffers (what arrives at one end was
    emitted by the other at least N steps before), so the block is a scan over the two
    buffers, read in arrival order, writing each emitted wave into the slot just read.
    Returns the new state and the block's (4, N) record (zeros beyond ``count``).
    """
    N = rod.n_cells
    off = s.step % N
    ups, downs = jnp.roll(s.up, -off), jnp.roll(s.down, -off)
    ends = s._replace(down=None, up=None)

    def body(c, x):
        j, e, d, a, b = x
        c2, ed, eu, out = _ends(rod, c, e, d, a, b, forced)
        on = j < count
        c2 = jax.tree_util.tree_map(lambda u, v: jnp.where(on, u, v), c2, c)
        rec = tuple(jnp.where(on, o, 0.0) for o in out) if record else ()
        return c2, (jnp.where(on, ed, d), jnp.where(on, eu, e), rec)

    ends, (nd, nu, out) = lax.scan(body, ends, (jnp.arange(N), ups, downs, p1, p2))
    new = ends._replace(down=jnp.roll(nd, off), up=jnp.roll(nu, off))
    return new, (jnp.stack(out) if record else None)


@eqx.filter_jit
def _record(rod: RodDrill, state: RodState, p1, p2, count, forced: bool):
    """``count`` ≤ len(p1) steps (traced; len(p1) a multiple of N) over the prescribed-force
    integrals (p1, p2), recording per step the mean top and bit forces and the work done on
    the top and on the rock: (state, (4, len(p1)) record, zeros beyond ``count``)."""
    N = rod.n_cells
    rec = jnp.zeros((4, p1.shape[0]), state.gap.dtype)

    def blk(i, carry):
        s, rec = carry
        lo = i * N
        a, b = lax.dynamic_slice(p1, (lo,), (N,)), lax.dynamic_slice(p2, (lo,), (N,))
        s, out = _block(rod, s, a, b, jnp.clip(count - lo, 0, N), forced)
        return s, lax.dynamic_update_slice(rec, out, (0, lo))
    return lax.fori_loop(0, (count + N - 1) // N, blk, (state, rec))


@eqx.filter_jit
def _advance(rod: RodDrill, state: RodState, n):
    """``n`` steps (traced) with the top unforced, nothing recorded."""
    N = rod.n_cells
    zero = jnp.zeros(N, state.gap.dtype)

    def blk(i, s):
        return _block(rod, s, zero, zero, jnp.clip(n - i * N, 0, N), False, False)[0]
    return lax.fori_loop(0, (n + N - 1) // N, blk, state)


CHUNK = 1 << 16  # steps per call of `_record`, rounded to a multiple of N


def _run(rod: RodDrill, state: RodState, n: int, p1=None, p2=None):
    """``n`` recorded steps in chunks: (final state, four (n,) records)."""
    forced = p1 is not None
    rod_a = _traced(rod)
    N = rod.n_cells
    size = N * max(1, CHUNK // N)
    rec = []
    for lo in range(0, n, size):
        hi = min(n, lo + size)
        a = np.zeros(size)
        b = np.zeros(size)
        if forced:
            a[:hi - lo], b[:hi - lo] = p1[lo:hi], p2[lo:hi]
        state, out = _record(rod_a, state, jnp.asarray(a), jnp.asarray(b),
                             jnp.asarray(hi - lo), forced)
        rec.append(np.asarray(out)[:, :hi - lo])
    return state, tuple(np.concatenate(rec, axis=1))


def _traced(rod: RodDrill) -> RodDrill:
    """The model with its numbers as arrays, so that jit compiles once per N (not per value)."""
    dt = jnp.result_type(float)
    return jax.tree_util.tree_map(lambda x: jnp.asarray(x, dt), rod)


def _steps(rod: RodDrill, duration) -> int:
    if not (isinstance(duration, (int, float)) and math.isfinite(duration) and duration > 0):
        raise ValueError(f"duration = {duration!r} is invalid: allowed a finite value > 0 (s)")
    return max(1, math.ceil(duration / float(rod.cell_time) - 1e-9))


# ------------------------------------------------------------------------------------------
# A single ball impact.
# ------------------------------------------------------------------------------------------
class Strike(NamedTuple):
    """One ball impact on the rod (SI units; velocities positive towards the rock)."""

    times: np.ndarray  #: (n,) start times of the steps (s), from the first touch
    top_force: np.ndarray  #: (n,) step-mean ball–top force (N)
    bit_force: np.ndarray  #: (n,) step-mean rock force on the bit (N)
    ball_velocity: float  #: the ball's velocity at the end (m/s; < 0: rebounding)
    restitution: float  #: −ball_velocity / v0, the rod's equivalent of α2
    contact_time: float  #: total time the ball touched the top (s)
    input_energy: float  #: ½ m v0² (J)
    top_work: float  #: work the ball did on the rod, ½m(v0² − V²) (J)
    rock_energy: float  #: work done on the rock (J): dissipated + still stored
    rock_dissipated: float  #: energy the rock dissipated (J)
    rock_impulse: float  #: impulse into the rock (N s)
    rod_energy: float  #: energy left in the rod's waves at the end (J)
    discretization: float  #: energy discarded by the cell projection (J), O(τ²)
    fraction: float  #: rock_energy / input_energy
    penetration: float  #: the rock surface's advance (m) (the bit's permanent penetration)
    state: RodState  #: the final state (to continue from)


def strike(rod: RodDrill, v0, *, duration, state: RodState | None = None) -> Strike:
    """A ball of mass ``rod.ball_mass`` hits the top of the rod at speed v0 > 0 (m/s).

    The ball touches the top at t = 0 with the rod in ``state`` (default: at rest on fresh
    rock, `rest_state`) and the model runs for ``duration`` seconds. Before any echo has
    returned (t < 2L/c) the contact force is Z v0 e^(−Zt/m) (module docstring).
    """
    if not (isinstance(v0, (int, float)) and math.isfinite(v0) and v0 > 0):
        raise ValueError(f"strike: v0 = {v0!r} is invalid: allowed a finite speed > 0 (m/s)")
    n = _steps(rod, duration)
    s0 = rest_state(rod) if state is None else state
    dt = s0.gap.dtype
    s0 = s0._replace(ball_on=jnp.array(True), contact=jnp.array(False),
                     gap=jnp.zeros((), dt), ball_v=jnp.asarray(v0, dt))
    s1, (ft, fb, _, _) = _run(rod, s0, n)
    return _strike_result(rod, v0, s0, s1, ft, fb)


def _strike_result(rod, v0, s0, s1, ft, fb) -> Strike:
    tau = float(rod.cell_time)
    n = len(ft)
    e_in = 0.5 * float(rod.ball_mass) * v0 * v0
    rock = float(s1.rock_work - s0.rock_work)
    stored = float(rock_stored_energy(rod, s1) - rock_stored_energy(rod, s0))
    v = float(s1.ball_v)
    return Strike(
        times=np.arange(n) * tau, top_force=np.asarray(ft), bit_force=np.asarray(fb),
        ball_velocity=v, restitution=-v / v0, contact_time=float(s1.contact_time - s0.contact_time),
        input_energy=e_in, top_work=float(s1.top_work - s0.top_work), rock_energy=rock,
        rock_dissipated=rock - stored, rock_impulse=float(s1.rock_impulse - s0.rock_impulse),
        rod_energy=float(rod_energy(rod, s1)),
        discretization=float(s1.discretization - s0.discretization), fraction=rock / e_in,
        penetration=float(rock_surface(rod, s1) - rock_surface(rod, s0)), state=s1)


# ------------------------------------------------------------------------------------------
# Prescribed force pulses at the top (one-way coupling).
# ------------------------------------------------------------------------------------------
def _pulse_input(times, impulses, what):
    t = np.asarray(times, np.float64).reshape(-1)
    j = np.asarray(impulses, np.float64).reshape(-1)
    if t.shape != j.shape:
        raise ValueError(f"{what}: times and impulses must have the same length, "
                         f"got {t.shape} and {j.shape}")
    if not (np.all(np.isfinite(t)) and np.all(t >= 0)):
        raise ValueError(f"{what}: pulse times must be finite and >= 0 (s)")
    if not (np.all(np.isfinite(j)) and np.all(j >= 0)):
        raise ValueError(f"{what}: impulses must be finite and >= 0 (N s): a contact only pushes")
    if np.any(np.diff(t) < 0):
        raise ValueError(f"{what}: pulse times must be sorted")
    return t, j


def exponential_pulses(tau: float, n: int, times, impulses, decay: float):
    """(∫F, ∫F²) over steps [iτ, (i+1)τ), i < n, of F(t) = Σ (I_j/θ) e^(−(t − t_j)/θ) H(t − t_j).

    Exact (closed forms) but for one simplification: pulses that start within the same step
    are merged into one at the earliest start (total impulse kept; the start moves by < τ).
    """
    from scipy.signal import lfilter

    t, j = _pulse_input(times, impulses, "exponential_pulses")
    if not (math.isfinite(decay) and decay > 0):
        raise ValueError(f"exponential_pulses: decay = {decay!r} is invalid: allowed a finite "
                         "value > 0 (s)")
    cell = np.floor(t / tau).astype(np.int64)
    keep = cell < n
    cell, t, j = cell[keep], t[keep], j[keep]
    J = np.zeros(n)
    delta = np.zeros(n)
    np.add.at(J, cell, j)
    first = np.unique(cell, return_index=True)
    delta[first[0]] = t[first[1]] - first[0] * tau
    delta = np.clip(delta, 0.0, tau)
    th = decay
    r = math.exp(-tau / th)
    tail = np.exp(-(tau - delta) / th)
    c = (J / th) * tail  # what a pulse started in step i adds to the force at (i+1)τ
    a_next = lfilter([1.0], [1.0, -r], c)  # a_{i+1} = r a_i + c_i
    a = np.concatenate([[0.0], a_next[:-1]])  # force at the start of step i
    i1 = a * th * (-np.expm1(-tau / th)) + J * (-np.expm1(-(tau - delta) / th))
    bb = a * np.exp(-delta / th) + J / th
    i2 = (a * a * th / 2 * (-np.expm1(-2 * delta / th))
          + bb * bb * th / 2 * (-np.expm1(-2 * (tau - delta) / th)))
    return i1, i2


def rectangular_pulses(tau: float, n: int, times, impulses, width: float):
    """(∫F, ∫F²) over the steps of non-overlapping rectangular pulses of height I_j/width."""
    t, j = _pulse_input(times, impulses, "rectangular_pulses")
    if not (math.isfinite(width) and width > 0):
        raise ValueError(f"rectangular_pulses: width = {width!r} is invalid: allowed a finite "
                         "value > 0 (s)")
    if np.any(np.diff(t) < width):
        raise ValueError("rectangular_pulses: pulses overlap (start spacing < width)")
    i1, i2 = np.zeros(n), np.zeros(n)
    edges = np.arange(n + 1) * tau
    for tj, jj in zip(t, j):
        lo, hi = int(np.floor(tj / tau)), int(np.floor((tj + width) / tau))
        lo, hi = max(lo, 0), min(hi, n - 1)
        if lo > n - 1:
            continue
        k = np.arange(lo, hi + 1)
        ov = np.clip(np.minimum(edges[k + 1], tj + width) - np.maximum(edges[k], tj), 0.0, None)
        h = jj / width
        i1[k] += h * ov
        i2[k] += h * h * ov
    return i1, i2


def rigid_pulse_decay(rod: RodDrill, alpha2: float) -> float:
    """θ = (m/Z)(1 + α2)/(1 − α2): the decay time of an exponential pulse that gives a
    quiescent rod the rigid deflector's impulse m(1 + α2)v and energy ½m(1 − α2²)v².

    (A pulse (I/θ)e^(−t/θ) into a rod at rest does the work I²/(2Zθ); equate it with
    ½m(1 − α2²)v² at I = m(1 + α2)v.) α2 = 0 gives m/Z, the pulse of a mass on a long rod.
    """
    if not (isinstance(alpha2, (int, float)) and 0 <= alpha2 < 1):
        raise ValueError(f"rigid_pulse_decay: alpha2 = {alpha2!r} is invalid: allowed [0, 1)")
    return float(rod.ball_mass / rod.impedance) * (1 + alpha2) / (1 - alpha2)


class Drive(NamedTuple):
    """The rod driven by prescribed force pulses at its top (one-way coupling), SI units."""

    times: np.ndarray  #: (n,) step start times (s)
    top_force: np.ndarray  #: (n,) step-mean top force (N)
    bit_force: np.ndarray  #: (n,) step-mean rock force on the bit (N)
    pulse_input: np.ndarray  #: (p,) work done on the top from each pulse's start to the next (J)
    pulse_rock: np.ndarray  #: (p,) work done on the rock over the same windows (J)
    input_energy: float  #: work done on the top in all (J)
    rock_energy: float  #: work done on the rock in all (J)
    rock_dissipated: float  #: of which dissipated (J)
    rock_impulse: float  #: impulse into the rock (N s)
    rod_energy: float  #: energy left in the rod (J)
    discretization: float  #: energy discarded by the cell projection (J)
    fraction: float  #: rock_energy / input_energy
    penetration: float  #: the rock surface's advance (m)
    state: RodState  #: the final state


def drive(rod: RodDrill, times, impulses, *, duration, shape: str = "exponential",
          decay: float | None = None, width: float | None = None,
          state: RodState | None = None) -> Drive:
    """Drive the top with force pulses of impulses I_j (N s) starting at t_j (s), for
    ``duration`` seconds from the rod's rest state (or ``state``).

    ``shape="exponential"``: F = (I/θ)e^(−t/θ), θ = ``decay`` (required; `rigid_pulse_decay`
    gives the one matching a rigid-deflector orbit); ``shape="rectangular"``: F = I/width for
    ``width`` seconds. Each pulse's share of the input and of the rock's work is what happens
    between its start and the next pulse's start.
    """
    n = _steps(rod, duration)
    tau = float(rod.cell_time)
    if shape == "exponential":
        if decay is None:
            raise ValueError("drive: shape='exponential' needs decay (s), e.g. rigid_pulse_decay")
        i1, i2 = exponential_pulses(tau, n, times, impulses, float(decay))
    elif shape == "rectangular":
        if width is None:
            raise ValueError("drive: shape='rectangular' needs width (s)")
        i1, i2 = rectangular_pulses(tau, n, times, impulses, float(width))
    else:
        raise ValueError(f"drive: shape = {shape!r} is invalid: allowed 'exponential', "
                         "'rectangular'")
    s = rest_state(rod) if state is None else state
    s0 = s
    s, (ft, fb, wt, wr) = _run(rod, s, n, i1, i2)
    # Each pulse's window: from the step it starts in to the step the next one starts in.
    t, _ = _pulse_input(times, impulses, "drive")
    first = np.clip(np.floor(t / tau).astype(np.int64), 0, n)
    ends = np.append(first[1:], n)
    cw, cr = np.concatenate([[0.0], np.cumsum(wt)]), np.concatenate([[0.0], np.cumsum(wr)])
    rock = float(s.rock_work - s0.rock_work)
    stored = float(rock_stored_energy(rod, s) - rock_stored_energy(rod, s0))
    e_in = float(s.top_work - s0.top_work)
    return Drive(times=np.arange(n) * tau, top_force=ft, bit_force=fb,
                 pulse_input=cw[ends] - cw[first], pulse_rock=cr[ends] - cr[first],
                 input_energy=e_in, rock_energy=rock, rock_dissipated=rock - stored,
                 rock_impulse=float(s.rock_impulse - s0.rock_impulse),
                 rod_energy=float(rod_energy(rod, s)),
                 discretization=float(s.discretization - s0.discretization),
                 fraction=rock / e_in if e_in > 0 else float("nan"),
                 penetration=float(rock_surface(rod, s) - rock_surface(rod, s0)),
                 state=s)


def lundberg_fraction(alpha):
    """2(1 − e^(−α))²/α: the fraction of a rectangular pulse's energy (duration T, force F0)
    that a rock of stiffness k with no energy return absorbs, α = kT/Z (Lundberg 1973).

    The bit force against the spring is 2F0(1 − e^(−kt/Z)) while the pulse lasts; with nothing
    returned the rock keeps F(T)²/(2k) of the pulse's F0²T/Z.
    """
    a = np.asarray(alpha, np.float64)
    return 2.0 * (-np.expm1(-a)) ** 2 / a


# ------------------------------------------------------------------------------------------
# Deflector impacts of a free-mass orbit, and the two-way coupled simulation.
# ------------------------------------------------------------------------------------------
class DeflectorImpacts(NamedTuple):
    """Explicit ball–deflector impacts of an orbit of the free-mass drill."""

    times: np.ndarray  #: absolute impact times (s)
    speeds: np.ndarray  #: the ball's speed at the impact (m/s)
    legs: np.ndarray  #: index of the map step each impact belongs to
    covered: float  #: fraction of the orbit's deflector impulse these impacts carry


def _first_bounce(drill: FreeMassDrill, z):
    """(time into the leg, speed) of the first deflector impact from a map state (Eq. 28)."""
    z = np.asarray(z, np.float64)
    g = float(drill.gravity)
    y0 = np.maximum(z[..., 1] - float(drill.u0) * np.cos(z[..., 0]), 0.0)
    vy = z[..., 3]
    D = np.sqrt(vy * vy + 2.0 * g * y0)
    with np.errstate(divide="ignore", invalid="ignore"):
        tw = np.where(vy > 0, (vy + D) / g, 2.0 * y0 / np.where(D - vy > 0, D - vy, 1.0))
    return tw, D


def deflector_impacts(orbit) -> DeflectorImpacts:
    """The deflector impacts of the free-flight legs of a `vibrojax.Orbit`.

    Legs without carry, rest or pinch: the first impact at the time and speed of Eq. (28)
    (stable form, as in `vibrojax.reconstruct`), the k-th at speed α2ᵏD, 2α2ᵏD/g after the
    previous one, as many as the map's ``deflector_hits``. Legs with a carry, a rest or a
    pinch are left out; ``covered`` says how much of the deflector impulse that leaves.
    """
    m = orbit.model
    info = orbit.info
    hits = np.asarray(info.deflector_hits).astype(np.int64)
    ok = ((np.asarray(info.carry_time) <= 0) & ~np.isfinite(np.asarray(info.rest_time))
          & ~np.isfinite(np.asarray(info.pinch_time)) & (hits > 0))
    tw, D = _first_bounce(m, orbit.states[:-1])
    a2, g = float(m.alpha2), float(m.gravity)
    ts, vs, legs = [], [], []
    for i in np.nonzero(ok)[0]:
        t, v = orbit.times[i] + tw[i], D[i]
        for _ in range(hits[i]):
            ts.append(t)
            vs.append(v)
            legs.append(i)
            v = a2 * v
            t = t + 2.0 * v / g
    imp = np.asarray(info.deflector_impulse, np.float64)
    vs = np.asarray(vs)
    total = float(np.sum(imp))
    covered = float(np.sum((1 + a2) * vs) / total) if total > 0 else float("nan")
    return DeflectorImpacts(np.asarray(ts), vs, np.asarray(legs, np.int64), covered)


class Coupled(NamedTuple):
    """A two-way coupled orbit: free-mass map steps whose deflector rebounds come from the rod."""

    times: np.ndarray  #: (n+1,) absolute times of the map states (s)
    states: np.ndarray  #: (n+1, 4) map states (φ, x, ẋ⁺, ẏ⁺)
    status: np.ndarray  #: (n,) map status of each step
    two_way: np.ndarray  #: (n,) the step's deflector impact was resolved by the rod
    impact_time: np.ndarray  #: (n,) absolute time of that impact (s; nan if none)
    impact_speed: np.ndarray  #: (n,) ball speed at it (m/s; nan if none)
    restitution: np.ndarray  #: (n,) rebound speed / impact speed from the rod (nan if none)
    rock_energy: np.ndarray  #: (n,) work done on the rock from this impact to the next (J)
    ball_energy: np.ndarray  #: (n,) ½ m D² of the impact (J)
    late: np.ndarray  #: (n,) the map's next plunger contact came within the strike window
    rebounces: np.ndarray  #: (n,) the leg, with the rod's restitution, bounced more than once
    uncovered: float  #: deflector impulse of legs not resolved by the rod / total (per m)
    state: RodState  #: the rod at the end


def _with_alpha2(drill: FreeMassDrill, a2):
    """The drill with its numbers as float arrays and α2 := a2 (one compilation for all)."""
    dt = jnp.result_type(float)
    d = jax.tree_util.tree_map(lambda x: jnp.asarray(x, dt), drill)
    return eqx.tree_at(lambda m: m.alpha2, d, jnp.asarray(a2, dt))


def _map_step(drill, z):
    zn, info = impact_map(drill, jnp.asarray(z, jnp.result_type(float))[None])
    return zn[0], jax.tree_util.tree_map(lambda x: x[0], info)


@eqx.filter_jit
def _strike_window(rod: RodDrill, state: RodState, gap, v, n):
    """The ball enters with ``gap`` and velocity ``v``, the model runs ``n`` steps (traced),
    and the ball is taken away again: (state, ball velocity at the end)."""
    s = state._replace(ball_on=jnp.array(True), contact=jnp.array(False), gap=gap, ball_v=v)
    s = _advance(rod, s, n)
    return s._replace(ball_on=jnp.array(False), contact=jnp.array(False)), s.ball_v


def default_window(rod: RodDrill) -> float:
    """4L/c + 2π√((m + ρAL)/k) (s): four transits plus a period of ball and stem on the rock,
    the time `coupled_simulate` lets a strike run by default."""
    return float(4.0 * rod.transit_time
                 + 2.0 * math.pi * math.sqrt((rod.ball_mass + rod.rod_mass) / rod.rock_stiffness))


def coupled_simulate(drill: FreeMassDrill, rod: RodDrill, z0, n: int, *, t0: float = 0.0,
                     window: float | None = None, reseat: bool = False,
                     stop_at: tuple = ()) -> Coupled:
    """Two-way coupling: ``n`` steps of the free-mass map from z0 = (φ, x, ẋ⁺, ẏ⁺) at t0, with
    the rod (mass ``rod.ball_mass`` for the ball) in place of the rigid deflector.

    For a step whose leg has one explicit deflector impact (and no carry, rest or pinch), the
    rod is advanced to that impact (time and speed D from Eq. (28)), the ball strikes it in its
    current state and the model runs for ``window`` seconds (`default_window`); the ball's speed
    w at the end gives e = w/D, and the step is redone with α2 := e. The ball's flight during
    the window neglects gravity and the plunger (``late`` flags steps where the plunger came
    back within it). e is clipped to [0, 1] for the map (``restitution`` keeps the raw
    value). Other steps use the model's α2 and the rod is not struck. ``reseat=True``
    puts the rod back at rest on fresh rock before every strike (independent blows). The run
    ends early after a step with a terminal status (STUCK, BUDGET, INVALID) or one in
    ``stop_at`` (e.g. ``(Status.PINCH, Status.LANDED)`` to stop where the ball has come to rest).

    The rod's top displacement (µm) is not fed back into the map's heights: the map's
    deflector stays at 0 (its frame follows the stem's advance).
    """
    if not (isinstance(n, int) and n >= 0):
        raise ValueError(f"coupled_simulate: n = {n!r} is invalid: allowed an int >= 0")
    z = np.asarray(z0, np.float64)
    if z.shape != (4,):
        raise ValueError(f"coupled_simulate: z0 must have shape (4,), got {z.shape}")
    tau = float(rod.cell_time)
    w = default_window(rod) if window is None else window
    n_win = _steps(rod, w)
    m = float(rod.ball_mass)
    dtype = jnp.result_type(float)
    s = rest_state(rod)
    rod_a = _traced(rod)
    rigid = _with_alpha2(drill, float(drill.alpha2))
    times, states = [t0], [z.copy()]
    cols = {k: [] for k in ("status", "two_way", "impact_time", "impact_speed", "restitution",
                            "rock_start", "ball_energy", "late", "rebounces")}
    unc, total = 0.0, 0.0
    t = t0
    for _ in range(n):
        zj = jnp.asarray(z, dtype)
        zt, info = _map_step(rigid, zj)
        hits = int(info.deflector_hits)
        simple = (hits == 1 and float(info.carry_time) <= 0
                  and not math.isfinite(float(info.rest_time))
                  and not math.isfinite(float(info.pinch_time)))
        total += float(info.deflector_impulse)
        row = {"two_way": simple, "impact_time": np.nan, "impact_speed": np.nan,
               "restitution": np.nan, "ball_energy": np.nan, "late": False, "rebounces": False,
               "rock_start": float(s.rock_work)}
        if simple:
            tw, D = _first_bounce(drill, z)
            tb = t + float(tw)
            cell = math.floor((tb - t0) / tau)
            cur = int(s.step)
            if reseat:  # the rod at rest on fresh rock; the running totals are kept
                s = rest_state(rod)._replace(
                    step=jnp.asarray(max(cell, cur), s.step.dtype), rock_work=s.rock_work,
                    rock_impulse=s.rock_impulse, top_work=s.top_work, top_impulse=s.top_impulse,
                    discretization=s.discretization, contact_time=s.contact_time)
            elif cell > cur:
                s = _advance(rod_a, s, jnp.asarray(cell - cur))
            delta = max(tb - t0 - int(s.step) * tau, 0.0)
            row["rock_start"] = float(s.rock_work)
            s, v_end = _strike_window(rod_a, s, jnp.asarray(float(D) * delta, dtype),
                                      jnp.asarray(float(D), dtype),
                                      jnp.asarray(n_win))
            e = -float(v_end) / float(D)
            zt, info = _map_step(_with_alpha2(drill, min(max(e, 0.0), 1.0)), zj)
            row.update(impact_time=tb, impact_speed=float(D), restitution=e,
                       ball_energy=0.5 * m * float(D) ** 2,
                       late=float(info.flight_time) < float(tw) + n_win * tau,
                       rebounces=int(info.deflector_hits) != 1)
        else:
            unc += float(info.deflector_impulse)
        row["status"] = int(info.status)
        for k, val in row.items():
            cols[k].append(val)
        z = np.asarray(zt, np.float64)
        t = t + float(info.flight_time)
        times.append(t)
        states.append(z.copy())
        if int(info.status) in (int(Status.STUCK), int(Status.BUDGET), int(Status.INVALID),
                                *(int(x) for x in stop_at)):
            break
    # Rock energy per impact: from this strike's start to the next strike's start (or the end).
    end_cell = math.floor((t - t0) / tau)
    if end_cell > int(s.step):
        s = _advance(rod_a, s, jnp.asarray(end_cell - int(s.step)))
    start = np.asarray(cols["rock_start"], np.float64)
    tw_mask = np.asarray(cols["two_way"], bool)
    rock = np.full(len(start), np.nan)
    idx = np.nonzero(tw_mask)[0]
    rock[idx] = np.append(start[idx[1:]], float(s.rock_work)) - start[idx]
    return Coupled(times=np.asarray(times), states=np.asarray(states),
                   status=np.asarray(cols["status"], np.int64), two_way=tw_mask,
                   impact_time=np.asarray(cols["impact_time"]),
                   impact_speed=np.asarray(cols["impact_speed"]),
                   restitution=np.asarray(cols["restitution"]), rock_energy=rock,
                   ball_energy=np.asarray(cols["ball_energy"]),
                   late=np.asarray(cols["late"], bool),
                   rebounces=np.asarray(cols["rebounces"], bool),
                   uncovered=unc / total if total > 0 else float("nan"), state=s)
