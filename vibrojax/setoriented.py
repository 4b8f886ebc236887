"""Set-oriented algorithms: the relative global attractor and unstable sets.

For a map ``T: R^n -> R^n`` (Eq. (36)) and a box ``Q``, the relative global attractor
is ``A_Q = intersection_{k >= 0} T^k(Q)`` (Eq. (37)). The subdivision algorithm of
Sec. 3.2 (Dellnitz and Hohmann 1997) approximates it by collections ``B^(i)`` of boxes
covering ``Q^(i)`` (Eq. (38)), repeating

1. *subdivision*: bisect every box, cycling the cutting direction;
2. *selection*: keep the boxes hit by the image of the current collection,
   ``B <- {b in B : b intersects T(union B)}``.

The image of a box is represented by the images of test points (footnote 1 of the paper:
forward images, no inverse map needed), or enclosed by a rectangle (:class:`OuterBoxMap`,
for an :class:`~vibrojax.boxes.Outer` description; :func:`box_map` picks the kind). The
sampled work is done by :class:`BoxMap`: it jits ``f`` (vmapped, unless ``f`` is a batched
map, see below), streams the test points through in chunks of bounded size, shards each
chunk over the local JAX devices (several processes split the boxes among them:
:mod:`vibrojax.distributed`), turns the images into box keys on the device and drops
non-finite images and images outside the domain (key ``-1``).

Maps
----
The engine takes a :class:`Map`, which wraps the user's function with what the engine must
know about it (a plain callable is taken as ``Map(f)``). ``Map(f)`` is a *point map*: ``f``
takes one state ``(n,)`` to its image ``(n,)`` and the engine vmaps it. ``Map(f,
batched=True)`` takes a chunk of states ``(B, n)`` to their images ``(B, n)``; the engine
calls it directly on each device's rows of a chunk. That matters for maps whose cost is
uneven across lanes (the drill's impact map gathers its few slow lanes into retry tiers;
under ``vmap`` every lane would pay the largest budget). For a map that treats rows
independently both give the same images; a batched map that does not (the drill's retry
tiers have a capacity per call) may give results that depend on the chunk and device
layout, in the lanes beyond that capacity.

``admissible``, a batched predicate ``(B, n) -> (B,)`` bool, marks the states that belong to
the state space (the drill: ball above the deflector, not moving into the plunger). Test
points where it is false get the key ``INADMISSIBLE`` (``-2``): they have no image, and
:func:`vibrojax.transfer.transition_matrix` does not count them among a box's test points,
so boxes cut by the boundary of the state space do not look as if they lost mass. With
Monte Carlo points a box's test points are drawn from its admissible part (``oversample``).

``observables``, a tuple of ``m`` names, says that ``f`` returns ``(images, values)`` with
``values`` of shape ``(B, m)`` (``(m,)`` for a point map): quantities of each step computed
with the image (for the drill: impulse, flight time). :func:`vibrojax.transfer.transition_matrix`
then also returns their mean over each box's admissible test points with finite values, from
the same map evaluations.
"""

from __future__ import annotations

import dataclasses
from collections import OrderedDict
from collections.abc import Callable, Iterator
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec
from tqdm.auto import tqdm

from vibrojax import distributed
from vibrojax.boxes import (
    Adaptive,
    BoxGrid,
    BoxSet,
    MonteCarlo,
    Outer,
    PointStrategy,
    as_strategy,
    check_device_depth,
    device_key_dtype,
    unique_keys,
)

__all__ = [
    "DEFAULT_CHUNK",
    "INADMISSIBLE",
    "BoxMap",
    "Map",
    "OuterBoxMap",
    "box_map",
    "lookup",
    "lookup_table",
    "map_test_points",
    "rect_cells",
    "rect_runs",
    "relative_attractor",
    "run_positions",
    "unstable_set",
]

#: Default number of test points evaluated per device call.
DEFAULT_CHUNK = 2**18

#: Key of a test point outside the state space (``Map.admissible`` false); ``-1`` is an image
#: outside the domain or non-finite.
INADMISSIBLE = -2
#: With ``Map.admissible`` and Monte Carlo test points, each box's ``k`` test points are the
#: first ``k`` admissible ones among ``OVERSAMPLE * k`` candidates (``Map.oversample``
#: overrides it; see :func:`map_test_points`), so boxes cut by the boundary of the state
#: space keep ``k`` points where their admissible part is not too thin.
OVERSAMPLE = 8
#: Collections much smaller than a chunk run in smaller batches, in these fractions of
#: the full batch (each size compiles once), if such a batch still holds at least
#: ``MIN_CLASS_POINTS`` test points (below that a compilation costs more than it saves).
BATCH_CLASSES = (64, 8)
MIN_CLASS_POINTS = 2**14

