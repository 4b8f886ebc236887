"""The elastic drill stem (vibrojax.models.rod): one impact, Lundberg's curve, one- vs two-way.

1. One impact of the seed's free mass on a steel stem of the seed's scale (the defaults of
   `RodDrill`: L = 0.2 m, 6 mm diameter, m = 3 g, rock k = 2·10⁸ N/m, γ = 10; the seed gives
   no stem data), at the median impact speed of the seed's orbit (its deflector impacts from
   `vibrojax.simulate`): force at the top and at the bit against Z v0 e^(−Zt/m), the rod's
   restitution, impulse and energy into the rock, the fraction of the impact energy that
   reaches it, at N = 100 … 800 (convergence).
2. Energy into the rock against its stiffness: a rectangular pulse with no energy returned
   (the model against Lundberg's 2(1 − e^(−α))²/α, α = kT/Z), and the ball's own impact at
   that speed for γ = inf and γ = 10 (α = k m/Z²).
3. One-way against two-way coupling over an ensemble of orbits from seed-like states
   (`vibrojax.transient.seed_like_states`): one-way drives the stem with the rigid orbit's
   deflector impulses (exponential pulses, `rigid_pulse_decay`); two-way lets the stem decide
   every single-bounce rebound (`coupled_simulate`). Both are stopped where the ball first
   comes to rest (the hopping regime is not made of blows).
   Per orbit: energy into the rock over the blows' ½mD² (ratio of sums), rock power, blows
   per second, the two-way restitution; then the ensemble mean with a 95 % t-interval.

Writes under ``--out`` (default results/rod_drill/): ``results.json`` (numbers from this run),
``rod_drill.png``.

    python experiments/rod_drill.py [--quick] [--out results/rod_drill]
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
from scipy import stats

import vibrojax as vj
from vibrojax.models import rod as R


def _num(v):
    """JSON-safe numbers: non-finite floats as null, numpy values as Python ones."""
    if isinstance(v, dict):
        return {k: _num(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_num(x) for x in v]
    if isinstance(v, np.ndarray):
        return _num(v.tolist())
    if isinstance(v, (bool, np.bool_)):
        return bool(v)
    if isinstance(v, np.integer):
        return int(v)
    if isinstance(v, (float, np.floating)):
        return float(v) if math.isfinite(v) else None
    return v


def _mean_ci(x) -> dict:
    """Mean of per-orbit values with a 95 % Student-t interval."""
    x = np.asarray([v for v in x if np.isfinite(v)], np.float64)
    if x.size == 0:
        return {"mean": None, "ci95": [None, None], "n": 0}
    m = float(x.mean())
    if x.size < 2:
        return {"mean": m, "ci95": [None, None], "n": int(x.size)}
    h = float(stats.t.ppf(0.975, x.size - 1) * x.std(ddof=1) / math.sqrt(x.size))
    return {"mean": m, "ci95": [m - h, m + h], "n": int(x.size)}


def one_impact(rod: R.RodDrill, v0: float, ns) -> dict:
    """A single strike at several N; the last N's histories are returned for the figure."""
    out = {"v0": v0, "by_n": {}}
    for n in ns:
        rn = R.RodDrill(**{**rod.to_dict(), "n_cells": n})
        r = R.strike(rn, v0, duration=40 * float(rn.transit_time))
        out["by_n"][n] = {k: getattr(r, k) for k in (
            "restitution", "contact_time", "input_energy", "rock_energy", "rock_dissipated",
            "rock_impulse", "rod_energy", "discretization", "fraction", "penetration")}
        out["by_n"][n]["peak_bit_force"] = float(r.bit_force.max())
        out["by_n"][n]["peak_top_force"] = float(r.top_force.max())
        out["by_n"][n]["balance_residual"] = (r.top_work - r.rod_energy - r.rock_energy
                                              - r.discretization) / r.input_energy
        hist = r
    out["history"] = hist
    return out


