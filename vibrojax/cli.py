"""Command line: ``python -m vibrojax attractor|matrix|basins ...``.

``attractor``
    Box covering of the relative global attractor of the drill's impact map on a domain
    Q (seed Sec. 3.2), saved as ``<out>/<name>.npz`` + ``.json`` (the model's parameters
    and the domain in the JSON ``meta``), with the seed's Fig. 8 and Fig. 9 projections.
``matrix``
    Ulam transition matrix of the map on a saved covering, with the drilling
    observables (impulse, flight time, energy) per box; ``--absorb-landing`` makes a
    plastic landing an escape (the transient, bouncing dynamics).
``basins``
    Attractors (closed classes, ``--max-escape``), basin probabilities and basin
    fractions from a saved transition matrix, with a basin figure projected on two
    chosen coordinates.

Each command prints the paths of what it wrote. Errors in the input (missing or
foreign files, bad domains, bad parameters) end the program with a one-line message
and exit status 2.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

MODEL_FLAGS = {
    # flag: (field, help)
    "u0": ("u0", "plunger vibration amplitude u0 (m)"),
    "frequency": ("frequency", "excitation frequency f (Hz)"),
    "mass-ratio": ("mass_ratio", "mass ratio mu = M/m"),
    "alpha1": ("alpha1", "restitution ball-plunger"),
    "alpha2": ("alpha2", "restitution ball-deflector"),
    "preload": ("preload", "preload F_A/M (m/s^2)"),
    "gravity": ("gravity", "gravity g (m/s^2)"),
}
COORD_NAMES = ("phase", "x", "xdot", "ydot")


class CLIError(Exception):
    """A user error: printed as one line, exit status 2."""


def _add_model_flags(p: argparse.ArgumentParser, note: str) -> None:
    from vibrojax.models.free_mass import FreeMassDrill

    g = p.add_argument_group("model parameters (SI units; defaults: the seed's example)" + note)
    d = FreeMassDrill()
    for flag, (field, text) in MODEL_FLAGS.items():
        g.add_argument(f"--{flag}", type=float, default=None,
                       help=f"{text} [default {getattr(d, field):g}]")
    from vibrojax.models.free_mass import PINCH_RULES

    g.add_argument("--pinch-rule", dest="pinch_rule", choices=PINCH_RULES, default=None,
                   help=f"how a pinch is resolved (docs/contact_rules.md) [default {d.pinch_rule}]")


def _model_from(args: argparse.Namespace, meta: dict[str, Any] | None = None):
    """The model from the flags; with ``meta`` (a saved result's), flags must agree."""
    from vibrojax.models.free_mass import FreeMassDrill

    given = {field: getattr(args, field) for _, (field, _) in MODEL_FLAGS.items()
             if getattr(args, field) is not None}
    if getattr(args, "pinch_rule", None) is not None:
        given["pinch_rule"] = args.pinch_rule
    if meta is not None:
        saved = meta.get("model")
        if not isinstance(saved, dict):
            if not given:
                raise CLIError("the input file holds no model parameters (meta.model); "
                               "give them as flags")
            saved = {}
        clash = {k: (v, saved[k]) for k, v in given.items() if k in saved and saved[k] != v}
        if clash:
            text = ", ".join(f"{k}={v[0]} (file: {v[1]})" for k, v in clash.items())
            raise CLIError(f"model flags differ from the parameters the input was made with: {text}")
        given = {**saved, **given}
    try:
        return FreeMassDrill(**{k: v if k == "pinch_rule" else float(v)
                                for k, v in given.items()})
    except (TypeError, ValueError) as e:
        raise CLIError(str(e)) from None


def _parse_domain(words: list[str], model) -> tuple[dict[str, list[float]], str]:
    from vibrojax import drill_analysis as da
    from vibrojax.models.free_mass import FreeMassDrill

    if len(words) == 1 and words[0] in ("auto", "example", "default"):
        how = words[0]
        if how == "default":
            how = "example" if model == FreeMassDrill() else "auto"
        if how == "example":
            return {k: list(v) for k, v in da.EXAMPLE_DOMAIN.items()}, "example"
        return da.suggest_domain(model), "auto (orbit from the seed's initial condition)"
    if len(words) != 6:
        raise CLIError("--domain takes 6 numbers X_LO X_HI XDOT_LO XDOT_HI YDOT_LO YDOT_HI "
                       f"(SI units) or one of auto, example, default; got {words}")
    try:
        v = [float(w) for w in words]
    except ValueError:
        raise CLIError(f"--domain: not numbers: {words}") from None
    lo, hi = v[0::2], v[1::2]
    for name, a, b in zip(("x", "xdot", "ydot"), lo, hi, strict=True):
        if not (math.isfinite(a) and math.isfinite(b)):
            raise CLIError(f"--domain: the {name} bounds must be finite, got {a}, {b}")
        if not a < b:
            raise CLIError(f"--domain: need lower < upper for {name}, got {a} >= {b}")
    return {"lower": lo, "upper": hi}, "given"


def _depth(v: str) -> int:
    from vibrojax.boxes import MAX_DEPTH

    try:
        d = int(v)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {v!r}") from None
    if not 0 <= d <= MAX_DEPTH:
        raise argparse.ArgumentTypeError(f"depth must be in [0, {MAX_DEPTH}], got {d}")
    return d


def _positive(v: str) -> int:
    try:
        k = int(v)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {v!r}") from None
    if k < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {k}")
    return k


def _coord(v: str) -> int:
    if v in COORD_NAMES:
        return COORD_NAMES.index(v)
    try:
        i = int(v)
    except ValueError:
        i = -1
    if not 0 <= i < 4:
        raise argparse.ArgumentTypeError(f"a coordinate is one of {COORD_NAMES} or 0-3, got {v!r}")
    return i


def _provenance() -> dict[str, Any]:
    import jax

    return {"created": time.strftime("%Y-%m-%dT%H:%M:%S"), "jax": jax.__version__,
            "devices": [str(d) for d in jax.devices()],
            "x64": bool(jax.config.jax_enable_x64)}


def _load(path: str, kind: str):
    from vibrojax.io import load_boxes, load_header, load_transfer, result_paths

    npz = result_paths(path)[0]
    if not npz.exists():
        raise CLIError(f"no such {kind} file: {npz}")
    try:
        header = load_header(path)
        obj = load_boxes(path) if kind == "covering" else load_transfer(path)
    except ValueError as e:
        raise CLIError(str(e)) from None
    return obj, header


def _write_json(path: Path, data: dict[str, Any]) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data, indent=2, default=float) + "\n")
    return path


