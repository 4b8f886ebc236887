"""Relative global attractor of the seed's example (Sec. 3.3, Figs. 8 and 9), its Ulam
transfer operator, and the split into the transient bouncing and the absorbing hopping.

Model: ``vibrojax.FreeMassDrill()`` defaults (u0 = 10 µm, f = 20 kHz, μ = 200,
α1 = 0.9, α2 = 0.7, F_A/M = 10 m/s², g = 9.81 m/s²).

Domain Q (SI units; state (φ, x, ẋ, ẏ) just after a ball–plunger contact)::

    φ ∈ [0, 2π) periodic,  x ∈ [−1e-5, 1e-2) m,  ẋ ∈ [−1, 1.5) m/s,  ẏ ∈ [−8, 2) m/s

chosen from orbit data (the script recomputes and records them): from the seed's initial
condition and others like it the contact states have x ∈ [7e-6, 7.8e-3] m,
ẋ ∈ [−0.52, 0.69] m/s, ẏ ∈ [−6.5, 1.1] m/s while the ball bounces, and once the ball
lies still the releases of the hopping oscillator have x = u0 cos φ ∈ [−u0, u0],
ẋ = −u0Ω sin φ ≤ u0Ω = 1.257 m/s, ẏ = 0. Q adds 15–30 % margins; the lower x edge is
the physical bound x ≥ u0 cos φ ≥ −u0 (ball above the deflector).

Depth: cyclic bisection, so depth d has 2^d cells in Q, ``2^ceil((d-i)/4)`` along
coordinate i; the default 18 gives 32 × 32 × 16 × 16 cells. The covering is a fat set in
4-D, so each two more levels cost several times more. Test points are drawn from the
admissible part of each box (ball above the deflector, ẏ ≤ ẋ + u0Ω sin φ).

What the resolution does and does not resolve (the numbers of a run are in its
``results.json``; the README quotes one):

- the mean impulse rate under the Ulam invariant measure differs from the identity by
  the Ulam momentum residual, to rounding;
- the 4-D box chain cannot separate the hopping curve (1-D) from the bouncing: the
  boxes around it hold states whose ball is still bouncing when the plunger returns
  (``hopping_boxes_in_main_class`` counts them), so the absorbing regime is analysed on
  its own, as a map of the release phase;
- the other closed classes are chatter boxes (steps of ~0.1 µs, a few admissible test
  points each), reported and set aside;
- the box chain's transient loses its mass mostly through the edge of Q after numerical
  diffusion, not through the squeeze sequences by which orbits land (confined to
  x − u0 cos φ ≲ µm, far below a box): compare its landing rate per step with the
  orbits'.

What is computed (all saved under ``results/attractor/``):

1. orbit data (ranges, and the lifetime of the bouncing before the ball comes to rest
   for good, from a few orbits of the seed's kind);
2. the covering of the relative attractor (Eqs. 37–38), and Figs. 8 and 9;
3. the Ulam matrix of the map on it, with per box the impulse, flight time and energy
   of the step: attractors (closed classes, ``max_escape`` = 1 %), the invariant measure
   of the main class and its density in the projections of Figs. 8–9, and the mean
   deflector impulse rate ``E[impulse] / E[flight time]``, which for an invariant
   measure must equal ``(1 + μ) g + μ F_A/M = 3971.81 m/s²`` (physics.md);
4. the Ulam matrix of the transient dynamics (a plastic landing counts as an escape):
   escape rate, mean lifetime, the conditionally invariant measure of the chaotic
   saddle and the drilling rates during the transient;
5. the absorbing regime (ball at rest, the oscillator hopping on it) as a map of the
   release phase, at high resolution: its invariant measure and drilling rates.

Run: ``python experiments/attractor.py [--depth D] [--points K]``.
"""

from __future__ import annotations

import argparse
import json
import math
import time
import warnings
from pathlib import Path

import jax
import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np

import vibrojax as vj
from vibrojax import drill_analysis as da
from vibrojax import plot as vplot
from vibrojax.boxes import BoxGrid, BoxSet, MonteCarlo
from vibrojax.io import checkpointed_attractor, save_boxes, save_transfer
from vibrojax.transfer import perron

