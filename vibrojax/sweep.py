"""Parameter studies of the free-mass drill: designs as batches, regimes, bifurcations.

A *sweep* is a :class:`~vibrojax.FreeMassDrill` whose fields are arrays (one entry per
design); the orbit tools of :mod:`vibrojax.measures` run all designs as one compiled
call (``jax.vmap`` over the designs, each design's initial states one batch of the
map). This module adds:

- :func:`designs`: a one- or two-parameter grid of designs around a base model;
- :func:`initial_states`: valid post-contact states "of the seed's kind";
- :func:`classify_orbits`: the long-run regime of each orbit from its sampled tail
  (periodic of period k, chaotic/aperiodic, hopping on the resting ball after a
  transient, stuck), and :func:`regime_fractions` per design;
- :func:`bifurcation`: impact states after a transient, for bifurcation diagrams;
- :func:`covering_study`: per parameter value, box covering → transfer operator →
  attractors → invariant measures → drilling rates per attractor and basin fractions,
  with :func:`match_attractors` keeping branches' identities along the sweep.
"""

from __future__ import annotations

import dataclasses
import enum
import math
from collections.abc import Sequence
from typing import Any, NamedTuple

import jax.numpy as jnp
import numpy as np

from .measures import MODEL_FIELDS, StepSamples, step_samples
from .models.free_mass import FreeMassDrill, Status

__all__ = [
    "Bifurcation",
    "Regime",
    "Regimes",
    "bifurcation",
    "classify_orbits",
    "covering_study",
    "designs",
    "initial_states",
    "match_attractors",
    "regime_fractions",
]

TWO_PI = 2.0 * math.pi


class Regime(enum.IntEnum):
    """Long-run regime of an orbit (:func:`classify_orbits`)."""

    PERIODIC = 0  #: bouncing, periodic with period k impacts (``Regimes.period``)
    CHAOTIC = 1  #: bouncing, no period up to ``max_period`` (chaotic or quasi-periodic)
    HOPPING = 2  #: the ball came to rest; the oscillator hops on it (plastic landings)
    STUCK = 3  #: the stack never releases
    FAILED = 4  #: the map could not resolve a step (BUDGET/INVALID)
    STALLED = 5  #: time stops: flights shorter than ``stall_time`` periods on average over
    #: the tail (a Zeno accumulation of contacts that the map's rules do not close, seen
    #: as repeated PINCH steps of ~1e-13 s with the tip resting on the ball at small μ)


def designs(base: FreeMassDrill | None = None, **axes: Sequence[float]):
    """A grid of designs: ``designs(mass_ratio=mus)`` or ``designs(mass_ratio=mus,
    frequency=fs)`` (the first parameter varies along the first axis).

    Returns ``(model, shape)``: a model whose varied fields are arrays of ``shape``
    (``(n,)`` or ``(n1, n2)``) and whose other fields are the base's (default: the seed's
    example). Values are validated like the model's own fields.
    """
    base = FreeMassDrill() if base is None else base
    if not 1 <= len(axes) <= 2:
        raise ValueError(f"designs: give one or two parameters, got {sorted(axes)}")
    bad = [k for k in axes if k not in MODEL_FIELDS]
    if bad:
        raise ValueError(f"designs: unknown parameters {bad}; allowed {list(MODEL_FIELDS)}")
    vals = {k: np.asarray(v, np.float64).reshape(-1) for k, v in axes.items()}
    for k, v in vals.items():
        if v.size == 0:
            raise ValueError(f"designs: no values for {k}")
        for x in (float(v.min()), float(v.max())):  # validate via the model's own checks
            dataclasses.replace(base, **{k: x})
    names = list(vals)
    if len(names) == 1:
        grids = {names[0]: vals[names[0]]}
    else:
        g1, g2 = np.meshgrid(vals[names[0]], vals[names[1]], indexing="ij")
        grids = {names[0]: g1, names[1]: g2}
    shape = next(iter(grids.values())).shape
    return dataclasses.replace(base, **{k: jnp.asarray(v) for k, v in grids.items()}), shape


