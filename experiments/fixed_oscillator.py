"""The one-degree-of-freedom impact oscillator (plunger at a fixed stand-off): a 2-D covering
of its relative global attractor, the invariant measures on it, and its basins at high
resolution.

Model: ``vibrojax.models.fixed_oscillator.FixedOscillator`` defaults (the seed's example,
u0 = 10 µm, f = 20 kHz, α1 = 0.9, α2 = 0.7, g = 9.81 m/s², with the oscillator held at
d = 100 µm). State (φ, ẏ⁺) just after a ball–plunger contact, on the grid
``default_grid(model)``: φ ∈ [0, 2π) periodic, ẏ⁺ ∈ [−1.05 s*, 1.05 u0Ω) with s* the speed
bound of ``speed_bound`` (the region ẏ⁺ ≥ −s* is absorbing, so the grid holds every
attractor). A step that ends with the ball at rest on the deflector for ever (status STUCK)
maps outside the state space: the ball's rest is the second, absorbing outcome.

What is computed (under ``results/fixed_oscillator/``, ``results.json`` and PNGs):

1. the covering of the relative global attractor at ``--depth`` (cyclic bisection: depth
   2m gives 2^m × 2^m cells), with ``--points`` Monte Carlo test points per box;
2. its Ulam matrix: attractors (the stable period-1 motion, one impact on each side per
   excitation period), the invariant measure of each and its drilling rates
   (E[impulse]/E[flight time], E[energy]/E[flight time]); the transient part (the chaotic
   saddle): escape rate, mean lifetime in map steps and its conditionally invariant
   measure (picture);
3. basins on the full grid at ``--basin-depth``: for every box the probability of ending on
   each attractor, the rest going to the ball's rest on the deflector; checked against
   orbits from uniformly drawn states (fractions with 95 % Wilson intervals);
4. the map's speed: impact maps per second on 2^20 states, float64, on this machine.

Run: ``python experiments/fixed_oscillator.py [--quick] [--depth D] [--basin-depth B]
[--points K] [--standoff D_M]``. ``--quick`` (depth 12, basins at 12, 8 points, 2^16 states
for the timing) takes a few seconds beyond compilation.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import jax
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.colors import LogNorm

import vibrojax as vj
from vibrojax.boxes import BoxSet
from vibrojax.models import fixed_oscillator as fo
from vibrojax.models.free_mass import Status

OUT = Path(__file__).resolve().parents[1] / "results" / "fixed_oscillator"
#: Attractors are the exactly closed classes of the box chain: the domain is absorbing, so the
#: only escape is the ball's rest, which is physics, and the chaotic saddle leaks slowly
#: (~1e-3 per step): any tolerance for sampling leaks would take it for an attractor.
MAX_ESCAPE = 0.0
#: A closed class whose steps last less than this on average is chatter at the tip (a box
#: on r ≈ 0 whose test points re-contact within nanoseconds), not an attractor.
CHATTER_FLIGHT_S = 1e-7
STEPS = 3000  # orbit steps for the outcome fractions and the survival of the transient


def wilson(k: int, n: int, z: float = 1.96) -> list[float]:
    """95 % Wilson score interval of a binomial fraction k/n."""
    if n == 0:
        return [math.nan, math.nan]
    p = k / n
    den = 1 + z * z / n
    mid = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return [mid - half, mid + half]


def uniform_states(model, grid, n: int, seed: int) -> np.ndarray:
    """n states drawn uniformly from the admissible part of the grid (ẏ ≤ u0Ω sin φ)."""
    rng = np.random.default_rng(seed)
    w = float(model.u0) * float(model.omega)
    out = np.zeros((0, 2))
    while len(out) < n:
        z = rng.uniform(grid.lower, grid.upper, (2 * n, 2))
        out = np.concatenate([out, z[z[:, 1] <= w * np.sin(z[:, 0])]])
    return out[:n]


def timing(model, n: int) -> dict:
    """Impact maps per second of ``fixed_oscillator.impact_map`` on n uniform states."""
    z = jax.device_put(uniform_states(model, fo.default_grid(model), n, seed=99))
    zn, info = fo.impact_map(model, z)
    zn.block_until_ready()
    best = math.inf
    for _ in range(3):
        t = time.perf_counter()
        zn, info = fo.impact_map(model, z)
        zn.block_until_ready()
        best = min(best, time.perf_counter() - t)
    return {"states": n, "dtype": str(z.dtype), "best_of_3_s": best, "maps_per_s": n / best,
            "mean_iterations": float(np.mean(np.asarray(info.iterations)))}


def orbit_outcomes(model, z: np.ndarray, atts_pts: list[np.ndarray], steps: int,
                   tol: float, checkpoint: int) -> tuple[np.ndarray, np.ndarray]:
    """Outcomes of orbits from z at step ``checkpoint`` and after ``steps``: the index of the
    attractor whose box centres the orbit is within ``tol`` (in units of the grid's extent)
    of, −1 at rest (STUCK), −2 still transient."""
    grid = fo.default_grid(model)
    scale = np.asarray(grid.upper) - np.asarray(grid.lower)

    def classify(zz, rested):
        out = np.where(rested, -1, -2)
        for a, pts in enumerate(atts_pts):
            d = np.abs(zz[:, None, :] - pts[None, :, :]) / scale
            d[..., 0] = np.minimum(d[..., 0], 1 - d[..., 0])
            out[~rested & (d.max(axis=-1).min(axis=1) <= tol)] = a
        return out

    rested = np.zeros(len(z), bool)
    zz = z.copy()
    at_check = None
    for i in range(steps):
        if i == checkpoint:
            at_check = classify(zz, rested)
        zn, info = fo.impact_map(model, zz)
        rested |= np.asarray(info.status) == Status.STUCK
        zz = np.asarray(zn)
    return at_check, classify(zz, rested)


def survival_rate(n_a: int, n_b: int, steps: int) -> dict:
    """Escape rate per step of the transient from n_a orbits alive at one step and n_b of
    them still alive ``steps`` later: κ = −ln(n_b/n_a)/steps, with the 95 % interval from
    the Wilson interval of the survival fraction."""
    if n_a == 0 or n_b == 0:
        return {"alive_start": n_a, "alive_end": n_b, "steps": steps}
    lo, hi = wilson(n_b, n_a)
    rate = -math.log(n_b / n_a) / steps
    return {"alive_start": n_a, "alive_end": n_b, "steps": steps, "escape_rate_per_step": rate,
            "escape_rate_ci95": [-math.log(hi) / steps, -math.log(lo) / steps],
            "mean_lifetime_steps": 1.0 / rate}


def split_chatter(T, classes: list[np.ndarray]) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """(attractors, chatter classes): closed classes whose mean flight time under their
    invariant measure is below CHATTER_FLIGHT_S are chatter at the tip."""
    atts, chat = [], []
    for a in classes:
        mu = vj.invariant_measure(T, a)
        (chat if T.mean("flight_time", mu) < CHATTER_FLIGHT_S else atts).append(a)
    return atts, chat


def describe(T, a: np.ndarray) -> dict:
    """An attractor's extent and drilling rates under its invariant measure."""
    mu = vj.invariant_measure(T, a)
    c = T.boxes.centers()[a]
    tau = T.mean("flight_time", mu)
    return {"boxes": len(a),
            "phase_range": [float(c[:, 0].min()), float(c[:, 0].max())],
            "ydot_range": [float(c[:, 1].min()), float(c[:, 1].max())],
            "mean_flight_time_s": tau,
            "deflector_hits_per_step": T.mean("deflector_hits", mu),
            "deflector_impulse_rate": T.mean("deflector_impulse", mu) / tau,
            "plunger_impulse_rate": T.mean("plunger_impulse", mu) / tau,
            "energy_rate_W_per_kg": T.mean("deflector_energy", mu) / tau}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--depth", type=int, default=18)
    ap.add_argument("--basin-depth", type=int, default=16)
    ap.add_argument("--points", type=int, default=16)
    ap.add_argument("--standoff", type=float, default=fo.DEFAULT_STANDOFF)
    ap.add_argument("--orbits", type=int, default=4096)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args()
    if args.quick:
        args.depth, args.basin_depth, args.points, args.orbits = 12, 12, 8, 1024
    jax.config.update("jax_enable_x64", True)
    t_all = time.perf_counter()
    model = fo.FixedOscillator(standoff=args.standoff)
    grid = fo.default_grid(model)
    f = fo.box_map(model)
    res: dict = {"model": model.to_dict(), "grid": grid.to_dict(), "depth": args.depth,
                 "basin_depth": args.basin_depth, "points": args.points,
                 "speed_bound_m_s": fo.speed_bound(model)}

    # 1. covering of the relative global attractor
    t = time.perf_counter()
    cover = vj.relative_attractor(f, grid, args.depth, args.points)
    res["covering"] = {"boxes": len(cover), "seconds": time.perf_counter() - t,
                       "area_fraction": len(cover) / 2**args.depth}

    # 2. Ulam matrix on it: attractors and their invariant measures
    t = time.perf_counter()
    T = vj.transition_matrix(f, cover, args.points)
    atts, chatter = split_chatter(T, vj.attractors(T, MAX_ESCAPE))
    res["transfer_seconds"] = time.perf_counter() - t
    res["chatter_classes"] = len(chatter)
    res["attractors"] = [describe(T, a) for a in atts]

    # 3. the full grid: basins, the chaotic saddle (transient) and its escape rate
    t = time.perf_counter()
    full = BoxSet.full(grid, args.basin_depth)
    Tb = vj.transition_matrix(f, full, args.points)
    atts_b, chatter_b = split_chatter(Tb, vj.attractors(Tb, MAX_ESCAPE))
    prob = vj.basins(Tb, atts_b + chatter_b)[:, : len(atts_b)]
    nu = vj.conditionally_invariant_measure(Tb, atts_b + chatter_b)
    res["basins"] = {"boxes": len(full), "attractors": [describe(Tb, a) for a in atts_b],
                     "chatter_classes": len(chatter_b), "seconds": time.perf_counter() - t}
    res["saddle"] = {"ulam_escape_rate_per_step": vj.escape_rate(Tb, atts_b + chatter_b),
                     "ulam_mean_lifetime_steps": vj.mean_lifetime(Tb, atts_b + chatter_b),
                     "mean_flight_time_s": Tb.mean("flight_time", nu),
                     "deflector_impulse_rate": Tb.mean("deflector_impulse", nu)
                     / Tb.mean("flight_time", nu),
                     "energy_rate_W_per_kg": Tb.mean("deflector_energy", nu)
                     / Tb.mean("flight_time", nu)}
    # outcome fractions under the uniform admissible measure: Ulam (the box probabilities at
    # the states' boxes) and orbits from the same states
    z0 = uniform_states(model, grid, args.orbits, seed=1)
    p_att = prob[full.index_of(np.asarray(grid.key(z0, args.basin_depth)))]
    pts = [full.centers()[a] for a in atts_b]
    tol = 2.0 / 2 ** (args.basin_depth // 2)  # two boxes
    out_a, out = orbit_outcomes(model, z0, pts, STEPS, tol, checkpoint=STEPS // 3)
    res["basins"]["fractions"] = []
    for a in range(len(atts_b)):
        k = int((out == a).sum())
        res["basins"]["fractions"].append({
            "attractor": a, "ulam": float(p_att[:, a].mean()), "orbits": k / len(z0),
            "orbits_ci95": wilson(k, len(z0))})
    k_rest, k_alive = int((out == -1).sum()), int((out == -2).sum())
    res["basins"]["rest"] = {"ulam": float(1 - p_att.sum(axis=1).mean()),
                             f"orbits_by_step_{STEPS}": k_rest / len(z0),
                             "orbits_ci95": wilson(k_rest, len(z0)),
                             f"still_transient_at_step_{STEPS}": k_alive / len(z0),
                             "still_transient_ci95": wilson(k_alive, len(z0))}
    # escape rate of the transient from the orbits: survival from step S/3 to step S
    res["saddle"]["orbits"] = survival_rate(int((out_a == -2).sum()), k_alive,
                                            STEPS - STEPS // 3)

    # 4. speed
    res["timing"] = timing(model, 2**16 if args.quick else 2**20)
    res["seconds_total"] = time.perf_counter() - t_all
    args.out.mkdir(parents=True, exist_ok=True)
    figure(model, grid, cover, T, atts, nu, full, prob, args.out / "fixed_oscillator.png")
    (args.out / "results.json").write_text(json.dumps(res, indent=2))
    print(json.dumps(res, indent=2))


def _image(boxes: BoxSet, values: np.ndarray) -> tuple[np.ndarray, tuple]:
    grid = boxes.grid
    idx = grid.unravel(boxes.keys, boxes.depth)
    nc = grid.cells(boxes.depth)
    img = np.full((nc[1], nc[0]), np.nan)
    img[idx[:, 1], idx[:, 0]] = values
    return img, (grid.lower[0], grid.upper[0], grid.lower[1], grid.upper[1])


def figure(model, grid, cover, T, atts, nu, full, prob, path: Path) -> None:
    """Left: the covering of the relative global attractor (grey) with the invariant density
    of its attractors. Middle: the conditionally invariant density of the chaotic saddle (the
    transient) on the full grid. Right: basins, the probability of ending on an attractor
    (the rest of the mass comes to rest on the deflector)."""
    w = float(model.u0) * float(model.omega)
    fig, axs = plt.subplots(1, 3, figsize=(18, 5.2), constrained_layout=True)
    img, ext = _image(cover, np.ones(len(cover)))
    axs[0].imshow(img, origin="lower", extent=ext, aspect="auto", cmap="Greys", vmin=0, vmax=2,
                  interpolation="nearest")
    mu = sum((vj.invariant_measure(T, a) for a in atts), np.zeros(len(cover)))
    if mu.max() > 0:
        _density(axs[0], fig, cover, mu, "magma", "invariant density of the attractors")
    axs[0].set_title(f"relative global attractor, depth {cover.depth}: {len(cover)} boxes",
                     fontsize=9)
    _density(axs[1], fig, full, nu, "viridis", "conditionally invariant density")
    axs[1].set_title(f"chaotic saddle (transient), depth {full.depth}", fontsize=9)
    p = prob.sum(axis=1) if prob.shape[1] else np.zeros(len(full))
    admissible = np.asarray(fo.admissible(model)(full.centers()))
    img, ext = _image(full, np.where(admissible, p, np.nan))
    im = axs[2].imshow(img, origin="lower", extent=ext, aspect="auto", cmap="coolwarm_r", vmin=0,
                       vmax=1, interpolation="nearest")
    fig.colorbar(im, ax=axs[2], label="P(periodic attractor); 1 − P: the ball comes to rest")
    axs[2].set_title(f"basins, depth {full.depth} ({len(full)} boxes), "
                     f"d = {model.standoff * 1e6:.0f} µm", fontsize=9)
    phi = np.linspace(0, 2 * np.pi, 400)
    for ax in axs:
        ax.plot(phi, w * np.sin(phi), "k-", lw=0.6)
        ax.set_xlabel("phase φ of the contact (rad)")
        ax.set_ylabel("ẏ⁺ (m/s)")
        ax.set_xlim(grid.lower[0], grid.upper[0])
        ax.set_ylim(grid.lower[1], grid.upper[1])
    fig.savefig(path, dpi=150)
    plt.close(fig)


def _density(ax, fig, boxes: BoxSet, measure: np.ndarray, cmap: str, label: str) -> None:
    dens = np.where(measure > 0, measure / boxes.box_volume, np.nan)
    pos = dens[np.isfinite(dens)]
    img, ext = _image(boxes, dens)
    im = ax.imshow(img, origin="lower", extent=ext, aspect="auto", cmap=cmap,
                   norm=LogNorm(vmin=max(pos.max() * 1e-5, pos.min()), vmax=pos.max()),
                   interpolation="nearest")
    fig.colorbar(im, ax=ax, label=label)


if __name__ == "__main__":
    main()
