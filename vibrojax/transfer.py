"""Transfer operators on box collections: Ulam matrices, invariant measures, attractors,
basins and escape from transient sets.

Ulam's method discretises the transfer (Perron-Frobenius) operator of a map ``T``
(Eq. (36)) on a box collection ``B_1..B_N`` (e.g. a covering of the relative attractor,
Eqs. (37)-(38)) by the transition probabilities

    P_ij = m(B_i  intersect  T^{-1} B_j) / m(B_i),

estimated with ``k`` test points per box: ``C_ij`` points of box ``i`` map into box ``j``.
Points whose image leaves the collection (outside the domain, not a box of the
collection, or non-finite) are *escaped*; they are counted, never renormalised away
silently:

- ``counts`` ``C`` (sparse, integer) and ``n_points`` ``k_i`` are the raw data;
- ``escape_i = 1 - sum_j C_ij / k_i``;
- ``substochastic = C_ij / k_i`` (rows sum to ``1 - escape_i``);
- ``matrix = C_ij / sum_j C_ij``: row-stochastic over the kept mass (rows with no kept
  mass are zero).

A measure is a row vector: ``mu_{t+1} = mu_t P``.
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Callable, Sequence
from functools import cached_property, partial

import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from jax.sharding import Mesh, NamedSharding, PartitionSpec
from scipy.sparse.csgraph import breadth_first_order, connected_components
from tqdm.auto import tqdm

from vibrojax import distributed
from vibrojax.boxes import BoxSet, Outer, PointStrategy, device_key_dtype, touching_groups
from vibrojax.setoriented import (
    DEFAULT_CHUNK,
    INADMISSIBLE,
    BoxMap,
    Map,
    OuterBoxMap,
    box_map,
    lookup,
    lookup_table,
    map_test_points,
    rect_runs,
    run_positions,
)

__all__ = [
    "TransferOperator",
    "attractors",
    "basin_fractions",
    "basins",
    "conditionally_invariant_measure",
    "density",
    "escape_rate",
    "invariant_measure",
    "mean_lifetime",
    "perron",
    "pipeline_throughput",
    "transition_matrix",
]

#: An outer box graph may enumerate at most this many cells (memory: 8 bytes each).
MAX_GRAPH_CELLS = 2**28
#: invariant_measure warns when its quasi-stationary measure loses more than this per step.
QUASI_WARN = 0.01
#: Eigenproblems up to this size are solved densely (ARPACK needs N >= 3 anyway).
DENSE_MAX = 256


class TransferOperator:
    """Ulam transition data of a map on a box collection.

    Args:
        boxes: the collection ``B_1..B_N``.
        counts: ``(N, N)`` sparse integer matrix, ``C_ij`` = test points of box ``i``
            whose image lies in box ``j``.
        n_points: ``(N,)`` test points per box.
        points: the test-point strategy used (for provenance), or None.
        observables: optional ``{name: (N,) array}``, per box the mean of a per-step
            quantity over the box's test points (``Map.observables``, see
            :mod:`vibrojax.setoriented`); NaN for a box without a usable test point.
        observed: ``(N,)`` number of test points behind those means.
    """

    def __init__(
        self,
        boxes: BoxSet,
        counts: sp.spmatrix,
        n_points: np.ndarray,
        points: PointStrategy | None = None,
        observables: dict[str, np.ndarray] | None = None,
        observed: np.ndarray | None = None,
    ) -> None:
        n = len(boxes)
        counts = sp.csr_matrix(counts, dtype=np.int64)
        n_points = np.asarray(n_points, dtype=np.int64)
        if counts.shape != (n, n) or n_points.shape != (n,):
            raise ValueError(
                f"counts {counts.shape} and n_points {n_points.shape} do not fit {n} boxes"
            )
        counts.sum_duplicates()
        kept = np.asarray(counts.sum(axis=1)).ravel()
        if (counts.data < 0).any() or np.any(kept > n_points) or np.any(n_points < 1):
            raise ValueError("need counts >= 0, n_points >= 1 and row sums <= n_points")
        self.boxes = boxes
        self.counts = counts
        self.n_points = n_points
        self.points = points
        self.kept = kept
        self.observables = {}
        for name, v in (observables or {}).items():
            v = np.asarray(v, dtype=np.float64)
            if v.shape != (n,):
                raise ValueError(f"observable {name!r} has shape {v.shape}, expected ({n},)")
            self.observables[str(name)] = v
        self.observed = None if observed is None else np.asarray(observed, dtype=np.int64)
        if self.observed is not None and self.observed.shape != (n,):
            raise ValueError(f"observed has shape {self.observed.shape}, expected ({n},)")

    def mean(self, name: str, measure: np.ndarray) -> float:
        """Average ``sum_i measure_i * observables[name]_i / sum_i measure_i`` over the boxes
        with a value (boxes without one are left out and the weights renormalised)."""
        if name not in self.observables:
            raise ValueError(f"no observable {name!r}; have {sorted(self.observables)}")
        v = self.observables[name]
        w = np.asarray(measure, dtype=np.float64)
        if w.shape != v.shape:
            raise ValueError(f"measure has shape {w.shape}, expected {v.shape}")
        have = np.isfinite(v)
        return float(np.sum(w[have] * v[have]) / np.sum(w[have]))

    def __len__(self) -> int:
        return len(self.boxes)

    def __repr__(self) -> str:
        return f"TransferOperator({len(self)} boxes, {self.counts.nnz} transitions)"

    @cached_property
    def escape(self) -> np.ndarray:
        """Fraction ``(N,)`` of each box's test points whose image left the collection."""
        return 1.0 - self.kept / self.n_points

    @cached_property
    def matrix(self) -> sp.csr_matrix:
        """Row-stochastic Ulam matrix over the kept mass, ``C_ij / sum_j C_ij`` (CSR)."""
        scale = np.divide(1.0, self.kept, out=np.zeros(len(self)), where=self.kept > 0)
        return sp.csr_matrix(sp.diags(scale) @ self.counts)

    @cached_property
    def substochastic(self) -> sp.csr_matrix:
        """Sub-stochastic Ulam matrix ``C_ij / k_i``; row ``i`` sums to ``1 - escape_i``."""
        return sp.csr_matrix(sp.diags(1.0 / self.n_points) @ self.counts)


