"""Box maps side by side on the Hénon and Leslie maps, and their Morse graphs.

For each map and each box-map mode (sampled Monte Carlo points, adaptive points,
padded corners, interval enclosure) at ``--depth``: the covering of the relative global
attractor, how many of 10^5 orbit points (iterated with numpy) fall outside it, the
attractors found by ``vibrojax.attractors`` with its defaults, and the Morse graph of
the box graph (sets, order, attracting sets). With ``--drill``, the same for the drill's
impact map on the seed example's domain at ``--drill-depth``, against the states of a
long orbit after its first 100 impacts (the modes that can lose the set lose some of
them; the outer mode cannot be trusted at grazing and keeps every box).

Writes ``<map>_morse.png`` (Morse graph and Morse sets of the interval mode, or of the
padded corners for the drill) and ``results.json`` under ``--out`` (default
``results/morse``); numbers are what this run measured.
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
from vibrojax import drill_analysis as da
from vibrojax import maps


def modes(points: int) -> dict:
    return {
        f"sampled ({points} Monte Carlo)": vj.MonteCarlo(points),
        f"adaptive (<= {points})": vj.Adaptive(points),
        "outer, padded corners": vj.Outer(),
        "outer, interval": vj.Outer("interval"),
    }


def study(f, grid, depth: int, mode, orbit: np.ndarray, chunk: int, graph: bool = True
          ) -> tuple[dict, object]:
    t0 = time.perf_counter()
    boxes = vj.relative_attractor(f, grid, depth, mode, progress=False, chunk=chunk)
    row = {"boxes": len(boxes), "orbit_points": len(orbit),
           "outside": int((~boxes.contains(orbit)).sum())}
    if not graph:
        return {**row, "seconds_with_compilation": time.perf_counter() - t0}, None
    T = vj.transition_matrix(f, boxes, mode, progress=False, chunk=chunk)
    row["seconds_with_compilation"] = time.perf_counter() - t0
    atts = vj.attractors(T)
    M = vj.morse_graph(T)
    c = boxes.centers()
    row["attractors"] = [{"boxes": len(a), "centre": c[a].mean(0).tolist(),
                          "orbit_share": float(boxes.select(a).contains(orbit).mean())}
                         for a in atts]
    row["morse"] = M.to_dict()
    return row, M


def figure(M, title: str, path: Path, labels: tuple[str, str]) -> None:
    fig, (a0, a1) = plt.subplots(1, 2, figsize=(11, 4.2), gridspec_kw={"width_ratios": [1, 1.6]})
    M.plot(a0)
    a0.set_title("Morse graph (attracting sets filled)")
    M.plot_sets(a1)
    a1.set_xlabel(labels[0])
    a1.set_ylabel(labels[1])
    a1.set_title("Morse sets")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--depth", type=int, default=20)
    ap.add_argument("--points", type=int, default=64, help="sampled / adaptive points per box")
    ap.add_argument("--drill", action="store_true", help="also the drill's impact map")
    ap.add_argument("--drill-depth", type=int, default=14)
    ap.add_argument("--out", default="results/morse")
    ap.add_argument("--quick", action="store_true", help="depth 14, drill depth 12")
    args = ap.parse_args(argv)
    if args.quick:
        args.depth, args.drill_depth = 14, 12
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    results: dict = {"depth": args.depth, "maps": {}}
    for name, f, grid, axes in (("henon", maps.henon, maps.henon_grid(), ("x", "y")),
                                ("leslie", maps.leslie, maps.leslie_grid(), ("x", "y"))):
        orbit = maps.orbit_points(name)
        rows = {}
        for label, mode in modes(args.points).items():
            rows[label], M = study(f, grid, args.depth, mode, orbit, vj.setoriented.DEFAULT_CHUNK)
            print(f"{name} depth {args.depth} {label}: {rows[label]['boxes']} boxes, "
                  f"{rows[label]['outside']} of {len(orbit)} orbit points outside, "
                  f"{len(rows[label]['attractors'])} attractors, Morse sets "
                  f"{rows[label]['morse']['sizes']}, attracting {rows[label]['morse']['attracting']}"
                  f" ({rows[label]['seconds_with_compilation']:.1f} s)", flush=True)
            if label == "outer, interval":
                figure(M, f"{name}, depth {args.depth}, interval enclosure",
                       out / f"{name}_morse.png", axes)
        results["maps"][name] = rows
    if args.drill:
        model = vj.FreeMassDrill()
        f, grid = da.box_map(model), da.drill_grid()
        orbit = vj.simulate(model, [0.0, 1e-3, 0.0, -1e-3], t_end=3.0).states[100:]
        rows = {}
        drill_modes = {"sampled (16 Monte Carlo)": vj.MonteCarlo(16),
                       f"adaptive (<= {args.points})": vj.Adaptive(args.points),
                       "outer, padded corners": vj.Outer()}
        for label, mode in drill_modes.items():
            # the padded corners of a box that straddles grazing span most of the domain:
            # its box graph would have ~N^2 edges, so only the covering is computed
            outer = isinstance(mode, vj.Outer)
            rows[label], _ = study(f, grid, args.drill_depth, mode, orbit, 2**15, not outer)
            r = rows[label]
            found = "" if outer else f", {len(r['attractors'])} attractors"
            print(f"drill depth {args.drill_depth} {label}: {r['boxes']} of "
                  f"{2 ** args.drill_depth} boxes, {r['outside']} of {len(orbit)} "
                  f"orbit states outside{found} ({r['seconds_with_compilation']:.1f} s)",
                  flush=True)
        results["drill"] = {"depth": args.drill_depth, "modes": rows}
    (out / "results.json").write_text(json.dumps(results, indent=1))
    print(f"written: {out}/results.json, {out}/henon_morse.png, {out}/leslie_morse.png")
    return results


if __name__ == "__main__":
    main()
