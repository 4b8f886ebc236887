"""Box grids, box collections and test points for set-oriented methods.

The set-oriented methods of Sec. 3.2 of the paper (after Dellnitz and Hohmann, and GAIO)
cover a rectangular region of interest ``Q`` of state space (Eq. (38)) by boxes that come
from repeated bisection of ``Q``.

Cyclic bisection
----------------
A box at *depth* ``d`` has been bisected ``d`` times, the cutting direction cycling
through the dimensions ``0, 1, ..., n-1, 0, 1, ...`` ("the cutting direction is cyclic
permuted along the n dimensions", Sec. 3.2). Going from depth ``d`` to ``d + 1`` splits
dimension ``d mod n``. Hence at depth ``d`` dimension ``i`` has been bisected

    k_i(d) = (d + n - 1 - i) // n

times, it has ``2**k_i`` cells, and the grid has ``2**d`` boxes in all.

Box keys
--------
A box is identified by its integer multi-index ``(j_0, ..., j_{n-1})``,
``0 <= j_i < 2**k_i``, flattened row-major to one integer key

    key = sum_i j_i * 2**s_i,   s_i = k_{i+1} + ... + k_{n-1},

i.e. the bit fields of the ``j_i`` concatenated. Keys fit in int64 up to depth 62.
Boxes are half-open, ``[lower + j w, lower + (j + 1) w)``; the lookup of a point is
``j_i = floor((x_i - lower_i) / w_i)`` (O(1), jittable). Points outside the domain, or
non-finite, get the key ``-1``; in periodic dimensions the coordinate is first wrapped
into the domain.

Test points
-----------
Strategies place ``k`` test points in every box, as points ``c + r * u`` with ``c`` the
centre, ``r`` the radius (half widths) and ``u`` in ``[-1, 1]^n``:
:class:`UniformGrid`, :class:`MonteCarlo`, :class:`QuasiMonteCarlo`, :class:`BoxFaces`
(lower-case aliases ``uniform_grid`` etc.). An ``int`` ``k`` means ``MonteCarlo(k)``.
The random strategy derives each box's points from its key and depth alone, so results
never depend on chunking, sharding or call order. :class:`Adaptive` places a lattice
that follows the map's Jacobian (the engine computes it).

Box maps
--------
Test points *sample* a box's image. :class:`Outer` describes an *enclosure* instead
(padded corner images, a curvature bound, or interval arithmetic): every box meeting the
enclosing rectangle is hit, so a covering cannot lose the set where the enclosure is
rigorous. The engine (:func:`vibrojax.setoriented.box_map`) turns either into the box
map it runs.
"""

from __future__ import annotations

import itertools
import warnings
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from functools import partial
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from scipy.stats import qmc

__all__ = [
    "MAX_DEPTH",
    "Adaptive",
    "BoxFaces",
    "BoxGrid",
    "BoxSet",
    "MonteCarlo",
    "Outer",
    "PointStrategy",
    "QuasiMonteCarlo",
    "UniformGrid",
    "adaptive",
    "as_strategy",
    "box_faces",
    "monte_carlo",
    "neighbours",
    "outer",
    "quasi_monte_carlo",
    "strategy_from_dict",
    "touching_groups",
    "uniform_grid",
    "unique_keys",
]

#: Deepest grid whose keys fit in int64 (with -1 reserved for "no box").
MAX_DEPTH = 62
#: Deepest grid whose keys fit in int32, the key type on the device without x64.
MAX_DEPTH_X32 = 30


def device_key_dtype() -> Any:
    """Integer dtype of box keys inside jitted code (int64 with x64 enabled, else int32)."""
    return jnp.int64 if jax.config.jax_enable_x64 else jnp.int32


def check_device_depth(depth: int) -> None:
    """Raise a ValueError when keys at ``depth`` do not fit the device key dtype."""
    if not jax.config.jax_enable_x64 and depth > MAX_DEPTH_X32:
        raise ValueError(
            f"depth {depth} needs int64 box keys; enable them with JAX_ENABLE_X64=1 "
            f"(without x64 the deepest grid is {MAX_DEPTH_X32})"
        )


def _check_depth(depth: Any) -> int:
    if isinstance(depth, (bool, np.bool_)) or not isinstance(depth, (int, np.integer)):
        raise ValueError(f"depth must be an integer, got {depth!r}")
    if not 0 <= depth <= MAX_DEPTH:
        raise ValueError(f"depth must be in [0, {MAX_DEPTH}], got {depth}")
    return int(depth)


def unique_keys(a: np.ndarray) -> np.ndarray:
    """Sorted unique values of a 1-D array, by sorting (numpy 2's hash-based unique is many times
    slower on large int64 arrays)."""
    a = np.sort(a)
    return a[np.concatenate([[True], a[1:] != a[:-1]])] if a.size else a