def lundberg_curve(rod: R.RodDrill, alphas) -> dict:
    """Model and formula for a rectangular pulse (T = 0.5 L/c, γ = inf) against α = kT/Z."""
    T = 0.5 * float(rod.transit_time)
    Z = float(rod.impedance)
    model = []
    for a in alphas:
        rk = R.RodDrill(**{**rod.to_dict(), "rock_stiffness": a * Z / T,
                           "unloading_ratio": math.inf})
        d = R.drive(rk, [0.0], [1000.0 * T], duration=2.5 * float(rk.transit_time),
                    shape="rectangular", width=T)
        model.append(d.rock_energy / (1000.0**2 * T / Z))
    return {"alpha": list(alphas), "model": model,
            "formula": R.lundberg_fraction(np.asarray(alphas)).tolist(), "pulse_s": T}


def ball_vs_stiffness(rod: R.RodDrill, v0: float, alphas) -> dict:
    """Fraction of the ball's impact energy into the rock against α = k m/Z² (γ = inf, 10)."""
    Z, m = float(rod.impedance), float(rod.ball_mass)
    res = {"alpha": list(alphas)}
    for g in (math.inf, 10.0):
        f, e = [], []
        for a in alphas:
            rk = R.RodDrill(**{**rod.to_dict(), "rock_stiffness": a * Z * Z / m,
                               "unloading_ratio": g})
            r = R.strike(rk, v0, duration=40 * float(rk.transit_time))
            f.append(r.fraction)
            e.append(r.restitution)
        res["gamma_" + ("inf" if math.isinf(g) else f"{g:g}")] = {"fraction": f,
                                                                  "restitution": e}
    return res


def _bouncing_part(orbit: vj.Orbit) -> vj.Orbit:
    """The orbit up to the first step in which the ball comes to rest (a rest, a pinch or a
    landing): the hopping regime's support and pinch impulses are not blows, and the stem,
    which the model leaves without a static load, would float free there."""
    info = orbit.info
    rest = (np.isfinite(np.asarray(info.rest_time)) | np.isfinite(np.asarray(info.pinch_time))
            | np.isin(np.asarray(info.status), [int(vj.Status.PINCH), int(vj.Status.LANDED)]))
    k = int(np.argmax(rest)) if rest.any() else len(orbit)
    k = max(k, 1)
    return vj.Orbit(orbit.times[:k + 1], orbit.states[:k + 1],
                    jax.tree_util.tree_map(lambda x: np.asarray(x)[:k], info), orbit.model)


def couplings(drill, rod, starts, n_steps: int) -> dict:
    """One-way and two-way coupling from each start: per-orbit means."""
    m, a2 = float(rod.ball_mass), float(drill.alpha2)
    th = R.rigid_pulse_decay(rod, a2)
    rows = []
    for z in starts:
        orbit = _bouncing_part(vj.simulate(drill, z, n=n_steps))
        imp = R.deflector_impacts(orbit)
        T1 = float(orbit.times[-1] - orbit.times[0])
        d = R.drive(rod, imp.times - orbit.times[0], m * (1 + a2) * imp.speeds, duration=T1,
                    decay=th)
        c = R.coupled_simulate(drill, rod, z, n_steps,
                               stop_at=(vj.Status.PINCH, vj.Status.LANDED))
        tw = c.two_way
        T2 = float(c.times[-1] - c.times[0])
        rows.append({
            "one_way": {"blows": len(imp.times), "time_s": T1,
                        "fraction_per_blow": float(np.sum(d.pulse_rock)
                                                   / np.sum(0.5 * m * imp.speeds**2)),
                        "rock_power_W": d.rock_energy / T1, "blow_rate_per_s": len(imp.times) / T1,
                        "input_over_rigid": float(np.sum(d.pulse_input) / np.sum(
                            0.5 * m * (1 - a2**2) * imp.speeds**2)),
                        "impulse_covered": imp.covered},
            "two_way": {"blows": int(tw.sum()), "time_s": T2, "steps": len(c.status),
                        "fraction_per_blow": float(np.sum(c.rock_energy[tw])
                                                   / np.sum(c.ball_energy[tw]))
                        if tw.any() else math.nan,
                        "rock_power_W": float(np.nansum(c.rock_energy)) / T2 if T2 > 0
                        else math.nan,
                        "blow_rate_per_s": int(tw.sum()) / T2 if T2 > 0 else math.nan,
                        "restitution": float(np.mean(c.restitution[tw])) if tw.any()
                        else math.nan,
                        "late_fraction": float(np.mean(c.late[tw])) if tw.any() else math.nan,
                        "ended_at_rest": bool(len(c.status) and c.status[-1] in (
                            int(vj.Status.PINCH), int(vj.Status.LANDED))),
                        "uncovered_impulse": c.uncovered},
        })
    summary = {}
    for side in ("one_way", "two_way"):
        keys = rows[0][side].keys()
        summary[side] = {k: _mean_ci([r[side][k] for r in rows]) for k in keys
                         if not isinstance(rows[0][side][k], bool)}
        summary[side]["ended_at_rest_fraction"] = float(np.mean(
            [r[side].get("ended_at_rest", False) for r in rows]))
    return {"orbits": rows, "summary": summary}