#: Transition matrices at depths up to this locate the image keys in a dense table of
#: ``2**depth + 1`` int32 positions (16 MiB at 22): one gather per test point instead of
#: a binary search in the sorted keys (on the drill at depth 12, 0.5 ms against ~5 ms of a
#: ~80 ms chunk).
DENSE_LOOKUP_DEPTH = 22


def _locator(boxes: BoxSet) -> tuple[jax.Array, bool, int]:
    """What :func:`_targets` locates image keys of ``boxes`` in: the table (on the
    device), whether it is dense, and the position it gives keys not in ``boxes``."""
    if boxes.depth <= DENSE_LOOKUP_DEPTH:
        n = len(boxes)
        inverse = np.full((1 << boxes.depth) + 1, n, dtype=np.int32)  # last: keys < 0
        inverse[boxes.keys] = np.arange(n, dtype=np.int32)
        return jnp.asarray(inverse), True, n
    table = lookup_table(boxes)
    return table, False, int(table.size)


@partial(jax.jit, static_argnames="dense")
def _targets(table: jax.Array, tk: jax.Array, dense: bool) -> tuple[jax.Array, jax.Array]:
    """Per test point of the image keys ``tk`` ``(B, k)``: its target's position in the
    collection (the locator's missing position for escaped points and for points outside
    the state space, key ``INADMISSIBLE``), and per box the number of the latter."""
    if dense:  # table[key]: the position of key, or the missing one; table[-1] for keys < 0
        pos = table[jnp.where(tk >= 0, tk, table.size - 1)]
    else:
        pos, found = lookup(table, tk)
        pos = jnp.where(found, pos, table.size)
    return pos, jnp.sum(tk == INADMISSIBLE, axis=1)