def _readonly(a: np.ndarray) -> np.ndarray:
    a.setflags(write=False)
    return a


class BoxGrid:
    """The rectangular domain ``Q = [lower, upper)`` and its cyclic bisections.

    Args:
        lower, upper: corners of the domain, shape ``(n,)``, ``lower < upper``.
        periodic: per dimension, whether the coordinate is periodic with period
            ``upper - lower`` (default: none periodic).
    """

    def __init__(
        self,
        lower: Sequence[float] | np.ndarray,
        upper: Sequence[float] | np.ndarray,
        periodic: Sequence[bool] | np.ndarray | None = None,
    ) -> None:
        lo = np.atleast_1d(np.asarray(lower, dtype=np.float64))
        hi = np.atleast_1d(np.asarray(upper, dtype=np.float64))
        if lo.ndim != 1 or hi.ndim != 1 or lo.shape != hi.shape or lo.size == 0:
            raise ValueError(
                f"lower and upper must be 1-D of equal length, got shapes {lo.shape} and {hi.shape}"
            )
        if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
            raise ValueError("lower and upper must be finite")
        if not np.all(lo < hi):
            raise ValueError(f"need lower < upper in every dimension, got {lo} and {hi}")
        if periodic is None:
            per = np.zeros(lo.shape, dtype=bool)
        else:
            per = np.atleast_1d(np.asarray(periodic))
            if per.shape != lo.shape or per.dtype != np.bool_:
                raise ValueError(
                    f"periodic must be {lo.size} booleans, got {np.asarray(periodic)!r}"
                )
        self.lower = _readonly(lo)
        self.upper = _readonly(hi)
        self.periodic = _readonly(per.copy())

    @property
    def ndim(self) -> int:
        """Dimension ``n`` of the state space."""
        return self.lower.size

    def splits(self, depth: int) -> np.ndarray:
        """Number of bisections ``k_i(d) = (d + n - 1 - i) // n`` of each dimension."""
        depth = _check_depth(depth)
        n = self.ndim
        return (depth + n - 1 - np.arange(n)) // n

    def cells(self, depth: int) -> np.ndarray:
        """Number of cells ``2**k_i`` per dimension at ``depth``."""
        return np.left_shift(np.int64(1), self.splits(depth))

    def shifts(self, depth: int) -> np.ndarray:
        """Bit offsets ``s_i`` of the dimensions' fields in a key (row-major)."""
        k = self.splits(depth)
        return np.concatenate([np.cumsum(k[::-1])[::-1][1:], [0]]).astype(np.int64)

    def width(self, depth: int) -> np.ndarray:
        """Box widths ``(upper - lower) / 2**k_i`` at ``depth``."""
        return (self.upper - self.lower) / self.cells(depth)

    def key(self, x: jax.Array, depth: int) -> jax.Array:
        """Keys of the boxes containing the points ``x`` (shape ``(..., n)``); jittable.

        Returns an integer array of shape ``x.shape[:-1]``, ``-1`` for points outside the
        domain or with a non-finite coordinate.
        """
        depth = _check_depth(depth)
        check_device_depth(depth)
        dt = device_key_dtype()
        return _key_jit(
            self,
            jnp.asarray(x),
            self.shifts(depth).astype(dt),
            self.cells(depth).astype(dt),
            self.width(depth),
        )

    def key_from_params(self, x: jax.Array, shifts: Any, cells: Any, width: Any) -> jax.Array:
        """:meth:`key` with the depth-dependent quantities passed as (traceable) arrays.

        Lets one compiled kernel serve every depth.
        """
        dt = device_key_dtype()
        x = jnp.asarray(x)
        # One column at a time: XLA on CPU handles a small minor axis of size n poorly.
        # NaN and inf fail the range test (mod(inf, c) is NaN), so they get -1 too.
        ok = jnp.ones(x.shape[:-1], dtype=bool)
        key = jnp.zeros(x.shape[:-1], dtype=dt)
        for i in range(self.ndim):
            q = jnp.floor((x[..., i] - self.lower[i]) / width[i])
            c = jnp.asarray(cells[i]).astype(x.dtype)
            if self.periodic[i]:
                q = jnp.mod(q, c)
            else:  # a point just below the upper edge may round up to the cell index c
                q = jnp.where(x[..., i] < self.upper[i], jnp.minimum(q, c - 1), q)
            ok = ok & (q >= 0) & (q < c)
            key = key + jnp.left_shift(jnp.where(ok, q, 0).astype(dt), jnp.asarray(shifts[i], dt))
        return jnp.where(ok, key, jnp.asarray(-1, dt))

    def unravel(self, keys: np.ndarray, depth: int) -> np.ndarray:
        """Multi-indices ``(M, n)`` of the boxes with the given keys."""
        keys = np.asarray(keys, dtype=np.int64)
        return (keys[:, None] >> self.shifts(depth)) & (self.cells(depth) - 1)

    def centers(self, keys: np.ndarray, depth: int) -> np.ndarray:
        """Centres ``(M, n)`` of the boxes with the given keys."""
        return self.lower + (self.unravel(keys, depth) + 0.5) * self.width(depth)

    def full(self, depth: int) -> BoxSet:
        """All ``2**depth`` boxes of the grid at ``depth``."""
        return BoxSet.full(self, depth)

    def to_dict(self) -> dict[str, list]:
        """JSON-able description of the domain."""
        return {
            "lower": self.lower.tolist(),
            "upper": self.upper.tolist(),
            "periodic": self.periodic.tolist(),
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> BoxGrid:
        """Inverse of :meth:`to_dict`."""
        return cls(d["lower"], d["upper"], d["periodic"])

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, BoxGrid):
            return NotImplemented
        return (
            np.array_equal(self.lower, other.lower)
            and np.array_equal(self.upper, other.upper)
            and np.array_equal(self.periodic, other.periodic)
        )

    def __hash__(self) -> int:
        return hash((self.lower.tobytes(), self.upper.tobytes(), self.periodic.tobytes()))

    def __repr__(self) -> str:
        return (
            f"BoxGrid(lower={self.lower.tolist()}, upper={self.upper.tolist()}, "
            f"periodic={self.periodic.tolist()})"
        )