# ------------------------------------------------------------------------------- commands


def cmd_attractor(args: argparse.Namespace) -> list[Path]:

    from vibrojax import drill_analysis as da
    from vibrojax import plot as vplot
    from vibrojax.boxes import MonteCarlo
    from vibrojax.io import checkpointed_attractor, save_boxes

    model = _model_from(args)
    domain, how = _parse_domain(args.domain, model)
    try:
        grid = da.drill_grid(domain["lower"], domain["upper"])
    except ValueError as e:
        raise CLIError(f"--domain: {e}") from None
    points = MonteCarlo(args.points, seed=args.seed)
    out = Path(args.out)
    tag = hashlib.sha256(json.dumps([model.to_dict(), grid.to_dict(), points.to_dict()],
                                    sort_keys=True).encode()).hexdigest()[:12]
    checkpoint = out / f".{args.name}_checkpoint_{tag}"
    # the same map as 'matrix' uses: with a persistent compilation cache
    # (JAX_COMPILATION_CACHE_DIR) the second command reuses this one's kernel
    f = da.box_map(model)
    t0 = time.perf_counter()
    boxes = checkpointed_attractor(checkpoint, f, grid, args.depth, points,
                                   progress=not args.no_progress, chunk=args.chunk)
    seconds = time.perf_counter() - t0
    meta = {
        "algorithm": "relative_attractor",
        "model": model.to_dict(),
        "domain": grid.to_dict(),
        "domain_choice": how,
        "coordinates": list(da.COORDINATES),
        "units": ["rad", "m", "m/s", "m/s"],
        "seconds": seconds,
        **_provenance(),
    }
    written = [save_boxes(out / args.name, boxes, meta, points=points)]
    title = f"depth {boxes.depth}, {len(boxes)} boxes, {points.k} test points/box"
    written += vplot.drill_covering_figures(boxes, model, out / args.name, title=title)
    return written