DEFAULT_DEPTH = 18
#: A closed class whose steps last less than this on average is a chatter artefact: the
#: map resolves chatter (plunger re-impacts microseconds apart) one impact per step, so a
#: box of chattering states keeps its few sampled points for ~100 steps (see README).
CHATTER_FLIGHT = 1e-5
#: Orbit states before this step are the transient into A_Q (left out of the checks).
TRANSIENT = 100


def _lifetime_ci(steps: float, events: int, level: float = 0.95) -> list[float]:
    """Confidence interval of an exponential mean lifetime from ``events`` observed ends
    in ``steps`` steps of exposure (right-censored orbits included): the exact
    chi-square interval [2 S / chi2(1 - a/2; 2k), 2 S / chi2(a/2; 2k + 2)]."""
    from scipy.stats import chi2

    a = 1.0 - level
    lo = 2 * steps / chi2.ppf(1 - a / 2, 2 * events) if events else 0.0
    hi = 2 * steps / chi2.ppf(a / 2, 2 * events + 2)
    return [float(lo), float(hi)]


def _orbits(model, n_orbits: int, t_end: float, rng: np.random.Generator) -> dict:
    """Lifetime of the bouncing before the first plastic landing, from the seed's
    initial condition and ``n_orbits - 1`` like it (x0 in [0.5, 2] mm, ẏ0 = −1 mm/s,
    ẋ0 = 0, start phase in [0, π] so that the state is valid)."""
    z0s = [[0.0, 1e-3, 0.0, -1e-3]] + [
        [rng.uniform(0.0, math.pi), rng.uniform(0.5e-3, 2e-3), 0.0, -1e-3]
        for _ in range(n_orbits - 1)
    ]
    steps, times, imp, flight, energy, landed, states = [], [], 0.0, 0.0, 0.0, 0, []
    for z0 in z0s:
        o = vj.simulate(model, z0, t_end=t_end)
        st = o.status
        hit = np.flatnonzero(np.isin(st, [int(vj.Status.LANDED), int(vj.Status.STUCK)]))
        cut = hit[0] if hit.size else len(st)  # bouncing legs before the landing leg
        steps.append(int(cut + 1) if hit.size else math.inf)
        times.append(float(o.times[cut + 1] - o.times[0]) if hit.size else math.inf)
        imp += float(np.sum(o.info.deflector_impulse[: cut + 1]))
        energy += float(np.sum(o.info.deflector_energy[: cut + 1]))
        flight += float(np.sum(o.info.flight_time[: cut + 1]))
        landed += int(hit.size > 0)
        states.append(o.states[TRANSIENT:])
    legs = sum(s for s in steps if math.isfinite(s)) + sum(
        len(s) + TRANSIENT - 1 for s, n in zip(states, steps, strict=True)
        if not math.isfinite(n))
    return {
        "initial_states": z0s,
        "t_end_s": t_end,
        "steps_to_landing": steps,
        "time_to_landing_s": times,
        "landed": landed,
        "landing_probability_per_step": landed / legs,
        "mean_lifetime_steps": legs / max(landed, 1),
        # exponential lifetimes, `landed` events in `legs` steps: exact chi-square interval
        "mean_lifetime_steps_ci95": _lifetime_ci(legs, landed),
        "mean_lifetime_s": flight / max(landed, 1),
        "mean_flight_time_s": flight / legs,
        "impulse_rate_bouncing": imp / flight,
        "energy_rate_bouncing": energy / flight,
        "note": "rates over the bouncing legs include the landing leg; they carry the "
                "boundary term of physics.md's finite-orbit identity",
        "_states": np.concatenate(states),
    }


def _classes(T, atts, mu_fn) -> list[dict]:
    Q = T.substochastic
    rows = []
    for a in atts:
        lam = perron(Q[a][:, a])[0] if len(a) > 1 else float(Q[a[0], a[0]])
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            mu = mu_fn(a)
        ft = T.mean("flight_time", mu)
        rows.append({"boxes": len(a), "leak_per_step": float(1.0 - lam),
                     "mean_flight_time_s": ft, "chatter_artefact": bool(ft < CHATTER_FLIGHT),
                     "test_points": int(T.observed[a].sum())})
    return rows


