"""Linear response of the drill's smoothed transfer operator, validated (issue 8, part 3).

:func:`vibrojax.linear_response` differentiates the stationary average of the smoothed box
chain ``z -> impact_map(z) + kick`` on an attractor's covering, here with ``theta`` = the
:class:`~vibrojax.FreeMassDrill` (all seven fields) and the observable's weights, by two
estimators: the *pathwise* gradient (through ``impact_map``'s derivative at every test
point) and the *randomized* one (``parameter_smoothing``: the chain whose steps draw their
parameters from ``N(theta, sigma^2)``, :data:`NOISE`; no derivative of the map; with standard
errors). Checked three ways:

1. **The momentum identity** (physics.md, "An exact identity"): the impulse rate into the
   stem is ``(1 + mu) g + mu F_A/M`` per unit ball mass under the invariant measure, so its
   derivatives are ``mu`` by the preload, ``1 + mu`` by gravity, ``g + F_A/M`` by the mass
   ratio and 0 by the rest. Every step satisfies ``impulse = ((1 + mu) g + mu F_A/M) tau +
   [ydot + mu xdot]`` exactly, so for any chain ``grad(impulse) - grad(Delta P)`` is the
   identity's gradient to rounding (the "decomposition error" column): the pathwise error
   is all in the gradient of the momentum residual ``E[Delta P] / E[tau]``.
2. **Central differences of the whole smoothed pipeline** (``.mean`` at ``theta +- h``, same
   boxes, points and smoothing) at a coarse relative step (``1e-2``: tens of test points
   change their contact sequence, so the map's jumps at grazing enter the difference).
3. **Long-orbit time averages** (``vibrojax.time_averages``, ensembles with 95 % intervals)
   differenced over steps of several per cent, for the design whose ball keeps bouncing
   (mu = 2: a chaotic attractor; the seed's mu = 200 ends hopping on the resting ball).

The cost of both gradients (all fields at once) against a forward evaluation is timed.

What it finds (``results.json``, ``table.md``; README, "Derivatives"): the pathwise gradient
is the exact derivative of the pipeline with its test points held, but not of the
physical average: the map jumps at grazing (a ball that just misses the plunger is caught
a flight later) and its derivative grows like 1/sqrt next to it, so the mass that crosses
the jumps is missed and the points next to grazing dominate. The randomized gradient sees
the jumps and reproduces the identity within its standard errors.

Writes ``results/drill_response/{results.json,table.md}``.

    python experiments/drill_response.py [--quick] [--out results/drill_response]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path
from typing import NamedTuple

import jax

jax.config.update("jax_enable_x64", True)

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

import vibrojax as vj
from vibrojax import drill_analysis as da
from vibrojax.boxes import BoxGrid, BoxSet, MonteCarlo, PointStrategy
from vibrojax.measures import MODEL_FIELDS, RemovalModel, blows, pool
from vibrojax.response import LinearResponse, linear_response, smoothed_transition
from vibrojax.sweep import initial_states

__all__ = [
    "BOUNCING_DOMAIN",
    "CHUNK",
    "NOISE",
    "NO_IMAGE",
    "ORBIT_STEPS",
    "QUANTITIES",
    "AdmissiblePoints",
    "Config",
    "Theta",
    "closed_class",
    "cost",
    "covering",
    "identity_gradient",
    "main",
    "model_grad",
    "model_stderr",
    "noise",
    "orbit_differences",
    "pipeline_difference",
    "response",
    "run_config",
    "step",
    "tables",
    "trim",
    "weights",
]

#: Statuses whose step has no image for the chain: BUDGET and INVALID as in
#: ``drill_analysis.box_map``, and STUCK (the stack never releases: flight time 0).
NO_IMAGE = (int(vj.Status.BUDGET), int(vj.Status.INVALID), int(vj.Status.STUCK))
#: A valid post-contact state (the seed's initial condition) evaluated in place of a
#: non-finite test point, so that its lane (whose image is NaN) has finite derivatives.
SAFE_STATE = (0.0, 1e-3, 0.0, -1e-3)
#: Per-step quantities (per unit ball mass) the observable combines, in this order.
QUANTITIES = (
    "deflector_impulse",  # m/s: impacts and support impulses (docs/contact_rules.md)
    "momentum_change",  # m/s: [ydot + mu xdot] from the state to its image
    "deflector_energy",  # J/kg: 1/2 (1 - alpha2^2) v^2 over deflector impacts (power)
    "removed_volume",  # m^3/kg: RemovalModel() threshold removal over the step's blows
)
#: Test points per device call: one fixed shape (linear_response pads the last chunk),
#: so the map compiles once for every box set of at least CHUNK / k boxes; small enough
#: for the test's chains, large enough that the per-call overhead stays small.
CHUNK = 2**10
#: (x, xdot, ydot) bounds of the mu = 2 design's domain: ``suggest_domain`` of
#: FreeMassDrill(mass_ratio=2) (its orbit from the seed's initial state, 25 % margins).
BOUNCING_DOMAIN = {"lower": [-1e-5, -2.8, -5.6], "upper": [0.15, 3.8, 2.6]}
#: Relative parameter steps for differences of long-orbit averages (several per cent:
#: the ensembles' intervals must be small against the change).
ORBIT_STEPS = {"u0": 0.1, "frequency": 0.05, "mass_ratio": 0.1, "alpha1": 0.02,
               "alpha2": 0.05, "preload": 0.2, "gravity": 0.2}


class Theta(NamedTuple):
    """The parameters :func:`linear_response` differentiates."""

    model: vj.FreeMassDrill  # the drill (its seven float fields)
    weights: jax.Array  # (len(QUANTITIES),): the observable is weights . quantities


class AdmissiblePoints(PointStrategy):
    """``k`` Monte Carlo test points per box, drawn from its admissible part.

    The first ``k`` admissible states among ``oversample * k`` Monte Carlo candidates of
    each box, admissible with a margin: the ball at least ``margin u0`` above the
    plunger's lowest reach (``x - u0 cos phi >= margin u0``) and leaving it at least
    ``margin u0 Omega`` faster (``xdot + u0 Omega sin phi - ydot >= margin u0 Omega``),
    the contact conditions of ``drill_analysis.admissible`` made robust to changes of u0
    and the frequency by up to ``margin / 2`` each, so that no test point becomes INVALID
    (a jump of the chain) within the parameter steps used here. Slots a box cannot fill
    are NaN (no image: they drop out of its row). The points depend on the box, the depth
    and ``seed`` only, not on the parameters differentiated. Only ``__call__`` is
    provided, which is what :func:`linear_response` uses.
    """

    def __init__(self, model: vj.FreeMassDrill, k: int, seed: int = 0, oversample: int = 8,
                 margin: float = 0.05):
        for name, v in (("k", k), ("oversample", oversample)):
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"AdmissiblePoints: {name} must be an integer >= 1, got {v!r}")
        if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
            raise ValueError(f"AdmissiblePoints: seed must be an integer >= 0, got {seed!r}")
        if not (isinstance(margin, (int, float)) and 0.0 <= margin < 1.0):
            raise ValueError(f"AdmissiblePoints: margin must be in [0, 1), got {margin!r}")
        self.model, self.k, self.seed, self.oversample = model, k, seed, oversample
        self.margin = float(margin)

    def count(self, n: int) -> int:
        return self.k

    def to_dict(self) -> dict:
        return {"kind": "admissible_monte_carlo", "k": self.k, "seed": self.seed,
                "oversample": self.oversample, "margin": self.margin}

    def admissible(self, z: np.ndarray) -> np.ndarray:
        """The margin test on states ``(..., 4)`` (NumPy)."""
        u0, w = float(self.model.u0), float(self.model.u0) * float(self.model.omega)
        gap = z[..., 1] - u0 * np.cos(z[..., 0])
        sep = z[..., 2] + w * np.sin(z[..., 0]) - z[..., 3]
        return (gap >= self.margin * u0) & (sep >= self.margin * w)

    def __call__(self, boxes: BoxSet) -> np.ndarray:
        cand = MonteCarlo(self.k * self.oversample, self.seed)(boxes)
        N, _M, n = cand.shape
        ok = self.admissible(cand)
        rank = np.cumsum(ok, axis=1) - 1
        r, c = np.nonzero(ok & (rank < self.k))
        out = np.full((N, self.k, n), np.nan)
        out[r, rank[r, c]] = cand[r, c]
        return out


def step(Z: jax.Array, theta: Theta):
    """The chain's step (batched, ``has_aux``): images ``(B, 4)`` of
    :func:`vibrojax.impact_map`, NaN for non-finite inputs and the statuses
    :data:`NO_IMAGE`; aux ``(q, tau)``: the per-step quantities ``(B, len(QUANTITIES))``
    (zero without an image) and the flight time (s; 1 without an image, which keeps the
    ratio's denominator positive: those lanes carry no weight)."""
    model = theta.model
    fin = jnp.all(jnp.isfinite(Z), axis=1)
    Zs = jnp.where(fin[:, None], Z, jnp.asarray(SAFE_STATE, Z.dtype))
    zn, info = vj.impact_map(model, Zs)
    bad = jnp.isin(info.status, jnp.asarray(NO_IMAGE)) | ~fin

    def momentum(z):  # per unit ball mass, physics.md
        return z[:, 3] + model.mass_ratio * z[:, 2]

    q = jnp.stack([info.deflector_impulse, momentum(zn) - momentum(Zs), info.deflector_energy,
                   blows(model, Zs, info, RemovalModel()).removed], axis=-1)
    tau = jnp.where(bad, 1.0, info.flight_time)
    return jnp.where(bad[:, None], jnp.nan, zn), (jnp.where(bad[:, None], 0.0, q), tau)


def _observable(Z, out, theta: Theta):
    return jnp.sum(out[1][0] * theta.weights, axis=-1)  # weights (4,) or one row per lane


def _flight_time(Z, out, theta: Theta):
    return out[1][1]


def weights(quantity: str) -> np.ndarray:
    """The weights selecting one of :data:`QUANTITIES`."""
    if quantity not in QUANTITIES:
        raise ValueError(f"quantity must be one of {QUANTITIES}, got {quantity!r}")
    return np.asarray([float(q == quantity) for q in QUANTITIES])


def response(model: vj.FreeMassDrill, boxes: BoxSet, quantity: str, *,
             points: PointStrategy, smoothing: float, gradient: bool = True,
             **kw) -> LinearResponse:
    """The rate ``E[quantity] / E[flight time]`` under the smoothed chain (per unit ball
    mass: m/s^2 for the impulse, W/kg for the energy, m^3/(s kg) for the removal) and its
    gradient (``grad`` a :class:`Theta`; ``grad.model`` holds d rate / d field).

    Every quantity shares one compiled map pass: they differ in ``theta.weights`` only.
    """
    theta = Theta(model, jnp.asarray(weights(quantity)))
    return linear_response(step, theta, boxes, _observable, points=points, smoothing=smoothing,
                           per=_flight_time, batched=True, uses_image=True, has_aux=True,
                           gradient=gradient, chunk=CHUNK, lane_parameters=True, **kw)


def model_grad(r: LinearResponse) -> dict[str, float]:
    """``{field: d rate / d field}`` from a :func:`response`."""
    return {k: float(getattr(r.grad.model, k)) for k in MODEL_FIELDS}


def identity_gradient(model: vj.FreeMassDrill) -> dict[str, float]:
    """Derivatives of ``(1 + mu) g + mu F_A/M`` (physics.md) by the model's fields."""
    mu, g, a = float(model.mass_ratio), float(model.gravity), float(model.preload)
    return {"u0": 0.0, "frequency": 0.0, "mass_ratio": g + a, "alpha1": 0.0, "alpha2": 0.0,
            "preload": mu, "gravity": 1.0 + mu}


def closed_class(P: sp.spmatrix) -> np.ndarray:
    """Indices of the largest closed class (strongly connected, nothing leaves it) of the
    graph of ``P``'s positive entries."""
    P = sp.csr_matrix(P)
    P.eliminate_zeros()
    n, lab = connected_components(P > 0, directed=True, connection="strong")
    r, c = (P > 0).nonzero()
    closed = np.setdiff1d(np.arange(n), lab[r[lab[r] != lab[c]]])
    sizes = np.bincount(lab, minlength=n)[closed]
    return np.flatnonzero(lab == closed[np.argmax(sizes)])


def trim(model: vj.FreeMassDrill, boxes: BoxSet, points: PointStrategy, smoothing: float,
         max_escape: float = 0.5, max_rounds: int = 50) -> BoxSet:
    """The largest closed class of the smoothed chain on ``boxes`` (so that its stationary
    distribution is unique): boxes that lose more than ``max_escape`` of their kicked mass
    (few admissible test points, images at the edge of the collection: such a box's row
    hangs on one or two test points and empties under small parameter changes) are
    removed and the rest restricted to the largest closed class, until nothing changes."""
    theta = Theta(model, jnp.asarray(weights(QUANTITIES[0])))
    for _ in range(max_rounds):
        P, esc = smoothed_transition(step, theta, boxes, points=points, smoothing=smoothing,
                                     batched=True, has_aux=True, chunk=CHUNK)
        live = esc <= max_escape
        if not live.all():
            boxes = boxes.select(np.flatnonzero(live))
            continue
        keep = closed_class(P)
        if keep.size == len(boxes):
            return boxes
        boxes = boxes.select(keep)
    raise RuntimeError(f"trim did not settle in {max_rounds} rounds")


def covering(model: vj.FreeMassDrill, grid: BoxGrid, depth: int, points: int = 16,
             max_escape: float = 0.1) -> BoxSet:
    """The relative attractor's covering (Eqs. 37-38) at ``depth``, restricted to the main
    attractor: the largest class ``vibrojax.attractors`` accepts (leak <= ``max_escape``)
    of its Ulam matrix (``points`` Monte Carlo test points per box for both)."""
    f = da.box_map(model, observables=False)
    boxes = vj.relative_attractor(f, grid, depth, points, progress=False)
    T = vj.transition_matrix(f, boxes, points, progress=False)
    atts = vj.attractors(T, max_escape=max_escape)
    if not atts:
        raise ValueError(f"the Ulam matrix at depth {depth} has no attractor leaking at most "
                         f"{max_escape}")
    return boxes.select(np.sort(max(atts, key=len)))


def _shifted(model: vj.FreeMassDrill, field: str, h: float) -> vj.FreeMassDrill:
    return dataclasses.replace(model, **{field: float(getattr(model, field)) + h})


def pipeline_difference(model, boxes, quantity, field, rel, *, points, smoothing) -> float:
    """Central difference ``(mean(theta + h) - mean(theta - h)) / 2h`` of the smoothed
    pipeline's rate, ``h = rel |field|`` (same boxes, test points, smoothing); NaN when the
    shifted chain is not valid on these boxes (a box keeps no mass, or several closed
    classes: :func:`linear_response` raises)."""
    h = rel * abs(float(getattr(model, field)))
    try:
        up, down = (response(_shifted(model, field, s), boxes, quantity, points=points,
                             smoothing=smoothing, gradient=False).mean for s in (h, -h))
    except ValueError:
        return float("nan")
    return (up - down) / (2.0 * h)


def orbit_differences(model: vj.FreeMassDrill, fields, *, orbits: int, impacts: int,
                      discard: int, steps: dict[str, float] | None = None) -> dict:
    """Central differences of long-orbit time averages: the base design and ``field +- h``
    (``h = steps[field] |field|``, default :data:`ORBIT_STEPS`) as one batch of designs,
    ``orbits`` starts each (``sweep.initial_states``, the same for every design),
    ``impacts`` steps after ``discard``. Per field and rate: the difference and its 95 %
    half-width (independent pooled intervals of the two designs, ``measures.pool``)."""
    steps = ORBIT_STEPS if steps is None else steps
    cols = {k: [float(getattr(model, k))] for k in MODEL_FIELDS}
    hs = {}
    for f in fields:
        h = steps[f] * abs(float(getattr(model, f)))
        hs[f] = h
        for s in (h, -h):
            for k in MODEL_FIELDS:
                cols[k].append(cols[k][0] + (s if k == f else 0.0))
    designs = dataclasses.replace(model, **{k: np.asarray(v) for k, v in cols.items()})
    z0 = initial_states(designs, orbits)  # (orbits, D, 4)
    avg = vj.time_averages(designs, z0, impacts, discard=discard)
    pooled = pool(avg, axis=0)
    out = {"orbits": orbits, "impacts": impacts, "discard": discard,
           "landed_fraction": np.asarray(pooled["landed_fraction"][0]).tolist(),
           "failed_steps": float(np.sum(np.asarray(avg.failed))), "fields": {}}
    names = {"impulse_rate": "deflector_impulse", "energy_rate": "deflector_energy",
             "removal_rate": "removed_volume"}
    base = {q: (float(pooled[r][0][0]), float(pooled[r][1][0])) for r, q in names.items()}
    out["base"] = {q: {"value": v, "ci95": c} for q, (v, c) in base.items()}
    for i, f in enumerate(fields):
        row = {"h": hs[f], "rel_step": steps[f]}
        for r, q in names.items():
            val, ci = np.asarray(pooled[r][0]), np.asarray(pooled[r][1])
            up, dn = 1 + 2 * i, 2 + 2 * i
            row[q] = {"difference": float((val[up] - val[dn]) / (2 * hs[f])),
                      "ci95": float(np.hypot(ci[up], ci[dn]) / (2 * hs[f]))}
        out["fields"][f] = row
    return out


# --------------------------------------------------------------------------- the study


#: Relative standard deviation of the parameter noise of the randomized gradient, per field
#: (alpha1 smaller, so that 0.9 + 3 sigma stays below 1).
NOISE = {"u0": 0.05, "frequency": 0.05, "mass_ratio": 0.05, "alpha1": 0.02, "alpha2": 0.05,
         "preload": 0.05, "gravity": 0.05}


def noise(model: vj.FreeMassDrill) -> Theta:
    """The absolute noise standard deviations of :data:`NOISE`, as a :class:`Theta` (zero on
    the observable's weights, which are not differentiated)."""
    stds = [NOISE[k] * abs(float(getattr(model, k))) for k in MODEL_FIELDS]
    m = eqx.tree_at(lambda d: [getattr(d, k) for k in MODEL_FIELDS], model, stds)
    return Theta(m, jnp.zeros(len(QUANTITIES)))


def model_stderr(r: LinearResponse) -> dict[str, float]:
    """``{field: standard error}`` of a randomized :func:`response`."""
    return {k: float(getattr(r.grad_stderr.model, k)) for k in MODEL_FIELDS}


class Config(NamedTuple):
    """One chain: the design, its covering's depth and the kick."""

    name: str  # "bouncing (mu = 2)" or "seed (mu = 200)"
    model: vj.FreeMassDrill  # the design
    grid: BoxGrid  # its domain
    depth: int  # subdivision depth of the covering
    smoothing: float  # kick standard deviation in box widths
    points: int  # admissible test points per box


def _timed(fn, *args, **kw):
    t = time.perf_counter()
    out = fn(*args, **kw)
    return out, time.perf_counter() - t


def run_config(c: Config, boxes: BoxSet, fields, coarse: float, fd_quantities) -> dict:
    """Means and both gradients of every quantity on one chain, and coarse central
    differences of the pipeline for ``fd_quantities`` (see the module docstring)."""
    pts = AdmissiblePoints(c.model, c.points)
    b, t_trim = _timed(trim, c.model, boxes, pts, c.smoothing)
    kw = {"points": pts, "smoothing": c.smoothing}
    res = {"design": c.name, "model": c.model.to_dict(), "depth": c.depth,
           "smoothing": c.smoothing, "points_per_box": c.points, "covering_boxes": len(boxes),
           "chain_boxes": len(b), "trim_s": t_trim, "noise": NOISE, "quantities": {}}
    sig = noise(c.model)
    for q in QUANTITIES:
        r, t_grad = _timed(response, c.model, b, q, **kw)
        row = {"mean": r.mean, "pathwise": model_grad(r), "pathwise_s": t_grad}
        res["escape_per_step"] = r.escape
        if q != "momentum_change":
            rr, t_rand = _timed(response, c.model, b, q, parameter_smoothing=sig, **kw)
            row.update(randomized=model_grad(rr), stderr=model_stderr(rr), randomized_s=t_rand)
        if q in fd_quantities:
            row["fd_coarse"] = {f: pipeline_difference(c.model, b, q, f, coarse, **kw)
                                for f in fields}
        res["quantities"][q] = row
    imp, mom = res["quantities"]["deflector_impulse"], res["quantities"]["momentum_change"]
    ident = float(da.impulse_identity(c.model))
    exact = identity_gradient(c.model)
    res["identity"] = ident
    res["identity_gradient"] = exact
    res["impulse_mean_rel_error"] = imp["mean"] / ident - 1.0
    res["decomposition_error"] = {
        "mean": imp["mean"] - mom["mean"] - ident,
        "grad": {f: imp["pathwise"][f] - mom["pathwise"][f] - exact[f] for f in MODEL_FIELDS}}
    return res


def cost(c: Config, boxes: BoxSet, repeats: int = 3) -> dict:
    """Warm wall time of :func:`response` (power into the stem): forward only, with the
    pathwise gradient, with the randomized one (all seven fields; best of ``repeats``)."""
    pts = AdmissiblePoints(c.model, c.points)
    b = trim(c.model, boxes, pts, c.smoothing)
    kw = {"points": pts, "smoothing": c.smoothing}
    variants = {"forward": {"gradient": False}, "pathwise": {},
                "randomized": {"parameter_smoothing": noise(c.model)}}
    best = {}
    for name, extra in variants.items():
        response(c.model, b, "deflector_energy", **extra, **kw)
        best[name] = min(_timed(response, c.model, b, "deflector_energy", **extra, **kw)[1]
                         for _ in range(repeats))
    n = int(np.sum(np.all(np.isfinite(pts(b)), axis=-1)))
    return {"design": c.name, "depth": c.depth, "smoothing": c.smoothing, "boxes": len(b),
            "test_points": n, **{f"{k}_s": v for k, v in best.items()},
            "pathwise_ratio": best["pathwise"] / best["forward"],
            "randomized_ratio": best["randomized"] / best["forward"]}


def _fmt(v: float) -> str:
    return f"{v:.4g}" if np.isfinite(v) else "nan"


def _pm(row: dict, f: str) -> str:
    return f"{_fmt(row['randomized'][f])} ± {_fmt(row['stderr'][f])}"


def tables(res: dict) -> str:
    """The markdown tables of ``table.md``."""
    lines = ["## Impulse rate: both gradients against the momentum identity's derivative", "",
             ("exact: d/d(preload, gravity, mass_ratio) = (mu, 1 + mu, g + F_A/M), 0 for the "
              "rest (per unit ball mass; d/d u0 in 1/s, d/d frequency in m/s); pathwise: "
              "through the map's derivative at each test point; randomized: parameter noise "
              "NOISE, ± one standard error; FD: central differences of the smoothed pipeline at "
              "the relative step shown; residual: the chain's mean impulse rate minus the "
              "identity, relative."), "",
             ("| design | depth | smoothing | boxes | escape/step | residual | field | exact | "
              "pathwise | randomized ± s.e. | FD coarse |"),
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in res["chains"]:
        q = r["quantities"]["deflector_impulse"]
        for f in res["fields"]:
            lines.append(
                f"| {r['design']} | {r['depth']} | {r['smoothing']} | {r['chain_boxes']} | "
                f"{r['escape_per_step']:.3f} | {r['impulse_mean_rel_error']:+.2e} | {f} | "
                f"{_fmt(r['identity_gradient'][f])} | {_fmt(q['pathwise'][f])} | {_pm(q, f)} | "
                f"{_fmt(q.get('fd_coarse', {}).get(f, np.nan))} |")
    for qname, title in (("deflector_energy", "Power into the stem (W/kg)"),
                         ("removed_volume", "Removal rate (m^3/(s kg))")):
        lines += ["", f"## {title}: gradients against differences", "",
                  ("| design | depth | smoothing | mean | field | pathwise | randomized ± s.e. | "
                   "FD coarse | long orbits (95 % CI) |"), "|---|---|---|---|---|---|---|---|---|"]
        for r in res["chains"]:
            q = r["quantities"][qname]
            orb = res.get("orbits", {}).get(r["design"])
            for f in res["fields"]:
                o = orb["fields"].get(f) if orb else None
                ocell = (f"{_fmt(o[qname]['difference'])} ± {_fmt(o[qname]['ci95'])}"
                         if o else "")
                lines.append(
                    f"| {r['design']} | {r['depth']} | {r['smoothing']} | {_fmt(q['mean'])} | "
                    f"{f} | {_fmt(q['pathwise'][f])} | {_pm(q, f)} | "
                    f"{_fmt(q.get('fd_coarse', {}).get(f, np.nan))} | {ocell} |")
    lines += ["", "## Cost: gradients by all seven fields against the forward pass", "",
              ("| design | depth | smoothing | boxes | test points | forward, s | "
               "pathwise, s (ratio) | randomized, s (ratio) |"),
              "|---|---|---|---|---|---|---|---|"]
    for c in res["cost"]:
        lines.append(f"| {c['design']} | {c['depth']} | {c['smoothing']} | {c['boxes']} | "
                     f"{c['test_points']} | {c['forward_s']:.2f} | {c['pathwise_s']:.2f} "
                     f"({c['pathwise_ratio']:.2f}) | {c['randomized_s']:.2f} "
                     f"({c['randomized_ratio']:.2f}) |")
    return "\n".join(lines) + "\n"


def _json(v):
    if isinstance(v, (np.integer,)):
        return int(v)
    if isinstance(v, (np.floating,)):
        return float(v)
    if isinstance(v, np.ndarray):
        return v.tolist()
    raise TypeError(type(v))


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true",
                    help="the mu = 2 design at depth 12 only, no differences, small ensembles")
    ap.add_argument("--out", default="results/drill_response")
    ap.add_argument("--points", type=int, default=8, help="admissible test points per box [8]")
    ap.add_argument("--coarse", type=float, default=1e-2,
                    help="relative step of the pipeline's central differences [1e-2]")
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    bouncing = vj.FreeMassDrill(mass_ratio=2.0)
    seed = vj.FreeMassDrill()
    bgrid = da.drill_grid(BOUNCING_DOMAIN["lower"], BOUNCING_DOMAIN["upper"])
    sgrid = da.drill_grid()
    fields = MODEL_FIELDS
    if args.quick:
        plan = [("bouncing (mu = 2)", bouncing, bgrid, 12, 0.15, ())]
        ens = {"orbits": 32, "impacts": 1000, "discard": 200}
    else:
        fd = ("deflector_impulse", "deflector_energy")
        plan = [("bouncing (mu = 2)", bouncing, bgrid, 12, 0.15, fd),
                ("bouncing (mu = 2)", bouncing, bgrid, 12, 0.3, ()),
                ("bouncing (mu = 2)", bouncing, bgrid, 14, 0.15, ()),
                ("seed (mu = 200)", seed, sgrid, 12, 0.15, ())]
        ens = {"orbits": 128, "impacts": 4000, "discard": 1000}
    res: dict = {"fields": list(fields), "coarse_step": args.coarse,
                 "points_per_box": args.points, "bouncing_domain": BOUNCING_DOMAIN,
                 "x64": bool(jax.config.jax_enable_x64), "chains": [], "cost": [],
                 "coverings": []}
    coverings: dict = {}
    for name, model, grid, depth, s, fdq in plan:
        if (name, depth) not in coverings:
            boxes, t_cov = _timed(covering, model, grid, depth)
            coverings[name, depth] = boxes
            res["coverings"].append({"design": name, "depth": depth,
                                     "main_class_boxes": len(boxes), "seconds": t_cov})
        c = Config(name, model, grid, depth, s, args.points)
        res["chains"].append(run_config(c, coverings[name, depth], fields, args.coarse, fdq))
        print(f"{name} depth {depth} smoothing {s}: done "
              f"({time.perf_counter() - t_start:.0f} s)", flush=True)
    name, model, grid, depth, s, _ = plan[0]
    res["cost"].append(cost(Config(name, model, grid, depth, s, args.points),
                            coverings[name, depth]))
    res["orbits"] = {"bouncing (mu = 2)": orbit_differences(bouncing, fields, **ens)}
    res["seconds"] = time.perf_counter() - t_start
    (out / "results.json").write_text(json.dumps(res, indent=1, default=_json) + "\n")
    (out / "table.md").write_text(tables(res))
    print(tables(res))
    print(out / "results.json")
    print(out / "table.md")
    return res


if __name__ == "__main__":
    main()