@dataclasses.dataclass(frozen=True)
class Map:
    """A map of states and what the engine needs to know about it (see the module docstring).

    Args:
        fn: the map: one state ``(n,) -> (n,)``, or with ``batched`` a chunk ``(B, n) -> (B,
            n)``; with ``observables`` it returns ``(images, values)``. Jittable.
        batched: ``fn`` takes chunks (the engine calls it on each device's rows) instead of
            single states (the engine vmaps it).
        admissible: batched predicate ``(B, n) -> (B,)`` bool of the states in the state space;
            test points where it is false have no image and are not counted.
        observables: names of the ``m`` per-step values ``fn`` returns with its images.
        oversample: Monte Carlo candidates per test point drawn to find admissible ones.

    Frozen and hashable: equal maps (the same functions and options) share compiled
    kernels. Calling a ``Map`` calls ``fn``.
    """

    fn: Callable
    batched: bool = False
    admissible: Callable[[jax.Array], jax.Array] | None = None
    observables: tuple[str, ...] = ()
    oversample: int = OVERSAMPLE

    def __post_init__(self) -> None:
        if not callable(self.fn):
            raise ValueError(f"Map: fn must be callable, got {self.fn!r}")
        if not isinstance(self.batched, bool):
            raise ValueError(f"Map: batched must be a bool, got {self.batched!r}")
        if self.admissible is not None and not callable(self.admissible):
            raise ValueError(f"Map: admissible must be callable or None, got {self.admissible!r}")
        names = self.observables
        if isinstance(names, str) or not all(isinstance(a, str) for a in names):
            raise ValueError(f"Map: observables must be a tuple of names, got {names!r}")
        object.__setattr__(self, "observables", tuple(names))
        over = self.oversample
        if isinstance(over, bool) or not isinstance(over, (int, np.integer)) or over < 1:
            raise ValueError(f"Map: oversample must be a positive integer, got {over!r}")

    def __call__(self, x):
        return self.fn(x)


def as_map(f: Map | Callable) -> Map:
    """``f`` if it is a :class:`Map`, else ``Map(f)`` (a plain point map)."""
    if isinstance(f, Map):
        return f
    if not callable(f):
        raise ValueError(f"expected a Map or a callable, got {type(f).__name__}")
    return Map(f)


def _check_map(f: Map, n: int) -> None:
    """ValueError unless ``f`` maps states of dimension ``n`` as the engine expects (point
    or batched, with ``observables`` and ``admissible`` as declared)."""
    batched, names = f.batched, f.observables
    fdt = jnp.result_type(float)
    shape = (2, n) if batched else (n,)
    out = jax.eval_shape(f, jax.ShapeDtypeStruct(shape, fdt))
    kind = "a batched map" if batched else "f"
    if names:
        vshape = shape[:-1] + (len(names),)
        if not (isinstance(out, tuple) and len(out) == 2 and out[1].shape == vshape):
            raise ValueError(
                f"{kind} with observables {names} must return (images, values "
                f"of shape {vshape}), it returns {out}"
            )
        out = out[0]
    if getattr(out, "shape", None) != shape:
        raise ValueError(f"{kind} must map shape {shape} to {shape}, it returns {out}")
    if f.admissible is not None:
        ok = jax.eval_shape(f.admissible, jax.ShapeDtypeStruct((2, n), fdt))
        if getattr(ok, "shape", None) != (2,) or ok.dtype != jnp.bool_:
            raise ValueError(f"admissible must map shape (2, {n}) to (2,) bool, got {ok}")


def _images(f: Map, x: jax.Array) -> jax.Array:
    """Images ``(M, n)`` of the states ``x`` ``(M, n)`` (vmapped for a point map; the
    observables, if any, dropped)."""
    out = f.fn(x) if f.batched else jax.vmap(f.fn)(x)
    return out[0] if f.observables else out


def _jacobians(f: Map, x: jax.Array) -> jax.Array:
    """Jacobians ``(M, n, n)`` of ``f`` at the states ``x`` ``(M, n)``, ``J[m, i, j] =
    d f_i / d x_j``: one forward-mode product per dimension, so a batched map (rows
    independent) works as well as a point map."""
    n = x.shape[-1]
    cols = [jax.jvp(lambda y: _images(f, y), (x,), (jnp.zeros_like(x).at[:, j].set(1.0),))[1]
            for j in range(n)]
    return jnp.stack(cols, axis=-1)