def initial_states(model: FreeMassDrill, n: int, *, seed: int = 0,
                   height: tuple[float, float] = (0.3e-3, 3e-3),
                   separation: float = 0.05) -> np.ndarray:
    """``n`` valid post-contact states of the seed's kind (float64, SI units).

    Phase uniform on [0, 2π); plunger height ``x − u0 cos φ`` uniform in ``height``
    (m; the seed starts at 1 mm); oscillator at rest (ẋ = 0, as in the seed); ball
    leaving the plunger downward at up to ``separation`` m/s relative to it (the seed:
    1 mm/s), so ẏ = ẋ + u0Ω sin φ − δ with δ uniform in [0, separation].

    Shape (n, 4) for a scalar model. The states depend on u0 and the frequency; when
    those are arrays of shape S (a batch of designs) the result has shape (n, *S, 4),
    the same random numbers for every design.
    """
    if int(n) != n or n < 1:
        raise ValueError(f"initial_states: n must be a positive integer, got {n!r}")
    u0 = np.asarray(model.u0, np.float64)
    om = TWO_PI * np.asarray(model.frequency, np.float64)
    S = np.broadcast_shapes(u0.shape, om.shape)
    rng = np.random.default_rng(seed)
    phi, gap, delta = (rng.uniform(0.0, TWO_PI, n), rng.uniform(*height, n),
                       rng.uniform(0.0, separation, n))
    phi, gap, delta = (a.reshape((n,) + (1,) * len(S)) for a in (phi, gap, delta))
    x = gap + u0 * np.cos(phi)
    ydot = u0 * om * np.sin(phi) - delta
    z = np.stack(np.broadcast_arrays(phi, x, np.zeros_like(x), ydot), axis=-1)
    return z


class Regimes(NamedTuple):
    """Per-orbit regimes (arrays of the orbits' batch shape)."""

    regime: np.ndarray  #: a `Regime` code
    period: np.ndarray  #: the period in impacts (PERIODIC, and HOPPING if periodic); 0: none
    spread: np.ndarray  #: the smallest relative recurrence distance found (diagnostic)


def _scales(model: FreeMassDrill, shape) -> np.ndarray:
    """Per-coordinate scales of (φ, x, ẋ, ẏ) for recurrence distances."""
    u0 = np.broadcast_to(np.asarray(model.u0, np.float64), shape)
    om = TWO_PI * np.broadcast_to(np.asarray(model.frequency, np.float64), shape)
    g = np.broadcast_to(np.asarray(model.gravity, np.float64), shape)
    pre = np.broadcast_to(np.asarray(model.preload, np.float64), shape)
    ell = u0 + (g + np.abs(pre)) / om**2
    return np.stack([np.ones(shape), ell, ell * om, ell * om], axis=-1)


def classify_orbits(model: FreeMassDrill, samples: StepSamples, *, max_period: int = 16,
                    tol: float = 1e-6, stall_time: float = 1e-6) -> Regimes:
    """The regime of each sampled orbit tail (:func:`vibrojax.measures.step_samples`).

    Rule: any step BUDGET/INVALID → FAILED; STUCK in the tail → STUCK; a landing
    (LANDED) in the tail → HOPPING; a mean flight time below ``stall_time`` excitation
    periods → STALLED; else PERIODIC with the smallest k ≤ ``max_period``
    such that every sampled state recurs after k steps, ``|z_{j+k} − z_j| ≤ tol`` in
    units of (1 rad, ℓ, ℓΩ, ℓΩ) with the phase difference wrapped (ℓ the map's length
    unit), else CHAOTIC. HOPPING orbits get a period too when their tail recurs.
    The tail must hold at least 2·max_period steps.
    """
    z = np.asarray(samples.states, np.float64)
    st = np.asarray(samples.status)
    n = z.shape[-2]
    if n < 2 * max_period:
        raise ValueError(f"classify_orbits: {n} sampled steps, need >= 2*max_period = "
                         f"{2 * max_period}")
    batch = z.shape[:-2]
    scale = _scales(model, batch)[..., None, :]
    best = np.full(batch, np.inf)
    period = np.zeros(batch, np.int64)
    w = n - max_period  # compare the same number of pairs for every k
    for k in range(max_period, 0, -1):
        d = z[..., k:k + w, :] - z[..., :w, :]
        d[..., 0] = (d[..., 0] + math.pi) % TWO_PI - math.pi
        dist = np.max(np.abs(d) / scale, axis=(-1, -2))
        best = np.minimum(best, dist)
        period = np.where(dist <= tol, k, period)  # loop downwards: the smallest k wins
    failed = np.isin(st, [int(Status.BUDGET), int(Status.INVALID)]).any(-1)
    stuck = (st == int(Status.STUCK)).any(-1)
    hopping = (st == int(Status.LANDED)).any(-1)
    regime = np.where(period > 0, Regime.PERIODIC, Regime.CHAOTIC)
    period_s = 1.0 / np.broadcast_to(np.asarray(model.frequency, np.float64), batch)
    stalled = np.asarray(samples.flight_time).mean(-1) < stall_time * period_s
    regime = np.where(stalled, Regime.STALLED, regime)
    regime = np.where(hopping, Regime.HOPPING, regime)
    regime = np.where(stuck, Regime.STUCK, regime)
    regime = np.where(failed, Regime.FAILED, regime)
    period = np.where(np.isin(regime, [Regime.PERIODIC, Regime.HOPPING]), period, 0)
    return Regimes(regime.astype(np.int64), period, best)


