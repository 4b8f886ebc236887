"""Drilling measures of the free-mass drill: per-step observables, time averages, removal.

Everything here is per unit *ball* mass unless a ball mass in kg is given (SI units
otherwise). The per-step quantities come from the map's :class:`~vibrojax.ImpactInfo`;
per-time rates are ratios of expectations, ``E[q per step] / E[flight time]``, which is
what an invariant measure of the impact map gives for a per-time quantity
(physics.md, "An exact identity").

**The momentum identity is a check, not a measure.** The mean impulse rate into the
deflector of any bounded motion is ``(1 + μ) g + μ F_A/M`` (physics.md); over a finite
orbit it holds exactly with the boundary term ``[ẏ⁺ + μ ẋ⁺]`` (per unit ball mass).
:func:`time_averages` returns both so that a user can see it hold to rounding.
Drilling measures must be nonlinear in the impacts: the energy delivered to the stem
(each deflector impact at speed v delivers ``½ (1 − α2²) v²``), the rate of impacts
above a fracture threshold, and the material-removal model below.

**Blows.** Between two ball–plunger contacts the ball only falls and bounces on the
deflector, so the explicit deflector impacts of one map step form a geometric sequence:
the k-th (k = 0, 1, …) carries energy ``E₁ α2^{2k}`` (the ball leaves at ``α2 v`` and
returns at the same speed). From the step's total energy E and impact count n this
gives ``E₁ = E (1 − α2²) / (1 − α2^{2n})`` exactly. A step that ends in a pinch
(``pinch_time`` finite) adds the pinch's sub-impacts, which happen at one instant: they
count as one blow with the energy not accounted for by the free-flight sequence (the
ball's whole kinetic energy ``½ v₁²`` when it came to rest first, with v₁ from the
step's initial state). A pinch reached without the ball resting first (a carried or
squeezed ball, a few per cent of steps) counts the whole step's energy as one blow;
:class:`TimeAverages` reports the fraction of such steps (``lumped_fraction``).

**Material removal** (:class:`RemovalModel`): a blow of energy ``e`` (J, ball mass
times the per-unit-mass energy) removes ``(e − e_th)/w`` cubic metres when ``e > e_th``
(a fracture threshold ``e_th`` and a specific energy ``w`` per removed volume, J/m³),
nothing below it. This is the simplest model with a threshold; its parameters are the
user's (defaults: order-of-magnitude values for a ~1 g free mass on rock, stated in the
class).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from . import distributed
from .models.free_mass import FreeMassDrill, ImpactInfo, Status, impact_map

__all__ = [
    "MODEL_FIELDS",
    "Blows",
    "RemovalModel",
    "StepSamples",
    "TimeAverages",
    "blows",
    "design_batch",
    "impulse_identity",
    "pool",
    "step_samples",
    "time_averages",
]

#: The array fields of :class:`~vibrojax.FreeMassDrill` (a batch of designs may set any).
MODEL_FIELDS = ("u0", "frequency", "mass_ratio", "alpha1", "alpha2", "preload", "gravity")
_ABSORBED = (int(Status.LANDED), int(Status.STUCK))
_FAILED = (int(Status.BUDGET), int(Status.INVALID))


class RemovalModel(eqx.Module):
    """Threshold removal: a blow of energy e (J) removes ``max(e − threshold, 0) /
    specific_energy`` (m³).

    Attributes:
        ball_mass: the free mass m (kg); converts the map's per-unit-mass energies.
            Default 1 g (a steel ball of ~6 mm).
        threshold: fracture threshold e_th (J) per blow. Default 1e-4 J.
        specific_energy: energy per removed volume w (J/m³). Default 2e8 J/m³, the
            order of the specific energy of percussive drilling in sandstone-like rock.
    """

    ball_mass: float = 1e-3
    threshold: float = 1e-4
    specific_energy: float = 2e8

    def __check_init__(self):
        vals = (self.ball_mass, self.threshold, self.specific_energy)
        if not all(isinstance(v, (int, float)) for v in vals):
            return  # traced
        if not (math.isfinite(self.ball_mass) and self.ball_mass > 0):
            raise ValueError(f"RemovalModel.ball_mass = {self.ball_mass!r}: allowed > 0 (kg)")
        if not (math.isfinite(self.threshold) and self.threshold >= 0):
            raise ValueError(f"RemovalModel.threshold = {self.threshold!r}: allowed >= 0 (J)")
        if not (math.isfinite(self.specific_energy) and self.specific_energy > 0):
            raise ValueError(
                f"RemovalModel.specific_energy = {self.specific_energy!r}: allowed > 0 (J/m^3)")


class Blows(NamedTuple):
    """The blows on the stem during one map step (per unit ball mass)."""

    first: jax.Array  #: energy of the first free-flight deflector impact (J/kg; 0: none)
    count: jax.Array  #: free-flight deflector impacts n (explicit; inf for a Zeno tail)
    pinch: jax.Array  #: energy of the pinch blow (J/kg; 0: no pinch)
    lumped: jax.Array  #: True where the whole step's energy was lumped into one blow
    above: jax.Array  #: number of blows above the removal threshold
    removed: jax.Array  #: removed volume per unit ball mass (m³/kg)


def blows(model: FreeMassDrill, z, info: ImpactInfo, removal: RemovalModel | None = None) -> Blows:
    """Decompose each step's deflector energy into blows (module docstring) and apply the
    removal model. ``z``: the states the steps started from, ``(..., 4)``."""
    removal = RemovalModel() if removal is None else removal
    dt = info.deflector_energy.dtype
    a2 = jnp.asarray(model.alpha2, dt)
    r = a2 * a2
    E = info.deflector_energy
    n = info.deflector_hits.astype(dt)
    pinched = jnp.isfinite(info.pinch_time)
    rested = jnp.isfinite(info.rest_time)
    # Free flight from the initial state: ball at height U with velocity ẏ⁺ (Eq. 7).
    U = jnp.maximum(z[..., 1] - model.u0 * jnp.cos(z[..., 0]), 0.0)
    v1sq = z[..., 3] ** 2 + 2.0 * model.gravity * U
    started_free = info.carry_time <= 0
    # (1) no pinch: a finite geometric sequence, exact.
    denom = jnp.where(n > 0, 1.0 - r**n, 1.0)
    first_geo = jnp.where((n > 0) & (denom > 0), E * (1.0 - r) / jnp.where(denom > 0, denom, 1.0),
                          jnp.where(n > 0, E / jnp.maximum(n, 1.0), 0.0))
    # (2) rest then pinch: the infinite sequence takes ½ v₁², the rest is the pinch blow.
    flight_e = jnp.where(started_free, 0.5 * v1sq, 0.0)
    first_rest = jnp.where(started_free, 0.5 * (1.0 - r) * v1sq, 0.0)
    lumped = pinched & ~(rested & started_free)
    first = jnp.where(pinched, jnp.where(lumped, 0.0, first_rest), first_geo)
    count = jnp.where(pinched, jnp.where(lumped, 0.0, jnp.inf), n)
    pinch = jnp.where(pinched, jnp.where(lumped, E, jnp.maximum(E - flight_e, 0.0)), 0.0)
    # Removal: blows e_k = first r^k (k < count) and the pinch blow (J/kg).
    eth = jnp.asarray(removal.threshold, dt) / jnp.asarray(removal.ball_mass, dt)
    K, over = _above_threshold(first, count, r, eth)
    pinch_above = pinch > eth
    removed = (over + jnp.where(pinch_above, pinch - eth, 0.0)) / removal.specific_energy
    above = K + pinch_above.astype(dt)
    return Blows(first, count, pinch, lumped, above, removed)


def _above_threshold(first, count, r, eth):
    """For the geometric blows e_k = first·r^k, k = 0 … count−1 (count may be inf,
    0 ≤ r ≤ 1, eth ≥ 0): the number K of blows with e_k > eth and Σ (e_k − eth) over them.

    e_k > eth ⇔ k < log(eth/first)/log r for 0 < r < 1 and eth > 0, so
    K = min(count, ceil(log(eth/first)/log r)); r = 0 leaves only the first blow; r = 1
    only occurs with first = 0 (α2 = 1 deposits no energy). With eth = 0 every blow
    counts (K = count, possibly infinite, Σ = first (1 − r^K)/(1 − r)).
    """
    hit = first > eth
    inner = (r > 0) & (r < 1)
    safe_r = jnp.where(inner, r, 0.5)
    x = jnp.log(jnp.where(hit & (eth > 0), eth / jnp.where(hit, first, 1.0), 0.5)) / jnp.log(safe_r)
    k_thr = jnp.where(eth > 0, jnp.ceil(x), jnp.inf)
    k_thr = jnp.where(inner, k_thr, jnp.where(r <= 0, 1.0, jnp.inf))
    K = jnp.where(hit, jnp.minimum(k_thr, count), 0.0)
    finite = jnp.isfinite(K)
    Kf = jnp.where(finite, K, 0.0)
    rK = jnp.where(finite, safe_r ** Kf, 0.0)
    geo = jnp.where(inner, first * (1.0 - rK) / (1.0 - safe_r),
                    jnp.where(r <= 0, jnp.where(K > 0, first, 0.0), first * Kf))
    over = jnp.where(K > 0, geo - Kf * eth, 0.0)
    return K, over


class TimeAverages(NamedTuple):
    """Time averages over the steps after ``discard`` of each orbit (per unit ball mass).

    Rates are ratios of sums over the averaged steps, Σ q / Σ flight time. Every field
    has the broadcast batch shape of the model's fields and ``z0[..., 0]``.
    """

    impulse_rate: jax.Array  #: Σ deflector impulse / T (m/s²): = identity + boundary / T
    energy_rate: jax.Array  #: Σ deflector energy / T (W/kg): power into the stem
    impact_rate: jax.Array  #: deflector impacts per second (explicit impacts only)
    landed_fraction: jax.Array  #: fraction of averaged steps ending LANDED or STUCK
    removal_rate: jax.Array  #: removed volume per time per unit ball mass (m³/(s·kg))
    blow_rate: jax.Array  #: blows above the removal threshold per second
    plunger_rate: jax.Array  #: ball–plunger contacts (map steps) per second
    mean_flight_time: jax.Array  #: T / number of steps (s)
    identity: jax.Array  #: (1 + μ) g + μ F_A/M (m/s²), physics.md
    boundary: jax.Array  #: [ẏ⁺ + μ ẋ⁺] from the first averaged state to the last (m/s)
    time: jax.Array  #: T, total time of the averaged steps (s)
    impulse: jax.Array  #: Σ deflector impulse (m/s)
    energy: jax.Array  #: Σ deflector energy (J/kg)
    hits: jax.Array  #: Σ deflector impacts
    removed: jax.Array  #: Σ removed volume (m³/kg)
    above: jax.Array  #: Σ blows above threshold
    landed: jax.Array  #: number of averaged steps ending LANDED or STUCK
    first_landing: jax.Array  #: index of the first step (from 0, discard included) ending
    #: LANDED/STUCK; −1 if none
    steps: jax.Array  #: averaged steps
    failed: jax.Array  #: averaged steps with status BUDGET or INVALID (should be 0)
    lumped: jax.Array  #: averaged steps whose pinch energy was lumped into one blow
    final: jax.Array  #: the last state, (..., 4)


class _Sums(NamedTuple):
    time: jax.Array
    impulse: jax.Array
    energy: jax.Array
    hits: jax.Array
    removed: jax.Array
    above: jax.Array
    landed: jax.Array
    failed: jax.Array
    lumped: jax.Array


def impulse_identity(model: FreeMassDrill):
    """``(1 + μ) g + μ F_A/M`` (m/s², per unit ball mass; arrays broadcast)."""
    mu = jnp.asarray(model.mass_ratio)
    return (1.0 + mu) * model.gravity + mu * model.preload


def _momentum(model: FreeMassDrill, z):
    return z[..., 3] + model.mass_ratio * z[..., 2]


def design_batch(model: FreeMassDrill, batch_shape: tuple[int, ...]):
    """Split a broadcast batch into designs × states.

    The model's array fields broadcast against ``batch_shape`` (the states' batch
    shape) to the full shape B. Axes of B along which some field varies are *design*
    axes; the rest are *state* axes. Returns ``(models, B, perm, D, E)``: ``models``
    with every field of shape (D,) (D designs, in the order of the design axes), B,
    the axis permutation that brings the design axes to the front, and the numbers
    of designs D and of states per design E. With scalar fields D = 1.
    """
    fields = {k: jnp.asarray(getattr(model, k)) for k in MODEL_FIELDS}
    shapes = [v.shape for v in fields.values()]
    try:
        P = np.broadcast_shapes(*shapes)
        B = np.broadcast_shapes(P, tuple(batch_shape))
    except ValueError as e:
        raise ValueError(
            f"model fields of shapes {dict(zip(MODEL_FIELDS, shapes))} do not broadcast "
            f"against the states' batch shape {tuple(batch_shape)}") from e
    Pp = (1,) * (len(B) - len(P)) + tuple(P)
    design = [i for i in range(len(B)) if Pp[i] > 1]
    state = [i for i in range(len(B)) if Pp[i] <= 1]
    perm = tuple(design + state)
    D = int(np.prod([B[i] for i in design], dtype=np.int64))
    E = int(np.prod([B[i] for i in state], dtype=np.int64))
    flat = {}
    for k, v in fields.items():
        v = jnp.broadcast_to(v, Pp)
        v = jnp.transpose(v, perm).reshape(D, -1)[:, 0]
        flat[k] = v
    return dataclasses.replace(model, **flat), B, perm, D, E


def _designs(models: FreeMassDrill, part: slice) -> FreeMassDrill:
    """The designs ``part`` of a batch from :func:`design_batch` (fields of shape (D,))."""
    return jax.tree_util.tree_map(lambda v: v[part], models)


def _to_designs(z, B, perm, D, E):
    z = jnp.broadcast_to(z, tuple(B) + (4,))
    return jnp.transpose(z, perm + (len(B),)).reshape(D, E, 4)


def _from_designs(x, B, perm):
    """(D, E, ...) back to B + (...)."""
    tail = x.shape[2:]
    shp = tuple(B[i] for i in perm) + tail
    x = x.reshape(shp)
    inv = tuple(np.argsort(perm))
    return jnp.transpose(x, inv + tuple(range(len(B), len(B) + len(tail))))


def _over_designs(fn, models, vectorize: bool):
    """Apply fn(model, z (E, 4)) over the designs: vmapped when ``vectorize`` (one compiled
    call), else for the one design. The choice follows the whole batch, not the part a
    process maps: vmapped code rounds differently from unbatched code, and a design must
    come out the same whichever part it is in."""
    if not vectorize:
        one = jax.tree_util.tree_map(lambda v: v[0], models)
        return lambda z: jax.tree_util.tree_map(lambda a: a[None], fn(one, z[0]))

    def run(z):
        if z.shape[0] == 1:
            # A lone design (one process's share of a sweep) is vmapped as two copies:
            # XLA compiles a size-1 batch axis away, and the code it then generates can
            # round differently (measured: 1e-11 after the retry tiers on a μ = 2 design,
            # then a different chaotic orbit) from the same design's row in a larger batch.
            two = jax.tree_util.tree_map(lambda v: jnp.concatenate([v, v]), models)
            out = jax.vmap(fn)(two, jnp.concatenate([z, z]))
            return jax.tree_util.tree_map(lambda a: a[:1], out)
        return jax.vmap(fn)(models, z)

    return run


@functools.partial(jax.jit, static_argnames=("n_impacts", "discard", "budget", "vectorize"))
def _averages(models, z, removal, n_impacts: int, discard: int, budget: int, vectorize: bool):
    dt = z.dtype

    def one_design(model, z):
        E = z.shape[0]
        zeros = jnp.zeros(E, dt)

        def body(carry, i):
            z, sums, first_land, z_start = carry
            zn, info = impact_map(model, z, budget=budget)
            b = blows(model, z, info, removal)
            keep = (i >= discard).astype(dt)
            landed = jnp.isin(info.status, jnp.asarray(_ABSORBED))
            failed = jnp.isin(info.status, jnp.asarray(_FAILED))
            new = _Sums(
                sums.time + keep * info.flight_time,
                sums.impulse + keep * info.deflector_impulse,
                sums.energy + keep * info.deflector_energy,
                sums.hits + keep * info.deflector_hits.astype(dt),
                sums.removed + keep * b.removed,
                sums.above + keep * jnp.where(jnp.isfinite(b.above), b.above, 0.0),
                sums.landed + keep * landed.astype(dt),
                sums.failed + keep * failed.astype(dt),
                sums.lumped + keep * b.lumped.astype(dt),
            )
            first_land = jnp.where((first_land < 0) & landed, i, first_land)
            z_start = jnp.where(i == discard, z, z_start)
            return (zn, new, first_land, z_start), None

        sums0 = _Sums(*([zeros] * len(_Sums._fields)))
        init = (z, sums0, jnp.full(E, -1, jnp.int32), z)
        (zf, sums, first_land, z_start), _ = jax.lax.scan(
            body, init, jnp.arange(discard + n_impacts, dtype=jnp.int32))
        return zf, sums, first_land, z_start

    zf, sums, first_land, z_start = _over_designs(one_design, models, vectorize)(z)
    return zf, sums, first_land, z_start


def _check_run_args(z0, n_impacts, discard):
    z0 = jnp.asarray(z0)
    if not jnp.issubdtype(z0.dtype, jnp.floating):
        z0 = z0.astype(jnp.result_type(float))
    if z0.ndim == 0 or z0.shape[-1] != 4:
        raise ValueError(f"z0 must have shape (..., 4), got {z0.shape}")
    if int(n_impacts) != n_impacts or n_impacts < 1:
        raise ValueError(f"n_impacts must be a positive integer, got {n_impacts!r}")
    if int(discard) != discard or discard < 0:
        raise ValueError(f"discard must be a non-negative integer, got {discard!r}")
    return z0, int(n_impacts), int(discard)


def time_averages(model: FreeMassDrill, z0, n_impacts: int, discard: int = 0, *,
                  removal: RemovalModel | None = None, budget: int = 8) -> TimeAverages:
    """Time averages of the drilling measures over orbits of the impact map.

    Args:
        model: the drill. Its fields may be arrays (a batch of designs); they broadcast
            against ``z0[..., 0]``, e.g. ``mass_ratio`` of shape (D,) with ``z0`` of
            shape (E, 1, 4) or (E, D, 4) gives results of shape (E, D).
        z0: initial states (φ, x, ẋ⁺, ẏ⁺), shape (..., 4), just after a ball–plunger
            contact (SI units).
        n_impacts: map steps averaged over, after ``discard`` steps dropped as transient.
        removal: the material-removal model (default :class:`RemovalModel`).
        budget: the map's per-lane iteration budget (retry tiers take the rest).

    Returns:
        :class:`TimeAverages`. The whole batch of designs and states runs as one
        compiled call (``jax.vmap`` over the designs, each design's states as one
        batch of the map).

    Per-time rates are Σ q / Σ flight time over the averaged steps; ``impulse_rate``
    equals ``identity + boundary / time`` to rounding (physics.md), so it checks the
    run rather than measuring the design.
    """
    z0, n_impacts, discard = _check_run_args(z0, n_impacts, discard)
    removal = RemovalModel() if removal is None else removal
    models, B, perm, D, E = design_batch(model, z0.shape[:-1])
    z = _to_designs(z0, B, perm, D, E)
    # in a multi-process run each process averages its share of the designs, split again
    # over its devices
    zf, sums, first_land, z_start = distributed.split_map(
        lambda part, dev: _averages(*jax.device_put((_designs(models, part), z[part], removal),
                                                    dev), n_impacts, discard, budget, D > 1),
        D, devices=True)

    def back(a):
        return _from_designs(jnp.asarray(a), B, perm)

    sums = _Sums(*(back(s) for s in sums))
    zf, z_start, first_land = back(zf), back(z_start), back(first_land)
    bshape = tuple(B)
    full = {k: jnp.broadcast_to(jnp.asarray(getattr(model, k)), bshape) for k in MODEL_FIELDS}
    bm = dataclasses.replace(model, **full)
    T = sums.time
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = jnp.where(T > 0, 1.0 / jnp.where(T > 0, T, 1.0), jnp.nan)
    steps = jnp.full(bshape, float(n_impacts), z.dtype)
    return TimeAverages(
        impulse_rate=sums.impulse * inv,
        energy_rate=sums.energy * inv,
        impact_rate=sums.hits * inv,
        landed_fraction=sums.landed / n_impacts,
        removal_rate=sums.removed * inv,
        blow_rate=sums.above * inv,
        plunger_rate=steps * inv,
        mean_flight_time=T / n_impacts,
        identity=impulse_identity(bm),
        boundary=_momentum(bm, zf) - _momentum(bm, z_start),
        time=T, impulse=sums.impulse, energy=sums.energy, hits=sums.hits,
        removed=sums.removed, above=sums.above, landed=sums.landed,
        first_landing=first_land, steps=steps, failed=sums.failed, lumped=sums.lumped,
        final=zf,
    )


def pool(avg: TimeAverages, axis=None) -> dict[str, np.ndarray]:
    """Pool an ensemble of orbits (ratio of sums over ``axis``) with a 95 % confidence
    interval from the spread of the per-orbit rates.

    Returns ``{name: (value, half_width)}`` for the rates: the pooled value is
    Σ q / Σ T over the orbits; the half-width is 1.96 times the standard error of the
    ratio estimator (delta method over orbits, each orbit one sample).
    """
    out = {}
    T = np.asarray(avg.time, np.float64)
    n = T.size if axis is None else T.shape[axis] if np.ndim(axis) == 0 else \
        int(np.prod([T.shape[a] for a in axis]))
    for name, tot in (("impulse_rate", avg.impulse), ("energy_rate", avg.energy),
                      ("impact_rate", avg.hits), ("removal_rate", avg.removed),
                      ("blow_rate", avg.above), ("plunger_rate", avg.steps)):
        q = np.asarray(tot, np.float64)
        Q, TT = q.sum(axis=axis), T.sum(axis=axis)
        R = Q / TT
        Rb = np.expand_dims(R, axis) if axis is not None else R
        resid = q - Rb * T
        var = (resid**2).sum(axis=axis) / max(n - 1, 1) * n / TT**2
        out[name] = (R, 1.96 * np.sqrt(var))
    lf = np.asarray(avg.landed_fraction, np.float64)
    m = lf.mean(axis=axis)
    s = lf.std(axis=axis, ddof=1) / math.sqrt(n) if n > 1 else np.zeros_like(m)
    out["landed_fraction"] = (m, 1.96 * s)
    return out


class StepSamples(NamedTuple):
    """Per-step samples along orbits (after ``discard``), for distributions and
    bifurcation diagrams; arrays of shape batch + (n_keep,) (states: + (4,))."""

    states: jax.Array  #: the state each kept step starts from
    flight_time: jax.Array  #: s
    deflector_energy: jax.Array  #: J/kg
    deflector_impulse: jax.Array  #: m/s
    first_blow: jax.Array  #: energy of the first free-flight deflector impact (J/kg)
    deflector_speed: jax.Array  #: speed of that impact (m/s): sqrt(2 e/(1 − α2²))
    impact_speed: jax.Array  #: relative speed at the closing ball–plunger contact (m/s)
    status: jax.Array  #: `Status` codes


@functools.partial(jax.jit, static_argnames=("n_keep", "discard", "budget", "vectorize"))
def _samples(models, z, n_keep: int, discard: int, budget: int, vectorize: bool):
    def one_design(model, z):
        def step(z, _):
            zn, info = impact_map(model, z, budget=budget)
            return zn, (z, info)

        if discard:
            z, _ = jax.lax.scan(lambda z, _: (impact_map(model, z, budget=budget)[0], None),
                                z, None, length=discard)
        _, (zs, info) = jax.lax.scan(step, z, None, length=n_keep)
        b = blows(model, zs, info)
        a2 = model.alpha2
        vd = jnp.sqrt(2.0 * b.first / jnp.where(a2 < 1, 1.0 - a2 * a2, 1.0))
        out = StepSamples(zs, info.flight_time, info.deflector_energy, info.deflector_impulse,
                          b.first, vd, info.impact_speed, info.status)
        # scan stacks along axis 0: move the step axis after the states' axis
        return jax.tree_util.tree_map(lambda a: jnp.moveaxis(a, 0, 1), out)

    return _over_designs(one_design, models, vectorize)(z)


def step_samples(model: FreeMassDrill, z0, n_keep: int, discard: int = 0, *,
                 budget: int = 8) -> StepSamples:
    """Run orbits from ``z0`` (broadcast with the model's array fields as in
    :func:`time_averages`), drop ``discard`` steps and return the next ``n_keep``."""
    z0, n_keep, discard = _check_run_args(z0, n_keep, discard)
    models, B, perm, D, E = design_batch(model, z0.shape[:-1])
    z = _to_designs(z0, B, perm, D, E)
    out = distributed.split_map(
        lambda part, dev: _samples(*jax.device_put((_designs(models, part), z[part]), dev),
                                   n_keep, discard, budget, D > 1),
        D, devices=True)
    return StepSamples(*(_from_designs(jnp.asarray(a), B, perm) for a in out))