class BoxMap:
    """A map ``f`` acting on boxes through test points.

    Args:
        f: a :class:`Map` (a plain callable is a point map ``(n,) -> (n,)``, vmapped and
            jitted; a batched map is jitted and called on each device's block of a chunk).
        grid: the box grid (domain) that images are looked up in.
        points: test-point strategy, or an int ``k`` for ``MonteCarlo(k)``.
        chunk: test points per device call (memory stays bounded by this); each call
            evaluates ``batch = ceil(chunk / k)`` whole boxes, rounded up to a multiple of
            the device count; collections of at most ``batch / 64`` (``batch / 8``) boxes
            run in batches of that size instead (see ``BATCH_CLASSES``).

    A chunk of box keys is laid out on a 1-D mesh over the process's local devices; in a
    multi-process run each process maps its share of the boxes (:mod:`vibrojax.distributed`)
    and the results are gathered. Every lane's result depends only on its box key, depth
    and test point, so results are identical for any number of devices and processes and
    any chunk size. The compiled kernel is cached per
    ``(f, grid, points)`` (and batch shape), so later calls with the same map (another depth, a
    resumed run, a transition matrix after a covering) do not compile it again.
    """

    def __init__(
        self, f: Map | Callable, grid: BoxGrid, points: int | PointStrategy, *, chunk: int = DEFAULT_CHUNK
    ) -> None:
        if not isinstance(grid, BoxGrid):
            raise ValueError(f"grid must be a BoxGrid, got {type(grid).__name__}")
        if isinstance(chunk, bool) or not isinstance(chunk, (int, np.integer)) or chunk < 1:
            raise ValueError(f"chunk must be a positive integer, got {chunk!r}")
        n = grid.ndim
        f = as_map(f)
        _check_map(f, n)
        self.batched = f.batched
        self.observables = f.observables
        self.admissible = f.admissible
        self.f = f
        self.grid = grid
        self.points = as_strategy(points)
        if isinstance(self.points, Outer):
            raise ValueError("an Outer box map is an OuterBoxMap (see box_map)")
        self.k = self.points.count(n)
        devices = jax.local_devices()  # each process maps its share on its own devices
        self.n_devices = len(devices)
        per_call = -(-int(chunk) // self.k)
        self.batch = self._round(per_call)
        mesh = Mesh(np.array(devices), ("boxes",))
        self._kernel = _compiled(f, grid, self.points, mesh)
        self._sharding = NamedSharding(mesh, PartitionSpec("boxes"))

    def _round(self, b: int) -> int:
        return -(-b // self.n_devices) * self.n_devices

    def batch_for(self, n_boxes: int) -> int:
        """Boxes per device call for a collection of ``n_boxes``: the full ``batch``, or a
        fixed fraction of it (``BATCH_CLASSES``) when the collection fits in one."""
        b = self.batch
        for frac in BATCH_CLASSES:
            small = self._round(-(-self.batch // frac))
            if n_boxes <= small < b and small * self.k >= MIN_CLASS_POINTS:
                return small
        return b

    def image_chunks(
        self, boxes: BoxSet
    ) -> Iterator[tuple[int, int, jax.Array, jax.Array]]:
        """Yield ``(start, m, keys, stats)``: the image keys ``(b, k)`` (on the device, ``b``
        from :meth:`batch_for`) of the test points of ``boxes.keys[start:start + m]``, for
        this process's share of ``boxes`` (all of them in a one-process run); rows
        ``>= m`` are padding (``-1``). ``stats`` ``(b, m_obs + 1)`` holds per box the sums
        of the observables over the admissible test points with finite values, and their
        number in the last column (``m_obs = len(self.observables)``).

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
        mine = distributed.share(len(boxes))
        B = self.batch_for(mine.stop - mine.start)
        pending = None
        for start in range(mine.start, mine.stop, B):
            part = boxes.keys[start : min(start + B, mine.stop)]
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
            pending = (start, m, *out)
        if pending is not None:
            yield pending

    def hits(self, boxes: BoxSet) -> np.ndarray:
        """Boolean mask over ``boxes``: which of them the images of their test points hit
        (the selection step, ``B intersect F(B)``)."""
        if len(boxes) == 0:
            return np.zeros(0, dtype=bool)
        if boxes.depth <= DENSE_DEPTH:  # flag the image boxes in a dense table
            mark = jnp.zeros((1 << boxes.depth) + 1, dtype=bool)
            for _, _, tk, _ in self.image_chunks(boxes):
                mark = _mark_dense(mark, tk)
            return distributed.gather_any(np.asarray(mark)[boxes.keys])
        table = lookup_table(boxes)
        hit = jnp.zeros(table.size, dtype=bool)
        for _, _, tk, _ in self.image_chunks(boxes):
            hit = _mark(hit, table, tk)
        return distributed.gather_any(np.asarray(hit)[: len(boxes)])

    def image_keys(self, boxes: BoxSet) -> np.ndarray:
        """Sorted unique keys of all boxes hit by the images of ``boxes``."""
        parts = [np.zeros(0, dtype=np.int64)]
        for _, _, tk, _ in self.image_chunks(boxes):
            s = np.asarray(_sort(tk)).astype(np.int64)
            first = np.concatenate([[True], s[1:] != s[:-1]])
            parts.append(s[first & (s >= 0)])
        return unique_keys(distributed.gather_concat(unique_keys(np.concatenate(parts))))


#: Sampled selection steps at depths up to this flag the image boxes in a dense table of
#: ``2**depth`` flags (O(1) per image instead of a binary search).
DENSE_DEPTH = 24
#: Outer box maps find the boxes of a run of keys from a dense prefix count over the grid
#: up to this depth (int32, 2**depth entries: 256 MB at 26), by binary search deeper.
DENSE_COVER_DEPTH = 26
#: Cells enumerated per host step by :class:`OuterBoxMap` (memory stays bounded).
CELL_CHUNK = 2**22


class OuterBoxMap:
    """A map ``f`` acting on boxes through enclosures of their images (see
    :class:`~vibrojax.boxes.Outer`): box ``b`` hits every box of the grid that meets the
    rectangle ``R(b)`` enclosing ``f(b)``.

    The rectangles are computed on the device in batches of boxes (the lattice images, or
    the interval enclosure); on the host each rectangle is runs of consecutive keys
    (:func:`rect_runs`), whose boxes in the collection are runs of positions, so the
    selection and the box graph cost O(boxes + edges), not O(cells of the grid).
    Rectangles are clipped to the domain (periodic dimensions wrap); a rectangle with a
    non-finite bound, or none of whose lattice points is admissible (``Map.admissible``),
    is empty (the box has no known image).

    Args:
        f: the map, as for :class:`BoxMap` (``"interval"`` needs a point map).
        grid: the domain.
        mode: the :class:`~vibrojax.boxes.Outer` description.
        chunk: lattice images per device call.
    """

    def __init__(self, f: Map | Callable, grid: BoxGrid, mode: Outer, *, chunk: int = DEFAULT_CHUNK) -> None:
        if not isinstance(grid, BoxGrid):
            raise ValueError(f"grid must be a BoxGrid, got {type(grid).__name__}")
        if not isinstance(mode, Outer):
            raise ValueError(f"mode must be an Outer, got {mode!r}")
        if isinstance(chunk, bool) or not isinstance(chunk, (int, np.integer)) or chunk < 1:
            raise ValueError(f"chunk must be a positive integer, got {chunk!r}")
        n = grid.ndim
        f = as_map(f)
        _check_map(f, n)
        self.f, self.grid, self.points = f, grid, mode
        self.observables: tuple[str, ...] = ()
        if mode.bound == "interval" and (f.batched or f.observables or f.admissible is not None):
            raise ValueError("bound='interval' needs a plain point map (n,) -> (n,)")
        per_box = 1 if mode.bound == "interval" else mode.k**n
        self.n_devices = len(jax.local_devices())
        b = max(1, -(-int(chunk) // per_box))
        self.batch = -(-b // self.n_devices) * self.n_devices
        self._kernel = _compiled_outer(f, grid, mode)

    def rects(self, boxes: BoxSet) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per box of ``boxes``: the first cell index ``(N, n)`` of its image rectangle,
        the rectangle's extent in cells ``(N, n)`` (0 for an empty image), and whether the
        enclosure reaches outside the domain ``(N,)``. In a multi-process run each process
        encloses its share of the boxes and the rectangles are gathered."""
        if boxes.grid != self.grid:
            raise ValueError(f"boxes live on {boxes.grid!r}, the map on {self.grid!r}")
        check_device_depth(boxes.depth)
        dt = device_key_dtype()
        d = boxes.depth
        params = (self.grid.shifts(d).astype(dt), self.grid.cells(d).astype(dt),
                  self.grid.width(d),  # cells of the lattice widened by _box_slack (+ rounding)
                  self.points.interpolation_error(
                      self.grid.width(d) + 4 * (self.points.k - 1) * _box_slack(self.grid)))
        mine = distributed.share(len(boxes))
        n, N = self.grid.ndim, mine.stop - mine.start
        # small collections run in smaller power-of-two batches (each compiles once)
        B = min(self.batch, max(MIN_TABLE, 1 << max(N - 1, 1).bit_length()))
        first = np.zeros((N, n), np.int64)
        ext = np.zeros((N, n), np.int64)
        out = np.zeros(N, bool)
        pending = []
        for start in range(0, N, B):
            part = boxes.keys[mine.start + start : mine.start + min(start + B, N)]
            keys = np.full(B, part[0] if part.size else 0, dtype=dt)
            keys[: part.size] = part
            pending.append((start, part.size, self._kernel(jnp.asarray(keys), *params)))
        for start, m, res in pending:
            lo, e, o = (np.asarray(a)[:m] for a in res)
            first[start : start + m], ext[start : start + m], out[start : start + m] = lo, e, o
        return tuple(distributed.gather_concat(a) for a in (first, ext, out))

    def cells(self, boxes: BoxSet) -> Iterator[tuple[int, int, np.ndarray]]:
        """Yield ``(r0, r1, keys)``: the keys of the cells met by the image rectangles of
        boxes ``r0..r1-1`` (see :func:`rect_cells`)."""
        first, ext, _ = self.rects(boxes)
        yield from rect_cells(self.grid, boxes.depth, first, ext)

    def hits(self, boxes: BoxSet) -> np.ndarray:
        """Boolean mask over ``boxes``: which of them meet an image rectangle."""
        if len(boxes) == 0:
            return np.zeros(0, dtype=bool)
        first, ext, _ = self.rects(boxes)
        _, lo, hi = rect_runs(self.grid, boxes.depth, first, ext)
        start, end = run_positions(boxes, lo, hi)
        n = len(boxes)  # boxes [start, end) are hit: a difference array over positions
        depth = np.bincount(start, minlength=n + 1) - np.bincount(end, minlength=n + 1)
        return np.cumsum(depth[:n]) > 0

    def image_keys(self, boxes: BoxSet) -> np.ndarray:
        """Sorted unique keys of all boxes met by the image rectangles of ``boxes``."""
        parts = [np.zeros(0, np.int64)] + [unique_keys(k) for _, _, k in self.cells(boxes)]
        return unique_keys(np.concatenate(parts))


def _compiled_outer(f: Map, grid: BoxGrid, mode: Outer) -> Callable:
    """``jit(_outer_rects)`` for ``(f, grid, mode)``, from the kernel cache of
    :func:`_compiled` (the interval enclosure is built once per entry)."""
    key = ("outer", f, grid, mode)
    if key not in _KERNELS:
        enclose = None
        if mode.bound == "interval":
            from vibrojax.interval import enclosure

            enclose = enclosure(f.fn, grid.ndim)
        _KERNELS[key] = (f, jax.jit(partial(_outer_rects, f, grid, mode, enclose)))
        if len(_KERNELS) > _KERNELS_MAX:
            _KERNELS.popitem(last=False)
    _KERNELS.move_to_end(key)
    return _KERNELS[key][1]


def _box_slack(grid: BoxGrid) -> np.ndarray:
    """How far :func:`_outer_rects` moves a box's bounds outward, ``8 eps (|lower| + |upper|)``.

    ``centre -+ radius`` (:func:`_place`) is rounded, inward about half the time, by less
    than ``3 eps (|lower| + |upper|)``, and the key lookup assigns to a box floats up to
    ``2 eps (|lower| + |upper|)`` outside it: the widened box holds the exact box and every
    point keyed to it, so the enclosure (or the lattice hull) is taken over all of it.
    """
    return 8 * float(jnp.finfo(jnp.result_type(float)).eps) * (np.abs(grid.lower)
                                                                + np.abs(grid.upper))


def _outer_rects(f, grid: BoxGrid, mode: Outer, enclose, keys, shifts, cells, width, err):
    """Image rectangles of the boxes ``keys`` in cell indices: first cell, extent, and
    whether the enclosure leaves the domain (see :class:`OuterBoxMap`)."""
    n = grid.ndim
    fdt = jnp.result_type(float)
    if enclose is None:
        u = jnp.broadcast_to(jnp.asarray(mode.lattice(n), fdt), (keys.shape[0], mode.k**n, n))
        x0 = _place(grid, keys, shifts, cells, width, u)
        # f at the lattice of the box widened by _box_slack, whose hull holds the exact box;
        # admissibility decided at the lattice as placed
        x = x0 + jnp.asarray(_box_slack(grid), fdt) * u
        y = _images(f, x.reshape(-1, n)).reshape(x.shape)
        ok = jnp.all(jnp.isfinite(y), axis=-1)
        if f.admissible is not None:
            ok = ok & f.admissible(x0.reshape(-1, n)).reshape(ok.shape)
        lo = jnp.min(jnp.where(ok[..., None], y, jnp.inf), axis=1)
        hi = jnp.max(jnp.where(ok[..., None], y, -jnp.inf), axis=1)
        empty = ~jnp.any(ok, axis=1)
    else:
        u = jnp.ones((keys.shape[0], 1, n), fdt)
        eps_box = jnp.asarray(_box_slack(grid), fdt)  # the enclosure's box holds the exact box
        blo = _place(grid, keys, shifts, cells, width, -u)[:, 0] - eps_box
        bhi = _place(grid, keys, shifts, cells, width, u)[:, 0] + eps_box
        lo, hi = enclose(blo, bhi)
        empty = ~jnp.all(jnp.isfinite(lo) & jnp.isfinite(hi), axis=1)
    lower = jnp.asarray(grid.lower, fdt)
    upper = jnp.asarray(grid.upper, fdt)
    w = jnp.asarray(width, fdt)
    # widen by the padding, the interpolation bound and a few ulps for the rounding here
    slack = 8 * jnp.finfo(fdt).eps * (jnp.abs(lo) + jnp.abs(hi) + jnp.abs(lower) + jnp.abs(upper))
    lo = lo - mode.pad * w - jnp.asarray(err, fdt) - slack
    hi = hi + mode.pad * w + jnp.asarray(err, fdt) + slack
    qlo = jnp.floor((lo - lower) / w)
    qhi = jnp.floor((hi - lower) / w)
    c = jnp.asarray(cells).astype(fdt)
    per = jnp.asarray(grid.periodic)
    outside = jnp.any(~per & ((qlo < 0) | (qhi >= c)), axis=1)
    empty = empty | jnp.any(~per & ((qhi < 0) | (qlo >= c)), axis=1)
    first = jnp.where(per, jnp.mod(qlo, c), jnp.clip(qlo, 0, c - 1))
    last = jnp.where(per, qlo + jnp.minimum(qhi - qlo, c - 1), jnp.clip(qhi, 0, c - 1))
    ext = jnp.where(per, last - qlo + 1, last - first + 1)
    ext = jnp.where(empty[:, None], 0, ext)
    dt = device_key_dtype()
    first = jnp.where(empty[:, None], 0, first)
    return first.astype(dt), ext.astype(dt), outside & ~empty


def rect_cells(grid: BoxGrid, depth: int, first: np.ndarray, ext: np.ndarray
               ) -> Iterator[tuple[int, int, np.ndarray]]:
    """Enumerate the cells of the rectangles ``[first, first + ext)`` (cell indices,
    periodic dimensions wrapped) in row order: yield ``(r0, r1, keys)``, the keys of the
    cells of rectangles ``r0..r1-1`` one rectangle after the other (each rectangle's in
    C order, so increasing unless it wraps), in pieces of about ``CELL_CHUNK`` cells.

    Rectangles of one shape are enumerated together by broadcasting their first cells
    against that shape's offsets (typically a few dozen shapes per collection)."""
    n = grid.ndim
    shifts, cells = grid.shifts(depth), grid.cells(depth)
    count = np.prod(ext, axis=1)
    ends = np.cumsum(count)
    r0 = 0
    while r0 < len(count):
        base = int(ends[r0 - 1]) if r0 else 0
        r1 = max(int(np.searchsorted(ends, base + CELL_CHUNK, side="right")), r0 + 1)
        e, c = ext[r0:r1], count[r0:r1]
        start = np.cumsum(c) - c
        keys = np.empty(int(c.sum()), np.int64)
        code = np.zeros(r1 - r0, np.int64)  # one integer per rectangle shape
        for i in range(n):
            code = code * (int(e[:, i].max()) + 1) + e[:, i]
        shapes = unique_keys(code)
        which = np.searchsorted(shapes, code)
        order = np.argsort(which.astype(np.int16 if shapes.size < 2**15 else np.int64),
                           kind="stable")
        bounds = np.searchsorted(which[order], np.arange(shapes.size + 1))
        for g in range(shapes.size):
            rows = order[bounds[g] : bounds[g + 1]]
            shape = e[rows[0]]
            if np.prod(shape) == 0:
                continue
            offs = np.stack(np.meshgrid(*[np.arange(v) for v in shape], indexing="ij"), -1)
            offs = offs.reshape(-1, n)
            k = np.zeros((rows.size, offs.shape[0]), np.int64)
            for i in range(n):
                j = first[r0 + rows, i][:, None] + offs[None, :, i]
                if grid.periodic[i]:
                    j %= cells[i]
                k |= j << shifts[i]
            keys[start[rows][:, None] + np.arange(offs.shape[0])[None, :]] = k
        yield r0, r1, keys
        r0 = r1


def rect_runs(grid: BoxGrid, depth: int, first: np.ndarray, ext: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The cells of the rectangles ``[first, first + ext)`` as runs of consecutive keys:
    along the last dimension a rectangle's cells have consecutive keys (its index is the
    lowest bit field), so a rectangle is ``prod(ext[:-1])`` runs. Returns ``(rows, lo,
    hi)``, per run its rectangle and the key range ``[lo, hi)``, rectangle after
    rectangle and in row-major order within one (a run that wraps around a periodic last
    dimension is split in two, at its end and at its start)."""
    n = grid.ndim
    shifts, cells = grid.shifts(depth), grid.cells(depth)
    count = np.prod(ext[:, :-1], axis=1) * (ext[:, -1] > 0)
    rows = np.repeat(np.arange(len(ext)), count)
    t = np.arange(rows.size) - np.repeat(np.cumsum(count) - count, count)
    base = np.zeros(rows.size, np.int64)
    for i in reversed(range(n - 1)):
        if i == 0:  # the outermost index needs no division
            j = np.repeat(first[:, 0], count) + t
        else:
            e = np.repeat(ext[:, i], count)
            j = np.repeat(first[:, i], count) + t % e
            t //= e
        if grid.periodic[i]:
            j %= cells[i]
        base |= j << shifts[i]
    a, e, c = np.repeat(first[:, -1], count), np.repeat(ext[:, -1], count), cells[-1]
    lo, hi = base | a, base + np.minimum(a + e, c)
    if grid.periodic[-1]:
        wrap = np.flatnonzero(a + e > c)
        if wrap.size:  # the wrapped part [0, a + e - c) of those runs, after each
            order = np.argsort(np.concatenate([np.arange(rows.size), wrap]), kind="stable")
            rows = np.concatenate([rows, rows[wrap]])[order]
            lo = np.concatenate([lo, base[wrap]])[order]
            hi = np.concatenate([hi, base[wrap] + (a + e - c)[wrap]])[order]
    return rows, lo, hi


def run_positions(boxes: BoxSet, lo: np.ndarray, hi: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Positions ``[start, end)`` in ``boxes`` of its boxes with keys in ``[lo, hi)``
    (contiguous, as the keys are sorted): from a dense prefix count of the collection
    over the grid up to ``DENSE_COVER_DEPTH``, else by binary search."""
    if boxes.depth <= DENSE_COVER_DEPTH:
        below = np.zeros((1 << boxes.depth) + 1, np.int32)  # below[k]: boxes with key < k
        below[boxes.keys + 1] = 1
        np.cumsum(below, out=below)
        return below[lo], below[hi]
    return np.searchsorted(boxes.keys, lo), np.searchsorted(boxes.keys, hi)


def box_map(f: Map | Callable, grid: BoxGrid, points: int | PointStrategy | Outer, *,
            chunk: int = DEFAULT_CHUNK) -> BoxMap | OuterBoxMap:
    """The box map the engine uses for ``points``: an :class:`OuterBoxMap` for an
    :class:`~vibrojax.boxes.Outer`, else a sampled :class:`BoxMap` (test points: an int
    for Monte Carlo, any :class:`~vibrojax.boxes.PointStrategy`, or
    :class:`~vibrojax.boxes.Adaptive`)."""
    points = as_strategy(points)
    if isinstance(points, Outer):
        return OuterBoxMap(f, grid, points, chunk=chunk)
    return BoxMap(f, grid, points, chunk=chunk)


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
    and for rows with ``valid`` false; ``INADMISSIBLE`` for test points outside the state
    space), and the per-box observable sums and counts (see ``BoxMap.image_chunks``);
    the depth enters only through the arrays."""
    n = grid.ndim
    x, inside = map_test_points(f, grid, points, keys, shifts, cells, width, depth)
    xf = x.reshape(-1, n)
    out = f.fn(xf) if f.batched else jax.vmap(f.fn)(xf)
    names = f.observables
    yf, vf = out if names else (out, jnp.zeros((xf.shape[0], 0), xf.dtype))
    tk = grid.key_from_params(yf.reshape(x.shape), shifts, cells, width)
    ok = valid[:, None] & jnp.ones(x.shape[:-1], dtype=bool)
    if inside is not None:
        tk = jnp.where(inside, tk, jnp.asarray(INADMISSIBLE, tk.dtype))
        ok = ok & inside
    tk = jnp.where(valid[:, None], tk, jnp.asarray(-1, tk.dtype))
    v = vf.reshape(x.shape[:-1] + (len(names),))
    use = ok & jnp.all(jnp.isfinite(v), axis=-1)
    sums = jnp.sum(jnp.where(use[..., None], v, 0.0), axis=1)
    stats = jnp.concatenate([sums, jnp.sum(use, axis=1)[:, None].astype(sums.dtype)], axis=1)
    return tk, stats


def map_test_points(
    f: Map | Callable,
    grid: BoxGrid,
    points: PointStrategy,
    keys: jax.Array,
    shifts: jax.Array,
    cells: jax.Array,
    width: jax.Array,
    depth: jax.Array,
) -> tuple[jax.Array, jax.Array | None]:
    """The test points ``(B, k, n)`` the engine maps for the boxes ``keys`` and whether
    each is admissible (None without ``Map.admissible``); jittable.

    With ``Map.admissible`` and a :class:`MonteCarlo` strategy they are the first ``k``
    admissible points among the box's ``k`` Monte Carlo points followed by
    ``(OVERSAMPLE - 1) k`` further candidates (:func:`extra_unit_points`); a box whose
    ``k`` Monte Carlo points are all admissible keeps exactly those. A box with fewer
    than ``k`` admissible candidates gets them and inadmissible padding. With
    :class:`~vibrojax.boxes.Adaptive` points the grid follows the Jacobian of ``f`` at the
    box centre, and the unused slots are marked not admissible."""
    n = grid.ndim
    f = as_map(f)
    admissible, over = f.admissible, int(f.oversample)
    if isinstance(points, Adaptive):
        centre = _place(grid, keys, shifts, cells, width, jnp.zeros((keys.shape[0], 1, n)))
        u, used = points.grid_points(_jacobians(f, centre[:, 0]), width)
        x = _place(grid, keys, shifts, cells, width, u)
        if admissible is not None:
            used = used & admissible(x.reshape(-1, n)).reshape(used.shape)
        return x, used
    x = box_test_points(grid, points, keys, shifts, cells, width, depth)
    if admissible is None:
        return x, None
    if not (isinstance(points, MonteCarlo) and over > 1):
        return x, admissible(x.reshape(-1, n)).reshape(x.shape[:-1])
    k = points.k
    u = extra_unit_points(keys, depth, (over - 1) * k, n, points.seed)
    cand = jnp.concatenate([x, _place(grid, keys, shifts, cells, width, u)], axis=1)
    good = admissible(cand.reshape(-1, n)).reshape(cand.shape[:-1])
    # slot of each admissible candidate among the first k (slot k collects the rest)
    rank = jnp.cumsum(good, axis=1) - 1
    slot = jnp.where(good & (rank < k), rank, k)
    rows = jnp.arange(cand.shape[0])[:, None]
    col = jnp.broadcast_to(jnp.arange(cand.shape[1], dtype=jnp.int32), slot.shape)
    pick = jnp.zeros((cand.shape[0], k + 1), jnp.int32).at[rows, slot].set(col)[:, :k]
    filled = jnp.zeros((cand.shape[0], k + 1), bool).at[rows, slot].set(True)[:, :k]
    return jnp.take_along_axis(cand, pick[..., None], axis=1), filled


def _mix32(h: jax.Array) -> jax.Array:
    """A 32-bit integer hash (the "lowbias32" finaliser)."""
    h = h ^ (h >> 16)
    h = h * jnp.uint32(0x7FEB352D)
    h = h ^ (h >> 15)
    h = h * jnp.uint32(0x846CA68B)
    return h ^ (h >> 16)


def extra_unit_points(keys: jax.Array, depth: jax.Array, m: int, n: int, seed: int = 0):
    """``m`` further pseudo-random points ``(B, m, n)`` in ``[-1, 1)^n`` per box, from a
    counter-based integer hash of (seed, depth, box key, index): cheap candidates for
    drawing test points from the admissible part of a box. Like the Monte Carlo points
    they depend only on the box and the depth (24-bit resolution per coordinate)."""
    if keys.dtype == jnp.int64:
        lo = (keys & 0xFFFFFFFF).astype(jnp.uint32)
        hi = (keys >> 32).astype(jnp.uint32)
    else:
        lo, hi = keys.astype(jnp.uint32), jnp.zeros(keys.shape, jnp.uint32)
    golden = jnp.uint32(0x9E3779B9)
    h = _mix32(jnp.asarray(depth).astype(jnp.uint32) + jnp.uint32(seed) * golden + golden)
    h = _mix32(h ^ _mix32(lo ^ golden))
    h = _mix32(h ^ _mix32(hi + golden))
    idx = jnp.arange(m * n, dtype=jnp.uint32)
    bits = _mix32(h[:, None] + (idx[None, :] + jnp.uint32(1)) * golden)
    fdt = jnp.result_type(float)
    u = (bits >> 8).astype(fdt) * (2.0 / 2**24) - 1.0
    return u.reshape(keys.shape[0], m, n)


def _place(grid: BoxGrid, keys, shifts, cells, width, u: jax.Array) -> jax.Array:
    """Points ``centre + radius * u`` of the boxes ``keys`` for relative points ``u``."""
    fdt = jnp.result_type(float)
    columns = []
    for i in range(grid.ndim):  # one column at a time, as in BoxGrid.key_from_params
        j = ((keys >> shifts[i]) & (cells[i] - 1)).astype(fdt)
        centre = grid.lower[i] + (j + 0.5) * width[i]
        columns.append(centre[:, None] + 0.5 * width[i] * u[..., i])
    return jnp.stack(columns, axis=-1)


def box_test_points(
    grid: BoxGrid,
    points: PointStrategy,
    keys: jax.Array,
    shifts: jax.Array,
    cells: jax.Array,
    width: jax.Array,
    depth: jax.Array,
) -> jax.Array:
    """Test points ``(B, k, n)`` of the boxes ``keys`` (jittable; the depth enters through
    the arrays, as in ``BoxGrid.key_from_params``)."""
    u = points.unit_points(keys, depth, grid.ndim)
    return _place(grid, keys, shifts, cells, width, u)


_KERNELS: OrderedDict[tuple, tuple[Map, Callable]] = OrderedDict()
_KERNELS_MAX = 16


def _compiled(f: Map, grid: BoxGrid, points: PointStrategy, mesh: Mesh) -> Callable:
    """``jit(_image_keys)`` for ``(f, grid, points)``, from a small LRU cache.

    On several devices the kernel is a ``shard_map`` over the 1-D ``mesh``: each device
    evaluates its own block of rows (boxes), so a batched map sees ``(B / D * k, n)``
    states and no data moves between devices. ``f`` (a :class:`Map`, hashable:
    equal maps share a kernel) is part of the key; the cache holds on to it, so that the
    identities of its functions are not reused meanwhile.
    """
    key = (f, grid, points, tuple(mesh.devices.flat))
    if key not in _KERNELS:
        kernel = partial(_image_keys, f, grid, points)
        if mesh.size > 1:
            row, rep = PartitionSpec("boxes"), PartitionSpec()
            # check_vma=False: a map's loops start from constants (counters, zeros) that
            # the check would want marked as varying over the mesh, one by one; the rows
            # are independent, so nothing here needs the replication check
            kernel = jax.shard_map(
                kernel, mesh=mesh, in_specs=(row, row, rep, rep, rep, rep), out_specs=(row, row),
                check_vma=False,
            )
        _KERNELS[key] = (f, jax.jit(kernel))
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
def _mark_dense(mark: jax.Array, tk: jax.Array) -> jax.Array:
    k = tk.ravel()
    return mark.at[jnp.where(k >= 0, k, mark.size - 1)].set(True)


@jax.jit
def _sort(tk: jax.Array) -> jax.Array:
    return jnp.sort(tk.ravel())


def relative_attractor(
    f: Map | Callable,
    grid: BoxGrid,
    depth: int,
    points: int | PointStrategy | Outer,
    *,
    start: BoxSet | None = None,
    progress: bool = True,
    chunk: int = DEFAULT_CHUNK,
    on_step: Callable[[BoxSet], None] | None = None,
) -> BoxSet:
    """Box covering of the relative global attractor ``A_Q`` (Eq. (37)) at ``depth``.

    Starting from ``start`` (default: the whole domain ``Q``, depth 0), repeat until
    ``depth``: subdivide every box (Eq. (38)), then keep the boxes hit by the images of
    the test points of the subdivided collection.

    Args:
        f: jittable map ``(n,) -> (n,)`` (or batched, see the module docstring).
        grid: the domain ``Q``.
        depth: final depth (``2**depth`` boxes would tile ``Q``).
        points: how a box's image is found (:func:`box_map`): test points (an int ``k``
            for Monte Carlo, a strategy, :class:`~vibrojax.boxes.Adaptive`), or an
            enclosure (:class:`~vibrojax.boxes.Outer`: the covering then cannot lose the
            set where the enclosure is rigorous).
        start: initial collection on ``grid`` at a depth ``<= depth``.
        progress: show a tqdm bar over the depth steps.
        chunk: test points per device call.
        on_step: called with the collection after every depth step (for progress reports
            or checkpoints: :func:`vibrojax.io.checkpointed_attractor` saves it there and
            resumes from it; this function itself does no file I/O).

    Returns:
        The covering as a :class:`BoxSet` at ``depth`` (possibly empty).
    """
    boxmap = box_map(f, grid, points, chunk=chunk)
    boxes = BoxSet.full(grid, 0) if start is None else start
    if not isinstance(boxes, BoxSet) or boxes.grid != grid:
        raise ValueError("start must be a BoxSet on the given grid")
    if boxes.depth > depth:
        raise ValueError(f"start is at depth {boxes.depth}, beyond the requested {depth}")
    with tqdm(
        total=depth, initial=boxes.depth, desc="relative attractor", disable=not progress
    ) as bar:
        while boxes.depth < depth:
            boxes = boxes.subdivide()
            boxes = boxes.select(boxmap.hits(boxes))
            if on_step is not None:
                on_step(boxes)
            bar.update(1)
            bar.set_postfix(boxes=len(boxes))
    return boxes


def unstable_set(
    f: Map | Callable,
    grid: BoxGrid,
    depth: int,
    seed_boxes: BoxSet | np.ndarray,
    points: int | PointStrategy | Outer,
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
    boxmap = box_map(f, grid, points, chunk=chunk)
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
