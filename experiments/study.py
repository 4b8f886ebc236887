"""One-parameter design studies of the free-mass drill (shared by the mass, frequency and
preload studies): bifurcation diagram, regimes, drilling performance per regime, and the
box-covering view at a few parameter values.

For a parameter p and its values:

1. **Bifurcation diagram** over ``--values`` values (default 1000) as one batched
   computation: ``--ics`` initial states of the seed's kind per value, ``--discard``
   impacts dropped, the next 48 plunger-impact phases plotted, each orbit's tail
   classified (`vibrojax.sweep.classify_orbits`: periodic k, chaotic, hopping after
   the ball came to rest, stalled, stuck).
2. **Drilling performance** at ``--perf-values`` values: ``--perf-ics`` orbits per value,
   ``--perf-discard`` impacts dropped, ``--perf-impacts`` averaged
   (`vibrojax.time_averages`); each orbit's regime from its next 48 impacts. Per value:
   the fraction of random starts in each regime (with 95 % binomial intervals) and the
   energy rate into the stem (W/kg), removal rate and effective blow speed
   energy/impulse pooled over the orbits of each regime (95 % intervals over orbits),
   and the momentum identity check (max relative error of the impulse rate).
3. **Box coverings** at ``--coverings`` values (`vibrojax.sweep.covering_study`): per
   attractor its basin fraction, invariant-measure drilling rates and the Ulam momentum
   residual, attractors matched along the values into branches.

Writes ``<name>_bifurcation.png``, ``<name>_performance.png`` and ``<name>.json`` under
``--out``.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

import vibrojax as vj
from vibrojax import sweep

REGIME_COLORS = {
    sweep.Regime.PERIODIC: "tab:blue", sweep.Regime.CHAOTIC: "tab:red",
    sweep.Regime.HOPPING: "tab:green", sweep.Regime.STUCK: "k",
    sweep.Regime.FAILED: "tab:gray", sweep.Regime.STALLED: "tab:orange",
}

DEFAULTS = {  # full run / --quick
    "values": (1000, 120), "ics": (8, 4), "discard": (2000, 400),
    "perf_values": (40, 8), "perf_ics": (96, 24), "perf_discard": (2000, 300),
    "perf_impacts": (4000, 600), "coverings": (3, 2), "depth": (12, 10),
}


def parser(description: str) -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=description)
    ap.add_argument("--quick", action="store_true", help="small sizes (about a minute)")
    ap.add_argument("--out", default=None, help="output folder")
    for k, (full, _) in DEFAULTS.items():
        ap.add_argument("--" + k.replace("_", "-"), type=int, default=None,
                        help=f"[{full}; --quick: {DEFAULTS[k][1]}]")
    ap.add_argument("--seed", type=int, default=0)
    return ap


def _sizes(args) -> dict[str, int]:
    i = 1 if args.quick else 0
    return {k: (getattr(args, k) if getattr(args, k) is not None else v[i])
            for k, v in DEFAULTS.items()}


def _binomial_ci(k: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """95 % Wilson interval of a proportion k/n."""
    z = 1.96
    p = k / n
    den = 1 + z * z / n
    c = (p + z * z / (2 * n)) / den
    h = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return c - h, c + h


def _pooled(q: np.ndarray, T: np.ndarray) -> tuple[float, float]:
    """Ratio of sums Σq/ΣT over orbits and its 95 % delta-method half-width."""
    n = len(q)
    if n == 0 or T.sum() <= 0:
        return math.nan, math.nan
    R = q.sum() / T.sum()
    if n < 2:
        return float(R), math.nan
    var = ((q - R * T) ** 2).sum() / (n - 1) * n / T.sum() ** 2
    return float(R), float(1.96 * math.sqrt(var))


def performance(model, values, param, n_starts, discard, impacts, seed=0,
                removal=None) -> dict:
    """Time averages per design (values of ``param``), split by each orbit's regime."""
    m, _ = sweep.designs(model, **{param: values})
    z0 = sweep.initial_states(m, n_starts, seed=seed)  # per design if they depend on it
    z0 = z0[:, None, :] if z0.ndim == 2 else z0  # (n, 1 or D, 4)
    a = vj.time_averages(m, z0, impacts, discard=discard, removal=removal)
    tail = vj.measures.step_samples(m, a.final, 48)
    reg = sweep.classify_orbits(m, tail, max_period=16)
    E, T, I = (np.asarray(x, np.float64) for x in (a.energy, a.time, a.impulse))
    V = np.asarray(a.removed, np.float64)
    ident = np.asarray(a.identity)[0]
    n = z0.shape[0]
    rows = []
    for j, v in enumerate(values):
        ok = T[:, j] > 0
        row = {"value": float(v), "identity": float(ident[j]),
               "impulse_rate_max_rel_error": float(np.max(np.abs(
                   I[ok, j] / T[ok, j] / ident[j] - 1))) if ok.any() else math.nan,
               "impulse_rate_pooled_rel_error": float(I[ok, j].sum() / T[ok, j].sum()
                                                      / ident[j] - 1) if ok.any() else math.nan,
               "failed_steps": int(np.asarray(a.failed)[:, j].sum()),
               "regimes": {}}
        allE = _pooled(E[ok, j], T[ok, j])
        row["energy_rate"] = allE
        row["removal_rate"] = _pooled(V[ok, j], T[ok, j])
        for r in sweep.Regime:
            sel = (reg.regime[:, j] == r) & ok
            k = int((reg.regime[:, j] == r).sum())
            if k == 0:
                continue
            lo, hi = _binomial_ci(np.asarray(k), n)
            per = reg.period[:, j][sel]
            row["regimes"][r.name.lower()] = {
                "fraction": k / n, "fraction_ci": [float(lo), float(hi)],
                "energy_rate": _pooled(E[sel, j], T[sel, j]),
                "removal_rate": _pooled(V[sel, j], T[sel, j]),
                "blow_speed": float(2 * E[sel, j].sum() / max(I[sel, j].sum(), 1e-300)),
                "periods": sorted({int(p) for p in per if p > 0}),
            }
        rows.append(row)
    return {"rows": rows, "orbits_per_value": n, "discard": discard, "impacts": impacts}