def _row_triplets(pos: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(row, target, count) of the distinct targets ``< size`` in each row of ``pos``
    ``(m, k)``: a sort per row and run lengths, on the host (numpy sorts such rows several
    times faster than XLA's CPU sort, and the host does it while the devices map the next
    chunk)."""
    m = pos.shape[0]
    code = (np.sort(pos, axis=1) + np.arange(m)[:, None] * (size + 1)).ravel()  # ascending
    first = np.flatnonzero(np.concatenate([[True], code[1:] != code[:-1]]))
    count = np.diff(np.append(first, code.size))
    row, target = np.divmod(code[first], size + 1)
    keep = target < size
    return row[keep], target[keep], count[keep]


def transition_matrix(
    f: Map | Callable,
    boxes: BoxSet,
    points: int | PointStrategy | Outer,
    *,
    chunk: int = DEFAULT_CHUNK,
    progress: bool = True,
) -> TransferOperator:
    """Ulam transition counts of ``f`` on ``boxes`` from ``points`` test points per box.

    Test points stream through the device in chunks (see :class:`BoxMap`); the image
    keys are located in the collection on the device, and per box run-length counted on
    the host into (source, target, count) triples, assembled into a CSR matrix.

    With ``Map.admissible`` (see :mod:`vibrojax.setoriented`), ``n_points`` counts only a
    box's test points inside the state space, so ``escape`` is the fraction of its
    admissible points whose image left; a box with no admissible test point keeps the
    nominal count and escapes entirely (its image is unknown). With ``Map.observables``,
    the result's ``observables`` hold their box means (``observed``: from how many
    test points).

    With an :class:`~vibrojax.boxes.Outer` box map the result is the *box graph*:
    ``C_ij = 1`` when the image rectangle of box ``i`` meets box ``j``, and ``n_points``
    the number of cells the rectangle meets (one more when it reaches outside the
    domain), so ``escape_i > 0`` exactly when the enclosure of the image of box ``i``
    reaches beyond the collection. Its ``matrix`` spreads a box's mass uniformly over
    its targets: use it for the graph (attractors, Morse graphs, which boxes can reach
    which), not for invariant measures, which need sampled test points.
    """
    boxmap = box_map(f, boxes.grid, points, chunk=chunk)
    if isinstance(boxmap, OuterBoxMap):
        return _box_graph(boxmap, boxes, progress)
    n = len(boxes)
    table, dense, missing = _locator(boxes) if n else (None, False, 0)
    rows, cols, vals = [np.zeros(0, np.int64)], [np.zeros(0, np.int64)], [np.zeros(0, np.int64)]
    n_points = np.full(n, boxmap.k, dtype=np.int64)
    stats = np.zeros((n, len(boxmap.observables) + 1))
    mine = distributed.share(n)  # this process's rows (all of them in a one-process run)

    def add(start, m, targets, st):  # one chunk's rows, on the host
        if boxmap.observables:
            stats[start : start + m] = np.asarray(st)[:m]
        pos, outside = (np.asarray(a)[:m] for a in targets)
        r, t, c = _row_triplets(pos.astype(np.int64), missing)
        rows.append(start + r)
        cols.append(t)
        vals.append(c)
        inside = boxmap.k - outside
        n_points[start : start + m] = np.where(inside > 0, inside, boxmap.k)
        bar.update(m)

    with tqdm(total=mine.stop - mine.start, desc="transition matrix", unit="box",
              disable=not progress) as bar:
        # a chunk's targets are read one chunk late: while the host counts them, the
        # devices map the next chunk and locate the current one's targets (reading them
        # at once would leave the devices idle during the host's part)
        late = None
        for start, m, tk, st in boxmap.image_chunks(boxes):
            now = (start, m, _targets(table, tk, dense), st)
            if late is not None:
                add(*late)
            late = now
        if late is not None:
            add(*late)
    # every process ends with all rows: triplets and per-box rows gathered in process order
    rows, cols, vals = (distributed.gather_concat(np.concatenate(a)) for a in (rows, cols, vals))
    n_points = distributed.gather_concat(n_points[mine])
    stats = distributed.gather_concat(stats[mine])
    counts = sp.csr_matrix((vals, (rows, cols)), shape=(n, n))
    if not boxmap.observables:
        return TransferOperator(boxes, counts, n_points, boxmap.points)
    observed = stats[:, -1].astype(np.int64)
    with np.errstate(invalid="ignore", divide="ignore"):
        means = stats[:, :-1] / np.where(observed > 0, observed, np.nan)[:, None]
    obs = dict(zip(boxmap.observables, means.T, strict=True))
    return TransferOperator(boxes, counts, n_points, boxmap.points, obs, observed)


def _box_graph(boxmap: OuterBoxMap, boxes: BoxSet, progress: bool) -> TransferOperator:
    """The 0/1 box graph of an outer box map on ``boxes`` (see :func:`transition_matrix`),
    assembled straight into CSR form: each rectangle is runs of consecutive keys, whose
    boxes in the collection are runs of consecutive positions (:func:`rect_runs`)."""
    n = len(boxes)
    first, ext, outside = boxmap.rects(boxes)
    count = np.prod(ext, axis=1)
    if count.sum() > MAX_GRAPH_CELLS:
        raise ValueError(
            f"the image rectangles of {n} boxes meet {int(count.sum())} cells (mean "
            f"{count.mean():.0f} per box): the enclosures are too coarse for a box graph "
            f"(a discontinuous map, or boxes too large); use test points instead"
        )
    with tqdm(total=n, desc="box graph", unit="box", disable=not progress) as bar:
        rows, lo, hi = rect_runs(boxmap.grid, boxes.depth, first, ext)
        start, end = run_positions(boxes, lo, hi)
        length = (end - start).astype(np.int64)
        kept = np.bincount(rows, weights=length, minlength=n).astype(np.int64)
        indptr = np.concatenate([[0], np.cumsum(kept)])
        offset = np.repeat(start.astype(np.int64) - (np.cumsum(length) - length), length)
        indices = (np.arange(int(indptr[-1])) + offset).astype(np.int32)
        bar.update(n)
    counts = sp.csr_matrix((np.ones(indices.size, np.int64), indices, indptr), shape=(n, n))
    n_points = np.maximum(count + outside, 1)
    return TransferOperator(boxes, counts, n_points, boxmap.points)


# ----------------------------------------------------------------------------- spectra


def perron(A: sp.csr_matrix) -> tuple[float, np.ndarray]:
    """Perron root ``lambda`` and left Perron vector ``v >= 0``, ``sum v = 1``, of a
    non-negative square matrix: ``v A = lambda v``.

    Small matrices are solved densely. Otherwise ARPACK finds the eigenvalue of largest
    modulus of the lazy matrix ``(I + A) / 2``: for ``|mu| <= lambda``,
    ``|1 + mu| < 1 + lambda`` unless ``mu = lambda``, so this is ``(1 + lambda) / 2``
    even when ``A`` is periodic (e.g. has eigenvalues ``-lambda``). Where ARPACK does
    not converge (leading eigenvalues crowded on a circle: a slowly mixing, nearly
    periodic class), Noda's iteration takes over. RuntimeError if the residual of the
    result exceeds 1e-8.
    """
    n = A.shape[0]
    if n <= DENSE_MAX:
        w, V = np.linalg.eig(A.toarray().T)
        i = int(np.argmax(w.real))
        lam, v = float(w[i].real), V[:, i].real
    else:
        lazy = (sp.identity(n, format="csr") + A.T.tocsr()) * 0.5
        try:
            w, V = spla.eigs(lazy, k=1, which="LM", v0=np.ones(n))
            lam, v = float(2.0 * w[0].real - 1.0), V[:, 0].real
        except spla.ArpackNoConvergence:  # crowded leading eigenvalues: Noda's iteration
            lam, v = _noda(A.T.tocsc())
    v = np.clip(v * np.sign(v.sum()), 0.0, None)
    v = v / v.sum()
    residual = np.abs(A.T @ v - lam * v).sum()
    if residual > 1e-8:
        raise RuntimeError(f"Perron vector did not converge (residual {residual:.2e})")
    return lam, v


def _noda(B: sp.csc_matrix, iterations: int = 50) -> tuple[float, np.ndarray]:
    """Perron root and right Perron vector of an irreducible non-negative ``B`` by Noda's
    iteration: for ``x > 0``, ``min (B x) / x <= lambda <= sigma = max (B x) / x``, and
    ``x' = (sigma I - B)^-1 x`` (sparse LU) stays positive while the bracket closes
    superlinearly, where ARPACK stalls on crowded leading eigenvalues (nearly periodic
    classes). Stops at a relative bracket of ``1e-13``."""
    m = B.shape[0]
    eye = sp.identity(m, format="csc")
    x = np.ones(m)
    for _ in range(iterations):
        ratio = (B @ x) / x
        lo, hi = float(ratio.min()), float(ratio.max())
        if hi - lo <= 1e-13 * hi:
            break
        try:
            y = spla.splu(sp.csc_matrix(hi * eye - B)).solve(x)
        except RuntimeError:  # sigma I - B singular: sigma is the root to working precision
            break
        if not (np.all(np.isfinite(y)) and np.all(y > 0)):
            break
        x = y / y.max()
    return 0.5 * (lo + hi), x


def _as_index(a: Sequence[int] | np.ndarray, n: int) -> np.ndarray:
    a = np.unique(np.asarray(a, dtype=np.int64))
    if a.size == 0 or a[0] < 0 or a[-1] >= n:
        raise ValueError(f"an attractor must be a non-empty index array into {n} boxes")
    return a


def _classes(T: TransferOperator) -> tuple[int, np.ndarray, np.ndarray]:
    """Strongly connected classes of the box graph (edge ``i -> j`` iff ``C_ij > 0``):
    their number, each box's class label, and per class whether it has an edge to
    another class."""
    n_cls, label = connected_components(T.counts, directed=True, connection="strong")
    c = T.counts.tocoo()
    exits = np.zeros(n_cls, dtype=bool)
    exits[label[c.row[label[c.row] != label[c.col]]]] = True
    return n_cls, label, exits


def _members(label: np.ndarray, which: np.ndarray) -> list[np.ndarray]:
    """Index arrays of the classes ``which``, ordered by their first box."""
    order = np.argsort(label, kind="stable")
    bounds = np.searchsorted(label[order], np.arange(label.max() + 2))
    classes = [order[bounds[a] : bounds[a + 1]] for a in np.flatnonzero(which)]
    return sorted(classes, key=lambda a: int(a[0]))


#: Default ``max_escape`` of :func:`attractors`: the mass a class may lose per step and
#: still count as an attractor (sampling leakage of coverings is 0.5-3 % per step on the
#: Henon and Leslie maps; a transient set of the drill loses its mass to the attractor it
#: reaches, which the minimality condition rejects whatever its loss).
MAX_ESCAPE = 0.1
#: A candidate that passes more than this fraction of the mass it loses on to other
#: candidates is a transient set feeding them, not an attractor (see :func:`attractors`).
FEED_LIMIT = 0.5


def attractors(
    T: TransferOperator, max_escape: float = MAX_ESCAPE, *, merge_touching: bool = False
) -> list[np.ndarray]:
    """The box approximations of the attractors: the minimal recurrent classes of the box
    graph that keep their mass up to ``max_escape`` per step.

    The rule, on the graph with an edge ``i -> j`` iff ``C_ij > 0``:

    1. *recurrent classes*: the strongly connected classes with an edge inside (more
       than one box, or one box mapping into itself), scipy.sparse.csgraph;
    2. *candidates*: recurrent classes that lose at most ``max_escape`` of their mass per
       step, ``1 - lambda <= max_escape`` with ``lambda`` the Perron root of the
       sub-stochastic matrix ``Q = C / k`` restricted to the class. Mass lost to the
       outside of the collection, to dead-end boxes at its fringe or to recurrent classes
       that leak more (sampling debris) is leakage, nothing more;
    3. *attractors*: candidates from which no other candidate can be reached (minimal
       in the order of the condensation of the graph, the attracting nodes of the Morse
       graph restricted to candidates), and candidates that reach others but pass at most
       ``FEED_LIMIT`` (half) of the mass they lose on to them. A transient set feeds the
       attractors it reaches with all it loses, however slowly it leaks; an attractor's
       leak is sampling error and goes mostly out of the covering (a covering of the
       drill's domain has single-box classes at chatter corners that catch a little of
       the attractor's leak);
    4. with ``merge_touching``, attractors whose boxes touch (closures intersect, see
       :func:`vibrojax.boxes.touching_groups`) are one attractor: a set on a box
       boundary splits into classes on either side when the test points of each side
       stay on their side. Off by default: distinct invariant sets can touch too (every
       box of the identity map is one); :func:`vibrojax.classify_attractors` merges after
       probing each class with orbits.

    ``max_escape = 0`` gives the closed classes exactly (no edge to another class, no
    escaped mass). Returns sorted index arrays into ``T.boxes``, ordered by their first
    box.
    """
    if not 0.0 <= max_escape < 1.0:
        raise ValueError(f"max_escape must be in [0, 1), got {max_escape}")
    if len(T) == 0:
        return []
    n_cls, label, _ = _classes(T)
    Q = T.substochastic
    c = Q.tocoo()
    same = label[c.row] == label[c.col]
    recurrent = np.zeros(n_cls, dtype=bool)
    recurrent[label[c.row[same]]] = True
    # lambda <= the largest row sum within the class: most classes fail that bound
    inner = np.bincount(c.row[same], weights=c.data[same], minlength=len(T))
    bound = np.zeros(n_cls)
    np.maximum.at(bound, label, inner)
    full = np.zeros(n_cls, dtype=bool)  # classes losing nothing: lambda = 1, no Perron solve
    out_mass = np.bincount(label, weights=1.0 - inner, minlength=n_cls)
    full[(out_mass <= 1e-12 * np.bincount(label, minlength=n_cls))] = True
    candidate = recurrent & full
    qsd: dict[int, tuple] = {}  # Perron root and vector of the leaking candidates
    for a in _members(label, recurrent & ~full & (bound >= 1.0 - max_escape)):
        lam, v = perron(Q[a][:, a])
        if 1.0 - lam <= max_escape:
            candidate[label[a[0]]] = True
            qsd[int(label[a[0]])] = (lam, v)
    if not candidate.any():
        return []
    keep = candidate & ~_reaches(T, label, n_cls, candidate)
    upstream = [c for c in np.flatnonzero(candidate & ~keep) if c in qsd]
    for c, fed in zip(upstream, _fed_fractions(T, label, candidate, upstream, qsd), strict=True):
        keep[c] = fed <= FEED_LIMIT
    found = _members(label, keep)
    if merge_touching and len(found) > 1:
        found = sorted(
            (np.unique(np.concatenate([found[a] for a in g])) for g in
             touching_groups(T.boxes, found)),
            key=lambda a: int(a[0]),
        )
    return found


def _fed_fractions(T: TransferOperator, label: np.ndarray, candidate: np.ndarray,
                   classes: Sequence[int], qsd: dict[int, tuple]) -> list[float]:
    """For each class of ``classes`` (leaking candidates that reach other candidates): the
    fraction of the mass it loses per step (``1 - lambda`` under its quasi-stationary
    measure, escape from the collection included) that ends in another candidate. Boxes
    in no candidate that the lost mass can reach get their probability ``h`` of ever
    entering a candidate from ``(I - Q_tt) h = Q_tc 1`` (mass lost from a class never
    returns to it: it would be part of the class)."""
    if not classes:
        return []
    Q = T.substochastic
    in_cand = candidate[label]
    members = {int(c): np.flatnonzero(label == c) for c in classes}
    outflow = {}
    for c, a in members.items():
        o = Q[a].T @ qsd[c][1]  # the mass leaving the class in one step, per target box
        o[a] = 0.0
        outflow[c] = o
    # the transient boxes the lost mass can reach
    start = np.flatnonzero(np.any([o > 0 for o in outflow.values()], axis=0) & ~in_cand)
    h = np.zeros(len(T))
    h[in_cand] = 1.0
    if start.size:
        t_mask = ~in_cand
        sub = Q[t_mask][:, t_mask]
        t_idx = np.flatnonzero(t_mask)
        pos = np.searchsorted(t_idx, start)
        reach = np.zeros(t_idx.size, dtype=bool)
        for p in pos:  # reachable set within the transient boxes
            if not reach[p]:
                reach[breadth_first_order(sub, int(p), directed=True,
                                          return_predecessors=False)] = True
        t = t_idx[reach]
        A = sp.identity(t.size, format="csc") - Q[t][:, t].tocsc()
        r = np.asarray(Q[t][:, np.flatnonzero(in_cand)].sum(axis=1)).ravel()
        h[t] = spla.spsolve(A, r) if t.size > 1 else r / A.toarray().ravel()
    return [float(outflow[int(c)] @ h / (1.0 - qsd[int(c)][0])) for c in classes]


def _reaches(T: TransferOperator, label: np.ndarray, n_cls: int, marked: np.ndarray
             ) -> np.ndarray:
    """Per class, whether a path of the box graph leads from it to another marked class.

    On the condensation (acyclic), the classes with such a path are those reached, going
    backwards along edges, from the classes with an edge into a marked one: one
    breadth-first search from a super-source (scipy.sparse.csgraph)."""
    c = T.counts.tocoo()
    cross = label[c.row] != label[c.col]
    src, dst = label[c.row[cross]], label[c.col[cross]]
    start = np.unique(src[marked[dst]])
    if start.size == 0:
        return np.zeros(n_cls, dtype=bool)
    # reversed condensation plus a node n_cls with an edge to every start class
    rows = np.concatenate([dst, np.full(start.size, n_cls)])
    cols = np.concatenate([src, start])
    rev = sp.csr_matrix((np.ones(rows.size, bool), (rows, cols)), shape=(n_cls + 1,) * 2)
    seen = breadth_first_order(rev, n_cls, directed=True, return_predecessors=False)
    below = np.zeros(n_cls + 1, dtype=bool)
    below[seen] = True
    return below[:n_cls]


def _absorption(M: sp.csr_matrix, classes: Sequence[np.ndarray]) -> np.ndarray:
    """Probabilities ``(N, A)`` that the chain with sub-stochastic matrix ``M`` started in
    box ``i`` is eventually absorbed in class ``a``: one-hot on the classes, and on the
    other boxes ``t`` the solution of ``(I - M_tt) h = M_t,a 1``."""
    n = M.shape[0]
    idx = [_as_index(a, n) for a in classes]
    member = np.full(n, -1)
    for a, ia in enumerate(idx):
        if np.any(member[ia] >= 0):
            raise ValueError("attractors overlap")
        member[ia] = a
    prob = np.zeros((n, len(idx)))
    prob[member >= 0, member[member >= 0]] = 1.0
    t = np.flatnonzero(member < 0)
    if t.size and idx:
        Mt = M[t]
        R = (Mt @ sp.csr_matrix(prob)).toarray()
        A = sp.identity(t.size, format="csc") - Mt[:, t].tocsc()
        h = np.asarray(spla.spsolve(A, R)).reshape(t.size, len(idx))
        if not np.all(np.isfinite(h)):
            raise ValueError("I - M_tt is singular: a closed class is missing from the list")
        prob[t] = h
    return prob


def basins(T: TransferOperator, atts: Sequence[np.ndarray]) -> np.ndarray:
    """Absorption probabilities ``(N, A)``: ``prob[i, a]`` = probability that the chain
    started in box ``i`` ends in attractor ``a``.

    With ``Q = C / k`` the sub-stochastic matrix, transient boxes ``t`` (in no attractor)
    and ``R[t, a] = sum_{j in a} Q_tj``, the probabilities solve

        (I - Q_tt) h = R        (sparse LU, scipy.sparse.linalg.spsolve);

    ``I - Q_tt`` is non-singular when ``atts`` holds every closed class
    (:func:`attractors`), for then every class of transient boxes leaks. Rows of
    attractor boxes are one-hot. Escaped mass is absorbed nowhere, so a row sums to the
    probability of never escaping (``< 1`` where mass escapes).
    """
    return _absorption(T.substochastic, atts)


def invariant_measure(
    T: TransferOperator, attractor: Sequence[int] | np.ndarray | None = None
) -> np.ndarray:
    """Invariant measure ``mu = mu P`` of the row-stochastic Ulam matrix ``P``
    (``T.matrix``), ``(N,)`` summing to 1.

    ``P`` is normalised over the kept mass, so escape (``T.escape``) is renormalised
    away here: right for a covering whose small leak is sampling error, wrong for an
    open system (check ``T.escape``; see :func:`conditionally_invariant_measure`).

    The stationary distributions of ``P`` are the convex combinations of those of the
    closed classes of its graph (transient boxes carry no mass). Each class measure is
    the left Perron vector of the (irreducible, stochastic) restriction of ``P`` to the
    class (:func:`perron`). With ``attractor`` (an index array, e.g. from
    :func:`attractors`) the measure of that class is returned. Otherwise, with a single
    closed class, its (unique) measure; with several, the long-time distribution of the
    chain started from the uniform (Lebesgue) measure on the boxes: the class measures
    weighted by the volume fractions absorbed into each class, renormalised.

    When mass leaves the given class, or no class is closed (mass reaches dead-end boxes
    whose test points all left the collection, as at the fringe of a covering), the
    result is the left Perron vector of the restriction of ``P`` (to the class, or to all
    boxes): the quasi-stationary measure, ``mu P = lambda mu`` with ``lambda < 1``. A
    RuntimeWarning is issued if ``1 - lambda > 0.01``, a loss above 1 % per step.
    """
    n = len(T)
    if n == 0:
        raise ValueError("no boxes")
    if attractor is not None:
        return _class_measure(T, _as_index(attractor, n))
    n_cls, label, exits = _classes(T)
    dead = np.zeros(n_cls, dtype=bool)
    dead[label[T.kept == 0]] = True
    classes = _members(label, ~exits & ~dead)
    if not classes:
        return _class_measure(T, np.arange(n))
    if len(classes) == 1:
        return _class_measure(T, classes[0])
    w = basin_fractions(_absorption(T.matrix, classes), T.boxes)
    mu = sum(wa * _class_measure(T, a) for wa, a in zip(w, classes, strict=True))
    return mu / mu.sum()


def _class_measure(T: TransferOperator, idx: np.ndarray) -> np.ndarray:
    """Left Perron vector of ``P`` restricted to the boxes ``idx``, zero elsewhere;
    warns when it is only quasi-stationary with a loss above ``QUASI_WARN`` per step."""
    lam, v = perron(T.matrix[idx][:, idx])
    if lam < 1.0 - QUASI_WARN:
        warnings.warn(
            f"no closed class: the measure is quasi-stationary, the Ulam matrix loses a "
            f"fraction {1 - lam:.3g} of its mass per step",
            RuntimeWarning,
            stacklevel=3,
        )
    mu = np.zeros(len(T))
    mu[idx] = v
    return mu


def density(measure: TransferOperator | np.ndarray, boxes: BoxSet | None = None) -> np.ndarray:
    """Per-box density ``mu_i / m(B_i)`` of a measure (or of ``invariant_measure(T)``
    when given a TransferOperator), for plotting against ``boxes.centers()``."""
    if isinstance(measure, TransferOperator):
        boxes = measure.boxes if boxes is None else boxes
        measure = invariant_measure(measure)
    if boxes is None:
        raise ValueError("boxes are needed to turn a measure into a density")
    mu = np.asarray(measure, dtype=np.float64)
    if mu.shape != (len(boxes),):
        raise ValueError(f"measure has shape {mu.shape}, expected ({len(boxes)},)")
    return mu / boxes.box_volume


def basin_fractions(prob: np.ndarray, boxes: BoxSet) -> np.ndarray:
    """Volume fractions ``(A,)`` of the collection attracted to each attractor:
    ``sum_i m(B_i) prob[i, a] / sum_i m(B_i)`` (all boxes of a BoxSet have one volume)."""
    prob = np.asarray(prob, dtype=np.float64)
    if prob.ndim != 2 or prob.shape[0] != len(boxes):
        raise ValueError(f"prob has shape {prob.shape}, expected ({len(boxes)}, A)")
    return prob.mean(axis=0)


def _transient_spectrum(
    T: TransferOperator, atts: Sequence[np.ndarray] | None
) -> tuple[float, np.ndarray]:
    """Perron root and (full-length) left Perron vector of ``Q`` on the transient boxes."""
    n = len(T)
    atts = attractors(T, 0.0) if atts is None else atts
    transient = np.ones(n, dtype=bool)
    for a in atts:
        transient[_as_index(a, n)] = False
    t = np.flatnonzero(transient)
    if t.size == 0:
        raise ValueError("no transient boxes: every box lies in an attractor")
    lam, v = perron(T.substochastic[t][:, t])
    nu = np.zeros(n)
    nu[t] = v
    return lam, nu


def escape_rate(T: TransferOperator, atts: Sequence[np.ndarray] | None = None) -> float:
    """Escape rate ``kappa = -log lambda`` from the transient boxes.

    ``lambda`` is the leading eigenvalue of the sub-stochastic matrix ``Q = C / k``
    restricted to the boxes in no attractor (``atts``, default the exactly closed
    classes, ``attractors(T, 0.0)``: in an open system escape is the physics, not
    leakage):
    the surviving mass decays like ``lambda^t`` (a transient chaotic saddle, say).
    """
    lam, _ = _transient_spectrum(T, atts)
    return float(-np.log(lam)) if lam > 0 else float("inf")


def mean_lifetime(T: TransferOperator, atts: Sequence[np.ndarray] | None = None) -> float:
    """Mean number of steps before escape, ``sum_t lambda^t = 1 / (1 - lambda)``, under
    the conditionally invariant measure (see :func:`escape_rate`)."""
    lam, _ = _transient_spectrum(T, atts)
    return float(1.0 / (1.0 - lam)) if lam < 1 else float("inf")


def conditionally_invariant_measure(
    T: TransferOperator, atts: Sequence[np.ndarray] | None = None
) -> np.ndarray:
    """Conditionally invariant measure ``nu Q = lambda nu`` on the transient boxes,
    ``(N,)`` summing to 1, zero on attractor boxes (see :func:`escape_rate`)."""
    return _transient_spectrum(T, atts)[1]


# --------------------------------------------------------------------------- throughput


def pipeline_throughput(
    f: Map | Callable,
    boxes: BoxSet,
    points: int | PointStrategy,
    repeats: int = 3,
    *,
    chunk: int = DEFAULT_CHUNK,
) -> dict[str, float]:
    """Test points per second of :func:`transition_matrix` (test points, map, key lookup,
    counting, transfer and assembly) and of the bare map on the same test points.

    The bare map is ``jit(f)`` for a batched map (``Map.batched``), else ``jit(vmap(f))``,
    called on exactly the chunks the pipeline evaluates (same boxes per call, same
    padding), with the test points made beforehand and not timed; with several devices
    each chunk is sharded over them as in the pipeline. Both rates are the best of
    ``repeats`` timed runs after a compiling warm-up run, the two run alternately;
    ``ratio`` is pipeline / map.
    """
    boxmap = BoxMap(f, boxes.grid, points, chunk=chunk)
    n_points = len(boxes) * boxmap.k

    def pipeline() -> None:
        transition_matrix(f, boxes, points, chunk=chunk, progress=False)

    n = boxes.grid.ndim
    b = boxmap.batch_for(len(boxes))
    sharding = NamedSharding(Mesh(np.array(jax.local_devices()), ("points",)),
                             PartitionSpec("points"))
    dt = device_key_dtype()
    d = boxes.depth
    params = (boxes.grid.shifts(d).astype(dt), boxes.grid.cells(d).astype(dt),
              boxes.grid.width(d), np.asarray(d, dtype=dt))
    make = jax.jit(lambda keys, *p: map_test_points(f, boxes.grid, boxmap.points, keys, *p)[0])
    chunks = []
    for start in range(0, len(boxes), b):  # the pipeline's chunks: padding repeats a box
        keys = np.full(b, boxes.keys[start], dtype=dt)
        part = boxes.keys[start : start + b]
        keys[: part.size] = part
        x = make(jnp.asarray(keys), *params).reshape(-1, n)
        chunks.append(jax.device_put(x, sharding).block_until_ready())
    fn = boxmap.f.fn
    if boxmap.batched and boxmap.n_devices > 1:
        row = PartitionSpec("points")
        fv = jax.jit(jax.shard_map(fn, mesh=sharding.mesh, in_specs=row, out_specs=row,
                                   check_vma=False))  # as the engine's kernel (setoriented)
    else:
        fv = jax.jit(fn if boxmap.batched else jax.vmap(fn))

    def bare() -> None:
        jax.block_until_ready([fv(x) for x in chunks])

    def seconds(run: Callable[[], None]) -> float:
        t0 = time.perf_counter()
        run()
        return time.perf_counter() - t0

    pipeline(), bare()  # compile
    # alternately, so that a slow spell of a shared machine hits both rates alike
    times = np.array([[seconds(pipeline), seconds(bare)] for _ in range(repeats)])
    t_pipe, t_map = times.min(axis=0)
    pipe, raw = n_points / t_pipe, n_points / t_map
    return {
        "pipeline_points_per_s": pipe,
        "map_points_per_s": raw,
        "ratio": pipe / raw,
        "n_points": float(n_points),
        "n_boxes": float(len(boxes)),
        "points_per_box": float(boxmap.k),
        "boxes_per_call": float(b),
        "n_devices": float(boxmap.n_devices),
        "batched": float(boxmap.batched),
    }
