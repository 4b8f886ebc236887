"""Results that last: box collections and transfer operators on disk.

Each result is a pair of files with a common stem:

- ``<stem>.npz``: the arrays, plus ``header``, a JSON string holding the format name and
  version, the domain (lower, upper, periodic), the depth, the test-point strategy, the
  package version and a free ``meta`` dict (for the model's parameters); a transfer
  operator with observables also lists their names (arrays ``observable_<i>``);
- ``<stem>.json``: the same header, indented, for people and tools that read JSON.

The ``.npz`` is authoritative: loading reads the header inside it, so a result stays
self-contained if the sidecar is lost. Both files are written to temporary names and
renamed into place, so an interrupted write never leaves a half-written result (which
matters for checkpoints).
"""

from __future__ import annotations

import hashlib
import json
import os
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import scipy.sparse as sp

from vibrojax import distributed
from vibrojax.boxes import BoxGrid, BoxSet, Outer, PointStrategy, as_strategy, strategy_from_dict
from vibrojax.setoriented import DEFAULT_CHUNK, Map, relative_attractor
from vibrojax.transfer import TransferOperator
from vibrojax.version import __version__

__all__ = [
    "BOXES_FORMAT",
    "TRANSFER_FORMAT",
    "checkpointed_attractor",
    "load_boxes",
    "load_header",
    "load_transfer",
    "result_paths",
    "save_boxes",
    "save_transfer",
]

BOXES_FORMAT = "vibrojax.boxes"
TRANSFER_FORMAT = "vibrojax.transfer"
FORMAT_VERSION = 1

PathLike = str | os.PathLike


def result_paths(path: PathLike) -> tuple[Path, Path]:
    """The ``(.npz, .json)`` pair for ``path`` (with or without the ``.npz`` suffix)."""
    p = Path(path)
    stem = p.with_suffix("") if p.suffix == ".npz" else p
    return stem.with_name(stem.name + ".npz"), stem.with_name(stem.name + ".json")


def _header(
    fmt: str, boxes: BoxSet, points: PointStrategy | None, meta: dict[str, Any] | None
) -> dict[str, Any]:
    if meta is not None and not isinstance(meta, dict):
        raise ValueError(f"meta must be a dict, got {type(meta).__name__}")
    header = {
        "format": fmt,
        "format_version": FORMAT_VERSION,
        "domain": boxes.grid.to_dict(),
        "depth": boxes.depth,
        "n_boxes": len(boxes),
        "points": None if points is None else points.to_dict(),
        "vibrojax_version": __version__,
        "meta": meta or {},
    }
    try:
        json.dumps(header)
    except TypeError as e:
        raise ValueError(f"meta must be JSON-serialisable: {e}") from None
    return header


def _write(path: PathLike, header: dict[str, Any], arrays: dict[str, np.ndarray]) -> Path:
    npz, sidecar = result_paths(path)
    npz.parent.mkdir(parents=True, exist_ok=True)
    tmp_npz = npz.with_name(npz.name + ".tmp")
    tmp_json = sidecar.with_name(sidecar.name + ".tmp")
    with open(tmp_npz, "wb") as fh:
        np.savez(fh, header=np.array(json.dumps(header)), **arrays)
    tmp_json.write_text(json.dumps(header, indent=2) + "\n")
    os.replace(tmp_npz, npz)
    os.replace(tmp_json, sidecar)
    return npz