def cmd_matrix(args: argparse.Namespace) -> list[Path]:
    from vibrojax import drill_analysis as da
    from vibrojax.boxes import MonteCarlo, strategy_from_dict
    from vibrojax.io import save_transfer
    from vibrojax.transfer import transition_matrix

    boxes, header = _load(args.covering, "covering")
    if boxes.grid.ndim != 4 or not boxes.grid.periodic[0]:
        raise CLIError(f"{args.covering} is not a covering of the drill's state space "
                       f"(phase, x, xdot, ydot) with a periodic phase")
    meta_in = header.get("meta", {})
    model = _model_from(args, meta_in)
    if args.points is not None:
        points = MonteCarlo(args.points, seed=args.seed)
    elif header.get("points"):
        points = strategy_from_dict(header["points"])
    else:
        points = MonteCarlo(32, seed=args.seed)
    f = da.box_map(model, absorb_landing=args.absorb_landing)
    t0 = time.perf_counter()
    T = transition_matrix(f, boxes, points, progress=not args.no_progress, chunk=args.chunk)
    seconds = time.perf_counter() - t0
    stem = Path(args.out) / args.name if args.out else \
        Path(args.covering).with_suffix("").with_name(args.name)
    summary = {
        "boxes": len(T), "transitions": int(T.counts.nnz), "test_points": int(T.n_points.sum()),
        "mean_escape": float(T.escape.mean()),
        "boxes_with_escape": int((T.escape > 0).sum()),
        "absorb_landing": bool(args.absorb_landing),
        "seconds": seconds, "points_per_s": float(len(T) * points.count(4) / seconds),
    }
    meta = {"algorithm": "transition_matrix", "model": model.to_dict(),
            "covering": str(Path(args.covering)), "absorb_landing": bool(args.absorb_landing),
            "summary": summary, **_provenance()}
    return [save_transfer(stem, T, meta)]


def cmd_basins(args: argparse.Namespace) -> list[Path]:

    from vibrojax import drill_analysis as da
    from vibrojax import plot as vplot
    from vibrojax.transfer import attractors, basin_fractions, basins, invariant_measure

    T, header = _load(args.transfer, "transfer")
    if not 0.0 <= args.max_escape < 1.0:
        raise CLIError(f"--max-escape must be in [0, 1), got {args.max_escape}")
    n = T.boxes.grid.ndim
    if any(c >= n for c in args.project) or args.project[0] == args.project[1]:
        raise CLIError(f"--project needs two distinct coordinates of the {n}-D state space")
    atts = attractors(T, max_escape=args.max_escape)
    prob = basins(T, atts) if atts else np.zeros((len(T), 0))
    frac = basin_fractions(prob, T.boxes) if atts else np.zeros(0)
    model_meta = header.get("meta", {}).get("model")
    rows = []
    for a, fr in zip(atts, frac, strict=True):
        row: dict[str, Any] = {"boxes": len(a), "basin_fraction": float(fr)}
        if T.observables and "flight_time" in T.observables:
            import warnings

            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)
                mu = invariant_measure(T, a)
            rates = da.drilling_rates(T, mu)
            row.update({k: float(v) for k, v in rates.items()})
        rows.append(row)
    order = np.argsort(-frac) if len(frac) else np.zeros(0, int)
    stem = Path(args.out) / args.name if args.out else \
        Path(args.transfer).with_suffix("").with_name(args.name)
    arrays = {"keys": T.boxes.keys, "probabilities": prob,
              "attractor_of_box": _labels(len(T), atts)}
    stem.parent.mkdir(parents=True, exist_ok=True)
    npz = stem.with_name(stem.name + ".npz")
    np.savez(npz, **arrays)
    summary = {
        "transfer": str(Path(args.transfer)), "max_escape": args.max_escape,
        "attractors": len(atts), "basin_fraction_total": float(frac.sum()),
        "escaping_fraction": float(1.0 - prob.sum(axis=1).mean()) if atts else 1.0,
        "by_basin_fraction": [rows[i] | {"index": int(i)} for i in order],
        "model": model_meta, **_provenance(),
    }
    if model_meta:
        from vibrojax.models.free_mass import FreeMassDrill

        summary["impulse_identity"] = da.impulse_identity(FreeMassDrill(**model_meta))
    written = [npz, _write_json(stem.with_name(stem.name + ".json"), summary)]
    labels = da.LABELS if n == 4 else [f"z{i}" for i in range(n)]
    written.append(vplot.basin_figure(T.boxes, prob, frac, tuple(args.project), labels,
                                      stem.with_name(stem.name + ".png")))
    return written


def cmd_scene(args: argparse.Namespace) -> list[Path]:
    """Run a scene file (vibrojax.scene): the simplest model that holds it, one analysis."""
    from vibrojax.scene import run_scene

    out = args.out if args.out else str(Path("results") / "scenes" / Path(args.file).stem)
    try:
        res = run_scene(args.file, out, quick=args.quick)
    except ValueError as e:
        raise CLIError(str(e)) from None
    return [Path(f) for f in res["files"]]


