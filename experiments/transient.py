"""Long-run regimes and transient chaos of the free-mass drill (seed's example, μ varied).

With the contact rules of docs/contact_rules.md the seed's chaotic bouncing (μ = 200) is a
transient that ends in the absorbing hopping regime (status LANDED); with a heavy free
mass (small μ) the sequential pinch separates and relaunches the ball (physics.md, "What
this does to the long run"). This script measures that with ensembles of orbits
(``vibrojax.transient``), never with single orbits:

1. μ = 200, initial states of the seed's kind (``seed_like_states``: φ ∈ [0, π],
   x ∈ [0.5, 4] mm, |ẋ|, |ẏ| ≤ 10 mm/s): lifetimes until the first plastic landing, the
   censored exponential fit of the mean (chi-square and bootstrap intervals), the
   Kaplan–Meier survival curve, the escape rate of its exponential tail, and the
   drilling rates during the transient (momentum identity checked on the same sums);
2. the seed's single state perturbed at rounding level (``rounding_perturbations``):
   the distribution of "the" seed orbit's lifetime;
3. the absorbing regime three ways: orbits after absorption (burn-in, then time
   averages; they all settle in one rounding-selected cycle through the stack release
   phase), renewal–reward averages over hop excursions from the stack release phase
   (``hop_excursions``, two perturbation spreads) and the Ulam chain of the
   release-phase map (``release_regime``);
4. the box chain with landing counted as escape (``chain_lifetimes``) in the map's
   coordinates and in (φ, log10 gap, ẋ, ẏ) coordinates, depth by depth, against the
   orbits' interval;
5. μ dependence: absorption probability within the censoring limit, mean lifetime,
   transient against absorbing drilling energy rate, for each pinch rule the model
   supports (``--pinch-rules``).

Writes under ``--out`` (default results/transient/): ``results.json`` (numbers computed by
this run only), ``survival.png``, ``mu_dependence.png``, ``chain_vs_depth.png``.

    python experiments/transient.py [--quick] [--out results/transient]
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
from vibrojax import transient as tr

CHUNK = 256  # map steps per device call, the same everywhere so that kernels are reused


def _rules_supported() -> tuple[str, ...]:
    """Pinch rules the installed model offers (("sequential",) if it has no choice)."""
    fields = getattr(vj.FreeMassDrill, "__dataclass_fields__", {})
    if "pinch_rule" not in fields:
        return ("sequential",)
    from vibrojax.models import free_mass

    return tuple(getattr(free_mass, "PINCH_RULES", ("sequential",)))


def _model(mu: float, rule: str) -> vj.FreeMassDrill:
    if rule == "sequential" and _rules_supported() == ("sequential",):
        return vj.FreeMassDrill(mass_ratio=float(mu))
    return vj.FreeMassDrill(mass_ratio=float(mu), pinch_rule=rule)


def _num(v):
    """JSON-safe numbers: non-finite floats as null, numpy scalars as Python ones."""
    if isinstance(v, dict):
        return {k: _num(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_num(x) for x in v]
    if isinstance(v, np.ndarray):
        return _num(v.tolist())
    if isinstance(v, (np.integer,)):
        return int(v)
    if isinstance(v, (float, np.floating)):
        return float(v) if math.isfinite(v) else None
    return v


def _fit(f: tr.ExponentialFit) -> dict:
    return {"events": f.events, "exposure": f.exposure, "rate": f.rate, "rate_ci": f.rate_ci,
            "mean": f.mean, "mean_ci": f.mean_ci}


def _stats(s: tr.LifetimeStats) -> dict:
    return {
        "orbits": s.orbits, "absorbed": s.absorbed, "failed": s.failed,
        "absorbed_fraction": s.absorbed_fraction, "absorbed_fraction_ci": s.absorbed_fraction_ci,
        "mean_impacts": _fit(s.impacts), "mean_impacts_bootstrap_ci": s.mean_impacts_boot_ci,
        "mean_seconds": _fit(s.seconds), "median_impacts": s.median_impacts,
        "median_seconds": s.median_seconds, "tail_start_impacts": s.tail_start,
        "tail": _fit(s.tail), "escape_rate_per_impact": s.escape_rate_per_impact,
        "escape_rate_per_impact_ci": s.escape_rate_per_impact_ci,
        "escape_rate_per_s": s.escape_rate_per_s, "mean_flight_time_s": s.mean_flight_time,
    }


def _rates(r: tr.RegimeRates) -> dict:
    return r._asdict()


def _absorbing(model, lt: tr.Lifetimes, lanes: int, burn: int, steps: int) -> dict | None:
    """Orbits after absorption: ``burn`` steps dropped, then ``steps`` steps averaged."""
    idx = np.flatnonzero(~lt.censored)[:lanes]
    if idx.size == 0:
        return None
    warm = tr.absorbing_regime(model, lt.final_state[idx], burn, chunk=CHUNK)
    run = tr.absorbing_regime(model, warm.final_state, steps, chunk=CHUNK)
    rates = tr.regime_rates(model, run)
    mu = float(model.mass_ratio)
    dP = np.abs(run.final_state[:, 3] + mu * run.final_state[:, 2]
                - run.initial_state[:, 3] - mu * run.initial_state[:, 2])
    phases = np.unique(np.round(np.mod(run.final_state[:, 0], 2 * np.pi), 6))
    return {**_rates(rates), "burn_in_steps": burn, "steps_per_orbit": steps,
            "distinct_final_phases": int(phases.size),
            "finite_time_bound": float(dP.sum() / run.flight_time.sum()),
            "lane_energy_rate_range": [float(np.min(run.deflector_energy / run.flight_time)),
                                       float(np.max(run.deflector_energy / run.flight_time))]}


def _excursions(model, n: int, spread: float) -> dict | None:
    if tr.stack_release_phase(model) is None:
        return None
    ex = tr.hop_excursions(model, n, spread=spread, chunk=CHUNK)
    if not np.all(ex.landings == ex.impacts) or ex.censored.all():
        return {"spread_rad": spread, "absorbing": False,
                "separated_fraction": float(np.mean(ex.landings < ex.impacts))}
    ok = ~ex.censored
    r = tr.regime_rates(model, ex, which=ok)
    return {"spread_rad": spread, "absorbing": True, "excursions": int(ok.sum()),
            "censored": int(ex.censored.sum()), "mean_hops": float(ex.impacts[ok].mean()),
            **_rates(r)}


def _ensemble(model, z0, max_impacts: int, progress: bool, tail_start=None):
    lt = tr.ensemble_lifetimes(model, z0, max_impacts, chunk=CHUNK, progress=progress)
    st = tr.lifetime_statistics(lt, tail_start=tail_start)
    return lt, st


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="results/transient", help="output folder")
    ap.add_argument("--quick", action="store_true",
                    help="small ensembles and depths, μ in {50, 200}, first pinch rule only")
    ap.add_argument("--orbits", type=int, default=None, help="μ = 200 ensemble [10000; quick 256]")
    ap.add_argument("--max-impacts", type=int, default=None,
                    help="censoring limit of the μ = 200 ensembles [30000; quick 20000]")
    ap.add_argument("--mus", default=None,
                    help="mass ratios of the sweep [10,20,50,100,200,400; quick 50,200]")
    ap.add_argument("--mu-orbits", type=int, default=None, help="orbits per μ [1000; quick 64]")
    ap.add_argument("--mu-max-impacts", type=int, default=None,
                    help="censoring limit of the sweep [10000; quick 3000]")
    ap.add_argument("--rounding", type=int, default=None,
                    help="rounding perturbations of the seed state [2000; quick 64]")
    ap.add_argument("--depths", default=None, help="chain depths, state coords [14,16,18; quick 8,10]")
    ap.add_argument("--gap-depths", default=None,
                    help="chain depths, gap coords [14,16,18,20; quick 8,10]")
    ap.add_argument("--points", type=int, default=32, help="test points per box [32]")
    ap.add_argument("--pinch-rules", default=None,
                    help="comma list of pinch rules for the sweep [all the model supports; "
                         "quick: the first]")
    ap.add_argument("--seed", type=int, default=0, help="seed of the initial-state ensembles")
    ap.add_argument("--no-progress", action="store_true")
    a = ap.parse_args(argv)
    q = a.quick
    n_main = a.orbits or (256 if q else 10_000)
    max_main = a.max_impacts or (20_000 if q else 30_000)
    n_mu = a.mu_orbits or (64 if q else 1000)
    max_mu = a.mu_max_impacts or (3000 if q else 10_000)
    n_round = a.rounding or (64 if q else 2000)
    depths = [int(d) for d in (a.depths or ("8,10" if q else "14,16,18")).split(",")]
    gdepths = [int(d) for d in (a.gap_depths or ("8,10" if q else "14,16,18,20")).split(",")]
    mus = [float(m) for m in (a.mus or ("50,200" if q else "10,20,50,100,200,400")).split(",")]
    supported = _rules_supported()
    if a.pinch_rules is None:
        rules = supported[:1] if q else supported
    else:
        rules = tuple(a.pinch_rules.split(","))
    bad = [r for r in rules if r not in supported]
    if bad:
        ap.error(f"pinch rules {bad} not supported by this vibrojax (has {list(supported)})")
    n_abs, burn, steps = (64, 16, 100) if q else (256, 16, 400)
    n_exc = 64 if q else 4096
    progress = not a.no_progress
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    timings: dict[str, float] = {}
    base = _model(200.0, "sequential")
    res: dict = {"model": base.to_dict(), "quick": q, "x64": bool(jax.config.jax_enable_x64),
                 "impulse_identity": vj.drill_analysis.impulse_identity(base),
                 "stack_release_phase_rad": tr.stack_release_phase(base),
                 "initial_states": {"kind": "seed_like_states", "seed": a.seed,
                                    "x_range_m": [0.5e-3, 4e-3], "phase_range_rad": [0, math.pi],
                                    "speed_m_s": 0.01}}

    # 1. the main ensemble
    t0 = time.perf_counter()
    z0 = tr.seed_like_states(n_main, seed=a.seed, model=base)
    lt, st = _ensemble(base, z0, max_main, progress)
    timings["main_ensemble"] = time.perf_counter() - t0
    res["main"] = {"orbits": n_main, "max_impacts": max_main, **_stats(st),
                   "transient_rates": _rates(tr.regime_rates(base, lt)),
                   "seconds": timings["main_ensemble"]}

    # 2. rounding perturbations of the seed's state
    t0 = time.perf_counter()
    lr, sr = _ensemble(base, tr.rounding_perturbations(n_round), max_main, progress)
    timings["rounding_ensemble"] = time.perf_counter() - t0
    res["rounding"] = {"orbits": n_round, "max_ulps": n_round - 1, **_stats(sr),
                       "impacts_quantiles_5_25_50_75_95": np.quantile(
                           lr.impacts[~lr.censored], [0.05, 0.25, 0.5, 0.75, 0.95]).tolist()
                       if (~lr.censored).any() else None,
                       "seconds": timings["rounding_ensemble"]}

    # 3. the absorbing regime
    t0 = time.perf_counter()
    res["absorbing"] = {
        "orbits_after_absorption": _absorbing(base, lt, n_abs, burn, steps),
        "excursions": [_excursions(base, n_exc, s) for s in (1e-9, 1e-6)],
        "release_map_chain": tr.release_regime(base, depth=8 if q else 12,
                                               points=16 if q else 64),
    }
    timings["absorbing"] = time.perf_counter() - t0

    # 4. the box chain
    t0 = time.perf_counter()
    res["chain"] = {
        "state": tr.chain_lifetimes(base, depths, points=a.points, coordinates="state",
                                    progress=progress),
        "gap": tr.chain_lifetimes(base, gdepths, points=a.points, coordinates="gap",
                                  progress=progress),
    }
    for rows in res["chain"].values():
        for row in rows:
            row["vs_orbit_tail_mean"] = row["mean_lifetime_impacts"] / st.tail.mean
            row["inside_orbit_tail_ci"] = bool(
                st.tail.mean_ci[0] <= row["mean_lifetime_impacts"] <= st.tail.mean_ci[1])
            row["landing_vs_orbits"] = row["escape_by_landing_per_impact"] / st.tail.rate
    timings["chain"] = time.perf_counter() - t0

    # 5. μ dependence, per pinch rule
    t0 = time.perf_counter()
    zs = tr.seed_like_states(n_mu, seed=a.seed + 1, model=base)
    sweep: dict = {}
    curves: dict = {}
    for rule in rules:
        rows = []
        for mu in mus:
            m = _model(mu, rule)
            l_mu, s_mu = _ensemble(m, zs, max_mu, progress)
            curves[(rule, mu)] = (s_mu, l_mu)
            ex = _excursions(m, n_exc if q else 1024, 1e-9)
            rows.append({"mass_ratio": mu, **_stats(s_mu),
                         "transient_rates": _rates(tr.regime_rates(m, l_mu)),
                         "absorbing_excursions": ex,
                         "absorbing_orbits": _absorbing(m, l_mu, n_abs if q else 128, burn,
                                                        steps // 2)})
        sweep[rule] = {"orbits": n_mu, "max_impacts": max_mu, "rows": rows}
    res["mu_sweep"] = sweep
    timings["mu_sweep"] = time.perf_counter() - t0
    res["timings_s"] = timings

    files = [_survival_figure(st, sr, curves, rules, out / "survival.png"),
             _mu_figure(sweep, out / "mu_dependence.png"),
             _chain_figure(res["chain"], st, out / "chain_vs_depth.png")]
    res["files"] = [str(p) for p in files] + [str(out / "results.json")]
    (out / "results.json").write_text(json.dumps(_num(res), indent=2) + "\n")
    _report(res)
    for p in res["files"]:
        print(p)
    return res


def _tail_line(ax, s: tr.LifetimeStats, color, label=None):
    n = s.survival_impacts
    if n.size == 0 or not math.isfinite(s.tail.mean):
        return
    S0 = np.interp(s.tail_start, n, s.survival) if s.tail_start > n[0] else 1.0
    x = np.linspace(s.tail_start, n.max(), 50)
    ax.plot(x, S0 * np.exp(-s.escape_rate_per_impact * (x - s.tail_start)), ls="--", lw=0.9,
            color=color, label=label)


def _survival_figure(st, sr, curves, rules, path: Path) -> Path:
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.6))
    ax = axes[0]
    ax.step(st.survival_impacts, st.survival, where="post", color="k", lw=1.4,
            label=f"μ = 200, {st.orbits} seed-like orbits")
    _tail_line(ax, st, "k", f"tail fit κ = {st.escape_rate_per_impact:.2e}/impact")
    if sr.survival_impacts.size:
        ax.step(sr.survival_impacts, sr.survival, where="post", color="tab:red", lw=1.0,
                label=f"μ = 200, seed state ± {sr.orbits - 1} ulp in x")
    ax.set_yscale("log")
    ax.set_xlabel("impacts n")
    ax.set_ylabel("survival P(N > n)")
    ax.set_ylim(max(0.5 / st.orbits, 1e-5), 1.2)
    ax.set_title("bouncing until the first plastic landing (Kaplan–Meier)", fontsize=10)
    ax.legend(fontsize=7)
    ax = axes[1]
    cmap = plt.get_cmap("viridis")
    mus = sorted({mu for (_, mu) in curves})
    for (rule, mu), (s, _) in curves.items():
        c = cmap(mus.index(mu) / max(len(mus) - 1, 1))
        ls = "-" if rule == rules[0] else ":"
        if s.survival_impacts.size == 0:  # nothing absorbed: survival 1 up to the limit
            ax.plot([0, s.impacts.exposure / s.orbits], [1, 1], color=c, ls=ls, lw=1.0,
                    label=f"μ = {mu:g} ({rule}): none absorbed")
            continue
        ax.step(s.survival_impacts, s.survival, where="post", color=c, ls=ls, lw=1.0,
                label=f"μ = {mu:g} ({rule})")
        _tail_line(ax, s, c)
    ax.set_yscale("log")
    ax.set_xlabel("impacts n")
    ax.set_ylabel("survival P(N > n)")
    ax.set_ylim(1e-4, 1.5)
    ax.set_title("μ dependence (dashed: fitted exponential tails)", fontsize=10)
    ax.legend(fontsize=6, ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return path


def _err(v, ci):
    lo, hi = ci
    lo = v if lo is None or not math.isfinite(lo) else lo
    hi = v if hi is None or not math.isfinite(hi) else hi
    return [[v - lo], [hi - v]]


def _mu_figure(sweep, path: Path) -> Path:
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.4))
    for k, (rule, block) in enumerate(sweep.items()):
        mk = "os^v"[k % 4]
        shift = 1.0 + 0.04 * k
        labelled = False
        for row in block["rows"]:
            mu = row["mass_ratio"] * shift
            m = row["mean_seconds"]
            if math.isfinite(m["mean"]):
                axes[0].errorbar([mu], [m["mean"]], yerr=_err(m["mean"], m["mean_ci"]),
                                 fmt=mk, color=f"C{k}", ms=4, capsize=2)
            else:
                axes[0].plot([mu], [m["mean_ci"][0]], marker="^", color=f"C{k}", ms=6)
            f = row["absorbed_fraction"]
            axes[1].errorbar([mu], [f], yerr=_err(f, row["absorbed_fraction_ci"]), fmt=mk,
                             color=f"C{k}", ms=4, capsize=2)
            tr_ = row["transient_rates"]
            axes[2].errorbar([mu], [tr_["energy_rate"]],
                             yerr=_err(tr_["energy_rate"], tr_["energy_rate_ci"]), fmt=mk,
                             color=f"C{k}", ms=4, capsize=2,
                             label=f"bouncing ({rule})" if row is block["rows"][0] else None)
            ex = row["absorbing_excursions"]
            if ex and ex.get("absorbing"):
                axes[2].errorbar([mu], [ex["energy_rate"]],
                                 yerr=_err(ex["energy_rate"], ex["energy_rate_ci"]), fmt=mk,
                                 mfc="none", color=f"C{k}", ms=7, capsize=2,
                                 label=None if labelled else f"hopping, excursions ({rule})")
                labelled = True
        axes[0].plot([], [], mk, color=f"C{k}", label=rule)
    axes[0].set_title("mean lifetime of the bouncing (95 % CI; ▲ = lower bound, none absorbed)",
                      fontsize=9)
    axes[0].set_ylabel("mean time to the first plastic landing (s)")
    axes[0].set_yscale("log")
    axes[1].set_title(f"absorbed within {next(iter(sweep.values()))['max_impacts']} impacts",
                      fontsize=9)
    axes[1].set_ylabel("fraction of orbits (Clopper–Pearson 95 %)")
    axes[2].set_title("drilling energy rate (per unit ball mass)", fontsize=9)
    axes[2].set_ylabel("W/kg")
    axes[2].set_yscale("log")
    for ax in axes:
        ax.set_xscale("log")
        ax.set_xlabel("mass ratio μ = M/m")
    axes[0].legend(fontsize=8)
    axes[2].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return path


def _chain_figure(chain, st, path: Path) -> Path:
    fig, ax = plt.subplots(figsize=(10, 4.6))
    all_d = [r["depth"] for rows in chain.values() for r in rows]
    x = [min(all_d) - 1, max(all_d) + 1]
    lo, hi = st.tail.mean_ci
    ax.fill_between(x, [lo, lo], [hi, hi], color="0.8",
                    label=f"orbits: tail mean 1/p, 95 % CI [{lo:.0f}, {hi:.0f}]")
    blo, bhi = st.impacts.mean_ci
    ax.fill_between(x, [blo, blo], [bhi, bhi], color="tab:orange", alpha=0.3,
                    label=f"orbits: mean lifetime, 95 % CI [{blo:.0f}, {bhi:.0f}]")
    for k, (name, rows) in enumerate(chain.items()):
        d = [r["depth"] for r in rows]
        ax.plot(d, [r["mean_lifetime_impacts"] for r in rows], "o-", color=f"C{k}",
                label=f"chain 1/(1−λ), {name} coordinates")
        ax.plot(d, [1.0 / r["escape_by_landing_per_impact"] if r["escape_by_landing_per_impact"]
                    > 0 else np.nan for r in rows], "x:", color=f"C{k}",
                label=f"chain 1/(landing per impact), {name}")
    ax.set_yscale("log")
    ax.set_xlim(*x)
    ax.set_xlabel("subdivision depth")
    ax.set_ylabel("impacts")
    ax.set_title("box chain with landing as escape against the orbits (μ = 200)", fontsize=10)
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return path


def _fmt_ci(ci, f="{:.4g}"):
    return "[" + ", ".join("inf" if c is None or not math.isfinite(c) else f.format(c)
                           for c in ci) + "]"


def _report(res: dict) -> None:
    m = res["main"]
    print(f"μ = 200, {m['orbits']} seed-like orbits (limit {m['max_impacts']}): absorbed "
          f"{m['absorbed']}, mean lifetime {m['mean_impacts']['mean']:.1f} impacts "
          f"{_fmt_ci(m['mean_impacts']['mean_ci'])} (bootstrap "
          f"{_fmt_ci(m['mean_impacts_bootstrap_ci'])}), {m['mean_seconds']['mean']:.4g} s "
          f"{_fmt_ci(m['mean_seconds']['mean_ci'])}, median {m['median_impacts']:.0f} impacts "
          f"/ {m['median_seconds']:.3g} s; tail after {m['tail_start_impacts']}: 1/p = "
          f"{m['tail']['mean']:.1f} {_fmt_ci(m['tail']['mean_ci'])}, κ = "
          f"{m['escape_rate_per_impact']:.4g}/impact {_fmt_ci(m['escape_rate_per_impact_ci'])}, "
          f"{m['escape_rate_per_s']:.3g}/s")
    t = m["transient_rates"]
    print(f"  transient: energy rate {t['energy_rate']:.1f} W/kg "
          f"{_fmt_ci(t['energy_rate_ci'], '{:.1f}')}, impulse rate {t['impulse_rate']:.1f} "
          f"(identity {t['impulse_identity']:.2f} + boundary {t['boundary_term']:.1f}; "
          f"residual {t['identity_residual']:.2e})")
    r = res["rounding"]
    print(f"seed state ± {r['max_ulps']} ulp: {r['orbits']} orbits, mean "
          f"{r['mean_impacts']['mean']:.1f} impacts {_fmt_ci(r['mean_impacts']['mean_ci'])}, "
          f"{r['mean_seconds']['mean']:.4g} s {_fmt_ci(r['mean_seconds']['mean_ci'])}; "
          f"quantiles 5/25/50/75/95 % {r['impacts_quantiles_5_25_50_75_95']}")
    ab = res["absorbing"]
    o = ab["orbits_after_absorption"]
    if o:
        print(f"absorbing, orbits after absorption ({o['orbits']} × {o['steps_per_orbit']} "
              f"steps): energy {o['energy_rate']:.1f} W/kg {_fmt_ci(o['energy_rate_ci'], '{:.1f}')}"
              f", impulse {o['impulse_rate']:.2f} (identity {o['impulse_identity']:.2f}, "
              f"boundary {o['boundary_term']:.2f}, bound {o['finite_time_bound']:.2f}), "
              f"{o['step_rate']:.2f} hops/s, {o['distinct_final_phases']} distinct final phases")
    for e in ab["excursions"]:
        if e and e.get("absorbing"):
            print(f"absorbing, excursions (spread {e['spread_rad']:.0e} rad, {e['excursions']}): "
                  f"energy {e['energy_rate']:.1f} W/kg {_fmt_ci(e['energy_rate_ci'], '{:.1f}')}, "
                  f"impulse {e['impulse_rate']:.3f} (residual {e['identity_residual']:.1e}), "
                  f"{e['mean_hops']:.2f} hops per excursion")
    c = ab["release_map_chain"]
    if c:
        print(f"absorbing, release-map chain (depth {c['depth']}): energy "
              f"{c['energy_rate']:.1f} W/kg, impulse {c['impulse_rate']:.2f}")
    for name, rows in res["chain"].items():
        for row in rows:
            print(f"chain {name} depth {row['depth']}: {row['boxes']} boxes, lifetime "
                  f"{row['mean_lifetime_impacts']:.1f} impacts ({row['vs_orbit_tail_mean']:.3f}"
                  f" × orbits' tail), landing {row['escape_by_landing_per_impact']:.3g}/impact "
                  f"({row['landing_vs_orbits']:.3g} × orbits), other escape "
                  f"{row['escape_other_per_impact']:.3g}, {row['seconds']:.0f} s")
    for rule, block in res["mu_sweep"].items():
        for row in block["rows"]:
            ex = row["absorbing_excursions"]
            exs = (f"{ex['energy_rate']:.0f} W/kg" if ex and ex.get("absorbing") else "none")
            print(f"{rule} μ = {row['mass_ratio']:g}: absorbed {row['absorbed']}/{row['orbits']} "
                  f"{_fmt_ci(row['absorbed_fraction_ci'], '{:.3f}')}, mean "
                  f"{row['mean_impacts']['mean']:.4g} impacts "
                  f"{_fmt_ci(row['mean_impacts']['mean_ci'])} = {row['mean_seconds']['mean']:.4g}"
                  f" s; energy bouncing {row['transient_rates']['energy_rate']:.0f} W/kg, "
                  f"hopping {exs}")
    print("timings (s):", {k: round(v, 1) for k, v in res["timings_s"].items()})


if __name__ == "__main__":
    from vibrojax import distributed

    distributed.use_cores()  # one JAX CPU device per core: the ensembles split over them
    main()
