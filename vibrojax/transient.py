"""Transient chaos and the long-run regimes of the free-mass drill.

With the contact rules of ``docs/contact_rules.md`` (Zeno rest, sequential pinch, stack
contact) the chaotic bouncing of the seed's example (μ = 200) is a transient: orbits end
in the absorbing *hopping* regime (the ball lies on the deflector, the oscillator lands
plastically on it and hops; map status LANDED, or STUCK when the stack never releases).
For heavy free masses (small μ) the pinch separates (status PINCH) and the ball is
relaunched (physics.md, "What this does to the long run").

This module measures that transient with ensembles of orbits and with the box chain:

- :func:`ensemble_lifetimes`: the whole ensemble ``(E, 4)`` advanced together by the
  batched :func:`vibrojax.impact_map` inside ``lax.scan`` chunks, each lane frozen at its
  first absorbing step (right-censored at ``max_impacts``), with per-orbit sums of the
  drilling quantities during the transient. :func:`absorbing_regime` runs states on in
  the absorbing regime for a fixed number of steps; :func:`hop_excursions` samples that
  regime as a renewal process through the stack release phase
  (:func:`stack_release_phase`), where every landing on the holding half of the circle
  releases.
- :func:`lifetime_statistics`: the censored exponential (geometric) maximum-likelihood
  fit of the mean lifetime with its chi-square confidence interval, the Kaplan–Meier
  survival curve and median, and the escape rate of the survival curve's exponential
  tail (fitted after an initial transient).
- :func:`regime_rates`: per-time drilling rates of a regime as ratio estimators
  ``Σ q / Σ T`` over orbits with delta-method intervals, and the momentum identity of
  physics.md (mean impulse rate ``(1 + μ) g + μ F_A/M``, exact with its boundary term).
- :func:`release_regime`: the absorbing regime as the Ulam chain of the release-phase
  map :func:`vibrojax.drill_analysis.release_map`.
- :func:`chain_lifetime`: escape rate and mean lifetime of the bouncing from the
  sub-stochastic Ulam matrix with landing counted as escape, in the map's own
  coordinates or in :func:`gap_map` coordinates ``(φ, log10 gap, ẋ, ẏ)`` that resolve
  the micrometre-to-picometre gaps through which orbits actually land (the squeeze).
- :func:`seed_like_states`, :func:`rounding_perturbations`: ensembles of initial states.

All states are SI ``(φ, x, ẋ, ẏ)`` just after a ball–plunger contact; sums are per unit
ball mass (impulse m/s, energy J/kg), as in :class:`vibrojax.ImpactInfo`.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from scipy import stats

from vibrojax import distributed
from vibrojax import drill_analysis as da
from vibrojax.boxes import BoxGrid, BoxSet, MonteCarlo
from vibrojax.models.free_mass import FreeMassDrill, Status, impact_map
from vibrojax.setoriented import Map, relative_attractor
from vibrojax.transfer import (
    attractors,
    conditionally_invariant_measure,
    escape_rate,
    invariant_measure,
    mean_lifetime,
    transition_matrix,
)

__all__ = [
    "SEED_STATE",
    "ExponentialFit",
    "LifetimeStats",
    "Lifetimes",
    "RegimeRates",
    "absorbing_regime",
    "censored_exponential_fit",
    "chain_lifetimes",
    "ensemble_lifetimes",
    "from_gap_coordinates",
    "gap_grid",
    "gap_map",
    "hop_excursions",
    "kaplan_meier",
    "lifetime_statistics",
    "regime_rates",
    "release_regime",
    "rounding_perturbations",
    "seed_like_states",
    "stack_release_phase",
    "to_gap_coordinates",
]

#: The seed's initial state (Sec. 3): φ = 0, x = 1 mm, ẋ = 0, ẏ = −1 mm/s.
SEED_STATE = (0.0, 1e-3, 0.0, -1e-3)
_ABSORBING = (int(Status.LANDED), int(Status.STUCK))
_UNRESOLVED = (int(Status.BUDGET), int(Status.INVALID))
#: A lane whose step comes back BUDGET this many times in a row is given up (``failed``).
MAX_RETRIES = 2
#: Working-set sizes: the live lanes are packed into the smallest of ``E`` and
#: ``MIN_BUCKET · 8^k`` that holds them (one compilation per size, shared across models).
MIN_BUCKET = 64
#: Ensembles of at least this many orbits are split over the local devices (one block per
#: device); smaller ones run on the first device. jit compiles a program once per device
#: (~8 s per working-set size for the drill's map here), and in a first call that costs
#: about what the split saves at ~10⁴ orbits (2000 orbits of the seed's kind to their first
#: landing: 47 s split against 29 s in a first call, 2.7 s against 5.9 s warm).
SPLIT_ORBITS = 8192


# --------------------------------------------------------------------------- initial states


def seed_like_states(n: int, *, seed: int = 0, x_range: tuple[float, float] = (0.5e-3, 4e-3),
                     phase_range: tuple[float, float] = (0.0, math.pi),
                     speed: float = 0.01, model: FreeMassDrill | None = None) -> np.ndarray:
    """``n`` initial states of the seed's kind, ``(n, 4)``: the seed's state
    :data:`SEED_STATE` with a random phase, height and small velocities.

    φ uniform in ``phase_range`` (default ``[0, π]``: there the plunger moves up, so the
    seed's ball at rest or slowly falling separates from it), x uniform in ``x_range``
    (m), ẋ and ẏ uniform in ``[−speed, speed]`` (m/s); ẏ is then capped at the plunger
    velocity ``ẋ + u0Ω sin φ`` so that every state is a valid post-contact state (ball
    not moving into the plunger). Reproducible from ``seed``.
    """
    if n < 1:
        raise ValueError(f"seed_like_states: n must be >= 1, got {n}")
    if not (0 < x_range[0] < x_range[1]) or speed < 0:
        raise ValueError(f"seed_like_states: need 0 < x_range[0] < x_range[1] and speed >= 0, "
                         f"got {x_range}, {speed}")
    model = FreeMassDrill() if model is None else model
    if x_range[0] <= float(model.u0):
        raise ValueError(f"seed_like_states: x_range[0] = {x_range[0]} must exceed u0 = "
                         f"{model.u0} (ball above the deflector)")
    rng = np.random.default_rng(seed)
    phi = rng.uniform(*phase_range, n)
    x = rng.uniform(*x_range, n)
    xd = rng.uniform(-speed, speed, n)
    yd = rng.uniform(-speed, speed, n)
    plunger = xd + float(model.u0) * float(model.omega) * np.sin(phi)
    return np.stack([phi, x, xd, np.minimum(yd, plunger)], axis=1)


def rounding_perturbations(n: int, state: Sequence[float] = SEED_STATE) -> np.ndarray:
    """``n`` copies of ``state`` whose height x differs by ``j`` units in the last place,
    ``j = 0 .. n−1`` (row 0 is ``state`` itself): the distribution of a single orbit's
    lifetime over the rounding of its initial condition (relative change ≤ n·2.2e-16)."""
    if n < 1:
        raise ValueError(f"rounding_perturbations: n must be >= 1, got {n}")
    z = np.tile(np.asarray(state, np.float64), (n, 1))
    x = z[0, 1]
    z[:, 1] = x + np.arange(n) * np.spacing(x)
    return z


# --------------------------------------------------------------------------- batched orbits


class Lifetimes(NamedTuple):
    """Per-orbit result of :func:`ensemble_lifetimes` (arrays of shape ``(E,)``)."""

    impacts: np.ndarray  #: map steps up to and including the first absorbing one (censored: taken)
    time: np.ndarray  #: s, time of the plastic landing in that step (censored: time simulated)
    censored: np.ndarray  #: no absorption within max_impacts (or the lane failed)
    failed: np.ndarray  #: lane stopped on a BUDGET/INVALID step (counted as censored there)
    status: np.ndarray  #: status of the last step counted (LANDED/STUCK when absorbed)
    flight_time: np.ndarray  #: s, Σ flight times of the counted steps (ends at the release)
    deflector_impulse: np.ndarray  #: m/s, Σ over the counted steps (support impulses included)
    deflector_energy: np.ndarray  #: J/kg, Σ ½(1−α2²)v² over the counted steps
    deflector_hits: np.ndarray  #: Σ explicitly resolved deflector impacts
    landings: np.ndarray  #: steps with status LANDED/STUCK among the counted ones
    initial_state: np.ndarray  #: (E, 4) the start states
    final_state: np.ndarray  #: (E, 4) the state after the last counted step
    max_impacts: int  #: the censoring limit


class _Lanes(NamedTuple):
    z: jax.Array
    alive: jax.Array
    steps: jax.Array
    retries: jax.Array
    failed: jax.Array
    status: jax.Array
    flight: jax.Array
    land_time: jax.Array
    impulse: jax.Array
    energy: jax.Array
    hits: jax.Array
    landings: jax.Array
    returned: jax.Array


#: Stop rules of the batched engine: none (fixed step count), the first absorbing step,
#: the first absorbing step that ends at a given release phase (a hop excursion's end).
_RUN, _ABSORB, _RETURN = 0, 1, 2
#: A release counts as the stack release phase φ_r when within this (rad) of it.
RETURN_TOL = 1e-10


@functools.partial(jax.jit, static_argnames=("chunk", "budget", "mode"))
def _advance(model: FreeMassDrill, lanes: _Lanes, max_steps, target, chunk: int, budget: int,
             mode: int) -> _Lanes:
    """``chunk`` batched map steps of the live lanes. A lane stops at ``max_steps`` counted
    steps, when it fails, and (``mode``) at its first absorbing step or at its first
    absorbing step that ends at the release phase ``target``."""

    def body(c: _Lanes, _):
        zn, info = impact_map(model, c.z, budget=budget)
        st = info.status
        unresolved = (st == Status.BUDGET) | (st == Status.INVALID)
        ok = c.alive & ~unresolved
        absorbed = ok & ((st == Status.LANDED) | (st == Status.STUCK))
        retries = jnp.where(ok, 0, c.retries + (c.alive & unresolved))
        fail = c.alive & ((st == Status.INVALID) | (retries >= MAX_RETRIES))
        steps = c.steps + ok
        new_land = absorbed & (c.landings == 0)
        land_time = jnp.where(new_land, c.flight + info.pinch_time, c.land_time)
        off = jnp.mod(zn[:, 0] - target + math.pi, 2 * math.pi) - math.pi
        done = {_RUN: jnp.zeros_like(ok), _ABSORB: absorbed,
                _RETURN: absorbed & (jnp.abs(off) <= RETURN_TOL)}[mode]
        stop = fail | (steps >= max_steps) | done
        return _Lanes(
            z=jnp.where(ok[:, None], zn, c.z),
            alive=c.alive & ~stop,
            steps=steps,
            retries=retries,
            failed=c.failed | fail,
            status=jnp.where(ok | fail, st, c.status),
            flight=c.flight + jnp.where(ok, info.flight_time, 0.0),
            land_time=land_time,
            impulse=c.impulse + jnp.where(ok, info.deflector_impulse, 0.0),
            energy=c.energy + jnp.where(ok, info.deflector_energy, 0.0),
            hits=c.hits + jnp.where(ok, info.deflector_hits, 0),
            landings=c.landings + absorbed,
            returned=c.returned | (done if mode == _RETURN else False),
        ), None

    return lax.scan(body, lanes, None, length=chunk)[0]


def _buckets(n: int) -> list[int]:
    sizes, b = [n], MIN_BUCKET
    while b < n:
        sizes.append(b)
        b *= 8
    return sorted(set(sizes))


def _check_states(z0, name: str) -> np.ndarray:
    z0 = np.asarray(z0, dtype=np.float64)
    if z0.ndim != 2 or z0.shape[1] != 4 or z0.shape[0] < 1:
        raise ValueError(f"{name}: z0 must have shape (E, 4) with E >= 1, got {z0.shape}")
    if not np.all(np.isfinite(z0)):
        raise ValueError(f"{name}: z0 has non-finite entries")
    return z0


def _drive(model: FreeMassDrill, z0: np.ndarray, max_steps: int, chunk: int, budget: int,
           mode: int, progress: bool, desc: str, target: float = 0.0) -> dict[str, np.ndarray]:
    """Host loop: advance the live lanes chunk by chunk, packed into a working set of the
    smallest bucket size that holds them; stop when no lane is live.

    An ensemble of at least `SPLIT_ORBITS` orbits is split into one contiguous block per
    local device (`use_cores`: one per core), each driven by its own loop on its device,
    the loops in threads side by side (`distributed.side_by_side`)."""
    E = z0.shape[0]
    host = {
        "z": z0.copy(), "alive": np.ones(E, bool), "steps": np.zeros(E, np.int64),
        "retries": np.zeros(E, np.int32), "failed": np.zeros(E, bool),
        "status": np.full(E, -1, np.int32), "flight": np.zeros(E), "land_time": np.full(E, np.inf),
        "impulse": np.zeros(E), "energy": np.zeros(E), "hits": np.zeros(E, np.int64),
        "landings": np.zeros(E, np.int64), "returned": np.zeros(E, bool),
    }
    devices = jax.local_devices()
    parts = len(devices) if E >= max(SPLIT_ORBITS, len(devices)) else 1
    bar = None
    if progress:
        from tqdm.auto import tqdm
        bar = tqdm(total=E, desc=desc, unit="orbit")
    distributed.side_by_side([
        functools.partial(_block_loop, model, host, distributed.block(E, parts, i),
                          devices[i] if parts > 1 else None, max_steps, target, chunk, budget,
                          mode, bar) for i in range(parts)])
    if bar is not None:
        bar.close()
    return host


def _block_loop(model: FreeMassDrill, host: dict[str, np.ndarray], part: slice, device,
                max_steps: int, target: float, chunk: int, budget: int, mode: int, bar) -> None:
    """`_drive`'s loop over the lanes ``part`` of ``host`` on ``device`` (None: JAX's
    default device), writing its results into ``host``; it ends when no lane is live."""
    dt = np.dtype(jnp.result_type(float))
    types = {"steps": np.int32, "retries": np.int32, "status": np.int32, "hits": np.int32,
             "landings": np.int32, "alive": bool, "failed": bool, "returned": bool}
    sizes = _buckets(part.stop - part.start)
    model, limit, goal = jax.device_put(
        (model, np.asarray(max_steps, np.int32), np.asarray(target, dt)), device)
    while True:
        work = part.start + np.flatnonzero(host["alive"][part])
        if work.size == 0:
            return
        size = next(s for s in sizes if s >= work.size)
        idx = np.concatenate([work, np.full(size - work.size, work[0])])
        cols = {k: np.asarray(v[idx], types.get(k, dt)) for k, v in host.items()}
        cols["alive"] &= np.arange(size) < work.size  # the padding is not live
        out = _advance(model, jax.device_put(_Lanes(**cols), device), limit, goal, chunk,
                       budget, mode)
        for k, v in out._asdict().items():
            host[k][work] = np.asarray(v)[: work.size]
        if bar is not None:
            bar.update(int(work.size - host["alive"][work].sum()))
            bar.set_postfix(live=int(host["alive"].sum()), steps=int(host["steps"].max()))


def ensemble_lifetimes(model: FreeMassDrill, z0, max_impacts: int, *, chunk: int = 256,
                       budget: int = 8, progress: bool = False) -> Lifetimes:
    """Impacts and time until the first absorption of every orbit of an ensemble.

    The ensemble ``z0`` ``(E, 4)`` is advanced together: each chunk is one jitted
    ``lax.scan`` of ``chunk`` batched :func:`vibrojax.impact_map` calls on the live lanes;
    a lane is frozen after its first step with status LANDED or STUCK (the plastic
    landing of docs/contact_rules.md, "The pinch": absorption into the hopping regime) or
    after ``max_impacts`` counted steps (right-censored). The host loop packs the live
    lanes into a smaller working set as they thin out and stops when none is live.

    A step that comes back BUDGET leaves the lane's state unchanged and is not counted;
    it is retried in the next step and after :data:`MAX_RETRIES` in a row (or at once on
    INVALID) the lane is given up: ``failed`` and ``censored`` at its last counted step.

    ``impacts`` counts the absorbing step (like the box chain's lifetime
    ``1/(1 − λ)``); the sums run over the same steps, so that per orbit
    ``Σ impulse = (1+μ) g T + μ (F_A/M) T + [ẏ + μẋ]`` from ``initial_state`` to
    ``final_state`` with ``T = flight_time`` (physics.md, "An exact identity").
    ``time`` is the instant of the plastic landing, within one excitation period of
    ``flight_time`` (the stack phase after it); for censored orbits both are the time
    simulated.

    With several local devices (`vibrojax.distributed.use_cores`: one per core) an
    ensemble of at least `SPLIT_ORBITS` orbits is split into one block per device, each
    driven in its own working set, the devices side by side (10⁴ orbits of the seed's
    kind to their first landing: 15 s warm on two CPU devices against 43 s on one; the
    first call, which compiles for each device, 62–72 s against 68–76 s).

    Reproducibility: a call is deterministic. The map computes a lane alike in any batch
    of up to ``free_mass.CHUNK`` lanes (larger batches run in chunks, which round
    differently within the root finder's tolerance), so an ensemble of up to ``CHUNK``
    orbits gives the same orbits on any number of devices, bit for bit
    (tests/test_sharding.py), and a single-state ensemble is bit-identical to
    :func:`vibrojax.simulate`. Orbits separate by ~30× per impact, so any change of
    rounding (a larger ensemble on another device count, another JAX version or CPU)
    changes single lifetimes after ~10 impacts: then only the statistics are
    reproducible (as for any chaotic orbit).
    """
    z0 = _check_states(z0, "ensemble_lifetimes")
    if not isinstance(max_impacts, (int, np.integer)) or max_impacts < 1:
        raise ValueError(f"ensemble_lifetimes: max_impacts must be an int >= 1, got {max_impacts!r}")
    if max_impacts >= 2**31 - 1:
        raise ValueError("ensemble_lifetimes: max_impacts must be below 2^31 - 1")
    if chunk < 1 or budget < 1:
        raise ValueError(f"ensemble_lifetimes: need chunk >= 1 and budget >= 1, got {chunk}, "
                         f"{budget}")
    # in a multi-process run each process drives its share of the orbits
    h = distributed.split_map(
        lambda part: _drive(model, z0[part], int(max_impacts), int(chunk), int(budget), _ABSORB,
                            progress, "transient"), z0.shape[0])
    absorbed = h["landings"] > 0
    return Lifetimes(
        impacts=h["steps"], time=np.where(absorbed, h["land_time"], h["flight"]),
        censored=~absorbed, failed=h["failed"], status=h["status"], flight_time=h["flight"],
        deflector_impulse=h["impulse"], deflector_energy=h["energy"],
        deflector_hits=h["hits"], landings=h["landings"], initial_state=z0,
        final_state=h["z"], max_impacts=int(max_impacts))


def absorbing_regime(model: FreeMassDrill, z0, steps: int, *, chunk: int = 64,
                     budget: int = 8, progress: bool = False) -> Lifetimes:
    """Run every state of ``z0`` ``(E, 4)`` for ``steps`` map steps without stopping at a
    landing (the same batched engine as :func:`ensemble_lifetimes`); the sums are over
    all steps. From the absorbed states of :func:`ensemble_lifetimes` (``final_state``)
    this samples the hopping regime; ``landings / impacts`` is the fraction of steps that
    end in a plastic landing (1 while the regime is absorbing). ``time`` and
    ``flight_time`` are both the time simulated; ``censored`` marks lanes that did not
    land at all."""
    z0 = _check_states(z0, "absorbing_regime")
    if not isinstance(steps, (int, np.integer)) or steps < 1:
        raise ValueError(f"absorbing_regime: steps must be an int >= 1, got {steps!r}")
    h = _drive(model, z0, int(steps), int(chunk), int(budget), _RUN, progress, "absorbing")
    return Lifetimes(
        impacts=h["steps"], time=h["flight"], censored=h["landings"] == 0, failed=h["failed"],
        status=h["status"], flight_time=h["flight"], deflector_impulse=h["impulse"],
        deflector_energy=h["energy"], deflector_hits=h["hits"], landings=h["landings"],
        initial_state=z0, final_state=h["z"], max_impacts=int(steps))


def stack_release_phase(model: FreeMassDrill) -> float | None:
    """φ_r = 2π − arccos((g + F_A/M)/(u0Ω²)): the phase at which the stack (oscillator
    resting on the ball on the deflector) releases (docs/contact_rules.md, "Stack contact
    after a plastic landing"); None if it never does (STUCK)."""
    acc = float(model.u0) * float(model.omega) ** 2
    ratio = (float(model.gravity) + float(model.preload)) / acc if acc > 0 else math.inf
    return 2 * math.pi - math.acos(ratio) if ratio < 1 else None


def hop_excursions(model: FreeMassDrill, n: int, *, spread: float = 1e-9,
                   max_steps: int = 512, seed: int = 0, chunk: int = 32, budget: int = 8,
                   progress: bool = False) -> Lifetimes:
    """Excursions of the hopping regime from the stack release phase back to it.

    In the absorbing regime every landing on a phase where the stack holds
    (u0Ω² cos φ ≤ g + F_A/M, half the circle) releases at the same phase φ_r
    (:func:`stack_release_phase`): the release map is flat there, so the regime is a
    renewal process through φ_r. Between two visits the hops expand phase differences
    by ~10⁴ per hop (the landing phase moves by Ω·dT_hop), so which excursion follows φ_r
    is decided by perturbations of ~1e-13 rad: a float64 orbit repeats one
    rounding-selected cycle, the exact dynamics another. The long-run rates are
    therefore renewal-reward averages E[Σ q] / E[T] over excursions started from
    ``release_states(φ_r + δ)``, δ uniform in ``[0, spread]`` (rad); pass them to
    :func:`regime_rates`. ``impacts`` counts the hops up to and including the first
    return to φ_r (``censored``: none within ``max_steps``); the sums run over the same
    hops, so the momentum identity holds with a boundary term of order μ u0Ω δ.
    """
    if not isinstance(n, (int, np.integer)) or n < 1:
        raise ValueError(f"hop_excursions: n must be an int >= 1, got {n!r}")
    if not spread >= 0 or not isinstance(max_steps, (int, np.integer)) or max_steps < 1:
        raise ValueError(f"hop_excursions: need spread >= 0 and max_steps >= 1, got {spread}, "
                         f"{max_steps}")
    phr = stack_release_phase(model)
    if phr is None:
        raise ValueError("hop_excursions: the stack never releases ((g + F_A/M) >= u0 Omega^2)")
    phi = phr + np.random.default_rng(seed).uniform(0.0, spread, int(n))
    z0 = np.asarray(da.release_states(model, jnp.asarray(phi)), np.float64)
    h = _drive(model, z0, int(max_steps), int(chunk), int(budget), _RETURN, progress,
               "excursions", target=phr)
    return Lifetimes(
        impacts=h["steps"], time=h["flight"], censored=~h["returned"], failed=h["failed"],
        status=h["status"], flight_time=h["flight"], deflector_impulse=h["impulse"],
        deflector_energy=h["energy"], deflector_hits=h["hits"], landings=h["landings"],
        initial_state=z0, final_state=h["z"], max_impacts=int(max_steps))


# --------------------------------------------------------------------------- statistics


class ExponentialFit(NamedTuple):
    """Maximum-likelihood fit of an exponential (or geometric) law to right-censored
    durations: rate = events / exposure."""

    events: int  #: uncensored durations d
    exposure: float  #: Σ durations (censored ones up to their censoring point)
    rate: float  #: d / exposure (per unit of the durations)
    rate_ci: tuple[float, float]  #: chi-square interval: χ²(α/2; 2d)/2S, χ²(1−α/2; 2d+2)/2S
    mean: float  #: exposure / d (inf if d = 0)
    mean_ci: tuple[float, float]  #: the rate interval inverted


def censored_exponential_fit(durations, censored, level: float = 0.95) -> ExponentialFit:
    """Exponential MLE of right-censored durations with an exact-Poisson (chi-square)
    confidence interval.

    For exponential lifetimes observed until a censoring time, the number of events d in
    a total exposure S is Poisson with mean rate·S, so the classical interval for the
    rate is ``[χ²(α/2; 2d) / 2S, χ²(1 − α/2; 2d + 2) / 2S]`` (α = 1 − level). For
    geometric (discrete) lifetimes counted in steps including the escaping one, the same
    ``d / S`` is the MLE of the escape probability per step p, and ``S / d`` of the mean
    ``1/p``; the interval holds to O(p).
    """
    t = np.asarray(durations, np.float64)
    c = np.asarray(censored, bool)
    if t.shape != c.shape or t.ndim != 1 or t.size == 0:
        raise ValueError(f"censored_exponential_fit: durations {t.shape} and censored "
                         f"{c.shape} must be equal non-empty 1-D shapes")
    if np.any(~np.isfinite(t)) or np.any(t < 0):
        raise ValueError("censored_exponential_fit: durations must be finite and >= 0")
    if not 0 < level < 1:
        raise ValueError(f"censored_exponential_fit: level must be in (0, 1), got {level}")
    d = int((~c).sum())
    S = float(t.sum())
    if S <= 0:
        raise ValueError("censored_exponential_fit: total exposure is zero")
    a = 1.0 - level
    lo = stats.chi2.ppf(a / 2, 2 * d) / (2 * S) if d > 0 else 0.0
    hi = stats.chi2.ppf(1 - a / 2, 2 * d + 2) / (2 * S)
    rate = d / S
    inv = (lambda r: 1.0 / r if r > 0 else math.inf)
    return ExponentialFit(d, S, rate, (float(lo), float(hi)), inv(rate), (inv(hi), inv(lo)))


def kaplan_meier(durations, censored) -> tuple[np.ndarray, np.ndarray]:
    """Kaplan–Meier survival curve ``S(t) = P(T > t)`` of right-censored durations.

    Returns ``(t, S)``: the distinct event times and S just after each (a step function,
    S = 1 before the first). A censored duration leaves the risk set after the events at
    the same time (the usual convention).
    """
    t = np.asarray(durations, np.float64)
    c = np.asarray(censored, bool)
    ev = np.sort(np.unique(t[~c]))
    if ev.size == 0:
        return ev, ev.copy()
    ts = np.sort(t)
    at_risk = t.size - np.searchsorted(ts, ev, side="left")
    te = np.sort(t[~c])
    deaths = np.searchsorted(te, ev, side="right") - np.searchsorted(te, ev, side="left")
    return ev, np.cumprod(1.0 - deaths / at_risk)


def _quantile(t: np.ndarray, S: np.ndarray, q: float) -> float:
    """Smallest event time with S ≤ 1 − q (inf if the curve stays above)."""
    hit = np.flatnonzero(S <= 1.0 - q)
    return float(t[hit[0]]) if hit.size else math.inf


class LifetimeStats(NamedTuple):
    """Summary of an ensemble's lifetimes (:func:`lifetime_statistics`)."""

    orbits: int  #: ensemble size E
    absorbed: int  #: orbits that reached the absorbing regime within max_impacts
    failed: int  #: orbits given up on an unresolved step
    absorbed_fraction: float  #: absorbed / E: probability to land within max_impacts
    absorbed_fraction_ci: tuple[float, float]  #: Clopper–Pearson interval
    impacts: ExponentialFit  #: censored exponential fit of the lifetime in impacts
    seconds: ExponentialFit  #: the same for the lifetime in seconds (time to the landing)
    mean_impacts_boot_ci: tuple[float, float]  #: bootstrap interval of Σ impacts / absorbed
    median_impacts: float  #: Kaplan–Meier median (inf if S stays above 1/2)
    median_seconds: float  #: Kaplan–Meier median in seconds
    tail_start: int  #: impacts after which the tail is fitted (the initial transient)
    tail: ExponentialFit  #: fit of the excess lifetime N − tail_start of orbits alive then
    escape_rate_per_impact: float  #: κ = −log(1 − p) from the tail's escape probability p
    escape_rate_per_impact_ci: tuple[float, float]  #: the tail interval mapped through κ(p)
    escape_rate_per_s: float  #: κ / mean flight time per impact during the transient
    mean_flight_time: float  #: s, Σ flight time / Σ impacts over all orbits
    survival_impacts: np.ndarray  #: Kaplan–Meier event impacts n
    survival: np.ndarray  #: P(N > n) at those n
    survival_seconds: np.ndarray  #: Kaplan–Meier event times t (s)
    survival_time: np.ndarray  #: P(T > t) at those t


def _clopper_pearson(k: int, n: int, level: float) -> tuple[float, float]:
    a = 1.0 - level
    lo = stats.beta.ppf(a / 2, k, n - k + 1) if k > 0 else 0.0
    hi = stats.beta.ppf(1 - a / 2, k + 1, n - k) if k < n else 1.0
    return float(lo), float(hi)


def lifetime_statistics(result: Lifetimes, *, tail_start: int | None = None,
                        level: float = 0.95, bootstrap: int = 1000,
                        seed: int = 0) -> LifetimeStats:
    """Mean lifetime with confidence intervals, survival curves and the escape rate.

    - mean lifetime (impacts, seconds): the censored exponential MLE
      :func:`censored_exponential_fit` (exposure / events; the plain mean when nothing is
      censored), its chi-square interval, and a nonparametric bootstrap interval of the
      same ratio over orbits (``bootstrap`` resamples; NaN if 0) that does not assume
      an exponential law;
    - Kaplan–Meier survival curves in impacts and in seconds, and their medians;
    - the escape rate of the exponential tail: orbits still bouncing after
      ``tail_start`` impacts (default: the Kaplan–Meier median, past the initial
      transient of the start states) are fitted by the geometric MLE of the excess
      lifetime, p = d / Σ (N − tail_start); ``κ = −log(1 − p)`` per impact is what the
      box chain's :func:`vibrojax.escape_rate` estimates, ``1/p`` its mean lifetime.
    """
    n = np.asarray(result.impacts, np.float64)
    t = np.asarray(result.time, np.float64)
    c = np.asarray(result.censored, bool)
    E = n.size
    if E == 0:
        raise ValueError("lifetime_statistics: empty ensemble")
    d = int((~c).sum())
    fit_n = censored_exponential_fit(n, c, level)
    fit_t = censored_exponential_fit(t, c, level)
    rng = np.random.default_rng(seed)
    boot = np.empty(max(bootstrap, 0))
    # resamples in chunks of ~4M indices: rng.integers(0, E, (m, E)) draws the same stream
    # as m calls rng.integers(0, E, E), so the values are those of a loop over resamples
    step = max(1, (1 << 22) // E)
    for b0 in range(0, boot.size, step):
        i = rng.integers(0, E, (min(step, boot.size - b0), E))
        k = (~c[i]).sum(axis=1)
        boot[b0:b0 + len(i)] = np.where(k > 0, n[i].sum(axis=1) / np.maximum(k, 1), np.inf)
    a = 1.0 - level
    if bootstrap < 1:
        boot_ci = (math.nan, math.nan)
    elif d == 0:
        boot_ci = (math.inf, math.inf)
    else:
        boot_ci = tuple(
            float(np.quantile(boot, p, method="inverted_cdf")) for p in (a / 2, 1 - a / 2))
    sn, Sn = kaplan_meier(n, c)
    st, St = kaplan_meier(t, c)
    med_n = _quantile(sn, Sn, 0.5)
    if tail_start is None:
        tail_start = int(med_n) if math.isfinite(med_n) else 0
    if tail_start < 0:
        raise ValueError(f"lifetime_statistics: tail_start must be >= 0, got {tail_start}")
    past = n > tail_start
    if not past.any():
        raise ValueError(f"lifetime_statistics: no orbit lives beyond tail_start = {tail_start}")
    tail = censored_exponential_fit(n[past] - tail_start, c[past], level)
    kap = (lambda p: -math.log1p(-min(p, 1.0)) if p < 1 else math.inf)
    tau = float(np.sum(result.flight_time) / max(np.sum(n), 1.0))
    return LifetimeStats(
        orbits=E, absorbed=d, failed=int(np.sum(result.failed)), absorbed_fraction=d / E,
        absorbed_fraction_ci=_clopper_pearson(d, E, level), impacts=fit_n, seconds=fit_t,
        mean_impacts_boot_ci=boot_ci, median_impacts=med_n,
        median_seconds=_quantile(st, St, 0.5), tail_start=int(tail_start), tail=tail,
        escape_rate_per_impact=kap(tail.rate),
        escape_rate_per_impact_ci=(kap(tail.rate_ci[0]), kap(tail.rate_ci[1])),
        escape_rate_per_s=kap(tail.rate) / tau if tau > 0 else math.inf,
        mean_flight_time=tau, survival_impacts=sn, survival=Sn, survival_seconds=st,
        survival_time=St)


class RegimeRates(NamedTuple):
    """Per-time drilling rates of a regime from per-orbit sums (:func:`regime_rates`).

    Each rate is the ratio estimator Σ_i q_i / Σ_i T_i over the orbits, with a
    delta-method interval from the orbits' scatter (orbits independent).
    """

    orbits: int  #: orbits used
    total_time: float  #: s, Σ T_i
    steps: int  #: Σ map steps
    energy_rate: float  #: W/kg, drilling energy delivered to the stem per unit time
    energy_rate_ci: tuple[float, float]  #: its interval
    impulse_rate: float  #: m/s², mean deflector impulse per unit time
    impulse_rate_ci: tuple[float, float]  #: its interval
    hit_rate: float  #: 1/s, explicitly resolved deflector impacts per unit time
    step_rate: float  #: 1/s, map steps (ball–plunger contacts or hops) per unit time
    landing_fraction: float  #: fraction of steps ending in a plastic landing
    impulse_identity: float  #: (1+μ)g + μF_A/M (physics.md, "An exact identity")
    boundary_term: float  #: m/s², Σ [ẏ + μẋ]_start^end / Σ T_i (the finite-time correction)
    identity_residual: float  #: impulse_rate − identity − boundary_term (rounding only)


def _ratio(num: np.ndarray, den: np.ndarray, level: float) -> tuple[float, tuple[float, float]]:
    r = float(num.sum() / den.sum())
    n = num.size
    if n < 2:
        return r, (-math.inf, math.inf)
    resid = num - r * den
    se = math.sqrt(np.sum(resid**2) / (n - 1) / n) / float(den.mean())
    z = stats.norm.ppf(0.5 + level / 2)
    return r, (r - z * se, r + z * se)


def regime_rates(model: FreeMassDrill, result: Lifetimes, *, which: np.ndarray | None = None,
                 level: float = 0.95) -> RegimeRates:
    """Drilling rates of the orbits in ``result`` (optionally the subset ``which``).

    Per-time rates are Σ q / Σ T over the orbits (the time average of the regime they
    sample). ``identity_residual`` checks physics.md's momentum balance on the same
    sums: Σ impulse = (1+μ)(g)T + μ(F_A/M)T + [ẏ + μẋ]_start^end for every orbit, so
    it is rounding only, while ``impulse_rate − impulse_identity = boundary_term`` is the
    finite-time deviation of the time average, O(μ u0Ω / T).
    """
    sel = np.ones(len(result.impacts), bool) if which is None else np.asarray(which)
    T = np.asarray(result.flight_time, np.float64)[sel]
    if T.size == 0 or T.sum() <= 0:
        raise ValueError("regime_rates: no orbit with positive time selected")
    mu = float(model.mass_ratio)
    z0, z1 = np.asarray(result.initial_state)[sel], np.asarray(result.final_state)[sel]
    dP = (z1[:, 3] + mu * z1[:, 2]) - (z0[:, 3] + mu * z0[:, 2])
    imp = np.asarray(result.deflector_impulse, np.float64)[sel]
    eng = np.asarray(result.deflector_energy, np.float64)[sel]
    steps = np.asarray(result.impacts)[sel]
    e, e_ci = _ratio(eng, T, level)
    i, i_ci = _ratio(imp, T, level)
    ident = da.impulse_identity(model)
    bnd = float(dP.sum() / T.sum())
    return RegimeRates(
        orbits=int(T.size), total_time=float(T.sum()), steps=int(steps.sum()),
        energy_rate=e, energy_rate_ci=e_ci, impulse_rate=i, impulse_rate_ci=i_ci,
        hit_rate=float(np.sum(np.asarray(result.deflector_hits)[sel]) / T.sum()),
        step_rate=float(steps.sum() / T.sum()),
        landing_fraction=float(np.sum(np.asarray(result.landings)[sel]) / max(steps.sum(), 1)),
        impulse_identity=ident, boundary_term=bnd, identity_residual=i - ident - bnd)


# --------------------------------------------------------------------------- box chains


def release_regime(model: FreeMassDrill, depth: int = 12, points: int = 64,
                   progress: bool = False) -> dict[str, Any] | None:
    """The absorbing regime as the Ulam chain of :func:`vibrojax.drill_analysis.release_map`
    (a map of the stack-release phase on ``[0, 2π)``, ``2^depth`` boxes, ``points`` Monte
    Carlo points each): invariant measure of its largest closed class and its drilling
    rates (:func:`vibrojax.drill_analysis.drilling_rates`). None when no release leads
    to another landing (the pinch separates: no hopping regime)."""
    grid = BoxGrid([0.0], [2 * math.pi], periodic=[True])
    f = da.release_map(model)
    T = transition_matrix(f, BoxSet.full(grid, depth), MonteCarlo(points), progress=progress)
    if T.kept.sum() == 0:
        return None
    atts = attractors(T)
    if not atts:
        return None
    main = max(atts, key=len)
    mu = invariant_measure(T, main)
    rates = da.drilling_rates(T, mu)
    return {"depth": depth, "points_per_box": points, "class_boxes": len(main),
            "leak_per_step": float(T.escape @ mu), **rates,
            "impulse_identity": da.impulse_identity(model)}


def to_gap_coordinates(model: FreeMassDrill, z: jax.Array) -> jax.Array:
    """``(φ, x, ẋ, ẏ) -> (φ, log10 g, ẋ, ẏ)`` with the gap ``g = x − u0 cos φ`` (m), the
    plunger's height above the deflector at the contact (= the ball's height). A gap
    ≤ 0 (a ball on the deflector: a stack release) gives −inf or NaN (outside any grid)."""
    z = jnp.asarray(z)
    gap = z[..., 1] - float(model.u0) * jnp.cos(z[..., 0])
    return jnp.stack([z[..., 0], jnp.log10(gap), z[..., 2], z[..., 3]], axis=-1)


def from_gap_coordinates(model: FreeMassDrill, w: jax.Array) -> jax.Array:
    """Inverse of :func:`to_gap_coordinates`: ``x = u0 cos φ + 10^w``."""
    w = jnp.asarray(w)
    x = float(model.u0) * jnp.cos(w[..., 0]) + 10.0 ** w[..., 1]
    return jnp.stack([w[..., 0], x, w[..., 2], w[..., 3]], axis=-1)


def gap_grid(log_gap: tuple[float, float] = (-14.0, -2.0),
             lower: Sequence[float] | None = None,
             upper: Sequence[float] | None = None) -> BoxGrid:
    """Box grid of :func:`gap_map`: ``[0, 2π) × [log_gap) × [ẋ) × [ẏ)``, phase periodic;
    ẋ, ẏ bounds default to :data:`vibrojax.drill_analysis.EXAMPLE_DOMAIN`. The default
    log10-gap range reaches from 10 mm (the top of the example's domain) down to 1e-14 m,
    below which the map resolves a squeezed ball as a pinch (``SQUEEZE_HEIGHT``·ℓ ≈ 1e-13
    m)."""
    lo = da.EXAMPLE_DOMAIN["lower"] if lower is None else list(lower)
    hi = da.EXAMPLE_DOMAIN["upper"] if upper is None else list(upper)
    if len(lo) != 3 or len(hi) != 3 or not log_gap[0] < log_gap[1]:
        raise ValueError(f"gap_grid: need 3 lower and 3 upper bounds of (x, xdot, ydot) and "
                         f"log_gap[0] < log_gap[1], got {lo}, {hi}, {log_gap}")
    return BoxGrid([0.0, log_gap[0], lo[1], lo[2]], [2 * math.pi, log_gap[1], hi[1], hi[2]],
                   periodic=[True, False, False, False])


def _landing_escapes(f):
    """A box map with observables whose landing steps (``landed`` = 1) map to NaN (escape)
    while their observables are kept, so that the escape can be split by cause."""
    col = da.OBSERVABLES.index("landed")

    def g(z: jax.Array):
        images, values = f(z)
        landed = values[:, col] > 0
        return jnp.where(landed[:, None], jnp.nan, images), values

    return Map(g, batched=True, admissible=f.admissible, observables=f.observables)


def gap_map(model: FreeMassDrill, *, absorb_landing: bool = True, budget: int | None = None):
    """The drill's box map (:func:`vibrojax.drill_analysis.box_map`) conjugated to the
    coordinates ``(φ, log10 gap, ẋ, ẏ)`` of :func:`to_gap_coordinates`.

    A box of these coordinates spans a fixed *ratio* of gaps, so a squeeze sequence
    (the gap shrinking about 0.66 per step at nearly fixed phase until the pinch) is
    followed box by box down to picometres, where the map's own coordinates lump every
    gap below a box width (0.3 mm at depth 18) together. A batched ``Map`` like ``box_map``'s
    (with ``admissible`` and ``observables``). With ``absorb_landing`` a landing
    step is an escape (its image NaN) but keeps its observables (``landed`` = 1), so the
    escape can be split into landing and leaving the domain; without, a landing's image
    (a stack release, gap 0) still leaves every gap grid.
    """
    f = da.box_map(model, budget=budget)
    w_plunger = float(model.u0) * float(model.omega)

    def g(w: jax.Array):
        images, values = f(from_gap_coordinates(model, w))
        return to_gap_coordinates(model, images), values

    g = Map(g, batched=True, admissible=lambda w: w[:, 3] <= w[:, 2] + w_plunger * jnp.sin(w[:, 0]),
            observables=f.observables)
    return _landing_escapes(g) if absorb_landing else g


def chain_lifetimes(model: FreeMassDrill, depths: Sequence[int], *, points: int = 32,
                    coordinates: str = "state", grid: BoxGrid | None = None,
                    progress: bool = False, chunk: int = 2**18) -> list[dict[str, Any]]:
    """Escape rate and mean lifetime of the bouncing from the box chain at each depth.

    The covering is the relative attractor (Eqs. 37–38) of the map with landing counted
    as escape, in the map's own coordinates (``coordinates="state"``, grid
    :func:`vibrojax.drill_analysis.drill_grid`) or in ``"gap"`` coordinates
    (:func:`gap_map`, grid :func:`gap_grid`); each depth continues the subdivision from
    the previous one (the same covering as a fresh run: test points depend only on box
    key and depth) with one compiled map. On it the sub-stochastic Ulam matrix Q gives,
    over the boxes outside its closed classes (chatter artefacts), the Perron root λ:
    escape rate κ = −log λ per impact (:func:`vibrojax.escape_rate`), mean lifetime
    1/(1 − λ) (:func:`vibrojax.mean_lifetime`) and the conditionally invariant measure ν
    (ν Q = λ ν). Under ν the escape per impact, 1 − λ, splits into landing (the
    ``landed`` observable) and the rest: leaving the covering through the edge of Q or
    into boxes it lacks, or unresolved lanes.
    """
    import time

    depths = [int(d) for d in depths]
    if not depths or any(d < 1 for d in depths) or depths != sorted(set(depths)):
        raise ValueError(f"chain_lifetimes: depths must be increasing positive ints, got {depths}")
    if coordinates not in ("state", "gap"):
        raise ValueError(f"chain_lifetimes: coordinates must be 'state' or 'gap', got "
                         f"{coordinates!r}")
    if coordinates == "state":
        grid = da.drill_grid() if grid is None else grid
        fs = _landing_escapes(da.box_map(model))
    else:
        grid = gap_grid() if grid is None else grid
        fs = gap_map(model, absorb_landing=True)
    pts = MonteCarlo(points)
    boxes, rows = None, []
    for depth in depths:
        t0 = time.perf_counter()
        boxes = relative_attractor(fs, grid, depth, pts, start=boxes, progress=progress,
                                   chunk=chunk)
        if len(boxes) == 0:
            raise ValueError(f"chain_lifetimes: the covering at depth {depth} is empty")
        Ts = transition_matrix(fs, boxes, pts, progress=progress, chunk=chunk)
        closed = attractors(Ts, 0.0)  # an open system: exactly closed classes
        kappa = escape_rate(Ts, closed)
        life = mean_lifetime(Ts, closed)
        nu = conditionally_invariant_measure(Ts, closed)
        tau = Ts.mean("flight_time", nu)
        land = Ts.mean("landed", nu)
        rows.append({
            "coordinates": coordinates, "depth": depth, "points_per_box": points,
            "boxes": len(boxes), "box_widths": boxes.grid.width(depth).tolist(),
            "closed_classes": len(closed), "escape_rate_per_impact": kappa,
            "mean_lifetime_impacts": life, "mean_flight_time_s": tau,
            "mean_lifetime_s": life * tau, "escape_by_landing_per_impact": land,
            "escape_other_per_impact": float(-math.expm1(-kappa)) - land,
            "energy_rate": Ts.mean("deflector_energy", nu) / tau,
            "seconds": time.perf_counter() - t0,
        })
    return rows