@partial(jax.jit, static_argnums=0)
def _key_jit(grid: BoxGrid, x: jax.Array, shifts: Any, cells: Any, width: Any) -> jax.Array:
    return grid.key_from_params(x, shifts, cells, width)


class BoxSet:
    """A collection of boxes of one grid at one depth: sorted unique int64 keys.

    Args:
        grid: the :class:`BoxGrid`.
        depth: bisection depth of the boxes.
        keys: box keys (any order, duplicates allowed); stored sorted and unique.
    """

    def __init__(self, grid: BoxGrid, depth: int, keys: np.ndarray | Sequence[int]) -> None:
        if not isinstance(grid, BoxGrid):
            raise ValueError(f"grid must be a BoxGrid, got {type(grid).__name__}")
        depth = _check_depth(depth)
        k = np.asarray(keys)
        if k.size == 0:
            k = np.zeros(0, dtype=np.int64)
        if k.ndim != 1 or not np.issubdtype(k.dtype, np.integer):
            raise ValueError(f"keys must be a 1-D integer array, got {k.dtype} {k.shape}")
        k = unique_keys(k.astype(np.int64))
        if k.size and (k[0] < 0 or k[-1] >= np.int64(1) << depth):
            raise ValueError(f"keys out of range [0, 2**{depth}) for depth {depth}")
        self.grid = grid
        self.depth = depth
        self.keys = _readonly(k)

    @classmethod
    def _trusted(cls, grid: BoxGrid, depth: int, keys: np.ndarray) -> BoxSet:
        """A collection from keys already sorted, unique, int64 and in range (no checks)."""
        self = cls.__new__(cls)
        self.grid, self.depth, self.keys = grid, depth, _readonly(keys)
        return self

    @classmethod
    def full(cls, grid: BoxGrid, depth: int) -> BoxSet:
        """All ``2**depth`` boxes of ``grid``."""
        depth = _check_depth(depth)
        return cls(grid, depth, np.arange(np.int64(1) << depth, dtype=np.int64))

    @classmethod
    def from_points(cls, grid: BoxGrid, depth: int, x: np.ndarray) -> BoxSet:
        """The boxes containing the points ``x`` (shape ``(M, n)``); outside points ignored."""
        x = np.asarray(x, dtype=np.float64)
        if x.ndim != 2 or x.shape[1] != grid.ndim:
            raise ValueError(f"points must have shape (M, {grid.ndim}), got {x.shape}")
        k = np.asarray(grid.key(jnp.asarray(x), depth))
        return cls(grid, depth, k[k >= 0])

    def __len__(self) -> int:
        return self.keys.size

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, BoxSet):
            return NotImplemented
        return (
            self.grid == other.grid
            and self.depth == other.depth
            and np.array_equal(self.keys, other.keys)
        )

    def __repr__(self) -> str:
        return f"BoxSet({len(self)} boxes, depth={self.depth}, {self.grid!r})"

    @property
    def radius(self) -> np.ndarray:
        """Half widths ``(n,)`` of the boxes."""
        return self.grid.width(self.depth) / 2

    @property
    def box_volume(self) -> float:
        """Lebesgue volume of one box."""
        return float(np.prod(self.grid.width(self.depth)))

    def volume(self) -> float:
        """Total volume of the collection."""
        return len(self) * self.box_volume

    def centers(self) -> np.ndarray:
        """Box centres, shape ``(N, n)``, in key order."""
        return self.grid.centers(self.keys, self.depth)

    def contains(self, x: np.ndarray) -> np.ndarray:
        """Whether each point of ``x`` (shape ``(M, n)``) lies in a box of the collection."""
        x = np.asarray(x, dtype=np.float64)
        if x.ndim != 2 or x.shape[1] != self.grid.ndim:
            raise ValueError(f"points must have shape (M, {self.grid.ndim}), got {x.shape}")
        return self.index_of(np.asarray(self.grid.key(jnp.asarray(x), self.depth))) >= 0

    def index_of(self, keys: np.ndarray) -> np.ndarray:
        """Positions of ``keys`` in :attr:`keys` (``-1`` where absent), by binary search."""
        keys = np.asarray(keys, dtype=np.int64)
        if self.keys.size == 0:
            return np.full(keys.shape, -1, dtype=np.int64)
        pos = np.searchsorted(self.keys, keys)
        hit = self.keys[np.minimum(pos, self.keys.size - 1)] == keys
        return np.where(hit, pos, -1)

    def select(self, which: np.ndarray) -> BoxSet:
        """The sub-collection given by a boolean mask or an index array into :attr:`keys`."""
        which = np.asarray(which)
        if which.dtype == np.bool_ and which.shape == self.keys.shape:  # stays sorted
            return BoxSet._trusted(self.grid, self.depth, self.keys[which])
        return BoxSet(self.grid, self.depth, self.keys[which])

    def _compatible(self, other: BoxSet) -> None:
        if not isinstance(other, BoxSet):
            raise ValueError(f"expected a BoxSet, got {type(other).__name__}")
        if self.grid != other.grid or self.depth != other.depth:
            raise ValueError(
                f"box sets differ in grid or depth: {self.grid!r} depth {self.depth} vs "
                f"{other.grid!r} depth {other.depth}"
            )

    def union(self, other: BoxSet) -> BoxSet:
        """Boxes in either collection (same grid and depth)."""
        self._compatible(other)
        return BoxSet(self.grid, self.depth, np.union1d(self.keys, other.keys))

    def intersection(self, other: BoxSet) -> BoxSet:
        """Boxes in both collections (same grid and depth)."""
        self._compatible(other)
        return BoxSet(
            self.grid, self.depth, np.intersect1d(self.keys, other.keys, assume_unique=True)
        )

    def difference(self, other: BoxSet) -> BoxSet:
        """Boxes in this collection and not in ``other`` (same grid and depth)."""
        self._compatible(other)
        return BoxSet(
            self.grid, self.depth, np.setdiff1d(self.keys, other.keys, assume_unique=True)
        )

    __or__ = union
    __and__ = intersection
    __sub__ = difference

    def subdivide(self) -> BoxSet:
        """Bisect every box along dimension ``depth mod n``: ``2 N`` boxes at ``depth + 1``.

        The new bit of that dimension's index is inserted at the low end of its field,
        at bit offset ``s_i`` (unchanged by the split).
        """
        if self.depth >= MAX_DEPTH:
            raise ValueError(f"cannot subdivide beyond depth {MAX_DEPTH}")
        i = self.depth % self.grid.ndim
        p = self.grid.shifts(self.depth + 1)[i]
        low = self.keys & ((np.int64(1) << p) - 1)
        base = ((self.keys >> p) << (p + 1)) | low
        children = np.sort(np.concatenate([base, base | (np.int64(1) << p)]))
        return BoxSet._trusted(self.grid, self.depth + 1, children)


