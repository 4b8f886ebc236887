"""Set-oriented analysis of the free-mass drill: box maps, domains and drilling measures.

This module joins the impact map (:mod:`vibrojax.models.free_mass`) to the generic engine
(:mod:`vibrojax.setoriented`, :mod:`vibrojax.transfer`):

- :func:`box_map`: the impact map as a *batched* :class:`~vibrojax.setoriented.Map` on
  states ``z = (φ, x, ẋ, ẏ)`` (SI units, just after a ball–plunger contact) with the
  state-space constraint as ``admissible`` (ball above the deflector, ``x − u0 cos φ ≥ 0``,
  and not moving into the plunger, ``ẏ ≤ ẋ + u0Ω sin φ``) and the step's impulse, flight
  time, energy … as ``observables``. With ``absorb_landing=True`` a step that ends in a plastic landing
  of the oscillator on the resting ball (status LANDED or STUCK) counts as an escape:
  that is the transient (bouncing) dynamics, whose escape rate is the rate at which the
  ball comes to rest for good (physics.md, "What this does to the long run").
- :func:`release_map`: the map restricted to the absorbing regime, where the ball lies
  on the deflector and the oscillator hops on it: its states are the stack releases
  ``(φ, u0 cos φ, −u0Ω sin φ, 0)`` (docs/contact_rules.md, "Stack contact"), a map of
  the phase circle.
- :func:`drilling_rates`: per-time averages under a box measure, ``E[q] / E[flight
  time]``, and the momentum check of physics.md: under an invariant measure the mean
  deflector impulse rate is ``(1 + μ) g + μ F_A/M`` exactly.

The phase coordinate is periodic on ``[0, 2π)``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from vibrojax.boxes import BoxGrid
from vibrojax.models.free_mass import FreeMassDrill, Status, impact_map
from vibrojax.setoriented import Map
from vibrojax.transfer import TransferOperator

__all__ = [
    "COORDINATES",
    "EXAMPLE_DOMAIN",
    "LABELS",
    "OBSERVABLES",
    "admissible",
    "attractor_region_states",
    "box_map",
    "drill_grid",
    "drilling_rates",
    "impulse_identity",
    "orbit_ranges",
    "release_map",
    "release_states",
    "suggest_domain",
]

COORDINATES = ("phase", "x", "xdot", "ydot")
#: Axis labels with units, in state order.
LABELS = ("phase φ (rad)", "x (m)", "ẋ (m/s)", "ẏ (m/s)")

#: Domain Q of (x, ẋ, ẏ) for the seed's example (the phase is [0, 2π), periodic). Chosen
#: from orbit data (``experiments/attractor.py`` checks it): from the seed's initial
#: condition and others like it, contact states have x in [7e-6, 7.8e-3] m, ẋ in
#: [−0.52, 0.69] m/s, ẏ in [−6.5, 1.1] m/s while the ball bounces; in the hopping
#: regime x = u0 cos φ in [−u0, u0], ẋ = −u0Ω sin φ up to u0Ω = 1.257 m/s and ẏ = 0.
#: Q adds margins of 15-30 % of those ranges; its lower x edge is the physical bound
#: x ≥ u0 cos φ ≥ −u0 (ball above the deflector).
EXAMPLE_DOMAIN = {"lower": [-1e-5, -1.0, -8.0], "upper": [1e-2, 1.5, 2.0]}

#: Per-step quantities returned by :func:`box_map` (per unit ball mass, SI units).
OBSERVABLES = (
    "flight_time",  # s, time to the next contact state
    "deflector_impulse",  # m/s, impacts plus support while resting (contact_rules.md)
    "deflector_energy",  # J/kg, 1/2 (1 - alpha2^2) v^2 summed over deflector impacts
    "deflector_hits",  # explicitly resolved deflector impacts
    "landed",  # 1 if the step ends in a plastic landing (LANDED or STUCK)
    "momentum_in",  # ydot + mu xdot of the state (m/s)
    "momentum_out",  # ydot + mu xdot of the image (m/s)
)
_ABSORBED = (int(Status.LANDED), int(Status.STUCK))


def drill_grid(
    lower: Sequence[float] | None = None, upper: Sequence[float] | None = None
) -> BoxGrid:
    """The box grid ``[0, 2π) × [lower, upper)`` of (φ, x, ẋ, ẏ), phase periodic.

    ``lower``, ``upper``: the three bounds of (x, ẋ, ẏ) in SI units (default
    :data:`EXAMPLE_DOMAIN`).
    """
    lo = EXAMPLE_DOMAIN["lower"] if lower is None else list(lower)
    hi = EXAMPLE_DOMAIN["upper"] if upper is None else list(upper)
    if len(lo) != 3 or len(hi) != 3:
        raise ValueError(
            f"the drill domain needs 3 lower and 3 upper bounds (x, xdot, ydot), got "
            f"{len(lo)} and {len(hi)}"
        )
    return BoxGrid([0.0, *lo], [2.0 * math.pi, *hi], periodic=[True, False, False, False])


def admissible(model: FreeMassDrill):
    """Batched predicate ``(B, 4) -> (B,)``: the state is a possible post-contact state,
    ``x − u0 cos φ ≥ 0`` and ``ẋ + u0Ω sin φ − ẏ ≥ 0`` (the map's own test adds a
    rounding tolerance, docs/contact_rules.md "Input validity")."""
    u0 = float(model.u0)
    w = u0 * float(model.omega)

    def ok(z: jax.Array) -> jax.Array:
        c, s = jnp.cos(z[:, 0]), jnp.sin(z[:, 0])
        return (z[:, 1] - u0 * c >= 0.0) & (z[:, 2] + w * s - z[:, 3] >= 0.0)

    return ok


def _values(model: FreeMassDrill, z: jax.Array, zn: jax.Array, info: Any) -> jax.Array:
    mu = float(model.mass_ratio)
    landed = jnp.isin(info.status, jnp.asarray(_ABSORBED)).astype(z.dtype)
    return jnp.stack(
        [
            info.flight_time,
            info.deflector_impulse,
            info.deflector_energy,
            info.deflector_hits.astype(z.dtype),
            landed,
            z[:, 3] + mu * z[:, 2],
            zn[:, 3] + mu * zn[:, 2],
        ],
        axis=-1,
    )


def _map_options(budget: int | None, retry: tuple | None) -> dict[str, Any]:
    """Keyword arguments for impact_map: only those given (else the map's defaults)."""
    opts: dict[str, Any] = {}
    if budget is not None:
        opts["budget"] = int(budget)
    if retry is not None:
        opts["retry"] = tuple(retry)
    return opts


def box_map(
    model: FreeMassDrill,
    *,
    absorb_landing: bool = False,
    observables: bool = True,
    budget: int | None = None,
    retry: tuple | None = None,
) -> Map:
    """The impact map as a batched box map ``(B, 4) -> (B, 4)`` for the engine.

    Lanes the map cannot resolve (BUDGET) or that are not valid states (INVALID) map to
    NaN, so the engine drops them; with ``absorb_landing`` so do steps ending in a
    plastic landing (LANDED, STUCK). With ``observables`` the map returns ``(images,
    values)``, values ``(B, 7)`` as named in :data:`OBSERVABLES` (NaN where the image is
    NaN). ``budget`` and ``retry`` go to :func:`impact_map` (default: its own).
    Returns a batched :class:`~vibrojax.setoriented.Map` with ``admissible``
    (:func:`admissible`) and the observables.
    """
    bad_codes = [int(Status.BUDGET), int(Status.INVALID)]
    if absorb_landing:
        bad_codes += list(_ABSORBED)
    bad_codes = jnp.asarray(bad_codes)
    opts = _map_options(budget, retry)

    def f(z: jax.Array):
        zn, info = impact_map(model, z, **opts)
        bad = jnp.isin(info.status, bad_codes)
        images = jnp.where(bad[:, None], jnp.nan, zn)
        if not observables:
            return images
        return images, jnp.where(bad[:, None], jnp.nan, _values(model, z, zn, info))

    return Map(f, batched=True, admissible=admissible(model),
               observables=OBSERVABLES if observables else ())


def attractor_region_states(n: int, seed: int = 0, model: FreeMassDrill | None = None
                            ) -> np.ndarray:
    """``n`` valid post-impact states ``(n, 4)`` spread over the region the seed's chaotic
    set occupies (a fixed test and benchmark population): phase uniform, x in (0, 4 mm]
    (at least 1 nm above the plunger), ẋ in ±0.3 m/s, the ball 0–3 m/s slower than the
    plunger tip. NumPy, float64, reproducible from ``seed``."""
    model = model or FreeMassDrill()
    rng = np.random.default_rng(seed)
    u0, w = float(model.u0), float(model.u0) * float(model.omega)
    ph = rng.uniform(0, 2 * np.pi, n)
    x = rng.uniform(0, 4e-3, n)
    xd = rng.uniform(-0.3, 0.3, n)
    yd = xd + w * np.sin(ph) - rng.uniform(0, 3, n)
    x = np.maximum(x, u0 * np.cos(ph) + 1e-9)
    return np.stack([ph, x, xd, yd], -1)


def release_states(model: FreeMassDrill, phase: jax.Array) -> jax.Array:
    """States ``(..., 4)`` of the oscillator released from the resting ball at ``phase``:
    tip at rest on the ball, ``x = u0 cos φ``, ``ẋ = −u0Ω sin φ``, ``ẏ = 0``."""
    u0, om = float(model.u0), float(model.omega)
    phase = jnp.asarray(phase)
    z = jnp.zeros_like(phase)
    return jnp.stack([phase, u0 * jnp.cos(phase), -u0 * om * jnp.sin(phase), z], axis=-1)


def release_map(model: FreeMassDrill, *, budget: int | None = None, retry: tuple | None = None):
    """The absorbing (hopping) regime as a batched map of the phase circle ``(B, 1)``.

    A release state (:func:`release_states`) is followed by a hop, a plastic landing and
    stack contact up to the next release (status LANDED); the map returns that release
    phase, NaN if the step ends otherwise (the pinch separated, or STUCK/BUDGET).
    ``admissible``: phases at which the stack can release, ``u0Ω² cos φ ≥ g + F_A/M``.
    Observables as in :func:`box_map`.
    """
    acc = float(model.u0) * float(model.omega) ** 2
    g_a = float(model.gravity) + float(model.preload)
    threshold = g_a / acc if acc > 0 else math.inf

    opts = _map_options(budget, retry)

    def f(p: jax.Array):
        z = release_states(model, p[:, 0])
        zn, info = impact_map(model, z, **opts)
        bad = info.status != int(Status.LANDED)
        values = jnp.where(bad[:, None], jnp.nan, _values(model, z, zn, info))
        return jnp.where(bad, jnp.nan, zn[:, 0])[:, None], values

    return Map(f, batched=True, admissible=lambda p: jnp.cos(p[:, 0]) >= threshold,
               observables=OBSERVABLES)


def impulse_identity(model: FreeMassDrill) -> float:
    """``(1 + μ) g + μ F_A/M`` (m/s² per unit ball mass): the time-average deflector
    impulse rate of any bounded motion (physics.md, "An exact identity")."""
    mu = float(model.mass_ratio)
    return (1.0 + mu) * float(model.gravity) + mu * float(model.preload)


def drilling_rates(T: TransferOperator, measure: np.ndarray) -> dict[str, float]:
    """Per-step means and per-time rates under a box measure (``measure`` over ``T.boxes``).

    Needs ``T.observables`` from :func:`box_map` or :func:`release_map`; box means are
    over admissible test points. Returns the mean flight time (s), the impulse rate
    ``E[impulse] / E[flight time]`` (m/s²), energy rate (W/kg), deflector-hit rate
    (1/s), landing probability per step, and the Ulam momentum residual
    ``(E[P_out] − E[P_in]) / E[flight time]`` with ``P = ẏ + μẋ``. The per-step momentum
    balance holds for every test point, so ``impulse rate − impulse_identity(model) =
    residual`` to rounding: the residual is how far the box measure is from invariant
    as seen by ``P`` (zero for an exact invariant measure), i.e. the error the
    resolution allows.
    """
    missing = [n for n in OBSERVABLES if n not in T.observables]
    if missing:
        raise ValueError(f"the transfer operator lacks the observables {missing}")
    mean = {name: T.mean(name, measure) for name in OBSERVABLES}
    tau = mean["flight_time"]
    rates = {
        "mean_flight_time_s": tau,
        "impulse_rate": mean["deflector_impulse"] / tau,
        "energy_rate": mean["deflector_energy"] / tau,
        "deflector_hit_rate": mean["deflector_hits"] / tau,
        "landing_probability_per_step": mean["landed"],
        "momentum_residual": (mean["momentum_out"] - mean["momentum_in"]) / tau,
    }
    return rates


def orbit_ranges(model: FreeMassDrill, z0: Sequence[float] | None = None,
                 t_end: float = 5.0) -> dict[str, Any]:
    """Ranges of (x, ẋ, ẏ) at the contact states of an orbit from ``z0`` (default: the
    seed's initial condition, x0 = 1 mm, ẏ0 = −1 mm/s), before and after the ball first
    comes to rest (status LANDED), and the time of that landing (s, inf if none)."""
    from vibrojax.simulate import simulate

    z0 = [0.0, 1e-3, 0.0, -1e-3] if z0 is None else list(z0)
    orbit = simulate(model, z0, t_end=t_end)
    st = orbit.status
    landed = np.flatnonzero(np.isin(st, _ABSORBED))
    cut = landed[0] + 1 if landed.size else len(orbit.states)
    parts = {"bouncing": orbit.states[:cut], "hopping": orbit.states[cut:]}
    out: dict[str, Any] = {
        "t_end_s": float(orbit.times[-1]),
        "steps": len(orbit),
        "first_landing_s": float(orbit.times[cut]) if landed.size else math.inf,
        "first_landing_step": int(cut) if landed.size else None,
    }
    for name, s in parts.items():
        out[name] = {
            c: [float(s[:, i].min()), float(s[:, i].max())] if len(s) else None
            for i, c in enumerate(COORDINATES)
            if i > 0
        }
        out[name]["states"] = len(s)
    out["impulse_rate"] = orbit.deflector_impulse_rate()
    return out


def _nice(v: float, step: float, up: bool) -> float:
    digits = max(0, -math.floor(math.log10(step)))
    return round((math.ceil if up else math.floor)(v / step) * step, digits)


def suggest_domain(model: FreeMassDrill, z0: Sequence[float] | None = None,
                   t_end: float = 5.0, margin: float = 0.25) -> dict[str, list[float]]:
    """A domain ``{"lower": [x, ẋ, ẏ], "upper": [...]}`` from an orbit (:func:`orbit_ranges`,
    bouncing and hopping parts together): each range widened by ``margin`` of its span on
    both sides and rounded outward to two significant digits of the span; the lower x
    bound is ``−u0``, the physical bound (``x ≥ u0 cos φ`` for the ball to be above the
    deflector)."""
    r = orbit_ranges(model, z0, t_end)
    lo, hi = [], []
    for c in COORDINATES[1:]:
        spans = [r[p][c] for p in ("bouncing", "hopping") if r[p]["states"]]
        a, b = min(s[0] for s in spans), max(s[1] for s in spans)
        span = max(b - a, 1e-12)
        step = 10.0 ** (math.floor(math.log10(span)) - 1)
        lo.append(_nice(a - margin * span, step, False))
        hi.append(_nice(b + margin * span, step, True))
    lo[0] = -float(model.u0)  # x >= u0 cos(phi) >= -u0 for every admissible state
    return {"lower": lo, "upper": hi}