def _read(path: PathLike, fmt: str | None) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """Header and arrays of a result file; ``fmt=None`` accepts any vibrojax format."""
    npz, _ = result_paths(path)
    if not npz.exists():
        raise FileNotFoundError(f"no such result file: {npz}")
    try:
        with np.load(npz, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
        header = json.loads(str(arrays.pop("header")))
    except (OSError, ValueError, KeyError, zipfile.BadZipFile, json.JSONDecodeError) as e:
        raise ValueError(f"{npz} is not a vibrojax result file ({e})") from None
    found = header.get("format") if isinstance(header, dict) else None
    expected = (BOXES_FORMAT, TRANSFER_FORMAT) if fmt is None else (fmt,)
    if found not in expected:
        raise ValueError(f"{npz} holds format {found!r}, expected one of {expected}")
    if header.get("format_version") != FORMAT_VERSION:
        raise ValueError(
            f"{npz} has format version {header.get('format_version')!r}, "
            f"this vibrojax reads version {FORMAT_VERSION}"
        )
    return header, arrays


def _boxes_from(header: dict[str, Any], arrays: dict[str, np.ndarray], path: Path) -> BoxSet:
    try:
        boxes = BoxSet(BoxGrid.from_dict(header["domain"]), header["depth"], arrays["keys"])
    except KeyError as e:
        raise ValueError(f"{path} lacks the entry {e}") from None
    if len(boxes) != header.get("n_boxes"):
        raise ValueError(f"{path}: header says {header.get('n_boxes')} boxes, found {len(boxes)}")
    return boxes


def load_header(path: PathLike) -> dict[str, Any]:
    """The header (domain, depth, strategy, version, ``meta``) of a saved result."""
    return _read(path, None)[0]


def save_boxes(
    path: PathLike,
    boxset: BoxSet,
    meta: dict[str, Any] | None = None,
    *,
    points: PointStrategy | None = None,
) -> Path:
    """Write ``boxset`` to ``<stem>.npz`` + ``<stem>.json``; returns the ``.npz`` path.

    ``points`` records the test-point strategy that produced the boxes; ``meta`` is any
    JSON-serialisable dict (the model's parameters, say).
    """
    if not isinstance(boxset, BoxSet):
        raise ValueError(f"expected a BoxSet, got {type(boxset).__name__}")
    return _write(path, _header(BOXES_FORMAT, boxset, points, meta), {"keys": boxset.keys})


def load_boxes(path: PathLike) -> BoxSet:
    """Read a box collection written by :func:`save_boxes`."""
    header, arrays = _read(path, BOXES_FORMAT)
    return _boxes_from(header, arrays, result_paths(path)[0])


def save_transfer(path: PathLike, T: TransferOperator, meta: dict[str, Any] | None = None) -> Path:
    """Write a transfer operator (its boxes, raw counts and points per box)."""
    if not isinstance(T, TransferOperator):
        raise ValueError(f"expected a TransferOperator, got {type(T).__name__}")
    c = T.counts
    arrays = {
        "keys": T.boxes.keys,
        "n_points": T.n_points,
        "counts_data": c.data,
        "counts_indices": c.indices,
        "counts_indptr": c.indptr,
    }
    header = _header(TRANSFER_FORMAT, T.boxes, T.points, meta)
    if T.observables:
        header["observables"] = list(T.observables)
        for i, v in enumerate(T.observables.values()):
            arrays[f"observable_{i}"] = v
        if T.observed is not None:
            arrays["observed"] = T.observed
    return _write(path, header, arrays)


def load_transfer(path: PathLike) -> TransferOperator:
    """Read a transfer operator written by :func:`save_transfer`."""
    header, arrays = _read(path, TRANSFER_FORMAT)
    npz = result_paths(path)[0]
    boxes = _boxes_from(header, arrays, npz)
    n = len(boxes)
    try:
        counts = sp.csr_matrix(
            (arrays["counts_data"], arrays["counts_indices"], arrays["counts_indptr"]),
            shape=(n, n),
        )
        n_points = arrays["n_points"]
        names = header.get("observables") or []
        obs = {name: arrays[f"observable_{i}"] for i, name in enumerate(names)}
    except KeyError as e:
        raise ValueError(f"{npz} lacks the entry {e}") from None
    points = None if header.get("points") is None else strategy_from_dict(header["points"])
    return TransferOperator(boxes, counts, n_points, points, obs, arrays.get("observed"))


# ---------------------------------------------------------------------------------------------
# Checkpoint and resume: a wrapper around the subdivision steps
# ---------------------------------------------------------------------------------------------
def _fingerprint(boxes: BoxSet) -> str:
    h = hashlib.sha256(boxes.keys.tobytes())
    h.update(f"{boxes.depth}".encode())
    return h.hexdigest()


def _resume(path: PathLike, grid: BoxGrid, points: PointStrategy | Outer, start: BoxSet,
            depth: int) -> BoxSet | None:
    """The boxes of a compatible checkpoint, None if there is none; ValueError if stale."""
    if not result_paths(path)[0].exists():
        return None
    header = load_header(path)
    meta = header.get("meta", {})
    saved = load_boxes(path)
    problems = []
    if meta.get("algorithm") != "relative_attractor":
        problems.append("it was not written by relative_attractor")
    if saved.grid != grid:
        problems.append(f"its domain is {saved.grid!r}")
    if header.get("points") != points.to_dict():
        problems.append(f"its test points are {header.get('points')}")
    if meta.get("start") != _fingerprint(start):
        problems.append("it started from a different box collection")
    if problems:
        raise ValueError(f"checkpoint {path} does not belong to this run: " + "; ".join(problems))
    if saved.depth > depth:
        raise ValueError(f"checkpoint {path} is at depth {saved.depth}, beyond the requested {depth}")
    return saved


def checkpointed_attractor(
    path: PathLike,
    f: Map | Callable,
    grid: BoxGrid,
    depth: int,
    points: int | PointStrategy | Outer,
    *,
    start: BoxSet | None = None,
    progress: bool = True,
    chunk: int = DEFAULT_CHUNK,
) -> BoxSet:
    """:func:`~vibrojax.setoriented.relative_attractor`, saved to ``path`` after every depth
    step and resumed from there.

    A later call with the same arguments (a larger ``depth`` allowed) starts from the last
    completed step. Test points depend only on box key and depth, so the result equals that
    of an uninterrupted run. A checkpoint of another domain, test-point strategy or start
    raises ValueError (the map itself cannot be checked); so does one deeper than ``depth``.

    In a multi-process run (:mod:`vibrojax.distributed`) process 0 alone reads and writes
    the checkpoint and hands what it read to the others, so the path need not be on a
    shared file system; every process returns the covering.
    """
    first = BoxSet.full(grid, 0) if start is None else start
    if not isinstance(first, BoxSet) or first.grid != grid:
        raise ValueError("start must be a BoxSet on the given grid")
    strategy = points if isinstance(points, Outer) else as_strategy(points)
    meta = {"algorithm": "relative_attractor", "start": _fingerprint(first)}
    resumed = _resume_on_writer(path, grid, strategy, first, depth)

    def save(boxes: BoxSet) -> None:
        if distributed.is_writer():
            save_boxes(path, boxes, meta, points=strategy)

    return relative_attractor(
        f, grid, depth, points, start=first if resumed is None else resumed, progress=progress,
        chunk=chunk, on_step=save)


def _resume_on_writer(path: PathLike, grid: BoxGrid, points: PointStrategy | Outer,
                      start: BoxSet, depth: int) -> BoxSet | None:
    """:func:`_resume` in process 0, its outcome (boxes, none, or the error) sent to all."""
    if distributed.process_count() == 1:
        return _resume(path, grid, points, start, depth)
    saved, error = None, ""
    if distributed.is_writer():
        try:
            saved = _resume(path, grid, points, start, depth)
        except ValueError as e:
            error = str(e)
    writer = distributed.is_writer()
    # process 0 contributes [found, depth] and its keys / message; the others nothing
    head = np.asarray([[saved is not None, -1 if saved is None else saved.depth]] if writer
                      else np.zeros((0, 2)), np.int64)
    head = distributed.gather_concat(head)[0]
    keys = distributed.gather_concat(saved.keys if saved is not None else np.zeros(0, np.int64))
    text = distributed.gather_concat(np.frombuffer(error.encode(), np.uint8) if writer
                                     else np.zeros(0, np.uint8))
    if text.size:
        raise ValueError(text.tobytes().decode())
    return BoxSet(grid, int(head[1]), keys) if head[0] else None