def _hop_boxes(model, boxes: BoxSet) -> np.ndarray:
    """Indices of the boxes that contain release states (the absorbing curve)."""
    phi = np.linspace(0.0, 2 * np.pi, 200_001)
    rs = np.asarray(da.release_states(model, jnp.asarray(phi)))
    idx = boxes.index_of(np.asarray(boxes.grid.key(jnp.asarray(rs), boxes.depth)))
    return np.unique(idx[idx >= 0])


def _release_regime(model, depth: int, k: int, progress: bool) -> tuple[dict, object]:
    """The hopping regime as a map of the release phase: Ulam matrix on all boxes of the
    circle (those outside the release arc have no admissible point and are dead ends),
    its closed class and invariant measure."""
    grid = BoxGrid([0.0], [2 * np.pi], periodic=[True])
    f = da.release_map(model)
    pts = MonteCarlo(k)
    boxes = BoxSet.full(grid, depth)
    T = vj.transition_matrix(f, boxes, pts, progress=progress)
    atts = vj.attractors(T)
    main = max(atts, key=len) if atts else np.arange(len(T))
    mu = vj.invariant_measure(T, main)
    rates = da.drilling_rates(T, mu)
    ident = da.impulse_identity(model)
    # P = ydot + mu xdot = -mu u0 Omega sin(phi) on release states: its oscillation over a
    # box of half-width r is at most 2 mu u0 Omega r, which bounds the Ulam residual
    mu_ = float(model.mass_ratio)
    bound = 2.0 * mu_ * float(model.u0) * float(model.omega) * float(boxes.radius[0]) \
        / rates["mean_flight_time_s"]
    phi = boxes.centers()[:, 0]
    out = {
        "depth": depth, "points_per_box": k, "boxes": len(boxes),
        "support_boxes": int((mu > 0).sum()),
        "largest_box_mass": float(mu.max()),
        "largest_box_phase_rad": float(phi[np.argmax(mu)]),
        "stack_release_phase_rad": float(2 * np.pi - np.arccos(
            (model.gravity + model.preload) / (model.u0 * model.omega**2))),
        "attractors": [len(a) for a in atts],
        "leak_per_step": float(T.escape @ mu),
        **rates,
        "impulse_identity": ident,
        "impulse_rate_relative_error": rates["impulse_rate"] / ident - 1.0,
        "residual_bound": bound,
        "mean_hop_height_m": float(np.sum(mu * (model.u0 * model.omega * np.sin(phi)) ** 2)
                                   / (2 * (model.gravity + model.preload))),
    }
    return out, (boxes, T, mu)


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--depth", type=int, default=DEFAULT_DEPTH,
                    help=f"subdivision depth of the covering [{DEFAULT_DEPTH}]")
    ap.add_argument("--points", type=int, default=32, help="Monte Carlo test points per box [32]")
    ap.add_argument("--out", default="results/attractor", help="output folder")
    ap.add_argument("--orbits", type=int, default=8, help="orbits for the lifetime check [8]")
    ap.add_argument("--orbit-time", type=float, default=6.0, help="length of each orbit (s) [6]")
    ap.add_argument("--release-depth", type=int, default=12,
                    help="depth of the phase-circle covering of the hopping regime [12]")
    ap.add_argument("--max-escape", type=float, default=0.01,
                    help="attractors: accept closed classes leaking at most this per step")
    ap.add_argument("--chunk", type=int, default=2**18, help="test points per device call")
    ap.add_argument("--no-progress", action="store_true")
    args = ap.parse_args(argv)
    if args.depth < 4 or args.points < 1:
        ap.error("need --depth >= 4 and --points >= 1")
    progress = not args.no_progress
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    model = vj.FreeMassDrill()
    grid = da.drill_grid()
    pts = MonteCarlo(args.points)
    ident = da.impulse_identity(model)
    timings: dict[str, float] = {}
    res: dict = {"model": model.to_dict(), "impulse_identity": ident,
                 "x64": bool(jax.config.jax_enable_x64)}

    # 1. orbit data
    t0 = time.perf_counter()
    ranges = da.orbit_ranges(model, t_end=5.0)
    orb = _orbits(model, args.orbits, args.orbit_time, np.random.default_rng(1))
    S = orb.pop("_states")
    inside = np.all((S[:, 1:] >= grid.lower[1:]) & (S[:, 1:] < grid.upper[1:]), axis=1)
    timings["orbits"] = time.perf_counter() - t0
    res["domain"] = {
        **grid.to_dict(), "coordinates": list(da.COORDINATES), "units": ["rad", "m", "m/s", "m/s"],
        "why": "ranges of x, xdot, ydot at the contact states of orbits from the seed's "
               "initial condition (bouncing and hopping), widened by 15-30 %; x >= -u0 is "
               "the physical bound (ball above the deflector)",
        "orbit_ranges_seed_ic": ranges,
        "orbit_states_inside_Q": f"{int(inside.sum())} of {len(S)} (after {TRANSIENT} steps)",
    }
    res["orbits"] = orb

    # 2. covering
    t0 = time.perf_counter()
    f = da.box_map(model)
    boxes = checkpointed_attractor(out / ".covering_checkpoint", f, grid, args.depth, pts,
                                   progress=progress, chunk=args.chunk)
    timings["covering"] = time.perf_counter() - t0
    meta = {"model": model.to_dict(), "domain_why": res["domain"]["why"],
            "algorithm": "relative_attractor", "coordinates": list(da.COORDINATES)}
    save_boxes(out / "covering", boxes, meta, points=pts)
    w = boxes.grid.width(boxes.depth)
    res["covering"] = {"depth": boxes.depth, "boxes": len(boxes), "points_per_box": args.points,
                       "cells_per_coordinate": boxes.grid.cells(boxes.depth).tolist(),
                       "box_widths": w.tolist(),
                       "fraction_of_Q": len(boxes) / 2.0**boxes.depth,
                       "seconds": timings["covering"]}
    orbit_in = boxes.contains(S[inside])
    res["covering"]["orbit_states_covered"] = f"{int(orbit_in.sum())} of {int(inside.sum())}"

    # 3. Ulam matrix of the map
    t0 = time.perf_counter()
    T = vj.transition_matrix(f, boxes, pts, progress=progress, chunk=args.chunk)
    timings["matrix"] = time.perf_counter() - t0
    save_transfer(out / "transfer", T, meta)
    atts = vj.attractors(T, max_escape=args.max_escape)
    rows = _classes(T, atts, lambda a: vj.invariant_measure(T, a))
    real = [a for a, r in zip(atts, rows, strict=True) if not r["chatter_artefact"]]
    main_cls = max(real, key=len)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        mu = vj.invariant_measure(T, main_cls)
    rates = da.drilling_rates(T, mu)
    hop = _hop_boxes(model, boxes)
    res["transfer"] = {
        "transitions": int(T.counts.nnz), "test_points": int(T.n_points.sum()),
        "admissible_fraction": float(T.n_points.sum() / (args.points * len(T))),
        "mean_escape_per_box": float(T.escape.mean()), "seconds": timings["matrix"],
        "points_per_s": float(T.n_points.sum() / timings["matrix"]),
    }
    res["attractors"] = {
        "max_escape": args.max_escape, "count": len(atts),
        "chatter_artefacts": int(sum(r["chatter_artefact"] for r in rows)),
        "classes": sorted(rows, key=lambda r: -r["boxes"])[:10],
        "main_class_boxes": len(main_cls),
        "main_class_share_of_covering": len(main_cls) / len(boxes),
        "hopping_boxes": int(hop.size),
        "hopping_boxes_in_main_class": int(np.isin(hop, main_cls).sum()),
    }
    res["invariant_measure"] = {
        **rates, "leak_per_step": float(T.escape @ mu),
        "mass_on_hopping_boxes": float(mu[hop].sum()),
        "impulse_rate_relative_error": rates["impulse_rate"] / ident - 1.0,
        "identity_check": "impulse_rate - impulse_identity = momentum_residual to rounding",
        "identity_check_error": rates["impulse_rate"] - ident - rates["momentum_residual"],
    }

    # 4. transient dynamics: landing is an escape
    t0 = time.perf_counter()
    fs = da.box_map(model, absorb_landing=True)
    Ts = vj.transition_matrix(fs, boxes, pts, progress=progress, chunk=args.chunk)
    timings["transient_matrix"] = time.perf_counter() - t0
    save_transfer(out / "transfer_transient", Ts, {**meta, "absorb_landing": True})
    closed = vj.attractors(Ts, 0.0)  # landing is an escape: exactly closed classes
    srows = _classes(Ts, closed, lambda a: vj.invariant_measure(Ts, a))
    kappa = vj.escape_rate(Ts, closed)
    life = vj.mean_lifetime(Ts, closed)
    nu = vj.conditionally_invariant_measure(Ts, closed)
    srates = da.drilling_rates(T, nu)  # T's observables: Ts drops the landing steps
    lam = math.exp(-kappa)
    land = srates["landing_probability_per_step"]
    leave_q = float(T.escape @ nu)
    res["transient"] = {
        "closed_classes_excluded": len(closed),
        "closed_classes_all_chatter": bool(all(r["chatter_artefact"] for r in srows)),
        "escape_rate_per_step": kappa, "mean_lifetime_steps": life,
        "survival_per_step": lam,
        "escape_rate_per_s": kappa / srates["mean_flight_time_s"],
        "mean_lifetime_s": life * srates["mean_flight_time_s"],
        "escape_by_landing_per_step": land,
        "escape_out_of_Q_or_unresolved_per_step": leave_q,
        "note": "escape = landing + leaving Q (or unresolved lanes); the orbits' landing "
                "probability per step is in orbits.landing_probability_per_step",
        **{f"cim_{k}": v for k, v in srates.items()},
        "mass_on_hopping_boxes": float(nu[hop].sum()),
    }

    # 5. absorbing regime
    t0 = time.perf_counter()
    res["hopping"], (rboxes, _, rmu) = _release_regime(model, args.release_depth, 64, progress)
    timings["hopping"] = time.perf_counter() - t0

    # figures
    t0 = time.perf_counter()
    head = f"depth {boxes.depth}, {len(boxes)} boxes, {args.points} test points/box"
    figs = vplot.drill_covering_figures(boxes, model, out / "covering", title=head)
    figs += vplot.drill_covering_figures(
        boxes, model, out / "invariant_density", weights=mu, what="invariant measure",
        title=f"{head}; main class, {len(main_cls)} boxes")
    figs.append(vplot.fig8(boxes, model, out / "transient_density_fig8.png", weights=nu,
                           title=f"transient: conditionally invariant measure, projection on "
                                 f"ẏ–ẋ\n{head}; lifetime {life:.0f} steps",
                           colorbar_label="density: mass per unit area, 1/(m/s)²"))
    figs.append(_hopping_figure(model, rboxes, rmu, res["hopping"], out / "hopping_measure.png"))
    timings["figures"] = time.perf_counter() - t0
    np.savez(out / "measures.npz", keys=boxes.keys, invariant=mu, conditionally_invariant=nu,
             main_class=main_cls, hopping_boxes=hop, release_keys=rboxes.keys, release_measure=rmu)
    res["timings_s"] = timings
    res["files"] = [str(p) for p in figs] + [
        str(out / n) for n in ("covering.npz", "covering.json", "transfer.npz", "transfer.json",
                               "transfer_transient.npz", "transfer_transient.json",
                               "measures.npz", "results.json")]
    (out / "results.json").write_text(json.dumps(res, indent=2, default=_json) + "\n")
    _report(res)
    for p in res["files"]:
        print(p)
    return res