def neighbours(boxes: BoxSet, idx: np.ndarray, periodic: np.ndarray | None = None
               ) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """The boxes of ``boxes`` that touch the boxes ``idx`` (positions in ``boxes``): per
    offset in ``{-1, 0, 1}^n`` other than 0, yield ``(rows into idx, positions in boxes)``
    of the neighbours that are in the collection. ``periodic`` (per dimension, default
    the grid's) says which coordinates wrap."""
    grid, d = boxes.grid, boxes.depth
    per = grid.periodic if periodic is None else np.asarray(periodic, dtype=bool)
    J = grid.unravel(boxes.keys[np.asarray(idx, dtype=np.int64)], d)
    cells = grid.cells(d)
    shifts = grid.shifts(d)
    for off in itertools.product((-1, 0, 1), repeat=grid.ndim):
        if not any(off):
            continue
        Jn = J + np.asarray(off)
        Jn = np.where(per, np.mod(Jn, cells), Jn)
        ok = np.all((Jn >= 0) & (Jn < cells), axis=1)
        pos = boxes.index_of(np.sum(Jn[ok] << shifts, axis=1))
        hit = pos >= 0
        yield np.flatnonzero(ok)[hit], pos[hit]


def touching_groups(boxes: BoxSet, sets: Sequence[Any], periodic: np.ndarray | None = None
                    ) -> list[list[int]]:
    """Groups of indices into ``sets`` (disjoint index arrays into ``boxes``) whose box
    unions touch, transitively: connected components of the "a box of a touches a box of
    b" graph, ordered by their first member. Two boxes of one depth touch when their
    closures intersect: their multi-indices differ by at most one in every coordinate
    (cyclically in the ``periodic`` dimensions, default the grid's)."""
    n = len(boxes)
    label = np.full(n, -1, dtype=np.int64)
    members = []
    for a, idx in enumerate(sets):
        ia = np.unique(np.asarray(idx, dtype=np.int64))
        if ia.size == 0 or ia[0] < 0 or ia[-1] >= n:
            raise ValueError(f"set {a} must be a non-empty index array into {n} boxes")
        if np.any(label[ia] >= 0):
            raise ValueError(f"set {a} overlaps set {int(label[ia].max())}")
        label[ia] = a
        members.append(ia)
    parent = list(range(len(members)))

    def find(a: int) -> int:
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    if members:
        idx = np.concatenate(members)
        own = label[idx]
        for rows, pos in neighbours(boxes, idx, periodic):
            other = label[pos]
            sel = (other >= 0) & (other != own[rows])
            for a, b in set(zip(own[rows][sel].tolist(), other[sel].tolist(), strict=True)):
                ra, rb = find(a), find(b)
                if ra != rb:
                    parent[max(ra, rb)] = min(ra, rb)
    groups: dict[int, list[int]] = {}
    for a in range(len(members)):
        groups.setdefault(find(a), []).append(a)
    return sorted(groups.values(), key=lambda g: g[0])