def plot_bifurcation(b: sweep.Bifurcation, param: str, label: str, path: Path, log: bool):
    v = b.values[param]
    phase = b.samples.states[..., 0]
    E, D, K = phase.shape
    reg = b.regimes.regime
    fig, (ax, ax2) = plt.subplots(2, 1, figsize=(10, 7), sharex=True,
                                  gridspec_kw={"height_ratios": [3, 1]})
    for r, col in REGIME_COLORS.items():
        sel = reg == r
        if not sel.any():
            continue
        xs = np.broadcast_to(v[None, :, None], (E, D, K))[sel]
        ax.plot(xs.ravel(), phase[sel].ravel(), ".", ms=1.0, mew=0, color=col, alpha=0.5)
        ax.plot([], [], "o", color=col, label=r.name.lower())
    ax.set_ylabel("phase φ of plunger impacts (rad)")
    ax.set_ylim(0, 2 * np.pi)
    ax.legend(loc="upper right", fontsize=8, markerscale=0.6)
    ax.set_title(f"bifurcation diagram over {D} values of {label}: {E} random starts each, "
                 f"{K} impacts after the transient")
    fr = sweep.regime_fractions(b.regimes)
    bottom = np.zeros(D)
    for r, col in REGIME_COLORS.items():
        f = fr[r.name.lower()]
        if f.any():
            ax2.fill_between(v, bottom, bottom + f, color=col, step="mid", lw=0)
            bottom = bottom + f
    ax2.set_ylabel("fraction of starts")
    ax2.set_xlabel(label)
    if log:
        ax2.set_xscale("log")
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


def plot_performance(perf: dict, cov: list, param: str, label: str, path: Path, log: bool):
    rows = perf["rows"]
    v = np.array([r["value"] for r in rows])
    fig, axs = plt.subplots(4, 1, figsize=(9, 12), sharex=True)
    ax = axs[0]
    for r, col in REGIME_COLORS.items():
        name = r.name.lower()
        pts = [(row["value"], *row["regimes"][name]["energy_rate"]) for row in rows
               if name in row["regimes"] and np.isfinite(row["regimes"][name]["energy_rate"][0])]
        if pts:
            x, y, e = np.array(pts).T
            ax.errorbar(x, y, yerr=np.nan_to_num(e), fmt="o-", ms=3, color=col, label=name,
                        capsize=2, lw=1)
    y, e = np.array([r["energy_rate"] for r in rows]).T
    ax.errorbar(v, y, yerr=np.nan_to_num(e), fmt="k--", lw=1, label="all starts (pooled)")
    for c in cov:
        for att in c["attractors"]:
            ax.plot(c["model"][param], att["energy_rate"], "kx", ms=8)
    ax.plot([], [], "kx", label="box-covering attractors (invariant measure)")
    ax.set_ylabel("power into the stem\n(W per kg of ball)")
    ax.set_yscale("log")
    ax.legend(fontsize=7)
    ax.set_title(f"drilling performance against {label} ({perf['orbits_per_value']} orbits "
                 f"per value, {perf['impacts']} impacts after {perf['discard']})")
    ax = axs[1]
    ident = np.array([r["identity"] for r in rows])
    for r, col in REGIME_COLORS.items():
        name = r.name.lower()
        pts = [(row["value"], row["regimes"][name]["energy_rate"][0] / row["identity"])
               for row in rows if name in row["regimes"]]
        if pts:
            x, yy = np.array(pts).T
            ax.plot(x, yy, "o-", ms=3, color=col, lw=1)
    ax.plot(v, y / ident, "k--", lw=1)
    ax.set_ylabel("power / pressing force (m/s)\n= P / ((m+M)g + F_A)")
    ax = axs[2]
    for r, col in REGIME_COLORS.items():
        name = r.name.lower()
        f = np.array([row["regimes"].get(name, {"fraction": 0.0})["fraction"] for row in rows])
        if f.any():
            lo = np.array([row["regimes"].get(name, {"fraction_ci": [0, 0]})["fraction_ci"][0]
                           for row in rows])
            hi = np.array([row["regimes"].get(name, {"fraction_ci": [0, 0]})["fraction_ci"][1]
                           for row in rows])
            ax.plot(v, f, "o-", ms=3, color=col, label=name)
            ax.fill_between(v, lo, hi, color=col, alpha=0.15)
    ax.set_ylabel("fraction of random starts\n(basin fraction)")
    ax.legend(fontsize=7)
    ax = axs[3]
    y, e = np.array([r["removal_rate"] for r in rows]).T
    ax.errorbar(v, y * 1e9, yerr=np.nan_to_num(e) * 1e9, fmt="o-", ms=3, color="tab:purple")
    ax.set_ylabel("removal rate (mm³/s per kg of ball)")
    ax.set_xlabel(label)
    if log:
        ax.set_xscale("log")
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