def _json(v):
    if isinstance(v, (np.integer,)):
        return int(v)
    if isinstance(v, (np.floating,)):
        return float(v)
    if isinstance(v, np.ndarray):
        return v.tolist()
    raise TypeError(type(v))


def _hopping_figure(model, boxes, mu, info, path: Path) -> Path:
    """Invariant density of the release phase (log scale; phases as φ − 2π past π, so the
    support [3π/2, 2π) ∪ [0, π/2) is one interval)."""
    phi = boxes.centers()[:, 0]
    shifted = np.where(phi > np.pi, phi - 2 * np.pi, phi)
    dens = mu / boxes.box_volume
    order = np.argsort(shifted)
    fig, ax = plt.subplots(figsize=(7.0, 4.4))
    ax.step(shifted[order], np.where(dens[order] > 0, dens[order], np.nan), where="mid",
            color="tab:blue", lw=0.9)
    ax.set_yscale("log")
    ax.set_xlabel("release phase φ − 2π (rad)")
    ax.set_ylabel("invariant density (1/rad)", color="tab:blue")
    support = shifted[mu > 0]
    ax.set_xlim(support.min() - 0.05, support.max() + 0.05)
    phr = info["stack_release_phase_rad"] - 2 * np.pi
    ax.axvline(phr, color="tab:red", lw=0.8, ls="--")
    ax.annotate(f"stack release phase: {info['largest_box_mass']:.1%} of the mass in one box",
                xy=(phr, dens.max()), xytext=(phr + 0.15, dens.max() / 3), fontsize=8,
                arrowprops={"arrowstyle": "->", "lw": 0.6})
    ax.set_title(f"absorbing regime (ball at rest, oscillator hopping): release phases\n"
                 f"depth {info['depth']}, {info['boxes']} boxes, {info['points_per_box']} test "
                 f"points/box; impulse rate {info['impulse_rate']:.2f} m/s² (identity "
                 f"{info['impulse_identity']:.2f})", fontsize=9)
    ax2 = ax.twinx()
    grid_phi = np.linspace(support.min() - 0.05, support.max() + 0.05, 400)
    ax2.plot(grid_phi, -model.u0 * model.omega * np.sin(grid_phi), "k:", lw=0.8)
    ax2.set_ylabel("release speed ẋ = −u0Ω sin φ (m/s), dotted")
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return path


