"""Design optimisation of the free-mass drill: adam on a smoothed transfer operator's power.

The objective is a drilling measure of the design θ = (μ, F_A/M, f) (mass ratio, preload,
excitation frequency; the other fields are the seed's example), the stationary average of
the smoothed transfer operator of the impact map (``vibrojax.linear_response``, issue 8):

    J(θ) = E_π[deflector energy per step] / E_π[flight time per step]         (W/kg)

the power into the stem per unit ball mass (physics.md, "Under the invariant measure of the
impact map, a per-time quantity is the ratio E[per-impact quantity] / E[flight time]";
``--objective power``), or J / ((1 + μ) g + μ F_A/M), the power per unit of the pressing
force the device transmits (m/s: an effective blow speed; ``power_per_force``, the
momentum identity of physics.md makes the denominator exact), or the removal rate of
:class:`vibrojax.measures.RemovalModel` (``removal``, m³/(s·kg)). π is the stationary
distribution of the chain z → f(z, θ) + ξ (a truncated Gaussian kick of ``--smoothing``
box widths) on a fixed box collection, conditioned on staying in it.

**Which boxes, as the design moves.** The attractor's covering depends on θ, but the
objective must be one function of θ for the optimiser and the brute-force scan to see the
same thing. So the collection U is fixed once: the union of the relative global
attractors (Eq. 37, ``vibrojax.relative_attractor``) of the start design and of the
corners of the parameter box (``--anchors corners``; ``diagonal``: the two extreme
corners), all on one grid wide enough for every design within the bounds (:data:`DOMAIN`,
from the ranges of contact states of orbits at the corners; test points: the admissible
ones of ``drill_response.AdmissiblePoints``). At a design θ the chain on U may have boxes
that keep little or no mass (their kicked images leave U) or several closed classes; J(θ)
is then evaluated on R(U, θ): U without the boxes that keep less than :data:`MIN_KEPT` of
their mass, then with those that keep none pruned (repeatedly, as pruning can empty
others), restricted to its largest closed class. Transient boxes carry no stationary mass
and the rows of a closed class do not change when the rest is dropped, so this is the
stationary average of the chain on the kept boxes whenever that is unique. R(U, θ)
changes by whole boxes, so J is piecewise smooth; the gradient is that of the current
piece. The run checks afterwards how much of the optimum's own covering lies in U, and
which fraction of long-orbit states falls in U.

**Optimiser.** Normalised coordinates u ∈ [0, 1]³: u = (log μ − log μ_lo) / (log μ_hi −
log μ_lo), affine in preload and frequency (:data:`BOUNDS`). ``optax.adam`` on −log J,
each step projected back onto [0, 1]³ (clipped); the reported optimum is the best
evaluated iterate. The gradient (``--gradient``): ``randomized`` (default), dJ/dθ of the
chain whose steps draw the three design parameters from a Gaussian of ``--noise-u`` in u
(``linear_response(parameter_smoothing=...)``, with standard errors); ``response``, the
pathwise reverse pass of ``linear_response``; or ``difference``, central differences of
the same J over ±``--fd-h`` in u.

**Why not the pathwise one.** With fixed test points J(θ) is a finite sum over test points
of a piecewise smooth map: where a test point's orbit passes a grazing contact the map
jumps (the ball just misses or hits the plunger) and its derivative has a 1/√ singularity
(physics.md). The pathwise gradient is the exact derivative of the current smooth piece,
but it sees neither the jumps nor the flux of mass across the moving grazing surface; in
the preload and the frequency, which move the contact times, it is dominated by the few
test points nearest grazing (on the μ = 2 design, for an exact 2, it gives 128 at depth 12
and −113 at depth 14: experiments/drill_response.py). The randomized gradient sees the jumps. The run's
``gradient_check`` compares the start's gradient with central differences of J over
±0.05 in u (the scale of an adam step).

**Brute-force check.** The same J (``linear_response(...).mean``, ``gradient=False``, same
U, points, smoothing) on an n × n grid over (μ, preload) at the optimum's frequency and an
n-point line over the frequency through the optimum; and long-orbit time averages
(``vibrojax.time_averages``, the engine of the mass/frequency/preload studies; ensembles of
orbits, pooled ratio with 95 % intervals, never one orbit) on n-point lines through the
optimum in each parameter and at the start design.

**Gradient check.** dJ/du at the start against central differences of J over ±0.05 in u
(the scale of an adam step): whether the local gradient predicts J where the optimiser
goes (test points near grazing, whose derivative has a 1/√ singularity, bend J on small
scales).

Writes ``results.json`` (every number in it comes from this run), ``design_optimisation.png``
(objective and parameters per iteration; the scans with the optimum marked; the long-orbit
sweeps), ``covering.npz``/``.json`` (U; a later run with the same domain, depth, test
points and anchors reuses it) and ``evaluations.json`` (every evaluation of J, so that a
stopped run resumes where it was) under ``--out``.

    python experiments/design_optimisation.py [--quick] [--objective power]
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import itertools
import json
import math
import time
from pathlib import Path
from typing import NamedTuple

import jax

jax.config.update("jax_enable_x64", True)

import equinox as eqx
import jax.numpy as jnp
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import optax
import scipy.sparse as sp
from drill_response import AdmissiblePoints
from scipy.sparse.csgraph import connected_components

import vibrojax as vj
from vibrojax import drill_analysis as da
from vibrojax.measures import MODEL_FIELDS
from vibrojax.response import linear_response, smoothed_transition


def _print(*a) -> None:
    print(*a, flush=True)


class Bound(NamedTuple):
    """The range of one design parameter and its normalised coordinate."""

    lower: float  # smallest allowed value (SI units)
    upper: float  # largest allowed value
    log: bool  # u is affine in log(value) (else in value)


#: The design parameters (fields of FreeMassDrill) and their bounds. μ from the regime
#: boundary of the mass study (below ≈ 50 the ball keeps bouncing, above ≈ 100 it ends
#: hopping) up to twice the seed's 200; preload from half to four times the seed's
#: 10 m/s² (at F_A/M → 0 the oscillator is thrown up by up to 8 cm at μ = 50, 25 kHz,
#: beyond any practical covering); frequency ±25 % about the seed's 20 kHz.
BOUNDS = {
    "mass_ratio": Bound(50.0, 400.0, True),
    "preload": Bound(5.0, 40.0, False),
    "frequency": Bound(15e3, 25e3, False),
}
PARAMS = tuple(BOUNDS)
LABELS = {"mass_ratio": "mass ratio μ = M/m", "preload": "preload F_A/M (m/s²)",
          "frequency": "frequency f (kHz)"}
#: The (x, ẋ, ẏ) domain shared by all designs (phase periodic on [0, 2π)). Contact states of
#: orbits (8 starts × 3000 impacts) at the 8 corners of BOUNDS and the seed's design lie in
#: x ≤ 18 mm (one corner, μ = 50, preload 5, 25 kHz: rare excursions to 53 mm), ẋ in
#: [−1.43, 1.60] m/s (u0Ω = 1.57 m/s at 25 kHz), ẏ in [−9.9, 2.0] m/s; the run reports the
#: fraction of long-orbit states outside.
DOMAIN = {"lower": [-1e-5, -1.5, -10.0], "upper": [2e-2, 1.8, 2.2]}
OBJECTIVES = ("power", "power_per_force", "removal")
ANCHORS = ("corners", "diagonal", "start")
GRADIENTS = ("randomized", "response", "difference")
UNITS = {"power": "W/kg", "power_per_force": "m/s", "removal": "m³/(s·kg)"}
#: Statuses that are "no image" for the chain (as vibrojax.drill_analysis.box_map marks
#: them), plus STUCK: an absorbing state with zero flight time.
NO_IMAGE = (int(vj.Status.BUDGET), int(vj.Status.INVALID), int(vj.Status.STUCK))

#: Half-width (in u) of the central differences that check the start's gradient: the
#: scale of one adam step.
GRADIENT_CHECK_H = 0.05
#: Standard deviation (in u) of the parameter noise of the randomized gradient: a tenth
#: of the adam step's scale.
NOISE_U = 0.02

DEFAULTS = {  # full run / --quick
    "depth": (12, 10), "cover_points": (16, 8), "points": (8, 4), "steps": (20, 6),
    "scan": (5, 3), "orbits": (48, 12), "discard": (2000, 200), "impacts": (4000, 400),
    "chunk": (4096, 1024),
}


# --------------------------------------------------------------------------- coordinates


def to_params(u: np.ndarray) -> dict[str, float]:
    """Design parameters (SI units) of the normalised coordinates ``u`` ∈ [0, 1]³."""
    out = {}
    for k, b, x in zip(PARAMS, BOUNDS.values(), np.asarray(u, np.float64), strict=True):
        if b.log:
            out[k] = float(math.exp(math.log(b.lower) + x * math.log(b.upper / b.lower)))
        else:
            out[k] = float(b.lower + x * (b.upper - b.lower))
    return out


def to_unit(params: dict[str, float]) -> np.ndarray:
    """Normalised coordinates of the design parameters; ValueError outside the bounds."""
    u = []
    for k, b in BOUNDS.items():
        v = float(params[k])
        if not b.lower <= v <= b.upper:
            raise ValueError(f"{k} = {v!r} is outside its bounds [{b.lower}, {b.upper}]")
        u.append(math.log(v / b.lower) / math.log(b.upper / b.lower) if b.log
                 else (v - b.lower) / (b.upper - b.lower))
    return np.array(u)


def unit_jacobian(u: np.ndarray) -> np.ndarray:
    """``dθ_k / du_k`` (the map u → θ is diagonal): θ log(hi/lo) or hi − lo."""
    p = to_params(u)
    return np.array([p[k] * math.log(b.upper / b.lower) if b.log else b.upper - b.lower
                     for k, b in BOUNDS.items()])


def parameter_noise(u: np.ndarray, model: vj.FreeMassDrill, noise_u: float
                    ) -> vj.FreeMassDrill:
    """The randomized gradient's noise as a model-shaped pytree of standard deviations:
    ``noise_u`` in u on the three design parameters (``noise_u dθ/du`` in θ), none on the
    other fields."""
    std = dict(zip(PARAMS, noise_u * unit_jacobian(u), strict=True))
    return eqx.tree_at(lambda m: [getattr(m, k) for k in MODEL_FIELDS], model,
                       [float(std.get(k, 0.0)) for k in MODEL_FIELDS])


def design(u: np.ndarray, base: vj.FreeMassDrill | None = None) -> vj.FreeMassDrill:
    """The model at ``u`` (other fields from ``base``, default the seed's example)."""
    base = vj.FreeMassDrill() if base is None else base
    return dataclasses.replace(base, **to_params(u))


def pressing_force(p: dict[str, float], gravity: float) -> tuple[float, np.ndarray]:
    """F = (1 + μ) g + μ F_A/M per unit ball mass (m/s², physics.md's identity) and
    ``dF/dθ`` in PARAMS order: (g + F_A/M, μ, 0)."""
    mu, a = p["mass_ratio"], p["preload"]
    return (1.0 + mu) * gravity + mu * a, np.array([gravity + a, mu, 0.0])


# --------------------------------------------------------------------------- the chain


def drill_step(Z: jax.Array, model: vj.FreeMassDrill):
    """The batched impact map for the chain: images ``(B, 4)`` (NaN: no image, statuses
    :data:`NO_IMAGE`) and the step's :class:`~vibrojax.ImpactInfo` as aux."""
    zn, info = vj.impact_map(model, Z)
    bad = jnp.isin(info.status, jnp.asarray(NO_IMAGE))
    return jnp.where(bad[:, None], jnp.nan, zn), info


def deflector_energy(z, out, model):
    """Energy delivered to the stem during the step, Σ ½(1 − α2²)v² (J/kg)."""
    return out[1].deflector_energy


def removed_volume(z, out, model):
    """Volume removed during the step by the default RemovalModel (m³/kg)."""
    return vj.measures.blows(model, z, out[1]).removed


def flight_time(z, out, model):
    """Duration of the step (s): the ``per`` of a per-time rate."""
    return out[1].flight_time


def covering_union(models: list[vj.FreeMassDrill], grid: vj.BoxGrid, depth: int,
                   points: int) -> tuple[vj.BoxSet, list[int]]:
    """Union of the relative global attractors (Eq. 37) of ``models`` on ``grid``, and
    each one's size."""
    union, sizes = None, []
    for m in models:
        b = vj.relative_attractor(da.box_map(m, observables=False), grid, depth=depth,
                                  points=points, progress=False)
        sizes.append(len(b))
        union = b if union is None else union.union(b)
    return union, sizes


class Restriction(NamedTuple):
    """R(U, θ): the collection the chain is evaluated on at one design."""

    boxes: vj.BoxSet  # the largest closed class of the pruned chain
    pruned: int  # boxes of U dropped because they (eventually) keep no mass
    closed_classes: int  # closed classes of the pruned chain


#: A box of R(U, θ) keeps at least this fraction of its kicked mass in the collection
#: (as experiments/drill_response.py's ``trim``): a box that keeps less hangs on one or
#: two test points, and one extra point of the randomized gradient then dominates the
#: whole sum (measured: dJ/du of 1e6 ± 1e6 at the seed's design, against 3e3 from
#: differences, before this rule).
MIN_KEPT = 0.5


def restrict(model: vj.FreeMassDrill, boxes: vj.BoxSet, *, points, smoothing: float,
             chunk: int, min_kept: float = MIN_KEPT) -> Restriction:
    """Drop the boxes of the smoothed chain on ``boxes`` that keep less than ``min_kept``
    of their mass in ``boxes``, prune those that keep none in the remaining collection
    (repeated until none is left; a threshold repeated the same way empties the
    collection at some designs) and keep the largest closed class.

    With ``P`` and ``escape`` of :func:`vibrojax.smoothed_transition`, box i's kicked mass
    that lands in box j is ``A_ij = P_ij (1 − escape_i)`` (in units of its test points);
    box i keeps Σ_{j∈S} A_ij of its mass in S. A closed class's rows stay inside it, so
    the chain restricted to it is the chain on S on those rows."""
    P, esc = smoothed_transition(drill_step, model, boxes, points=points, smoothing=smoothing,
                                 batched=True, has_aux=True, chunk=chunk)
    A = sp.csr_matrix(sp.diags(1.0 - esc) @ P)
    keep = (esc < 1.0) & (esc <= 1.0 - min_kept)
    while True:
        mass = A @ keep.astype(np.float64)
        new = keep & (mass > 0)
        if new.sum() == keep.sum():
            break
        keep = new
    idx = np.flatnonzero(keep)
    if idx.size == 0:
        raise ValueError("every box of the collection loses all its mass at this design")
    B = A[idx][:, idx]
    n, label = connected_components(B > 0, directed=True, connection="strong")
    r, c = (B > 0).nonzero()
    leaving = np.unique(label[r[label[r] != label[c]]])
    closed = np.setdiff1d(np.arange(n), leaving)
    sizes = np.array([(label == k).sum() for k in closed])
    main = closed[int(np.argmax(sizes))]
    return Restriction(boxes.select(idx[label == main]), int(len(boxes) - idx.size),
                       int(closed.size))


class Evaluation(NamedTuple):
    """The objective at one design."""

    u: np.ndarray  # (3,) normalised coordinates
    params: dict  # the design parameters (SI units)
    value: float  # J(θ), the objective (UNITS[objective])
    power: float  # power into the stem per unit ball mass (W/kg) (removal: removal rate)
    power_per_force: float  # power / ((1 + μ) g + μ F_A/M) (m/s)
    grad_params: np.ndarray | None  # (3,) dJ/dθ in PARAMS order (None: not computed)
    grad_u: np.ndarray | None  # (3,) dJ/du
    escape: float  # mass the smoothed chain loses per step in stationarity
    boxes: int  # boxes of R(U, θ)
    pruned: int  # boxes of U pruned at this design
    seconds: float  # wall time of the evaluation
    grad_stderr_u: np.ndarray | None = None  # (3,) standard errors of a randomized dJ/du

    def to_json(self) -> dict:
        d = self._asdict()
        for k in ("u", "grad_params", "grad_u", "grad_stderr_u"):
            d[k] = None if d[k] is None else [float(x) for x in d[k]]
        return d


class EvaluationCache:
    """Evaluations of J already done, on disk (``evaluations.json`` under the output
    folder), so that a run that was stopped resumes where it was: every step is
    deterministic, so a rerun asks for the same designs in the same order and finds them.
    Entries are valid only for the settings and collection U they were made with
    (``meta``: the objective's settings and U's keys); other entries are discarded."""

    def __init__(self, path: Path, meta: dict):
        self.path, self.meta, self.entries = path, meta, {}
        if path.exists():
            saved = json.loads(path.read_text())
            if json.dumps(saved.get("meta"), sort_keys=True) == json.dumps(meta, sort_keys=True):
                self.entries = saved["entries"]

    @staticmethod
    def key(u: np.ndarray, gradient: bool) -> str:
        return ("g:" if gradient else "v:") + ",".join(float(x).hex() for x in u)

    def get(self, u: np.ndarray, gradient: bool) -> Evaluation | None:
        d = self.entries.get(self.key(u, gradient))
        if d is None:
            return None
        arr = {k: None if d[k] is None else np.asarray(d[k], np.float64)
               for k in ("u", "grad_params", "grad_u", "grad_stderr_u")
               if k in d}
        return Evaluation(**{**d, **arr})

    def put(self, e: Evaluation, gradient: bool) -> None:
        self.entries[self.key(e.u, gradient)] = e.to_json()
        tmp = self.path.with_suffix(".tmp")
        tmp.write_text(json.dumps({"meta": self.meta, "entries": self.entries}))
        tmp.replace(self.path)


def evaluate(u: np.ndarray, U: vj.BoxSet, cfg: dict, gradient: bool,
             cache: EvaluationCache | None = None) -> Evaluation:
    """J at ``u`` on R(U, θ) (and its gradient): one :func:`restrict` pass and one
    ``linear_response`` (reverse mode when ``gradient``); from ``cache`` if it has it."""
    t0 = time.perf_counter()
    u = np.clip(np.asarray(u, np.float64), 0.0, 1.0)
    if cache is not None:
        hit = cache.get(u, gradient)
        if hit is not None:
            return hit
    model = design(u)
    # admissible test points (drill_response.AdmissiblePoints): none is INVALID, so no box
    # loses mass to the contact conditions, and none turns INVALID under the noise
    kw = {"points": AdmissiblePoints(model, cfg["points"]), "smoothing": cfg["smoothing"],
          "chunk": cfg["chunk"]}
    R = restrict(model, U, min_kept=cfg.get("min_kept", MIN_KEPT), **kw)
    obs = removed_volume if cfg["objective"] == "removal" else deflector_energy
    noise = None
    if gradient and cfg["gradient"] == "randomized":
        noise = parameter_noise(u, model, cfg["noise_u"])
    r = linear_response(drill_step, model, R.boxes, obs, per=flight_time, batched=True,
                        uses_image=True, has_aux=True, gradient=gradient,
                        parameter_smoothing=noise, lane_parameters=True, **kw)
    p = to_params(u)
    F, dF = pressing_force(p, float(model.gravity))
    g = None if not gradient else np.array([float(getattr(r.grad, k)) for k in PARAMS])
    se = None if noise is None else np.array([float(getattr(r.grad_stderr, k))
                                              for k in PARAMS])
    if cfg["objective"] == "power_per_force":
        value = r.mean / F
        g = None if g is None else g / F - r.mean * dF / F**2
        se = None if se is None else se / F
    else:
        value = r.mean
    e = Evaluation(
        u=u, params=p, value=float(value), power=float(r.mean),
        power_per_force=float(r.mean / F), grad_params=g,
        grad_u=None if g is None else g * unit_jacobian(u), escape=float(r.escape),
        boxes=len(R.boxes), pruned=R.pruned, seconds=time.perf_counter() - t0,
        grad_stderr_u=None if se is None else se * unit_jacobian(u),
    )
    if cache is not None:
        cache.put(e, gradient)
    return e


# --------------------------------------------------------------------------- the studies


def optimise(u0: np.ndarray, objective, steps: int, lr: float, log=_print,
             unit: str = "") -> list:
    """``steps`` projected adam steps on −log J from ``u0``.

    ``objective(u)`` returns an :class:`Evaluation` (at least ``value`` > 0 and ``grad_u``,
    dJ/du). Each step is ``u ← clip(u + adam(∇_u(−log J)), 0, 1)``, the projection onto
    the bounds. Returns the ``steps + 1`` evaluated iterates."""
    opt = optax.adam(lr)
    u = np.clip(np.asarray(u0, np.float64), 0.0, 1.0)
    state = opt.init(jnp.asarray(u))
    hist = []
    for k in range(steps + 1):
        e = objective(u)
        hist.append(e)
        log(f"  iter {k:2d}: J = {e.value:.6g} {unit}, "
            + ", ".join(f"{n} = {v:.4g}" for n, v in to_params(u).items())
            + f", escape {e.escape:.3f}, {e.boxes} boxes ({e.seconds:.1f} s)")
        if k == steps:
            break
        if not (np.isfinite(e.value) and e.value > 0 and np.all(np.isfinite(e.grad_u))):
            raise ValueError(f"objective not positive and finite at iteration {k}: {e}")
        loss_grad = jnp.asarray(-np.asarray(e.grad_u) / e.value)  # d(−log J)/du
        updates, state = opt.update(loss_grad, state)
        u = np.clip(np.asarray(optax.apply_updates(jnp.asarray(u), updates)), 0.0, 1.0)
    return hist


def scan(u_opt: np.ndarray, U: vj.BoxSet, cfg: dict, n: int, log=_print,
         cache: EvaluationCache | None = None) -> dict:
    """J on an n × n grid of (μ, preload) at the optimum's frequency and on an n-point
    frequency line through the optimum (forward only), with the argmax of each."""
    t = np.linspace(0.0, 1.0, n)
    grid2 = np.full((n, n), np.nan)
    ppf2 = np.full((n, n), np.nan)
    for i, j in itertools.product(range(n), range(n)):
        e = evaluate(np.array([t[i], t[j], u_opt[2]]), U, cfg, gradient=False, cache=cache)
        grid2[i, j], ppf2[i, j] = e.value, e.power_per_force
    line = [evaluate(np.array([u_opt[0], u_opt[1], s]), U, cfg, gradient=False, cache=cache)
            for s in t]
    i, j = np.unravel_index(int(np.argmax(grid2)), grid2.shape)
    kf = int(np.argmax([e.value for e in line]))
    log(f"  scan: max J on the (μ, preload) grid {grid2[i, j]:.6g} at u = ({t[i]:.2f}, "
        f"{t[j]:.2f}); on the frequency line {line[kf].value:.6g} at u_f = {t[kf]:.2f}")
    return {
        "u": t.tolist(),
        "mass_ratio": [to_params([x, 0, 0])["mass_ratio"] for x in t],
        "preload": [to_params([0, x, 0])["preload"] for x in t],
        "frequency": [to_params([0, 0, x])["frequency"] for x in t],
        "frequency_fixed": to_params(u_opt)["frequency"],
        "grid_value": grid2.tolist(),  # [i_mu][j_preload]
        "grid_power_per_force": ppf2.tolist(),
        "grid_argmax_u": [float(t[i]), float(t[j])],
        "grid_max": float(grid2[i, j]),
        "line_value": [e.value for e in line],
        "line_power_per_force": [e.power_per_force for e in line],
        "line_argmax_u": float(t[kf]),
        "line_max": float(line[kf].value),
    }


def long_orbits(u_opt: np.ndarray, u_start: np.ndarray, U: vj.BoxSet, n: int, cfg: dict,
                seed: int) -> dict:
    """Time averages of long orbits on n-point lines through the optimum in each parameter
    and at the start design: per design ``cfg["orbits"]`` starts of the seed's kind,
    ``cfg["discard"]`` impacts dropped, ``cfg["impacts"]`` averaged, one batched call; the
    pooled power (Σ energy / Σ time over the orbits) with its 95 % interval
    (``vibrojax.measures.pool``), the fraction of averaged steps that end in a plastic
    landing (hopping), and the fraction of the orbits' last states inside U."""
    t = np.linspace(0.0, 1.0, n)
    us = [np.where(np.arange(3) == d, s, u_opt) for d in range(3) for s in t] + [u_start]
    ps = [to_params(u) for u in us]
    base = vj.FreeMassDrill()
    m = dataclasses.replace(base, **{k: jnp.asarray([p[k] for p in ps]) for k in PARAMS})
    z0 = vj.sweep.initial_states(m, cfg["orbits"], seed=seed)  # (E, D, 4)
    avg = vj.time_averages(m, z0, cfg["impacts"], discard=cfg["discard"])
    pooled = vj.measures.pool(avg, axis=0)
    fin = np.asarray(avg.final, np.float64)  # (E, D, 4)
    inside = U.contains(fin.reshape(-1, 4)).reshape(fin.shape[:2]).mean(axis=0)
    g = float(base.gravity)
    rows = []
    for k, (u, p) in enumerate(zip(us, ps, strict=True)):
        F = pressing_force(p, g)[0]
        key = "removal_rate" if cfg["objective"] == "removal" else "energy_rate"
        val, hw = (float(np.asarray(x)[k]) for x in pooled[key])
        rows.append({
            "line": PARAMS[k // n] if k < 3 * n else "start", "u": [float(x) for x in u],
            "params": p, "rate": val, "rate_ci95": hw,
            "power_per_force": val / F, "power_per_force_ci95": hw / F,
            "landed_fraction": float(np.asarray(pooled["landed_fraction"][0])[k]),
            "impulse_rate_rel_error": float(np.asarray(pooled["impulse_rate"][0])[k] / F - 1),
            "failed_steps": int(np.asarray(avg.failed)[:, k].sum()),
            "final_states_in_covering": float(inside[k]),
        })
    return {"orbits": cfg["orbits"], "discard": cfg["discard"], "impacts": cfg["impacts"],
            "rows": rows}


# --------------------------------------------------------------------------- the figure


def _phys(k: str, v):
    return np.asarray(v) / 1e3 if k == "frequency" else np.asarray(v)


def plot(res: dict, path: Path) -> None:
    """Objective and parameters per iteration; the scans with the optimum marked; the
    long-orbit sweeps through the optimum."""
    hist, obj = res["history"], res["config"]["objective"]
    unit = UNITS[obj]
    opt = res["optimum"]
    it = np.arange(len(hist))
    fig, axs = plt.subplots(2, 4, figsize=(19, 8.5))
    ax = axs[0, 0]
    ax.plot(it, [h["value"] for h in hist], "o-", color="k")
    ax.axhline(res["scan"]["grid_max"], color="tab:red", ls=":", label="max of the (μ, F_A/M) scan")
    ax.set_xlabel("adam iteration")
    ax.set_ylabel(f"objective J ({obj}, {unit})")
    ax.set_title("smoothed-chain objective per iteration")
    ax.legend(fontsize=8)
    for d, k in enumerate(PARAMS):
        ax = axs[0, d + 1]
        b = BOUNDS[k]
        ax.plot(it, _phys(k, [h["params"][k] for h in hist]), "o-", color="tab:blue")
        for v in (b.lower, b.upper):
            ax.axhline(_phys(k, v), color="gray", ls="--", lw=1)
        ax.set_xlabel("adam iteration")
        ax.set_ylabel(LABELS[k])
        if b.log:
            ax.set_yscale("log")
        ax.set_title(f"{k} (bounds dashed)")
    sc = res["scan"]
    ax = axs[1, 0]
    mu, pre = np.asarray(sc["mass_ratio"]), np.asarray(sc["preload"])
    G = np.asarray(sc["grid_value"])
    pc = ax.pcolormesh(np.asarray(sc["u"]), np.asarray(sc["u"]), G.T, shading="nearest",
                       cmap="viridis")
    fig.colorbar(pc, ax=ax, label=f"J ({unit})")
    traj = np.array([h["u"] for h in hist])
    ax.plot(traj[:, 0], traj[:, 1], "w.-", lw=1, ms=4, label="adam path (projected)")
    ax.plot(*opt["u"][:2], "r*", ms=16, label="optimiser's optimum")
    ax.plot(*sc["grid_argmax_u"], "ws", mfc="none", ms=14, mew=2, label="scan maximum")
    ax.set_xticks(sc["u"], [f"{x:.0f}" for x in mu])
    ax.set_yticks(sc["u"], [f"{x:.1f}" for x in pre])
    ax.set_xlabel(LABELS["mass_ratio"])
    ax.set_ylabel(LABELS["preload"])
    ax.set_title(f"scan at f = {sc['frequency_fixed'] / 1e3:.2f} kHz", fontsize=10)
    ax.legend(fontsize=7, loc="lower left")
    lo = res["long_orbits"]
    for d, k in enumerate(PARAMS):
        ax = axs[1, d + 1]
        rows = [r for r in lo["rows"] if r["line"] == k] if lo else []
        x = _phys(k, [r["params"][k] for r in rows])
        y = np.array([r["rate"] for r in rows])
        e = np.array([r["rate_ci95"] for r in rows])
        if obj == "power_per_force":
            y = np.array([r["power_per_force"] for r in rows])
            e = np.array([r["power_per_force_ci95"] for r in rows])
        if rows:
            ax.errorbar(x, y, yerr=e, fmt="s--", color="tab:orange", capsize=3,
                        label=f"long orbits ({lo['orbits']} per design, 95 % CI)")
        if k == "frequency":
            ax.plot(_phys(k, sc["frequency"]), sc["line_value"], "o-", color="k",
                    label="J (smoothed chain)")
        else:
            i = int(np.argmin(np.abs(np.asarray(sc["u"]) - opt["u"][1 - d])))
            xs = _phys(k, sc[k])
            ys = G[:, i] if d == 0 else G[i, :]
            other = "preload" if d == 0 else "mass_ratio"
            ax.plot(xs, ys, "o-", color="k",
                    label=f"J, scan row at {other} = {sc[other][i]:.3g}")
        ax.axvline(_phys(k, opt["params"][k]), color="tab:red", ls="-", lw=1.5,
                   label="optimum")
        ax.set_xlabel(LABELS[k])
        ax.set_ylabel(unit)
        if BOUNDS[k].log:
            ax.set_xscale("log")
        ax.legend(fontsize=7)
        ax.set_title(f"through the optimum along {k}", fontsize=10)
    fig.suptitle(f"design optimisation of the free-mass drill: {obj}, adam with the "
                 f"{res['config']['gradient']} gradient (depth "
                 f"{res['config']['depth']}, {res['covering']['union_boxes']} boxes, smoothing "
                 f"{res['config']['smoothing']} box widths)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# --------------------------------------------------------------------------- driver


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small sizes (about two minutes)")
    ap.add_argument("--out", default="results/design_optimisation", help="output folder")
    ap.add_argument("--objective", choices=OBJECTIVES, default="power")
    ap.add_argument("--anchors", choices=ANCHORS, default=None,
                    help="designs whose coverings make U: the start and the corners of the "
                         "bounds, the start and the two extreme corners, the start alone "
                         "[corners; --quick: start]")
    ap.add_argument("--gradient", choices=GRADIENTS, default="randomized",
                    help="dJ/du for adam: linear_response with randomized parameters "
                         "(--noise-u), its pathwise reverse pass, or central differences of "
                         "J over ±--fd-h in u [randomized]")
    ap.add_argument("--noise-u", type=float, default=NOISE_U,
                    help=f"parameter noise (std in u) of the randomized gradient [{NOISE_U}]")
    ap.add_argument("--fd-h", type=float, default=GRADIENT_CHECK_H,
                    help=f"half-width of the differences in u [{GRADIENT_CHECK_H}]")
    ap.add_argument("--smoothing", type=float, default=0.5, help="kick std in box widths")
    ap.add_argument("--lr", type=float, default=None, help="adam step in u [0.1; quick 0.15]")
    for k, (full, quick) in DEFAULTS.items():
        ap.add_argument("--" + k.replace("_", "-"), type=int, default=None,
                        help=f"[{full}; --quick: {quick}]")
    ap.add_argument("--seed", type=int, default=0)
    return ap


def config(args) -> dict:
    """The run's settings from the parsed arguments (ValueError on bad ones)."""
    i = 1 if args.quick else 0
    cfg = {k: (getattr(args, k) if getattr(args, k) is not None else v[i])
           for k, v in DEFAULTS.items()}
    cfg["objective"] = args.objective
    cfg["anchors"] = args.anchors or ("start" if args.quick else "corners")
    cfg["smoothing"] = float(args.smoothing)
    cfg["gradient"] = args.gradient
    cfg["fd_h"] = float(args.fd_h)
    cfg["noise_u"] = float(args.noise_u)
    if not 0 < cfg["noise_u"] <= 0.2:
        raise ValueError("--noise-u must be in (0, 0.2]")
    if not 0 < cfg["fd_h"] <= 0.5:
        raise ValueError("--fd-h must be in (0, 0.5]")
    cfg["lr"] = float(args.lr if args.lr is not None else (0.15 if args.quick else 0.1))
    for k in ("depth", "cover_points", "points", "scan", "chunk"):
        if cfg[k] < (2 if k == "scan" else 1):
            raise ValueError(f"--{k.replace('_', '-')} must be >= {2 if k == 'scan' else 1}")
    for k in ("steps", "orbits", "discard", "impacts"):
        if cfg[k] < 0:
            raise ValueError(f"--{k} must be >= 0")
    if cfg["orbits"] and cfg["impacts"] < 1:
        raise ValueError("--impacts must be >= 1 when --orbits > 0")
    if not (cfg["smoothing"] > 0 and cfg["lr"] > 0):
        raise ValueError("--smoothing and --lr must be positive")
    return cfg


def _load_covering(path: Path, meta: dict) -> tuple[vj.BoxSet | None, list[int]]:
    """The union covering saved by an earlier run with the same settings (else None)."""
    if not path.exists():
        return None, []
    head = vj.io.load_header(path)
    saved = head.get("meta", {})
    if any(json.dumps(saved.get(k)) != json.dumps(v) for k, v in meta.items()):
        return None, []
    return vj.io.load_boxes(path), list(saved["anchor_boxes"])


def difference_gradient(u: np.ndarray, U: vj.BoxSet, cfg: dict, h: float,
                        cache: EvaluationCache | None = None) -> np.ndarray:
    """Central differences of J over ±h in each coordinate of u (one-sided where ±h
    leaves [0, 1]): the slope of J on the scale h, jumps of the sampled J included."""
    g = []
    for k in range(3):
        e = np.eye(3)[k]
        up, um = np.clip(u + h * e, 0, 1), np.clip(u - h * e, 0, 1)
        jp = evaluate(up, U, cfg, gradient=False, cache=cache).value
        jm = evaluate(um, U, cfg, gradient=False, cache=cache).value
        g.append((jp - jm) / (up[k] - um[k]))
    return np.array(g)


def objective_for(U: vj.BoxSet, cfg: dict, cache: EvaluationCache | None = None):
    """``u -> Evaluation`` for :func:`optimise`: dJ/du from linear_response's reverse pass
    (``cfg["gradient"] == "response"``) or from :func:`difference_gradient` over
    ``cfg["fd_h"]`` ("difference", 6 more evaluations of J)."""
    def objective(u):
        if cfg["gradient"] in ("randomized", "response"):
            return evaluate(u, U, cfg, gradient=True, cache=cache)
        t0 = time.perf_counter()
        e = evaluate(u, U, cfg, gradient=False, cache=cache)
        g = difference_gradient(e.u, U, cfg, cfg["fd_h"], cache=cache)
        return e._replace(grad_u=g, grad_params=g / unit_jacobian(e.u),
                          seconds=time.perf_counter() - t0)
    return objective


def gradient_check(e0: Evaluation, U: vj.BoxSet, cfg: dict, h: float,
                   cache: EvaluationCache | None = None) -> dict:
    """At the start: linear_response's dJ/du against central differences of J over ±h in
    u, whether the local gradient predicts J on the scale of an adam step."""
    ev = e0 if cfg["gradient"] != "difference" else evaluate(e0.u, U, cfg, True, cache=cache)
    grad = ev.grad_u
    fd = (e0.grad_u if cfg["gradient"] == "difference" and cfg["fd_h"] == h
          else difference_gradient(e0.u, U, cfg, h, cache=cache))
    return {"h_u": h, "method": cfg["gradient"], "gradient_u": [float(x) for x in grad],
            "gradient_stderr_u": (None if ev.grad_stderr_u is None
                                  else [float(x) for x in ev.grad_stderr_u]),
            "central_difference_u": [float(x) for x in fd]}


def run(cfg: dict, out: Path, seed: int = 0, log=_print) -> dict:
    """The whole study; writes results.json and design_optimisation.png under ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    timings: dict[str, float] = {}
    start = vj.FreeMassDrill()
    u_start = to_unit({k: getattr(start, k) for k in PARAMS})
    grid = da.drill_grid(DOMAIN["lower"], DOMAIN["upper"])

    t0 = time.perf_counter()
    corners = [np.array(c, float) for c in itertools.product((0, 1), repeat=3)]
    anchors = [u_start] + {"corners": corners, "diagonal": [corners[0], corners[-1]],
                           "start": []}[cfg["anchors"]]
    meta = {"domain": DOMAIN, "depth": cfg["depth"], "cover_points": cfg["cover_points"],
            "anchors_u": [a.tolist() for a in anchors]}
    U, sizes = _load_covering(out / "covering.npz", meta)
    if U is None:
        U, sizes = covering_union([design(u) for u in anchors], grid, cfg["depth"],
                                  cfg["cover_points"])
        vj.io.save_boxes(out / "covering.npz", U, {**meta, "anchor_boxes": sizes})
        how = "computed"
    else:
        how = f"reused from {out / 'covering.npz'}"
    timings["covering"] = time.perf_counter() - t0
    log(f"[design] U: union of {len(anchors)} coverings at depth {cfg['depth']} "
        f"(sizes {sizes}): {len(U)} boxes, {how} ({timings['covering']:.0f} s)")

    settings = {k: cfg[k] for k in ("objective", "points", "smoothing", "chunk", "gradient",
                                    "noise_u")}
    cache = EvaluationCache(out / "evaluations.json", {
        **settings, "covering": meta, "keys_sha256": hashlib.sha256(U.keys.tobytes()).hexdigest()})
    if cache.entries:
        log(f"[design] resuming: {len(cache.entries)} evaluations from {cache.path}")

    t0 = time.perf_counter()
    hist = optimise(u_start, objective_for(U, cfg, cache), cfg["steps"], cfg["lr"], log=log,
                    unit=UNITS[cfg["objective"]])
    timings["optimise"] = time.perf_counter() - t0
    k_best = int(np.argmax([e.value for e in hist]))
    best = hist[k_best]
    log(f"[design] optimum (best iterate {k_best}): J = {best.value:.6g}, "
        + ", ".join(f"{k} = {v:.4g}" for k, v in best.params.items()))

    t0 = time.perf_counter()
    gc = gradient_check(hist[0], U, cfg, GRADIENT_CHECK_H, cache)
    timings["gradient_check"] = time.perf_counter() - t0
    log(f"[design] at the start dJ/du = {np.round(gc['gradient_u'], 1).tolist()}, central "
        f"differences over ±{GRADIENT_CHECK_H} in u: "
        f"{np.round(gc['central_difference_u'], 1).tolist()}")

    t0 = time.perf_counter()
    sc = scan(best.u, U, cfg, cfg["scan"], log=log, cache=cache)
    timings["scan"] = time.perf_counter() - t0
    step = 1.0 / (cfg["scan"] - 1)
    d_grid = np.abs(best.u[:2] - np.asarray(sc["grid_argmax_u"]))
    d_line = abs(best.u[2] - sc["line_argmax_u"])
    agree = bool(np.all(d_grid <= step + 1e-12) and d_line <= step + 1e-12)

    t0 = time.perf_counter()
    own = vj.relative_attractor(da.box_map(design(best.u), observables=False), grid,
                                depth=cfg["depth"], points=cfg["cover_points"], progress=False)
    in_U = float(U.contains(own.centers()).mean()) if len(own) else math.nan
    timings["optimum_covering"] = time.perf_counter() - t0
    log(f"[design] the optimum's own covering: {len(own)} boxes, {in_U:.3f} of them in U")

    lo = None
    if cfg["orbits"]:
        t0 = time.perf_counter()
        lo = long_orbits(best.u, u_start, U, cfg["scan"], cfg, seed)
        timings["long_orbits"] = time.perf_counter() - t0
        for r in lo["rows"]:
            log(f"  long orbits {r['line']:>10s} "
                + ", ".join(f"{k} = {v:.4g}" for k, v in r["params"].items())
                + f": {r['rate']:.5g} ± {r['rate_ci95']:.2g}, landed {r['landed_fraction']:.3f}"
                f", in U {r['final_states_in_covering']:.2f}")

    res = {
        "config": cfg, "seed": seed, "x64": bool(jax.config.jax_enable_x64),
        "bounds": {k: b._asdict() for k, b in BOUNDS.items()}, "domain": DOMAIN,
        "base_model": start.to_dict(), "start_u": u_start.tolist(),
        "covering": {"anchors_u": [a.tolist() for a in anchors], "anchor_boxes": sizes,
                     "union_boxes": len(U), "depth": cfg["depth"],
                     "optimum_covering_boxes": len(own), "optimum_covering_in_union": in_U},
        "history": [e.to_json() for e in hist],
        "optimum": {**best.to_json(), "iteration": k_best},
        "start": hist[0].to_json(),
        "improvement": best.value / hist[0].value - 1.0,
        "gradient_check": gc,
        "scan": sc,
        "agreement": {"scan_step_u": step, "grid_distance_u": d_grid.tolist(),
                      "line_distance_u": d_line, "within_one_step": agree,
                      "optimum_minus_scan_max": best.value - max(sc["grid_max"], sc["line_max"])},
        "long_orbits": lo,
        "timings_s": timings,
    }
    (out / "results.json").write_text(json.dumps(res, indent=1, default=float))
    plot(res, out / "design_optimisation.png")
    log(f"[design] wrote {out / 'results.json'}, {out / 'design_optimisation.png'}")
    return res


def main(argv=None) -> dict:
    args = parser().parse_args(argv)
    return run(config(args), Path(args.out), seed=args.seed)


if __name__ == "__main__":
    main()