def run(name: str, param: str, label: str, values_fn, args, log: bool = False) -> dict:
    """The whole study; ``values_fn(n)`` gives n parameter values."""
    s = _sizes(args)
    out = Path(args.out or f"results/{name}")
    out.mkdir(parents=True, exist_ok=True)
    base = vj.FreeMassDrill()
    res: dict = {"parameter": param, "base_model": base.to_dict(), "sizes": s,
                 "x64": bool(jax.config.jax_enable_x64), "timings_s": {}}

    t0 = time.perf_counter()
    vals = values_fn(s["values"])
    m, _ = sweep.designs(base, **{param: vals})
    z0 = sweep.initial_states(m, s["ics"], seed=args.seed)  # per design (they depend on f)
    b = sweep.bifurcation(m, z0, n_keep=48, discard=s["discard"])
    dt = time.perf_counter() - t0
    res["timings_s"]["bifurcation"] = dt
    res["bifurcation"] = {
        "values": s["values"], "ics": s["ics"], "discard": s["discard"], "kept": 48,
        "maps_per_second": s["values"] * s["ics"] * (s["discard"] + 48) / dt,
        "regime_fractions": {k: np.asarray(v).tolist() for k, v in
                             sweep.regime_fractions(b.regimes).items()},
        "parameter_values": np.asarray(vals).tolist(),
    }
    plot_bifurcation(b, param, label, out / f"{name}_bifurcation.png", log)
    print(f"[{name}] bifurcation: {s['values']} values x {s['ics']} starts in {dt:.1f} s")

    t0 = time.perf_counter()
    pv = values_fn(s["perf_values"])
    perf = performance(base, pv, param, s["perf_ics"], s["perf_discard"], s["perf_impacts"],
                       seed=args.seed + 1)
    res["timings_s"]["performance"] = time.perf_counter() - t0
    res["performance"] = perf
    worst = max(abs(r["impulse_rate_pooled_rel_error"]) for r in perf["rows"]
                if np.isfinite(r["impulse_rate_pooled_rel_error"]))
    res["identity_check"] = {"max_pooled_rel_error": worst}
    print(f"[{name}] performance: {s['perf_values']} values x {s['perf_ics']} orbits in "
          f"{res['timings_s']['performance']:.1f} s; impulse rate vs identity: max pooled "
          f"relative error {worst:.2e}")

    t0 = time.perf_counter()
    cv = values_fn(s["coverings"]) if s["coverings"] else []
    cov = sweep.covering_study([vj.FreeMassDrill(**{**base.to_dict(), param: float(x)})
                                for x in cv], depth=s["depth"], progress=True) if len(cv) else []
    res["timings_s"]["coverings"] = time.perf_counter() - t0
    res["coverings"] = cov
    for c in cov:
        for att in c["attractors"]:
            print(f"[{name}] covering {param}={c['model'][param]:.4g} (depth {c['depth']}, "
                  f"{c['covering_boxes']} boxes, {c['artefacts']} artefacts): branch "
                  f"{att['branch']} {att['kind']} (period {att['period']}) basin "
                  f"{att['basin_fraction']:.3f} energy {att['energy_rate']:.1f} W/kg, impulse "
                  f"rate/identity - 1 = {att['impulse_rate'] / att['impulse_identity'] - 1:.2e}")
    plot_performance(perf, cov, param, label, out / f"{name}_performance.png", log)
    for row in perf["rows"]:
        regs = ", ".join(f"{k} {v['fraction']:.2f} ({v['energy_rate'][0]:.0f} W/kg)"
                         for k, v in row["regimes"].items())
        print(f"[{name}] {param} = {row['value']:.4g}: {regs}")
    path = out / f"{name}.json"
    path.write_text(json.dumps(res, indent=1, default=float))
    print(f"[{name}] wrote {path}, {out / (name + '_bifurcation.png')}, "
          f"{out / (name + '_performance.png')}")
    return res
