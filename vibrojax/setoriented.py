"""Set-oriented algorithms: the relative global attractor and unstable sets.

For a map ``T: R^n -> R^n`` (Eq. (36)) and a box ``Q``, the relative global attractor
is ``A_Q = intersection_{k >= 0} T^k(Q)`` (Eq. (37)). The subdivision algorithm of
Sec. 3.2 (Dellnitz and Hohmann 1997) approximates it by collections ``B^(i)`` of boxes
covering ``Q^(i)`` (Eq. (38)), repeating

1. *subdivision*: bisect every box, cycling the cutting direction;
2. *selection*: keep the boxes hit by the image of the current collection,
   ``B <- {b in B : b intersects T(union B)}``.

The image of a box is represented by the images of test points (footnote 1 of the paper:
forward images, no inverse map needed). The work is done by :class:`BoxMap`: it vmaps and
jits ``f``, streams the test points through in chunks of bounded size, shards each chunk
over all JAX devices, turns the images into box keys on the device and drops non-finite
images and images outside the domain (key ``-1``).
"""

from __future__ import annotations

import hashlib
import os
from collections import OrderedDict
from collections.abc import Callable, Iterator
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec
from tqdm.auto import tqdm

from vibrojax.boxes import (
    BoxGrid,
    BoxSet,
    PointStrategy,
    as_strategy,
    check_device_depth,
    device_key_dtype,
)
from vibrojax.io import load_boxes, load_header, result_paths, save_boxes

__all__ = [
    "DEFAULT_CHUNK",
    "BoxMap",
    "lookup",
    "lookup_table",
    "relative_attractor",
    "unstable_set",
]

#: Default number of test points evaluated per device call.
DEFAULT_CHUNK = 2**18

Map = Callable[[jax.Array], jax.Array]


