"""Regime maps of the free-mass drill over two parameters: μ × frequency and μ × preload.

For every design on a ``--n`` × ``--n`` grid (one batched computation per map),
``--ics`` random starts of the seed's kind (`vibrojax.sweep.initial_states`) run
``--discard`` impacts; the next 48 are classified (`vibrojax.sweep.classify_orbits`:
periodic of period k, chaotic, hopping on the resting ball after a transient, stalled,
stuck). Per design the map shows the most common regime (shade: its share of the
starts), and beside it the power into the stem over the 48 kept impacts divided by the
pressing force ((m + M) g + F_A, per unit ball mass), pooled over the starts.

Writes ``regime_map_<pair>.png`` and ``regime_map.json`` under ``--out`` (default
``results/regime_map``); ``--quick`` takes about a minute.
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
from matplotlib.colors import ListedColormap

import vibrojax as vj
from vibrojax import sweep

PAIRS = {
    "mu_frequency": ("mass_ratio", "frequency", lambda n: np.geomspace(2.0, 1000.0, n),
                     lambda n: np.linspace(5e3, 40e3, n), "mass ratio μ", "frequency f (Hz)"),
    "mu_preload": ("mass_ratio", "preload", lambda n: np.geomspace(2.0, 1000.0, n),
                   lambda n: np.linspace(0.0, 200.0, n), "mass ratio μ", "preload F_A/M (m/s²)"),
}
COLORS = ["tab:blue", "tab:red", "tab:green", "k", "tab:gray", "tab:orange"]


def regime_map(pair: str, n: int, ics: int, discard: int, seed: int = 0) -> dict:
    p1, p2, f1, f2, _, _ = PAIRS[pair]
    base = vj.FreeMassDrill()
    v1, v2 = f1(n), f2(n)
    m, shape = sweep.designs(base, **{p1: v1, p2: v2})
    z0 = sweep.initial_states(m, ics, seed=seed)  # per design: they depend on f
    t0 = time.perf_counter()
    b = sweep.bifurcation(m, z0, n_keep=48, discard=discard)
    dt = time.perf_counter() - t0
    fr = sweep.regime_fractions(b.regimes)
    stack = np.stack([fr[r.name.lower()] for r in sweep.Regime])  # (R, n, n)
    dominant = np.argmax(stack, 0)
    share = np.max(stack, 0)
    E = b.samples.deflector_energy.sum(-1)
    T = b.samples.flight_time.sum(-1)
    ident = np.asarray(vj.measures.impulse_identity(m))
    with np.errstate(invalid="ignore", divide="ignore"):
        eff = E.sum(0) / T.sum(0) / ident
    return {"pair": pair, "parameters": [p1, p2], "values": [v1.tolist(), v2.tolist()],
            "shape": list(shape), "ics": ics, "discard": discard, "seconds": dt,
            "maps_per_second": float(np.prod(shape) * ics * (discard + 48) / dt),
            "dominant": dominant.tolist(), "dominant_share": share.tolist(),
            "fractions": {r.name.lower(): fr[r.name.lower()].tolist() for r in sweep.Regime},
            "modal_period": np.asarray(fr["period"]).tolist(),
            "power_per_force_m_s": eff.tolist()}


def plot(res: dict, path: Path) -> None:
    _, _, _, _, l1, l2 = PAIRS[res["pair"]]
    v1, v2 = (np.asarray(v) for v in res["values"])
    dom = np.asarray(res["dominant"])
    share = np.asarray(res["dominant_share"])
    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(13, 5))
    cmap = ListedColormap(COLORS)
    ext = [np.log10(v1[0]), np.log10(v1[-1]), v2[0], v2[-1]]
    ax.imshow(dom.T, origin="lower", aspect="auto", extent=ext, cmap=cmap, vmin=-0.5,
              vmax=len(COLORS) - 0.5, interpolation="nearest", alpha=None)
    ax.imshow(np.ones_like(share.T), origin="lower", aspect="auto", extent=ext, cmap="gray",
              alpha=np.clip(1.0 - share.T, 0, 1) * 0.8, vmin=0, vmax=1, interpolation="nearest")
    for r, c in zip(sweep.Regime, COLORS, strict=True):
        if (dom == r).any():
            ax.plot([], [], "s", color=c, label=r.name.lower())
    ax.legend(fontsize=8, loc="upper right")
    ax.set_xlabel(f"log10 {l1}")
    ax.set_ylabel(l2)
    ax.set_title(f"most common regime of {res['ics']} random starts\n(paler: less common)")
    eff = np.asarray(res["power_per_force_m_s"], np.float64)
    im = ax2.imshow(eff.T, origin="lower", aspect="auto", extent=ext, cmap="viridis",
                    interpolation="nearest")
    fig.colorbar(im, ax=ax2, label="power / pressing force (m/s)")
    ax2.set_xlabel(f"log10 {l1}")
    ax2.set_ylabel(l2)
    ax2.set_title("power into the stem per unit pressing force\n(48 impacts after the transient)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--n", type=int, default=None, help="grid points per axis [40; quick 12]")
    ap.add_argument("--ics", type=int, default=None, help="starts per design [6; quick 3]")
    ap.add_argument("--discard", type=int, default=None, help="[2000; quick 300]")
    ap.add_argument("--out", default="results/regime_map")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    n = args.n or (12 if args.quick else 40)
    ics = args.ics or (3 if args.quick else 6)
    discard = args.discard if args.discard is not None else (300 if args.quick else 2000)
    if n < 2 or ics < 1 or discard < 0:
        ap.error("need --n >= 2, --ics >= 1, --discard >= 0")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    results = {}
    for pair in PAIRS:
        res = regime_map(pair, n, ics, discard, args.seed)
        plot(res, out / f"regime_map_{pair}.png")
        results[pair] = res
        counts = {r.name.lower(): int((np.asarray(res["dominant"]) == r).sum())
                  for r in sweep.Regime}
        print(f"[regime_map] {pair}: {n}x{n} designs x {ics} starts in {res['seconds']:.1f} s "
              f"({res['maps_per_second'] / 1e6:.2f} M maps/s); designs by most common "
              f"regime: {counts}")
    path = out / "regime_map.json"
    path.write_text(json.dumps(results))
    print(f"[regime_map] wrote {path} and the PNGs beside it")
    return results


if __name__ == "__main__":
    from vibrojax import distributed

    distributed.use_cores()  # one JAX CPU device per core: the designs split over them
    main()