def figure(path, imp, lund, ball, coup, rod):
    h = imp["history"]
    Z, m = float(rod.impedance), float(rod.ball_mass)
    fig, ax = plt.subplots(2, 2, figsize=(12, 9))
    a = ax[0, 0]
    t = h.times * 1e6
    a.plot(t, h.top_force / 1e3, lw=0.8, label="ball–top force")
    a.plot(t, h.bit_force / 1e3, lw=0.8, label="rock force on the bit")
    tt = np.linspace(0, 2 * float(rod.transit_time), 400)
    a.plot(tt * 1e6, Z * imp["v0"] * np.exp(-Z * tt / m) / 1e3, "k--", lw=0.8,
           label="Z v0 e^(−Zt/m)")
    for k in (1, 2, 3, 4):
        a.axvline(k * float(rod.transit_time) * 1e6, color="0.8", lw=0.5)
    a.set_xlim(0, 4.5 * float(rod.transit_time) * 1e6)
    a.set_xlabel("t (µs)")
    a.set_ylabel("force (kN)")
    a.set_title(f"one impact at v0 = {imp['v0']:.2f} m/s (grey: multiples of L/c)")
    a.legend(fontsize=8)
    a = ax[0, 1]
    a.semilogx(lund["alpha"], lund["formula"], "k-", label="Lundberg 2(1−e^(−α))²/α")
    a.semilogx(lund["alpha"], lund["model"], "o", ms=4, label="model, rectangular pulse, γ = ∞")
    for key, st in (("gamma_inf", "s-"), ("gamma_10", "^-")):
        a.semilogx(ball["alpha"], ball[key]["fraction"], st, ms=4, lw=0.8,
                   label=f"ball impact, {key.replace('gamma_', 'γ = ').replace('inf', '∞')}"
                         " (α = km/Z²)")
    a.set_xlabel("α")
    a.set_ylabel("fraction of the energy into the rock")
    a.set_title("energy into the rock against rock stiffness")
    a.legend(fontsize=8)
    a = ax[1, 0]
    keys = ["fraction_per_blow", "restitution"]
    s1, s2 = coup["summary"]["one_way"], coup["summary"]["two_way"]
    x = np.arange(2)
    w = 0.35
    for off, s, lab, col in ((-w / 2, s1, "one-way", "C0"), (w / 2, s2, "two-way", "C1")):
        vals = [s[k]["mean"] if k in s and s[k]["mean"] is not None else np.nan for k in keys]
        if lab == "one-way":
            vals[1] = 0.7
        lo = [v - (s[k]["ci95"][0] if k in s and s[k]["ci95"][0] is not None else v)
              for v, k in zip(vals, keys)]
        a.bar(x + off, vals, w, yerr=[lo, lo], color=col, label=lab, capsize=3)
    a.set_xticks(x, ["rock energy per blow / ½mD²", "rebound speed ratio"])
    a.set_title("per blow (ensemble mean, 95 % CI; one-way rebound is α2)")
    a.legend(fontsize=8)
    a = ax[1, 1]
    keys = ["rock_power_W", "blow_rate_per_s"]
    for off, s, lab, col in ((-w / 2, s1, "one-way", "C0"), (w / 2, s2, "two-way", "C1")):
        vals = [s[k]["mean"] / (1000.0 if k == "blow_rate_per_s" else 1.0) for k in keys]
        lo = [(s[k]["mean"] - s[k]["ci95"][0]) / (1000.0 if k == "blow_rate_per_s" else 1.0)
              if s[k]["ci95"][0] is not None else 0 for k in keys]
        a.bar(x + off, vals, w, yerr=[lo, lo], color=col, label=lab, capsize=3)
    a.set_xticks(x, ["rock power (W)", "blows per ms"])
    a.set_title("rates while the ball bounces (ensemble mean, 95 % CI)")
    a.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="results/rod_drill", help="output folder")
    ap.add_argument("--quick", action="store_true", help="small ensemble, coarse grids")
    ap.add_argument("--orbits", type=int, default=None, help="ensemble size [24; quick 4]")
    ap.add_argument("--steps", type=int, default=None, help="map steps per orbit [200; quick 40]")
    a = ap.parse_args(argv)
    q = a.quick
    n_orb = a.orbits or (4 if q else 24)
    n_steps = a.steps or (40 if q else 200)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.time()
    drill = vj.FreeMassDrill()
    rod = R.RodDrill()

    # 1. The typical impact speed of the seed's orbit (bouncing part, before any landing).
    orbit = vj.simulate(drill, [0.0, 1e-3, 0.0, -1e-3], t_end=0.1 if q else 0.3)
    imps = R.deflector_impacts(orbit)
    v_med = float(np.median(imps.speeds))
    ns = (100, 200, 400) if q else (100, 200, 400, 800)
    imp = one_impact(rod, v_med, ns)

    # 2. Lundberg's curve and the ball's impact against rock stiffness.
    alphas = np.geomspace(0.05, 20, 10 if q else 25)
    lund = lundberg_curve(R.RodDrill(n_cells=400), alphas)
    ball = ball_vs_stiffness(R.RodDrill(n_cells=200), v_med, np.geomspace(0.05, 20, 8 if q else 16))

    # 3. One-way against two-way coupling.
    starts = vj.transient.seed_like_states(n_orb, seed=1)
    rod_c = R.RodDrill(n_cells=200)
    coup = couplings(drill, rod_c, starts, n_steps)

    figure(out / "rod_drill.png", imp, lund, ball, coup, rod)
    res = {
        "rod": rod.to_dict(), "drill": drill.to_dict(), "quick": q,
        "derived": {"wave_speed": float(rod.wave_speed), "impedance": float(rod.impedance),
                    "transit_time": float(rod.transit_time), "rod_mass": float(rod.rod_mass),
                    "ball_decay_m_over_Z": float(rod.ball_mass / rod.impedance),
                    "rigid_pulse_decay": R.rigid_pulse_decay(rod, drill.alpha2)},
        "seed_orbit": {"t_end": float(orbit.times[-1]), "impacts": len(imps.speeds),
                       "speed_median": v_med,
                       "speed_quartiles": np.percentile(imps.speeds, [25, 75]).tolist()},
        "one_impact": {k: v for k, v in imp.items() if k != "history"},
        "command": "python experiments/rod_drill.py" + (" --quick" if q else ""),
        "lundberg": lund,
        "lundberg_max_abs_error": float(np.max(np.abs(np.array(lund["model"])
                                                      - np.array(lund["formula"])))),
        "ball_vs_stiffness": ball,
        "couplings": {"rod": rod_c.to_dict(), "orbits": n_orb, "steps": n_steps,
                      "starts": np.asarray(starts).tolist(), **coup},
        "seconds": time.time() - t_start,
    }
    (out / "results.json").write_text(json.dumps(_num(res), indent=1))
    s = coup["summary"]
    print(f"median impact speed {v_med:.3f} m/s; one impact (N={ns[-1]}): "
          f"fraction {imp['by_n'][ns[-1]]['fraction']:.4f}, "
          f"restitution {imp['by_n'][ns[-1]]['restitution']:.4f}")
    print(f"Lundberg max |model − formula| = {res['lundberg_max_abs_error']:.2e}")
    for side in ("one_way", "two_way"):
        print(side, {k: (round(v["mean"], 4) if v["mean"] is not None else None)
                     for k, v in s[side].items() if isinstance(v, dict)})
    print(f"wrote {out}/results.json, rod_drill.png in {res['seconds']:.0f} s")
    return res


if __name__ == "__main__":
    main()