class BoxMap:
    """A point map ``f: (n,) -> (n,)`` acting on boxes through test points.

    Args:
        f: jittable map of one state; the engine vmaps and jits it.
        grid: the box grid (domain) that images are looked up in.
        points: test-point strategy, or an int ``k`` for ``MonteCarlo(k)``.
        chunk: test points per device call (memory stays bounded by this); each call
            evaluates ``batch = ceil(chunk / k)`` whole boxes, rounded up to a multiple of
            the device count.

    A chunk of box keys is laid out on a 1-D mesh over ``jax.devices()``; every lane's
    result depends only on its box key, depth and test point, so results are identical
    for any number of devices and any chunk size. The compiled kernel is cached per
    ``(f, grid, points)`` (and batch shape), so later calls with the same map (another depth, a
    resumed run, a transition matrix after a covering) do not compile it again.
    """

    def __init__(
        self, f: Map, grid: BoxGrid, points: int | PointStrategy, *, chunk: int = DEFAULT_CHUNK
    ) -> None:
        if not isinstance(grid, BoxGrid):
            raise ValueError(f"grid must be a BoxGrid, got {type(grid).__name__}")
        if isinstance(chunk, bool) or not isinstance(chunk, (int, np.integer)) or chunk < 1:
            raise ValueError(f"chunk must be a positive integer, got {chunk!r}")
        n = grid.ndim
        out = jax.eval_shape(f, jax.ShapeDtypeStruct((n,), jnp.result_type(float)))
        if getattr(out, "shape", None) != (n,):
            raise ValueError(f"f must map shape ({n},) to ({n},), it returns {out}")
        self.f = f
        self.grid = grid
        self.points = as_strategy(points)
        self.k = self.points.count(n)
        devices = jax.devices()
        self.n_devices = len(devices)
        per_call = -(-int(chunk) // self.k)
        self.batch = -(-per_call // self.n_devices) * self.n_devices
        self._kernel = _compiled(f, grid, self.points)
        self._sharding = NamedSharding(Mesh(np.array(devices), ("boxes",)), PartitionSpec("boxes"))

    def image_chunks(self, boxes: BoxSet) -> Iterator[tuple[int, int, jax.Array]]:
        """Yield ``(start, m, keys)``: the image keys ``(batch, k)`` (on the device) of the
        test points of ``boxes.keys[start:start + m]``; rows ``>= m`` are padding (``-1``).

        The next chunk is dispatched before the current one is handed out, so the device
        keeps working while the caller processes it.
        """
        if boxes.grid != self.grid:
            raise ValueError(f"boxes live on {boxes.grid!r}, the map on {self.grid!r}")
        check_device_depth(boxes.depth)
        dt = device_key_dtype()
        d = boxes.depth
        params = (
            self.grid.shifts(d).astype(dt),
            self.grid.cells(d).astype(dt),
            self.grid.width(d),
            np.asarray(d, dtype=dt),
        )
        B = self.batch
        pending = None
        for start in range(0, len(boxes), B):
            part = boxes.keys[start : start + B]
            m = part.size
            keys = np.full(B, part[0], dtype=dt)
            keys[:m] = part
            valid = np.arange(B) < m
            out = self._kernel(
                jax.device_put(keys, self._sharding),
                jax.device_put(valid, self._sharding),
                *params,
            )
            if pending is not None:
                yield pending
            pending = (start, m, out)
        if pending is not None:
            yield pending

    def hits(self, boxes: BoxSet) -> np.ndarray:
        """Boolean mask over ``boxes``: which of them the images of their test points hit
        (the selection step, ``B intersect F(B)``)."""
        if len(boxes) == 0:
            return np.zeros(0, dtype=bool)
        table = lookup_table(boxes)
        hit = jnp.zeros(table.size, dtype=bool)
        for _, _, tk in self.image_chunks(boxes):
            hit = _mark(hit, table, tk)
        return np.asarray(hit)[: len(boxes)]

    def image_keys(self, boxes: BoxSet) -> np.ndarray:
        """Sorted unique keys of all boxes hit by the images of ``boxes``."""
        parts = [np.zeros(0, dtype=np.int64)]
        for _, _, tk in self.image_chunks(boxes):
            s = np.asarray(_sort(tk)).astype(np.int64)
            first = np.concatenate([[True], s[1:] != s[:-1]])
            parts.append(s[first & (s >= 0)])
        return np.unique(np.concatenate(parts))


#: Smallest lookup table; tables are padded to powers of two from here on, so the small
#: lookup kernels compile once per size class instead of once per collection size.
MIN_TABLE = 2**12


def lookup_table(boxes: BoxSet) -> jax.Array:
    """The sorted keys of ``boxes`` on the device, padded with the largest key value to
    ``max(MIN_TABLE, 2**ceil(log2 N))`` entries (the padding never matches a key)."""
    dt = device_key_dtype()
    size = max(MIN_TABLE, 1 << (len(boxes) - 1).bit_length())
    table = np.full(size, np.iinfo(dt).max, dtype=dt)
    table[: len(boxes)] = boxes.keys
    return jnp.asarray(table)


def _image_keys(
    f: Map,
    grid: BoxGrid,
    points: PointStrategy,
    keys: jax.Array,
    valid: jax.Array,
    shifts: jax.Array,
    cells: jax.Array,
    width: jax.Array,
    depth: jax.Array,
) -> jax.Array:
    """Keys ``(B, k)`` of the images of the test points of boxes ``keys`` (``-1``: none,
    and for rows with ``valid`` false); the depth enters only through the arrays."""
    n = grid.ndim
    fdt = jnp.result_type(float)
    u = points.unit_points(keys, depth, n)
    columns = []
    for i in range(n):  # one column at a time, as in BoxGrid.key_from_params
        j = ((keys >> shifts[i]) & (cells[i] - 1)).astype(fdt)
        centre = grid.lower[i] + (j + 0.5) * width[i]
        columns.append(centre[:, None] + 0.5 * width[i] * u[..., i])
    x = jnp.stack(columns, axis=-1)
    y = jax.vmap(f)(x.reshape(-1, n)).reshape(x.shape)
    tk = grid.key_from_params(y, shifts, cells, width)
    return jnp.where(valid[:, None], tk, jnp.asarray(-1, tk.dtype))


_KERNELS: OrderedDict[tuple, tuple[Map, Callable]] = OrderedDict()
_KERNELS_MAX = 16


def _compiled(f: Map, grid: BoxGrid, points: PointStrategy) -> Callable:
    """``jit(_image_keys)`` for ``(f, grid, points)``, from a small LRU cache.

    ``f`` is part of the key if it is hashable (equal maps share a kernel), else its
    identity is; the cache holds on to ``f``, so that identity is not reused meanwhile.
    """
    try:
        hash(f)
        fkey: object = f
    except TypeError:
        fkey = ("id", id(f))
    key = (fkey, grid, points)
    if key not in _KERNELS:
        _KERNELS[key] = (f, jax.jit(partial(_image_keys, f, grid, points)))
        if len(_KERNELS) > _KERNELS_MAX:
            _KERNELS.popitem(last=False)
    _KERNELS.move_to_end(key)
    return _KERNELS[key][1]


@jax.jit
def lookup(table: jax.Array, tk: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Positions of the keys ``tk`` in the sorted ``table`` and whether they are there."""
    pos = jnp.minimum(jnp.searchsorted(table, tk), table.size - 1)
    return pos, (table[pos] == tk) & (tk >= 0)


@jax.jit
def _mark(hit: jax.Array, table: jax.Array, tk: jax.Array) -> jax.Array:
    pos, found = lookup(table, tk.ravel())
    return hit.at[jnp.where(found, pos, hit.size)].set(True, mode="drop")


@jax.jit
def _sort(tk: jax.Array) -> jax.Array:
    return jnp.sort(tk.ravel())


def _fingerprint(boxes: BoxSet) -> str:
    h = hashlib.sha256(boxes.keys.tobytes())
    h.update(f"{boxes.depth}".encode())
    return h.hexdigest()


def _resume(
    checkpoint: str | os.PathLike,
    grid: BoxGrid,
    points: PointStrategy,
    start: BoxSet,
    depth: int,
) -> BoxSet | None:
    """The boxes of a compatible checkpoint, None if there is none; ValueError if stale."""
    if not result_paths(checkpoint)[0].exists():
        return None
    header = load_header(checkpoint)
    meta = header.get("meta", {})
    saved = load_boxes(checkpoint)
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
        raise ValueError(
            f"checkpoint {checkpoint} does not belong to this run: " + "; ".join(problems)
        )
    if saved.depth > depth:
        raise ValueError(
            f"checkpoint {checkpoint} is at depth {saved.depth}, beyond the requested {depth}"
        )
    return saved


def relative_attractor(
    f: Map,
    grid: BoxGrid,
    depth: int,
    points: int | PointStrategy,
    *,
    start: BoxSet | None = None,
    progress: bool = True,
    checkpoint: str | os.PathLike | None = None,
    chunk: int = DEFAULT_CHUNK,
) -> BoxSet:
    """Box covering of the relative global attractor ``A_Q`` (Eq. (37)) at ``depth``.

    Starting from ``start`` (default: the whole domain ``Q``, depth 0), repeat until
    ``depth``: subdivide every box (Eq. (38)), then keep the boxes hit by the images of
    the test points of the subdivided collection.

    Args:
        f: jittable map ``(n,) -> (n,)``.
        grid: the domain ``Q``.
        depth: final depth (``2**depth`` boxes would tile ``Q``).
        points: test points per box: an int ``k`` (Monte Carlo) or a strategy.
        start: initial collection on ``grid`` at a depth ``<= depth``.
        progress: show a tqdm bar over the depth steps.
        checkpoint: file stem; after every depth step the collection is saved there, and
            a later call with the same arguments (a larger ``depth`` allowed) resumes from
            the last completed step. Test points depend only on box key and depth, so the
            result equals that of an uninterrupted run. A checkpoint of another domain,
            strategy or start raises ValueError; the map itself cannot be checked.
        chunk: test points per device call.

    Returns:
        The covering as a :class:`BoxSet` at ``depth`` (possibly empty).
    """
    boxmap = BoxMap(f, grid, points, chunk=chunk)
    boxes = BoxSet.full(grid, 0) if start is None else start
    if not isinstance(boxes, BoxSet) or boxes.grid != grid:
        raise ValueError("start must be a BoxSet on the given grid")
    if boxes.depth > depth:
        raise ValueError(f"start is at depth {boxes.depth}, beyond the requested {depth}")
    meta = {"algorithm": "relative_attractor", "start": _fingerprint(boxes)}
    if checkpoint is not None:
        boxes = _resume(checkpoint, grid, boxmap.points, boxes, depth) or boxes
    with tqdm(
        total=depth, initial=boxes.depth, desc="relative attractor", disable=not progress
    ) as bar:
        while boxes.depth < depth:
            boxes = boxes.subdivide()
            boxes = boxes.select(boxmap.hits(boxes))
            if checkpoint is not None:
                save_boxes(checkpoint, boxes, meta, points=boxmap.points)
            bar.update(1)
            bar.set_postfix(boxes=len(boxes))
    return boxes


def unstable_set(
    f: Map,
    grid: BoxGrid,
    depth: int,
    seed_boxes: BoxSet | np.ndarray,
    points: int | PointStrategy,
    *,
    progress: bool = True,
    chunk: int = DEFAULT_CHUNK,
) -> BoxSet:
    """Box covering of the unstable set of the invariant set in ``seed_boxes`` (within Q).

    Continuation at fixed depth (Dellnitz and Hohmann): with ``B = B_new = seed``, repeat
    ``B_new <- F(B_new) \\ B``, ``B <- B | B_new`` until nothing new is found, where
    ``F(C)`` are the boxes hit by the images of the test points of ``C``. Started from a
    box containing a fixed point, ``B`` covers the part of its unstable manifold inside
    the domain (images leaving the domain are dropped). The loop ends because the grid
    is finite.

    Args:
        seed_boxes: a BoxSet on ``grid`` at ``depth``, or points ``(M, n)`` (the boxes
            containing them are the seed).
    """
    boxmap = BoxMap(f, grid, points, chunk=chunk)
    if isinstance(seed_boxes, BoxSet):
        if seed_boxes.grid != grid or seed_boxes.depth != depth:
            raise ValueError("seed_boxes must be on the given grid at the given depth")
        boxes = seed_boxes
    else:
        boxes = BoxSet.from_points(grid, depth, np.asarray(seed_boxes))
    new = boxes
    with tqdm(desc="unstable set", unit="step", disable=not progress) as bar:
        while len(new):
            new = BoxSet(grid, depth, boxmap.image_keys(new)) - boxes
            boxes = boxes | new
            bar.update(1)
            bar.set_postfix(boxes=len(boxes))
    return boxes