# --------------------------------------------------------------------------- test points


class PointStrategy:
    """Places ``k`` test points in each box (abstract base).

    Subclasses implement :meth:`unit_points`, giving points in ``[-1, 1]^n`` relative to
    each box; the test points of box ``b`` are ``center_b + radius * u``.
    """

    def count(self, n: int) -> int:
        """Number ``k`` of test points per box in dimension ``n``."""
        raise NotImplementedError

    def unit_points(self, keys: jax.Array, depth: jax.Array, n: int) -> jax.Array:
        """Relative test points ``(B, k, n)`` for the boxes ``keys`` at ``depth`` (jittable)."""
        raise NotImplementedError

    def to_dict(self) -> dict[str, Any]:
        """JSON-able description (used for provenance and checkpoint checks)."""
        raise NotImplementedError

    def __call__(self, boxes: BoxSet) -> np.ndarray:
        """Absolute test points ``(N, k, n)`` of every box of ``boxes``."""
        n = boxes.grid.ndim
        check_device_depth(boxes.depth)
        keys = jnp.asarray(boxes.keys, dtype=device_key_dtype())
        u = np.asarray(_unit_jit(self, keys, jnp.asarray(boxes.depth), n), dtype=np.float64)
        return boxes.centers()[:, None, :] + boxes.radius * u


@partial(jax.jit, static_argnums=(0, 3))
def _unit_jit(strategy: PointStrategy, keys: jax.Array, depth: jax.Array, n: int) -> jax.Array:
    return strategy.unit_points(keys, depth, n)


class _TemplateStrategy(PointStrategy):
    """A strategy with the same relative points in every box."""

    def template(self, n: int) -> np.ndarray:
        """The relative points ``(k, n)`` in ``[-1, 1]^n``."""
        raise NotImplementedError

    def count(self, n: int) -> int:
        return self.template(n).shape[0]

    def unit_points(self, keys: jax.Array, depth: jax.Array, n: int) -> jax.Array:
        t = jnp.asarray(self.template(n), dtype=jnp.result_type(float))
        return jnp.broadcast_to(t, (keys.shape[0],) + t.shape)


def _positive_int(name: str, v: Any, minimum: int = 1) -> int:
    if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, np.integer)) or v < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {v!r}")
    return int(v)


@dataclass(frozen=True)
class UniformGrid(_TemplateStrategy):
    """A tensor grid of ``k_per_dim`` points per dimension at the centres of a regular
    subdivision of the box: ``u = (2 j + 1) / k - 1``, ``j = 0..k-1``.

    ``k_per_dim`` is an int (same in every dimension) or one int per dimension.
    """

    k_per_dim: int | tuple[int, ...]

    def __post_init__(self) -> None:
        k = self.k_per_dim
        if isinstance(k, (list, tuple, np.ndarray)):
            object.__setattr__(self, "k_per_dim", tuple(_positive_int("k_per_dim", v) for v in k))
        else:
            object.__setattr__(self, "k_per_dim", _positive_int("k_per_dim", k))

    def template(self, n: int) -> np.ndarray:
        k = self.k_per_dim
        ks = (k,) * n if isinstance(k, int) else k
        if len(ks) != n:
            raise ValueError(f"k_per_dim has {len(ks)} entries for a {n}-dimensional grid")
        axes = [(2 * np.arange(m) + 1) / m - 1 for m in ks]
        return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, n)

    def to_dict(self) -> dict[str, Any]:
        k = self.k_per_dim
        return {"kind": "uniform_grid", "k_per_dim": list(k) if isinstance(k, tuple) else k}