def _labels(n: int, atts: list[np.ndarray]) -> np.ndarray:
    lab = np.full(n, -1, dtype=np.int64)
    for i, a in enumerate(atts):
        lab[a] = i
    return lab


# ------------------------------------------------------------------------------- parser


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m vibrojax", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="command", required=True)

    a = sub.add_parser("attractor", help="box covering of the relative global attractor")
    _add_model_flags(a, "")
    a.add_argument("--domain", nargs="+", default=["default"], metavar="V",
                   help="Q for (x, xdot, ydot): X_LO X_HI XDOT_LO XDOT_HI YDOT_LO YDOT_HI (SI), "
                        "or 'example' (the seed example's Q), 'auto' (from an orbit), "
                        "'default' (example for the default model, else auto); the phase is "
                        "always [0, 2 pi), periodic")
    a.add_argument("--depth", type=_depth, default=16, help="bisection depth [16]")
    a.add_argument("--points", type=_positive, default=32,
                   help="Monte Carlo test points per box [32]")
    a.add_argument("--seed", type=int, default=0, help="test-point seed [0]")
    a.add_argument("--out", default="results/cli", help="output folder [results/cli]")
    a.add_argument("--name", default="covering", help="file stem [covering]")
    a.add_argument("--chunk", type=_positive, default=2**18, help="test points per device call")
    a.add_argument("--no-progress", action="store_true", help="no progress bars")
    a.set_defaults(run=cmd_attractor)

    m = sub.add_parser("matrix", help="Ulam transition matrix on a saved covering")
    m.add_argument("covering", help="covering file (.npz) written by 'attractor'")
    _add_model_flags(m, "; read from the covering, flags must agree")
    m.add_argument("--points", type=_positive, default=None,
                   help="test points per box [the covering's strategy, so that the matrix "
                        "is closed on it]")
    m.add_argument("--seed", type=int, default=0, help="test-point seed with --points [0]")
    m.add_argument("--absorb-landing", action="store_true",
                   help="count a plastic landing (ball at rest for good) as an escape")
    m.add_argument("--out", default=None, help="output folder [the covering's]")
    m.add_argument("--name", default="transfer", help="file stem [transfer]")
    m.add_argument("--chunk", type=_positive, default=2**18, help="test points per device call")
    m.add_argument("--no-progress", action="store_true", help="no progress bars")
    m.set_defaults(run=cmd_matrix)

    b = sub.add_parser("basins", help="attractors, basin probabilities and basin fractions")
    b.add_argument("transfer", help="transition matrix file (.npz) written by 'matrix'")
    b.add_argument("--max-escape", type=float, default=0.01,
                   help="accept closed classes leaking at most this per step [0.01]")
    b.add_argument("--project", nargs=2, type=_coord, default=[3, 2], metavar=("H", "V"),
                   help="coordinates of the basin figure (names or 0-3) [ydot xdot]")
    b.add_argument("--out", default=None, help="output folder [the transfer file's]")
    b.add_argument("--name", default="basins", help="file stem [basins]")
    b.set_defaults(run=cmd_basins)

    s = sub.add_parser("scene", help="run a scene file (TOML): the simplest model that holds "
                                     "it, one analysis (vibrojax.scene)")
    s.add_argument("file", help="scene file (.toml), e.g. experiments/scenes/free_mass.toml")
    s.add_argument("--out", default=None, help="output folder [results/scenes/<file stem>]")
    s.add_argument("--quick", action="store_true", help="small sizes (vibrojax.scene.QUICK)")
    s.set_defaults(run=cmd_scene)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from vibrojax import distributed

    # one JAX CPU device per core, so that the engine keeps every core busy with chunks
    # of the map (nothing when JAX is already running, as under the tests)
    distributed.use_cores()
    # under `python -m vibrojax.launch -n N -- python -m vibrojax ...` (or a cluster's
    # scheduler) the processes join; each computes the whole result, process 0 writes it
    distributed.initialize()
    try:
        if distributed.is_writer():
            written = args.run(args)
        else:  # the other processes' copies of the files go to a scratch directory
            with tempfile.TemporaryDirectory() as scratch:
                if hasattr(args, "out"):
                    args.out = scratch
                args.run(args)
            written = []
    except CLIError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    for path in written:
        print(path)
    return 0
