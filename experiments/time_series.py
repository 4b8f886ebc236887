"""Figs. 4–7 of the seed: time series of the oscillator x(t), the ball y(t) and the
plunger u(t) from the seed's initial conditions (t0 = 0, x0 = 1 mm, ẋ0 = 0,
ẏ0 = −1 mm/s; the seed's example parameters).

Writes results/time_series/fig4_55ms.png, fig5_detail_10ms.png,
fig6_multiple_impact.png, fig7_550ms.png and summary.json.

    python experiments/time_series.py [--t-end 0.55] [--out results/time_series] [--ensemble 64]

Long orbits are chaotic: two correct implementations separate after ~10 ms of
simulated time (physics.md), so the figures agree with the seed's qualitatively
(the fall of the oscillator, the ball's bouncing frequency rising as the gap
closes, multiple impacts at the plunger, the climb back to a few mm), not line by
line. Hence x(45 ms), which the seed quotes, is reported as a distribution over orbits
whose initial height is perturbed at rounding level, with the seed's value placed in it.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import jax

jax.config.update("jax_enable_x64", True)

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

import vibrojax as vj
from vibrojax import Status

SEED_Z0 = (0.0, 1e-3, 0.0, -1e-3)


#: The seed's value of the oscillator position at 45 ms (its Fig. 4), mm.
SEED_X45_MM = 2.3


def x_at_45ms(model, n: int) -> dict:
    """x(45 ms) over ``n`` orbits whose initial height differs from the seed's by
    0..n-1 units in the last place (``vibrojax.transient.rounding_perturbations``): a
    chaotic orbit's value at 45 ms is a draw from this distribution, not a result. Returns
    the quantiles (mm) and where the seed's 2.3 mm falls in it."""
    z0 = vj.transient.rounding_perturbations(n, SEED_Z0)
    xs = np.array([vj.reconstruct(vj.simulate(model, z, t_end=0.046), np.array([0.045]))["x"][0]
                   for z in z0]) * 1e3
    q = np.quantile(xs, [0.1, 0.25, 0.5, 0.75, 0.9])
    return {"orbits": n, "perturbation": "x0 + j ulp, j = 0..n-1", "mm": xs.tolist(),
            "quantiles_10_25_50_75_90_mm": q.tolist(), "min_mm": float(xs.min()),
            "max_mm": float(xs.max()), "seed_mm": SEED_X45_MM,
            "seed_value_percentile": float(100.0 * np.mean(xs <= SEED_X45_MM))}


def _plot(orbit, t0, t1, n, path, title, show_u=False, marks=None):
    t = np.linspace(t0, t1, n)
    r = vj.reconstruct(orbit, t)
    fig, ax = plt.subplots(figsize=(9, 4.2))
    ax.plot(t * 1e3, r["y"] * 1e3, color="0.65", lw=0.8, label="ball y(t)")
    ax.plot(t * 1e3, r["x"] * 1e3, color="k", lw=1.2, label="oscillator x(t)")
    if show_u:
        ax.plot(t * 1e3, r["u"] * 1e3, color="tab:blue", lw=0.8, label="plunger u(t)")
    if marks is not None:
        sel = (marks >= t0) & (marks <= t1)
        rr = vj.reconstruct(orbit, marks[sel])
        ax.plot(marks[sel] * 1e3, rr["y"] * 1e3, "rv", ms=4, label="plunger impacts")
    ax.set_xlabel("t (ms)")
    ax.set_ylabel("height above deflector (mm)")
    ax.set_title(title)
    ax.set_xlim(t0 * 1e3, t1 * 1e3)
    ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


def _multiple_impact(orbit, near):
    """Time of the plunger re-impact (no deflector impact in between) closest to `near`."""
    hits = np.asarray(orbit.info.deflector_hits)
    st = orbit.status
    plunger = np.isin(st, [Status.OK, Status.GRAZING, Status.STICKING])
    multi = np.nonzero(plunger & (hits == 0))[0]
    multi = multi[multi > 0]
    if len(multi) == 0:
        return None
    j = multi[np.argmin(np.abs(orbit.times[multi + 1] - near))]
    return orbit.times[j], orbit.times[j + 1]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--t-end", type=float, default=0.55, help="simulated time (s)")
    ap.add_argument("--out", default="results/time_series")
    ap.add_argument("--ensemble", type=int, default=64,
                    help="orbits from the seed's state perturbed at rounding level, for "
                         "x(45 ms) [64]")
    args = ap.parse_args(argv)
    if not args.t_end > 0.06:
        ap.error("--t-end must exceed 0.06 s (Fig. 4 shows 55 ms)")
    os.makedirs(args.out, exist_ok=True)
    model = vj.FreeMassDrill()
    orbit = vj.simulate(model, SEED_Z0, t_end=args.t_end, progress=sys.stderr.isatty())
    T = orbit.times[-1]
    marks = orbit.times[1:]

    _plot(orbit, 0.0, 0.055, 60_000, f"{args.out}/fig4_55ms.png",
          "Fig. 4: first 55 ms (oscillator dark, ball light grey)")
    _plot(orbit, 0.0090, 0.0115, 20_000, f"{args.out}/fig5_detail_10ms.png",
          "Fig. 5: detail around 10 ms; the plunger's 20 kHz vibration is visible",
          show_u=True, marks=marks)
    mi = _multiple_impact(orbit, near=0.00917)
    if mi is not None:
        a, b = mi
        pad = max(3 * (b - a), 2e-5)
        _plot(orbit, max(0.0, a - pad), min(T, b + pad), 20_000,
              f"{args.out}/fig6_multiple_impact.png",
              f"Fig. 6: a multiple impact at the plunger ({a * 1e3:.4f} and {b * 1e3:.4f} ms)",
              show_u=True, marks=marks)
    _plot(orbit, 0.0, min(T, args.t_end), 200_000, f"{args.out}/fig7_550ms.png",
          f"Fig. 7: first {min(T, args.t_end) * 1e3:.0f} ms")

    st = orbit.status
    imp, rhs = orbit.momentum_balance()
    summary = {
        "model": model.to_dict(), "z0": SEED_Z0, "t_end": float(T), "impacts": len(orbit),
        "status_counts": {Status(i).name: int((st == i).sum()) for i in np.unique(st)},
        "multiple_impact_times_s": mi,
        "x_at_45ms": x_at_45ms(model, args.ensemble),
        "deflector_impulse_sum": imp, "momentum_balance_rhs": rhs,
    }
    with open(f"{args.out}/summary.json", "w") as fh:
        json.dump(summary, fh, indent=2)
    x45 = summary["x_at_45ms"]
    printed = {k: v for k, v in summary.items() if k != "x_at_45ms"}
    print(json.dumps(printed, indent=2))
    lo, q1, med, q3, hi = x45["quantiles_10_25_50_75_90_mm"]
    print(f"x(45 ms) over {x45['orbits']} orbits perturbed at rounding level: median "
          f"{med:.2f} mm, quartiles {q1:.2f}-{q3:.2f}, 10-90 % {lo:.2f}-{hi:.2f}, range "
          f"{x45['min_mm']:.2f}-{x45['max_mm']:.2f} mm; the seed's {SEED_X45_MM} mm is at "
          f"the {x45['seed_value_percentile']:.0f}th percentile")
    print(f"figures written to {args.out}/")


if __name__ == "__main__":
    main()