@dataclass(frozen=True)
class MonteCarlo(PointStrategy):
    """``k`` independent uniform points per box.

    The points of a box come from ``jax.random`` keyed by ``(seed, depth, box key)``
    only, so they are the same whatever the chunking, sharding or order of evaluation.
    """

    k: int
    seed: int = 0

    def __post_init__(self) -> None:
        _positive_int("k", self.k)
        _positive_int("seed", self.seed, minimum=0)

    def count(self, n: int) -> int:
        return self.k

    def unit_points(self, keys: jax.Array, depth: jax.Array, n: int) -> jax.Array:
        root = jax.random.fold_in(jax.random.key(self.seed), depth)
        if keys.dtype == jnp.int64:  # fold in both 32-bit halves of the key
            lo = (keys & 0xFFFFFFFF).astype(jnp.uint32)
            hi = (keys >> 32).astype(jnp.uint32)
        else:
            lo = keys.astype(jnp.uint32)
            hi = jnp.zeros_like(lo)

        def one(a: jax.Array, b: jax.Array) -> jax.Array:
            rk = jax.random.fold_in(jax.random.fold_in(root, a), b)
            return jax.random.uniform(
                rk, (self.k, n), dtype=jnp.result_type(float), minval=-1.0, maxval=1.0
            )

        return jax.vmap(one)(lo, hi)

    def to_dict(self) -> dict[str, Any]:
        return {"kind": "monte_carlo", "k": self.k, "seed": self.seed}


@dataclass(frozen=True)
class QuasiMonteCarlo(_TemplateStrategy):
    """``k`` points of a scrambled Sobol sequence (scipy.stats.qmc, fixed ``seed``), the
    same relative points in every box."""

    k: int
    seed: int = 0

    def __post_init__(self) -> None:
        _positive_int("k", self.k)
        _positive_int("seed", self.seed, minimum=0)

    def template(self, n: int) -> np.ndarray:
        with warnings.catch_warnings():  # balance warning for k not a power of two
            warnings.simplefilter("ignore", UserWarning)
            s = qmc.Sobol(d=n, scramble=True, seed=self.seed).random(self.k)
        return 2.0 * s - 1.0

    def to_dict(self) -> dict[str, Any]:
        return {"kind": "quasi_monte_carlo", "k": self.k, "seed": self.seed}


@dataclass(frozen=True)
class BoxFaces(_TemplateStrategy):
    """Points on the boundary of the box: the points of the ``k^n`` lattice
    ``linspace(-1, 1, k)^n`` with at least one coordinate ``= +-1`` (corners included),
    ``k^n - (k - 2)^n`` points; ``k = 2`` gives the ``2^n`` corners."""

    k: int

    def __post_init__(self) -> None:
        _positive_int("k", self.k, minimum=2)

    def template(self, n: int) -> np.ndarray:
        a = np.linspace(-1.0, 1.0, self.k)
        g = np.stack(np.meshgrid(*([a] * n), indexing="ij"), axis=-1).reshape(-1, n)
        return g[np.any(np.abs(g) == 1.0, axis=1)]

    def to_dict(self) -> dict[str, Any]:
        return {"kind": "box_faces", "k": self.k}