def regime_fractions(regimes: Regimes, axis: int = 0) -> dict[str, np.ndarray]:
    """Fraction of orbits (over ``axis``, the initial states) in each regime, and the most
    common period among the periodic ones (0 if none)."""
    r = np.asarray(regimes.regime)
    out = {reg.name.lower(): (r == reg).mean(axis=axis) for reg in Regime}
    per = np.where(r == Regime.PERIODIC, regimes.period, 0)
    moved = np.moveaxis(per, axis, -1)
    kmax = int(per.max()) if per.size else 0
    counts = np.stack([(moved == k).sum(-1) for k in range(1, kmax + 1)], -1) if kmax else None
    out["period"] = (np.argmax(counts, -1) + 1) * (counts.max(-1) > 0) if kmax else \
        np.zeros(moved.shape[:-1], np.int64)
    return out


class Bifurcation(NamedTuple):
    """Impact states after a transient, per design and initial state."""

    values: dict[str, np.ndarray]  #: the swept parameters, arrays of the designs' shape
    samples: StepSamples  #: arrays (E, *designs, n_keep[, 4])
    regimes: Regimes  #: per orbit, (E, *designs)


def bifurcation(model: FreeMassDrill, z0, n_keep: int = 64, discard: int = 2000, *,
                max_period: int = 16, tol: float = 1e-6, budget: int = 8) -> Bifurcation:
    """Orbits of every design from every initial state: drop ``discard`` impacts, keep
    ``n_keep`` (one compiled call), and classify each orbit's tail.

    ``model``: a batch of designs (:func:`designs`), fields of shape S; ``z0``: (E, 4)
    initial states shared by all designs, or (E, *S, 4) per design (as
    :func:`initial_states` gives when u0 or the frequency vary). Results have shape
    (E, *S[, n_keep[, 4]]).
    """
    z0 = np.asarray(z0, np.float64)
    shape = np.broadcast_shapes(*(np.shape(getattr(model, k)) for k in MODEL_FIELDS))
    if z0.ndim == 2 and z0.shape[1] == 4:
        zb = z0.reshape((z0.shape[0],) + (1,) * len(shape) + (4,))
    elif z0.shape[1:] == tuple(shape) + (4,):
        zb = z0
    else:
        raise ValueError(f"bifurcation: z0 must have shape (E, 4) or (E, *{tuple(shape)}, 4), "
                         f"got {z0.shape}")
    s = step_samples(model, jnp.asarray(zb), n_keep, discard, budget=budget)
    s = StepSamples(*(np.asarray(a) for a in s))
    values = {k: np.broadcast_to(np.asarray(getattr(model, k), np.float64), shape)
              for k in MODEL_FIELDS if np.ndim(getattr(model, k))}
    return Bifurcation(values, s, classify_orbits(model, s, max_period=max_period, tol=tol))


# ---------------------------------------------------------------------------------------------
# Per-attractor drilling measures from box coverings, and branches along a sweep
# ---------------------------------------------------------------------------------------------
def _attractor_features(T, att: np.ndarray, measure: np.ndarray) -> np.ndarray:
    """Measure-weighted mean box centre of an attractor, in the grid's unit coordinates."""
    grid = T.boxes.grid
    c = T.boxes.centers()[att]
    lo, hi = np.asarray(grid.lower), np.asarray(grid.upper)
    u = (c - lo) / (hi - lo)
    w = measure[att] / measure[att].sum()
    feats = []
    for i in range(u.shape[1]):
        if grid.periodic[i]:  # circular mean
            ang = TWO_PI * u[:, i]
            feats += [np.sum(w * np.cos(ang)) / 2 + 0.5, np.sum(w * np.sin(ang)) / 2 + 0.5]
        else:
            feats.append(np.sum(w * u[:, i]))
    return np.asarray(feats)


