"""Scaling the drill up: how the power into the stem and the removal rate grow with the
vibration amplitude u0, the frequency f and the free mass.

The map depends only on the dimensionless groups (A, ε, a) = (u0, g, F_A/M)/(ℓ, ℓΩ², ℓΩ²)
with ℓ = u0 + (g + |F_A/M|)/Ω², and on μ, α1, α2 (tests/test_sweep.py checks that two
designs with equal groups have the same dimensionless orbit). Lengths scale with ℓ ≈ u0,
speeds with ℓΩ ≈ u0Ω, times with 1/Ω. The momentum identity fixes the mean impulse rate
at the pressing force (m + M) g + F_A, so the power into the stem is

    P = ((m + M) g + F_A) · v_eff,    v_eff = u0Ω · Ψ(ε, a, μ, α1, α2),

where v_eff = E[energy per step]/E[impulse per step] is an effective blow speed (for
single deflector impacts at speed v it is (1 − α2) v/2). ε and a are ~1e-4 for the
seed's example, so if Ψ has a finite limit as ε, a → 0 the power grows
*linearly* in u0 and f (not as u0² f³, as dimensional analysis alone would allow).
The script measures P against u0 and against f at μ = 20 (``--mass-ratio``; there the
ball keeps bouncing, whereas at the seed's μ = 200 orbits end hopping, where the power
depends on which hop cycle rounding selects), and against μ ∈ [2, 50]
(``--orbits`` random starts per design,
``--discard`` impacts dropped, ``--impacts`` averaged), fits log-log slopes, and plots
Ψ = P / (force · u0Ω) against u0Ω²/g to show whether it collapses.

Writes ``scaling.png`` and ``scaling.json`` under ``--out`` (default results/scaling);
``--quick`` in about a minute.
"""

from __future__ import annotations

import argparse
import json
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


def _series(param: str, values, orbits: int, discard: int, impacts: int, seed: int,
            base: vj.FreeMassDrill) -> dict:
    m, _ = sweep.designs(base, **{param: values})
    z0 = sweep.initial_states(m, orbits, seed=seed)
    z0 = z0[:, None, :] if z0.ndim == 2 else z0
    t0 = time.perf_counter()
    a = vj.time_averages(m, z0, impacts, discard=discard)
    dt = time.perf_counter() - t0
    p = vj.measures.pool(a, axis=0)
    ident = np.asarray(a.identity)[0]
    u0 = np.broadcast_to(np.asarray(m.u0, np.float64), ident.shape)
    om = 2 * np.pi * np.broadcast_to(np.asarray(m.frequency, np.float64), ident.shape)
    E, dE = p["energy_rate"]
    R, dR = p["removal_rate"]
    psi = E / ident / (u0 * om)
    logv, logE = np.log(np.asarray(values, np.float64)), np.log(E)
    A = np.stack([logv, np.ones_like(logv)], 1)
    coef, *_ = np.linalg.lstsq(A, logE, rcond=None)
    resid = logE - A @ coef
    se = np.sqrt(resid @ resid / max(len(logv) - 2, 1) / ((logv - logv.mean()) ** 2).sum())
    return {"parameter": param, "values": np.asarray(values).tolist(),
            "energy_rate_W_per_kg": E.tolist(), "energy_rate_ci": dE.tolist(),
            "removal_rate_m3_per_s_kg": R.tolist(), "removal_rate_ci": dR.tolist(),
            "pressing_force_per_ball_mass": ident.tolist(),
            "impulse_rate_rel_error": (p["impulse_rate"][0] / ident - 1).tolist(),
            "landed_fraction": p["landed_fraction"][0].tolist(),
            "psi": psi.tolist(), "u0_omega2_over_g": (u0 * om**2 / 9.81).tolist(),
            "slope": float(coef[0]), "slope_ci": float(1.96 * se), "seconds": dt}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--n", type=int, default=None, help="values per series [10; quick 5]")
    ap.add_argument("--orbits", type=int, default=None, help="[64; quick 16]")
    ap.add_argument("--discard", type=int, default=None, help="[2000; quick 300]")
    ap.add_argument("--impacts", type=int, default=None, help="[4000; quick 600]")
    ap.add_argument("--out", default="results/scaling")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--mass-ratio", type=float, default=20.0,
                    help="μ of the u0 and f series [20: the ball keeps bouncing; at the seed's "
                         "200 it ends hopping, where the hop cycle is selected at rounding level]")
    args = ap.parse_args(argv)
    q = args.quick
    n = args.n or (5 if q else 10)
    orbits = args.orbits or (16 if q else 64)
    discard = args.discard if args.discard is not None else (300 if q else 2000)
    impacts = args.impacts or (600 if q else 4000)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    base = vj.FreeMassDrill(mass_ratio=args.mass_ratio)
    res = {"orbits": orbits, "discard": discard, "impacts": impacts, "series": {},
           "base_model": base.to_dict()}
    for param, vals in (("u0", np.geomspace(2.5e-6, 40e-6, n)),
                        ("frequency", np.geomspace(5e3, 80e3, n)),
                        ("mass_ratio", np.geomspace(2.0, 50.0, n))):
        s = _series(param, vals, orbits, discard, impacts, args.seed, base)
        res["series"][param] = s
        print(f"[scaling] power ∝ {param}^{s['slope']:.3f} ± {s['slope_ci']:.3f} "
              f"({n} values x {orbits} orbits, {s['seconds']:.1f} s); psi from "
              f"{min(s['psi']):.3f} to {max(s['psi']):.3f}; landed fraction "
              f"{min(s['landed_fraction']):.2f}-{max(s['landed_fraction']):.2f}")
    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(12, 4.5))
    for param, mk in (("u0", "o"), ("frequency", "s"), ("mass_ratio", "^")):
        s = res["series"][param]
        v = np.asarray(s["values"])
        rel = v / v[0]
        E = np.asarray(s["energy_rate_W_per_kg"])
        ax.errorbar(rel, E / E[0], yerr=np.asarray(s["energy_rate_ci"]) / E[0], fmt=mk + "-",
                    ms=4, capsize=2, label=f"{param}: slope {s['slope']:.2f} ± {s['slope_ci']:.2f}")
        ax2.plot(s["u0_omega2_over_g"], s["psi"], mk, label=f"varying {param}")
    ax.plot([1, 16], [1, 16], "k:", label="slope 1")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("parameter / its smallest value")
    ax.set_ylabel("power into the stem / its value there")
    ax.legend(fontsize=8)
    ax.set_title(f"power against u0, f and μ (μ = {base.mass_ratio:g} for the first two;"
                 " others: the seed's example)", fontsize=9)
    ax2.set_xscale("log")
    ax2.set_xlabel("u0Ω²/g (plunger acceleration / gravity)")
    ax2.set_ylabel("Ψ = P / (pressing force · u0Ω)")
    ax2.set_title("collapse: effective blow speed in units of u0Ω")
    ax2.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "scaling.png", dpi=130)
    plt.close(fig)
    (out / "scaling.json").write_text(json.dumps(res))
    print(f"[scaling] wrote {out / 'scaling.json'} and {out / 'scaling.png'}")
    return res


if __name__ == "__main__":
    main()
