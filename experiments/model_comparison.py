"""One design through the three models: what each predicts and what each costs (issue 10, part 4).

The design is the seed's example (Sec. 3): u0 = 10 µm, f = 20 kHz, α1 = 0.9, α2 = 0.7,
μ = 200, F_A/M = 10 m/s², g = 9.81 m/s², with the free mass of `RodDrill` (m = 3 g) and its
steel stem on rock (L = 0.2 m, 6 mm diameter, k = 2·10⁸ N/m, γ = 10; N = 200 cells). Four
levels of detail:

1. ``FixedOscillator``: the oscillator held at a stand-off d. d is the free-mass drill's mean
   oscillator position: the time average of x(t) (Eq. 9 and the carry and stack phases,
   `vibrojax.reconstruct`, sampled every 2 µs) over the bouncing part of the orbits of the
   ensemble of item 2, pooled over the ensemble (Σ∫x dt / ΣT, with its 95 % interval); the
   seed orbit's own average (from the seed's initial state, bouncing part) is reported
   beside it, not used (one chaotic orbit);
2. ``FreeMassDrill``: the seed's four-dimensional map;
3. ``RodDrill`` one-way: the rigid orbits' deflector impacts drive the elastic stem as
   exponential pulses of the rigid impulse (`vibrojax.rod.drive`, `rigid_pulse_decay`);
4. ``RodDrill`` two-way: the stem decides every single-bounce rebound
   (`vibrojax.rod.coupled_simulate`).

Predictions, over ensembles of orbits from the seed's kind of initial state
(`vibrojax.transient.seed_like_states`; for the fixed oscillator its analogue
`vibrojax.scene.seed_like_fixed`), each orbit's window ending before the ball first comes to
rest (the regime of blows; `vibrojax.scene.ensemble_window`, `rod_orbit`), pooled as ratios of
sums with 95 % delta-method intervals (`vibrojax.scene.ensemble_rates`, `rod_rates`):
plunger impacts per second, impulse rate into the stem (rigid) or the rock (rod) in N, and
energy rate into the stem or the rock in W (rigid: m · per-unit-mass rates).

Costs, measured in the same run on this machine: impact maps per second of each rigid map on
a batch of 2^14 states (float64, warm, best of 3), and for every model the sequential rate
(one orbit, warm): a single-lane ``lax.scan`` of the rigid maps (as `vibrojax.simulate` runs
them) along the ensemble orbit that bounces longest, for its bouncing steps (at most 2048), the rod's coupled steps (one-way: simulate + drive; two-way:
coupled_simulate, host loops over blows) over two orbits of the ensemble.

Writes ``results/model_comparison/results.json`` (the table, the ensembles' details, the
stand-off's derivation) and ``model_comparison.png``.

    python experiments/model_comparison.py [--quick] [--out results/model_comparison]
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import time
from pathlib import Path

import jax
import jax.numpy as jnp

jax.config.update("jax_enable_x64", True)

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

import vibrojax as vj
from vibrojax import scene as S
from vibrojax.models import fixed_oscillator as fo
from vibrojax.models import rod as R

OUT = Path(__file__).resolve().parents[1] / "results" / "model_comparison"
ROWS = ("FixedOscillator", "FreeMassDrill", "RodDrill one-way", "RodDrill two-way")


def bouncing_mean_height(drill, starts, steps: int, dt: float = 2e-6) -> dict:
    """Per orbit ∫x dt and T over the bouncing part (up to the step in which the ball first
    comes to rest), from the closed forms sampled every ``dt``; pooled mean with its 95 %
    interval."""
    num, den = [], []
    for z in starts:
        orbit = S.bouncing_part(vj.simulate(drill, z, n=steps))
        T = float(orbit.times[-1] - orbit.times[0])
        if T <= 0:
            continue
        t = np.arange(orbit.times[0], orbit.times[-1], dt)
        x = vj.reconstruct(orbit, t)["x"]
        num.append(float(np.mean(x)) * T)
        den.append(T)
    return S.pooled_rate(np.array(num), np.array(den))


def seed_orbit_height(drill, steps: int, dt: float = 2e-6) -> float:
    """The seed orbit's own mean x over its bouncing part (a single chaotic orbit: context
    only)."""
    orbit = S.bouncing_part(vj.simulate(drill, vj.transient.SEED_STATE, n=steps))
    t = np.arange(orbit.times[0], orbit.times[-1], dt)
    return float(np.mean(vj.reconstruct(orbit, t)["x"]))


def batch_rate(fn, z: np.ndarray) -> float:
    """Maps per second of a batched map on the states z (warm, best of 3)."""
    zj = jax.device_put(z)
    out = fn(zj)
    jax.block_until_ready(out)
    best = math.inf
    for _ in range(3):
        t = time.perf_counter()
        jax.block_until_ready(fn(zj))
        best = min(best, time.perf_counter() - t)
    return len(z) / best


@functools.partial(jax.jit, static_argnames=("step", "n"))
def _scan(step, model, z, n: int):
    """n map steps of one orbit (lax.scan over one lane, budget 24, as `vibrojax.simulate`)."""
    def body(z, _):
        zn, _ = step(model, z[None], budget=24)
        return zn[0], None

    return jax.lax.scan(body, z, None, length=n)[0]


def sequential_rate(step, model, z0, n: int) -> float:
    """Map steps per second of one orbit of n steps (warm, best of 3)."""
    z = jnp.asarray(z0)
    jax.block_until_ready(_scan(step, model, z, n))
    best = math.inf
    for _ in range(3):
        t = time.perf_counter()
        jax.block_until_ready(_scan(step, model, z, n))
        best = min(best, time.perf_counter() - t)
    return n / best


def tile(z: np.ndarray, n: int) -> np.ndarray:
    return np.asarray(z)[np.arange(n) % len(z)]


def row(rates: dict, keys: tuple[str, str, str], scale: tuple[float, float, float]) -> dict:
    out = {}
    for name, k, s in zip(("impact_rate_per_s", "impulse_rate_N", "energy_rate_W"), keys, scale,
                          strict=True):
        r = rates[k]
        out[name] = {"value": None if r["value"] is None else r["value"] * s,
                     "ci95": [None if c is None else c * s for c in r["ci95"]],
                     "orbits": r["orbits"]}
    return out


def figure(table: dict, path: Path, title: str) -> None:
    fig, axs = plt.subplots(1, 4, figsize=(17, 4.6))
    quantities = (("impact_rate_per_s", "plunger impacts per second"),
                  ("impulse_rate_N", "impulse rate into stem / rock (N)"),
                  ("energy_rate_W", "energy rate into stem / rock (W)"))
    x = np.arange(len(ROWS))
    for ax, (k, lab) in zip(axs[:3], quantities, strict=True):
        v = np.array([table[r][k]["value"] if table[r][k]["value"] is not None else np.nan
                      for r in ROWS])
        lo = np.array([table[r][k]["ci95"][0] if table[r][k]["ci95"][0] is not None else np.nan
                       for r in ROWS])
        hi = np.array([table[r][k]["ci95"][1] if table[r][k]["ci95"][1] is not None else np.nan
                       for r in ROWS])
        err = np.nan_to_num(np.stack([v - lo, hi - v]), nan=0.0)
        ax.bar(x, v, yerr=err, capsize=4, color=[f"C{i}" for i in range(len(ROWS))])
        ax.set_xticks(x, [r.replace(" ", "\n") for r in ROWS], fontsize=8)
        ax.set_title(lab + "\n(pooled, 95 % CI)", fontsize=9)
        if k == "impact_rate_per_s":  # how long the blows last before the ball rests
            for i, r in enumerate(ROWS):
                ax.annotate(f"{table[r]['window_s'] * 1e3:.3g} ms", (i, 0), xytext=(0, 3),
                            textcoords="offset points", ha="center", fontsize=7,
                            color="white")
    ax = axs[3]
    batch = [table[r]["cost"].get("maps_per_s_batch") for r in ROWS]
    seq = [table[r]["cost"].get("steps_per_s_sequential") for r in ROWS]
    w = 0.38
    ax.bar(x - w / 2, [b if b else np.nan for b in batch], w, color="0.3",
           label="batch of 2^14 (maps/s)")
    ax.bar(x + w / 2, [s if s else np.nan for s in seq], w, color="0.7",
           label="one orbit, sequential (steps/s)")
    ax.set_yscale("log")
    ax.set_xticks(x, [r.replace(" ", "\n") for r in ROWS], fontsize=8)
    ax.set_title("cost: map steps per second (log)", fontsize=9)
    ax.legend(fontsize=7)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small ensembles")
    ap.add_argument("--out", type=Path, default=OUT)
    a = ap.parse_args(argv)
    q = a.quick
    n_fm, n_fo, n_rod = (16, 32, 2) if q else (64, 256, 8)
    steps, rod_steps = (100, 20) if q else (2000, 200)
    batch = 2**12 if q else 2**14
    t_all = time.perf_counter()
    drill = vj.FreeMassDrill()
    rod = R.RodDrill(n_cells=200)
    m = float(rod.ball_mass)
    starts = vj.transient.seed_like_states(n_fm, seed=1, model=drill)

    # 1. the stand-off: the free-mass drill's mean oscillator position while the ball bounces
    h = bouncing_mean_height(drill, starts, steps)
    d = h["value"]
    fixed = vj.FixedOscillator(u0=drill.u0, frequency=drill.frequency, standoff=d,
                               alpha1=drill.alpha1, alpha2=drill.alpha2, gravity=drill.gravity)

    # 2. predictions
    w_fo = S.ensemble_window(fixed, S.seed_like_fixed(fixed, n_fo, seed=1), steps)
    w_fm = S.ensemble_window(drill, starts, steps)
    r_fo, r_fm = S.ensemble_rates(w_fo, m), S.ensemble_rates(w_fm, m)
    rod_rows = {side: [S.rod_orbit(drill, rod, z, rod_steps, side) for z in starts[:n_rod]]
                for side in ("one_way", "two_way")}
    r_rod = {side: S.rod_rates(rows) for side, rows in rod_rows.items()}
    rigid = ("impact_rate_per_s", "impulse_rate_N", "energy_rate_W")
    rodk = ("impact_rate_per_s", "rock_impulse_rate_N", "rock_power_W")
    table = {"FixedOscillator": row(r_fo, rigid, (1, 1, 1)),
             "FreeMassDrill": row(r_fm, rigid, (1, 1, 1)),
             "RodDrill one-way": row(r_rod["one_way"], rodk, (1, 1, 1)),
             "RodDrill two-way": row(r_rod["two_way"], rodk, (1, 1, 1))}
    for name, r in zip(ROWS, (r_fo, r_fm, r_rod["one_way"], r_rod["two_way"]), strict=True):
        table[name]["window_s"] = r["mean_window_s"]  # mean window before the ball rests
    for name, r in (("FixedOscillator", r_fo), ("FreeMassDrill", r_fm)):
        table[name]["rested_fraction"] = r["rested_fraction"]

    # 3. costs (warm: everything above compiled the kernels timed here)
    z_fo = tile(S.seed_like_fixed(fixed, 256, seed=2), batch)
    z_fm = tile(vj.drill_analysis.attractor_region_states(256, seed=2), batch)
    table["FixedOscillator"]["cost"] = {
        "maps_per_s_batch": batch_rate(lambda z: fo.impact_map(fixed, z), z_fo)}
    table["FreeMassDrill"]["cost"] = {
        "maps_per_s_batch": batch_rate(lambda z: vj.impact_map(drill, z), z_fm)}
    # sequential: the ensemble orbit that bounces longest, for as many steps as it bounces
    # (capped at 2048), so that only steps of the bouncing regime are timed
    z_fo0 = S.seed_like_fixed(fixed, n_fo, seed=1)
    for name, step, model, w, z in (("FixedOscillator", fo.impact_map, fixed, w_fo, z_fo0),
                                    ("FreeMassDrill", vj.impact_map, drill, w_fm, starts)):
        i = int(np.argmax(w.steps))
        n_seq = int(min(w.steps[i], 2048))
        table[name]["cost"]["steps_per_s_sequential"] = sequential_rate(step, model, z[i], n_seq)
        table[name]["cost"]["sequential_steps_timed"] = n_seq
    for side, name in (("one_way", "RodDrill one-way"), ("two_way", "RodDrill two-way")):
        warm = [S.rod_orbit(drill, rod, z, rod_steps, side) for z in starts[:2]]
        table[name]["cost"] = {"steps_per_s_sequential": sum(r["steps"] for r in warm)
                               / sum(r["seconds"] for r in warm)}

    res = {
        "command": "python experiments/model_comparison.py" + (" --quick" if q else ""),
        "design": {"drill": drill.to_dict(), "rod": rod.to_dict(), "ball_mass_kg": m,
                   "fixed_oscillator": fixed.to_dict()},
        "standoff": {"value_m": d, "pooled_mean_x_bouncing": h,
                     "seed_orbit_mean_x_bouncing_m": seed_orbit_height(drill, steps),
                     "how": "time average of the oscillator centre x(t) over the bouncing part "
                            "(before the ball first comes to rest) of the FreeMassDrill "
                            "ensemble's orbits, pooled (sum of integrals / sum of durations)"},
        "ensembles": {"FreeMassDrill_orbits": n_fm, "FixedOscillator_orbits": n_fo,
                      "RodDrill_orbits": n_rod, "steps": steps, "rod_steps": rod_steps,
                      "window": "each orbit until the step before the ball first comes to rest"},
        "table": table,
        "details": {"FixedOscillator": r_fo, "FreeMassDrill": r_fm,
                    "RodDrill": {s: {k: v for k, v in r.items()} for s, r in r_rod.items()},
                    "RodDrill_per_orbit": rod_rows},
        "batch": batch,
        "devices": [str(x) for x in jax.devices()],
    }
    res["seconds"] = time.perf_counter() - t_all
    a.out.mkdir(parents=True, exist_ok=True)
    figure(table, a.out / "model_comparison.png",
           f"seed design, m = {m * 1e3:g} g; fixed stand-off d = {d * 1e3:.3f} mm (mean x of "
           f"the free-mass drill); windows end before the ball first rests; {res['command']}")
    (a.out / "results.json").write_text(json.dumps(S.to_json(res), indent=1) + "\n")
    print(f"stand-off d = {d * 1e3:.4f} mm  (95 % CI {h['ci95'][0] * 1e3:.4f} - "
          f"{h['ci95'][1] * 1e3:.4f} mm)")
    hdr = f"{'model':18s} {'impacts/s':>20s} {'impulse N':>22s} {'energy W':>22s} " \
          f"{'maps/s batch':>13s} {'steps/s seq':>12s} {'window ms':>10s}"
    print(hdr)

    def fmt(r):
        if r["value"] is None:
            return "-"
        lo, hi = r["ci95"]
        return f"{r['value']:.4g} [{lo:.3g}, {hi:.3g}]" if lo is not None else f"{r['value']:.4g}"

    for name in ROWS:
        t_ = table[name]
        b = t_["cost"].get("maps_per_s_batch")
        print(f"{name:18s} {fmt(t_['impact_rate_per_s']):>20s} {fmt(t_['impulse_rate_N']):>22s} "
              f"{fmt(t_['energy_rate_W']):>22s} {(f'{b:.3g}' if b else '-'):>13s} "
              f"{t_['cost']['steps_per_s_sequential']:12.3g} {t_['window_s'] * 1e3:10.3g}")
    print(f"wrote {a.out}/results.json, model_comparison.png in {res['seconds']:.0f} s")
    return res


if __name__ == "__main__":
    main()