def match_attractors(previous: Sequence[np.ndarray], current: Sequence[np.ndarray],
                     max_distance: float = 0.2) -> list[int | None]:
    """Match attractors across neighbouring parameter values by their features
    (measure-weighted mean positions in the domain's unit coordinates; see
    :func:`covering_study`): an optimal assignment (Hungarian) on Euclidean distances,
    pairs farther than ``max_distance`` left unmatched. Returns for each current
    attractor the index of its predecessor, or None (a new branch)."""
    from scipy.optimize import linear_sum_assignment

    out: list[int | None] = [None] * len(current)
    if not len(previous) or not len(current):
        return out
    cost = np.array([[np.linalg.norm(np.asarray(p) - np.asarray(c)) for p in previous]
                     for c in current])
    rows, cols = linear_sum_assignment(cost)
    for r, c in zip(rows, cols, strict=True):
        if cost[r, c] <= max_distance:
            out[r] = int(c)
    return out


def covering_study(models: Sequence[FreeMassDrill], *, depth: int = 14, points: int = 32,
                   domain: dict[str, list[float]] | None = None, max_escape: float = 0.1,
                   classify: bool = True, progress: bool = False) -> list[dict[str, Any]]:
    """Per design (a list of scalar models): the relative global attractor of the drill's
    box map, its transfer operator, the closed classes leaking at most ``max_escape``
    (:func:`vibrojax.attractors`; the default 0.1 because sampled coverings leak a few per
    cent of an attractor's mass at modest depths; each row reports its ``leak`` per
    step), classified and merged by
    :func:`vibrojax.classify.classify_attractors` (touching classes are one attractor;
    single-box chatter artefacts are reported and set aside; each attractor periodic
    with its period, chaotic, or unresolved), and per attractor its basin fraction (by
    box volume of the covering), its invariant measure's drilling rates
    (:func:`vibrojax.drill_analysis.drilling_rates`; for merged classes the members'
    measures weighted by their basin fractions) and a branch label that follows it along
    the list (:func:`match_attractors`).

    ``domain``: ``{"lower": [x, ẋ, ẏ], "upper": [...]}`` shared by all designs (default:
    :func:`vibrojax.drill_analysis.suggest_domain` of each design). Coverings are one
    per design (not batched over designs): each is already a large batch of the map.
    """
    from tqdm.auto import tqdm

    from . import drill_analysis as da
    from .classify import classify_attractors, drill_point_map, drill_scale
    from .setoriented import relative_attractor
    from .transfer import attractors, basin_fractions, basins, invariant_measure, transition_matrix

    out: list[dict[str, Any]] = []
    prev_feats: list[np.ndarray] = []
    prev_labels: list[int] = []
    next_label = 0
    for model in tqdm(list(models), desc="coverings", disable=not progress):
        dom = da.suggest_domain(model) if domain is None else domain
        f = da.box_map(model)
        grid = da.drill_grid(dom["lower"], dom["upper"])
        boxes = relative_attractor(f, grid, depth=depth, points=points)
        T = transition_matrix(f, boxes, points=points)
        atts = attractors(T, max_escape=max_escape)
        prob = basins(T, atts) if atts else np.zeros((len(boxes), 0))
        fr = basin_fractions(prob, boxes) if atts else np.zeros(0)
        if classify and atts:
            found = classify_attractors(T, atts, drill_point_map(model), prob=prob,
                                        scale=drill_scale(model), points=points)
        else:
            found = None
        groups = ([(a.members, a.kind, a.period, a.lyapunov) for a in found] if found is not None
                  else [((i,), "unresolved", 0, math.nan) for i in range(len(atts))])
        feats, rows, artefacts = [], [], 0
        for members, kind, period, lyap in groups:
            if kind == "artefact":
                artefacts += 1
                continue
            w = np.array([fr[i] for i in members])
            w = w / w.sum() if w.sum() > 0 else np.full(len(members), 1 / len(members))
            mu = sum(wi * invariant_measure(T, atts[i]) for wi, i in zip(w, members, strict=True))
            idx = np.concatenate([np.asarray(atts[i]) for i in members])
            rates = da.drilling_rates(T, mu)
            feats.append(_attractor_features(T, idx, mu))
            rows.append({"boxes": len(idx), "closed_classes": len(members), "kind": kind,
                         "leak": float(T.escape @ mu),
                         "period": int(period), "lyapunov_per_step": float(lyap),
                         "basin_fraction": float(sum(fr[i] for i in members)),
                         "impulse_identity": float(da.impulse_identity(model)), **rates})
        match = match_attractors(prev_feats, feats)
        labels = []
        for m in match:
            if m is None:
                labels.append(next_label)
                next_label += 1
            else:
                labels.append(prev_labels[m])
        for r, lab in zip(rows, labels, strict=True):
            r["branch"] = lab
        out.append({"model": model.to_dict(), "domain": dom, "depth": depth,
                    "covering_boxes": len(boxes), "closed_classes": len(atts),
                    "artefacts": artefacts, "attractors": rows})
        prev_feats, prev_labels = feats, labels
    return out