def _report(res: dict) -> None:
    c, im, tr, hp = res["covering"], res["invariant_measure"], res["transient"], res["hopping"]
    print(f"covering: depth {c['depth']}, {c['boxes']} boxes ({c['fraction_of_Q']:.3f} of Q), "
          f"orbit states covered {c['orbit_states_covered']}")
    a = res["attractors"]
    print(f"attractors (max_escape {a['max_escape']}): {a['count']} closed classes, "
          f"{a['chatter_artefacts']} chatter artefacts; main class {a['main_class_boxes']} boxes")
    print(f"invariant measure: impulse rate {im['impulse_rate']:.1f} m/s^2 vs identity "
          f"{res['impulse_identity']:.1f} ({100 * im['impulse_rate_relative_error']:+.2f} %; "
          f"Ulam momentum residual {im['momentum_residual']:+.1f}); energy rate "
          f"{im['energy_rate']:.0f} W/kg")
    print(f"transient: escape rate {tr['escape_rate_per_step']:.3g}/step "
          f"({tr['escape_rate_per_s']:.3g}/s), mean lifetime {tr['mean_lifetime_steps']:.0f} "
          f"steps = {tr['mean_lifetime_s']:.3g} s; by landing {tr['escape_by_landing_per_step']:.2g}"
          f"/step; orbits ({len(res['orbits']['steps_to_landing'])}): lifetime "
          f"{res['orbits']['mean_lifetime_steps']:.0f} steps [95 % CI "
          f"{res['orbits']['mean_lifetime_steps_ci95'][0]:.0f}-"
          f"{res['orbits']['mean_lifetime_steps_ci95'][1]:.0f}] = "
          f"{res['orbits']['mean_lifetime_s']:.3g} s")
    print(f"hopping: impulse rate {hp['impulse_rate']:.2f} vs {hp['impulse_identity']:.2f} "
          f"({100 * hp['impulse_rate_relative_error']:+.3f} %, bound "
          f"{100 * hp['residual_bound'] / hp['impulse_identity']:.3f} %), energy rate "
          f"{hp['energy_rate']:.1f} W/kg")


if __name__ == "__main__":
    main()