@dataclass(frozen=True)
class Adaptive(PointStrategy):
    """Test points that follow the map's Jacobian (after Junge 2000 and GAIO.jl's
    ``AdaptiveBoxMap``): box ``b`` gets a tensor grid of ``m_j`` equally spaced points
    along each dimension ``j``, from edge to edge (``linspace(-1, 1, m_j)``; the centre if
    ``m_j = 1``), with

        m_j = 1 + ceil( density * max_i |J_ij| w_j / w_i ),   J = Df(centre of b),

    clipped to ``[min_per_dim, max_points]``, so that the images of neighbouring points lie
    within ``1 / density`` box widths ``w_i`` of each other wherever ``f`` is close to its
    linearisation over the box. A spacing of one box width (``density = 1``, Junge's
    choice) can still step over the corner of a box that the image crosses; the default
    ``density = 3`` with two points per dimension at least misses such corners only where
    the image cuts them by less than about a third of a box width. When
    ``prod m_j > max_points`` all ``m_j`` are scaled down by the same factor (the grid is
    then coarser than that promise, in stretched boxes only). ``J`` comes from
    ``jax.jvp`` of the map (one per dimension; a batched map works too); a non-finite
    ``J`` (a map without a derivative there) gives the largest grid.

    Unused slots of the fixed ``max_points`` per box carry the key ``INADMISSIBLE`` of
    :mod:`vibrojax.setoriented`: they are not test points, and a transition matrix counts
    only the box's grid points. Cost: ``max_points`` lanes per box are evaluated whatever
    ``m``, so choose it near the largest grid the map needs.
    """

    max_points: int = 64
    min_per_dim: int = 2
    density: float = 3.0

    def __post_init__(self) -> None:
        _positive_int("max_points", self.max_points)
        _positive_int("min_per_dim", self.min_per_dim)
        if not (np.isfinite(self.density) and self.density > 0):
            raise ValueError(f"density must be a positive number, got {self.density!r}")
        object.__setattr__(self, "density", float(self.density))

    def count(self, n: int) -> int:
        if self.min_per_dim**n > self.max_points:
            raise ValueError(
                f"min_per_dim**n = {self.min_per_dim**n} exceeds max_points {self.max_points}"
            )
        return self.max_points

    def unit_points(self, keys: jax.Array, depth: jax.Array, n: int) -> jax.Array:
        raise ValueError("Adaptive test points depend on the map; the engine places them")

    def grid_points(self, jac: jax.Array, width: Any) -> tuple[jax.Array, jax.Array]:
        """Relative points ``(B, max_points, n)`` in ``[-1, 1]^n`` and which of them are
        used ``(B, max_points)``, for Jacobians ``jac`` ``(B, n, n)`` at the box centres."""
        n = jac.shape[-1]
        w = jnp.asarray(width, dtype=jac.dtype)
        stretch = jnp.max(jnp.abs(jac) * w[None, None, :] / w[None, :, None], axis=1)
        stretch = self.density * stretch
        stretch = jnp.where(jnp.isfinite(stretch), stretch, float(self.max_points))
        m = jnp.clip(1 + jnp.ceil(stretch * (1 - 1e-12)), self.min_per_dim, self.max_points)
        total = jnp.prod(m, axis=1, keepdims=True)
        shrink = jnp.minimum(1.0, (self.max_points / total) ** (1.0 / n))
        m = jnp.maximum(jnp.floor(m * shrink * (1 + 1e-12)), self.min_per_dim)
        m = m.astype(jnp.int32)
        slot = jnp.arange(self.max_points, dtype=jnp.int32)[None, :]
        stride = jnp.cumprod(jnp.concatenate([jnp.ones_like(m[:, :1]), m[:, :-1]], 1), axis=1)
        digit = (slot[:, :, None] // stride[:, None, :]) % m[:, None, :]
        u = 2 * digit.astype(jac.dtype) / jnp.maximum(m - 1, 1)[:, None, :].astype(jac.dtype) - 1
        u = jnp.where(m[:, None, :] == 1, 0.0, u)
        return u, slot < jnp.prod(m, axis=1)[:, None]

    def to_dict(self) -> dict[str, Any]:
        return {"kind": "adaptive", "max_points": self.max_points,
                "min_per_dim": self.min_per_dim, "density": self.density}


#: How an :class:`Outer` box map bounds the image of a box.
OUTER_BOUNDS = ("corners", "interval")


@dataclass(frozen=True)
class Outer:
    """An outer box map: the image of a box is a rectangle enclosing ``f(box)``, and every
    box of the grid that meets the rectangle is hit (GAIO.jl's ``PointDiscretizedBoxMap``
    with corner points, CMGDB's padded corner map, or an interval enclosure).

    Args:
        bound: ``"corners"``: the bounding box of the images of the lattice
            ``linspace(-1, 1, k)^n`` of the box (``k = 2``: its corners), widened by
            ``pad`` box widths and, with ``curvature``, by the interpolation bound below;
            ``"interval"``: the interval enclosure of ``f`` over the box
            (:func:`vibrojax.interval.enclosure`; ``f`` must be written in the primitives
            it supports: arithmetic, powers, exp, log, sin, ...; no branches).
        k: lattice points per dimension for ``"corners"`` (``k^n`` images per box).
        pad: widening in box widths (default 1 for ``"corners"`` without ``curvature``,
            as CMGDB pads; else 0).
        curvature: optional ``(n, n)`` bounds ``M_ij >= sup |d^2 f_i / dx_j^2|`` over the
            domain (a number means all entries). The multilinear interpolant ``I f`` of the
            lattice values is a convex combination of them, and differs from ``f`` on a
            lattice cell by at most ``e_i = sum_j M_ij h_j^2 / 8``, ``h_j = w_j / (k - 1)``
            the lattice cell width (``w_j`` the box width at the boxes' depth): ``I`` is the
            product of the 1-D linear interpolations ``I_j`` (each a convex combination),
            ``f - I f = sum_j I_1 ... I_{j-1} (f - I_j f)`` and ``|f - I_j f| <=
            M_ij h_j^2 / 8``, so mixed derivatives do not enter; ``[min - e, max + e]`` over
            the lattice images encloses ``f(box)``, and the bound is attained (``x^2`` on a
            box centred at 0): rigorous for a ``C^2`` map given a true ``M``.

    Guarantees: with ``"interval"``, or ``"corners"`` with a true ``curvature``, the hit
    boxes contain the whole image of each box (rounding is accounted for: the box as the
    engine places it from its key, and its lattice, are widened by ``8 eps (|lower| +
    |upper|)`` so as to hold the exact box, ``e`` is taken for the widened cells, and every
    bound is widened by a few ulps), so a covering cannot lose the set. Padded corners without
    ``curvature`` are a heuristic that holds once boxes are small compared with the
    scale on which ``f`` bends (CMGDB's choice). Neither holds for a discontinuous map
    (the drill at grazing): the image of a box that straddles a discontinuity is not near
    its corners' images.
    """

    bound: str = "corners"
    k: int = 2
    pad: float | None = None
    curvature: Any = None

    def __post_init__(self) -> None:
        if self.bound not in OUTER_BOUNDS:
            raise ValueError(f"bound must be one of {OUTER_BOUNDS}, got {self.bound!r}")
        _positive_int("k", self.k, minimum=2)
        if self.pad is None:
            default = 1.0 if self.bound == "corners" and self.curvature is None else 0.0
            object.__setattr__(self, "pad", default)
        if not (np.isfinite(self.pad) and self.pad >= 0):
            raise ValueError(f"pad must be a finite number >= 0, got {self.pad!r}")
        object.__setattr__(self, "pad", float(self.pad))
        if self.curvature is not None:
            if self.bound != "corners":
                raise ValueError("curvature applies to bound='corners' only")
            M = np.asarray(self.curvature, dtype=np.float64)
            if not (np.all(np.isfinite(M)) and np.all(M >= 0)) or M.ndim > 2:
                raise ValueError(f"curvature must be finite, >= 0, scalar or (n, n), got {M}")
            object.__setattr__(self, "curvature", tuple(map(tuple, np.atleast_2d(M).tolist())))

    def lattice(self, n: int) -> np.ndarray:
        """The relative lattice ``(k^n, n)`` in ``[-1, 1]^n`` whose images are bounded."""
        a = np.linspace(-1.0, 1.0, self.k)
        return np.stack(np.meshgrid(*([a] * n), indexing="ij"), axis=-1).reshape(-1, n)

    def interpolation_error(self, width: np.ndarray) -> np.ndarray:
        """``e_i = sum_j M_ij h_j^2 / 8`` for boxes of widths ``width`` (zeros without
        ``curvature``)."""
        n = width.size
        if self.curvature is None:
            return np.zeros(n)
        M = np.broadcast_to(np.asarray(self.curvature, dtype=np.float64), (n, n))
        h = width / (self.k - 1)
        return M @ (h**2) / 8.0

    def to_dict(self) -> dict[str, Any]:
        return {"kind": "outer", "bound": self.bound, "k": self.k, "pad": self.pad,
                "curvature": None if self.curvature is None else [list(r) for r in self.curvature]}


uniform_grid = UniformGrid
monte_carlo = MonteCarlo
adaptive = Adaptive
outer = Outer
quasi_monte_carlo = QuasiMonteCarlo
box_faces = BoxFaces

_KINDS: dict[str, type] = {
    "adaptive": Adaptive,
    "outer": Outer,
    "uniform_grid": UniformGrid,
    "monte_carlo": MonteCarlo,
    "quasi_monte_carlo": QuasiMonteCarlo,
    "box_faces": BoxFaces,
}


def as_strategy(points: int | PointStrategy | Outer) -> PointStrategy | Outer:
    """``points`` as a strategy: an int ``k`` means ``MonteCarlo(k)``."""
    if isinstance(points, (PointStrategy, Outer)):
        return points
    if isinstance(points, (int, np.integer)) and not isinstance(points, (bool, np.bool_)):
        return MonteCarlo(int(points))
    raise ValueError(
        f"points must be an int (Monte Carlo points per box), a PointStrategy or Outer, "
        f"got {points!r}"
    )


def strategy_from_dict(d: dict[str, Any]) -> PointStrategy | Outer:
    """Inverse of ``PointStrategy.to_dict``."""
    d = dict(d)
    kind = d.pop("kind", None)
    if kind not in _KINDS:
        raise ValueError(f"unknown test-point strategy {kind!r}")
    if kind == "uniform_grid" and isinstance(d.get("k_per_dim"), list):
        d["k_per_dim"] = tuple(d["k_per_dim"])
    return _KINDS[kind](**d)
