"""Morse graphs of box graphs: the recurrent sets of a transfer operator and their order.

The *box graph* of a :class:`~vibrojax.transfer.TransferOperator` ``T`` on boxes
``B_1..B_N`` has an edge ``i -> j`` iff ``C_ij > 0`` (a test point of ``B_i`` maps into
``B_j``): the combinatorial outer approximation of the map (seed Eqs. (36)-(38), the
Ulam discretisation of the transfer operator on a covering). As in CMGDB (the
Conley-Morse graph database):

- a **Morse set** is a strongly connected component of the box graph that is
  *recurrent*: more than one box, or a single box with a self-loop ``C_ii > 0``. When
  the box graph is an outer approximation of the map (test points only sample it),
  every invariant set inside the collection lies in the union of the Morse sets; the
  other boxes are *transient* (each is visited at most once by a path);
- Morse set ``a`` **reaches** ``b`` (``a != b``) if the box graph has a path from a box
  of ``a`` to a box of ``b``, through any boxes, transient ones included. Between
  distinct components this is a strict partial order (the components form a DAG);
- the **Morse graph** is the Hasse diagram of that order: ``a -> b`` iff ``a`` reaches
  ``b`` and no third set ``c`` has ``a`` reaching ``c`` reaching ``b`` (the transitive
  reduction).

Sets that reach no other set (the minimal elements) are the box analogues of
attractors (the closed classes of :func:`vibrojax.attractors` are among them; a minimal
set may still leak mass out of the collection); sets reached by no other are the
repellers. An isolated set is both.

A fixed point on a box boundary is covered by a box on each side, and each side may
map into itself: one invariant set can appear as up to ``2^n`` Morse sets one box
apart (:func:`vibrojax.classify.merge_touching` merges touching classes).

**Algorithm.** Components come from ``scipy.sparse.csgraph.connected_components``
(strong). Reachability is worked out on the condensation DAG (one node per component,
``V`` nodes, ``E`` edges) by a topological sweep: every transient node ``v`` gets the
list ``D(v)`` of the Morse sets reachable from it by a path with no Morse set inside,

    D(v) = union over successors w of v of ({w} if w is a Morse set, else D(w)),

evaluated by Kahn's algorithm from the sinks, one numpy round per level of the
transient DAG (all nodes whose transient successors are done, at once: gathers, a sort,
no Python loop over nodes). A Morse set's successors in this "direct" relation are the
union over its own successors; the order (``reach``) is the transitive closure of the
direct relation (a second sweep, on the ``S`` sets), and every Hasse edge is a direct
one. The work is ``O(E + sum_v |D(v)|)``, small because ``D(v)`` lists only the first
sets met, plus a fixed cost per round (about 0.4 ms here); the rounds are the longest
transient path (15 to 50 for the Ulam graphs of 1e6 boxes tried). The alternative, one
breadth-first search per Morse set (``breadth_first_order`` on the condensation with
the Morse nodes' out edges cut, so that a search stops at the first sets it meets),
has a fixed cost of about 1 ms per search at 1e6 boxes (scipy allocates per-node
arrays) plus the nodes reached: a second or more with a thousand sets, but no cost per
level. It wins on a deep DAG with few sets (a slow drift through many boxes), and the
default ``method="auto"`` switches to it there (see :func:`morse_graph`).

**Escape.** ``escape[a] = 1 - lambda_a`` with ``lambda_a`` the Perron root of the
sub-stochastic Ulam matrix ``Q = C / k`` (``T.substochastic``) restricted to set ``a``:
the fraction of the set's quasi-stationary mass that leaves it per step (to transient
boxes, to other sets, or out of the collection); ``-log(1 - escape)`` is the escape
rate of a transient set (for the open tent map of slope 3, ``1/3``: rate ``log 3/2``).
Constant inner row sums give it exactly (``Q_aa 1 = c 1`` makes ``c`` the Perron
root); small sets are solved densely, large ones by Noda's iteration
(:func:`_perron_root`), which brackets ``lambda`` between Collatz-Wielandt bounds.
ARPACK on the lazy matrix ``(I + Q_aa) / 2`` was tried first and did not converge on
slowly mixing sets (a leaky cycle of 400 boxes, with or without chords), whose leading
eigenvalues crowd together.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy.sparse.csgraph import breadth_first_order, connected_components

from vibrojax.boxes import BoxSet
from vibrojax.transfer import TransferOperator

__all__ = ["MorseGraph", "morse_graph"]

#: Perron roots of sets up to this many boxes are found by a dense eigensolve.
DENSE_MAX = 256
#: At most this many Morse sets: ``reach`` is a dense (S, S) bool matrix (S^2 bytes).
MAX_SETS = 20_000
#: Most Noda iterations for the Perron root of a larger set.
NODA_ITERATIONS = 50
#: method="auto" gives up the sweep after max(AUTO_MIN_ROUNDS, S (V + E) / AUTO_BFS) rounds.
AUTO_MIN_ROUNDS = 256
AUTO_BFS = 3_000_000


# ------------------------------------------------------------------------------ result


@dataclass(frozen=True, eq=False)
class MorseGraph:
    """The Morse graph of a box graph (see :func:`morse_graph`)."""

    boxes: BoxSet
    """The box collection ``T.boxes`` the sets index into."""

    sets: list[np.ndarray]
    """Morse sets: sorted int64 index arrays into :attr:`boxes`, ordered by first box."""

    edges: list[tuple[int, int]]
    """Sorted ``(a, b)`` pairs of the Hasse diagram: ``a`` reaches ``b``, with no set
    in between (transitive reduction of :attr:`reach`)."""

    reach: np.ndarray
    """``(S, S)`` bool, ``reach[a, b]``: a path of the box graph leads from set ``a`` to
    set ``b`` (transitive closure; the diagonal is False)."""

    attracting: np.ndarray
    """Indices of the sets that reach no other set (minimal nodes: box attractors)."""

    repelling: np.ndarray
    """Indices of the sets reached by no other set (maximal nodes: box repellers)."""

    escape: np.ndarray
    """``(S,)`` fraction of each set's mass lost per step, ``1 - lambda`` with
    ``lambda`` the Perron root of ``T.substochastic`` restricted to the set (NaN where
    the eigensolver did not converge)."""

    def __len__(self) -> int:
        return len(self.sets)

    def __repr__(self) -> str:
        return (
            f"MorseGraph({len(self)} sets over {len(self.boxes)} boxes, {len(self.edges)} "
            f"edges, attracting={self.attracting.tolist()})"
        )

    @property
    def sizes(self) -> np.ndarray:
        """Number of boxes of each set, ``(S,)``."""
        return np.array([a.size for a in self.sets], dtype=np.int64)

    def set_boxes(self, a: int) -> BoxSet:
        """The boxes of Morse set ``a`` as a :class:`BoxSet`."""
        if not 0 <= int(a) < len(self):
            raise ValueError(f"set index {a} out of range [0, {len(self)})")
        return self.boxes.select(self.sets[int(a)])

    def layers(self) -> np.ndarray:
        """Layer of each set, ``(S,)``: the length of the longest path of the Hasse
        diagram from a repelling set (the sources) to it."""
        s = len(self)
        parent = np.zeros((s, s), dtype=bool)
        for a, b in self.edges:
            parent[a, b] = True
        layer = np.zeros(s, dtype=np.int64)
        # a reaches b implies b has more ancestors than a: a topological order
        for b in np.argsort(self.reach.sum(axis=0), kind="stable"):
            if parent[:, b].any():
                layer[b] = layer[parent[:, b]].max() + 1
        return layer

    def colors(self) -> np.ndarray:
        """RGBA colour of each set's node, ``(S, 4)``: a categorical colour for an
        attracting set, the same colour paled towards white for the others."""
        import matplotlib as mpl

        s = len(self)
        cmap = mpl.colormaps["tab10" if s <= 10 else "tab20"]
        rgba = np.array([cmap(a % cmap.N) for a in range(s)]).reshape(s, 4)
        pale = np.ones(s, dtype=bool)
        pale[self.attracting] = False
        rgba[pale, :3] = 0.6 + 0.4 * rgba[pale, :3]
        return rgba

    def plot(self, ax=None):
        """Draw the Morse graph with matplotlib: nodes in layers by the longest path from
        the sources (top to bottom), attracting sets filled with their colour, labels
        ``index: box count``, arrows for the edges of the Hasse diagram. Returns the axes."""
        import matplotlib.pyplot as plt

        if ax is None:
            _, ax = plt.subplots(figsize=(6, 4))
        s = len(self)
        layer = self.layers()
        pos = np.zeros((s, 2))
        for h in np.unique(layer):
            members = np.flatnonzero(layer == h)
            pos[members, 0] = np.arange(members.size) - (members.size - 1) / 2
            pos[members, 1] = -h
        radius = 16.0  # node radius in points
        for a, b in self.edges:
            ax.annotate(
                "", xy=pos[b], xytext=pos[a],
                arrowprops={"arrowstyle": "-|>", "color": "0.3", "shrinkA": radius,
                            "shrinkB": radius, "lw": 1.0},
            )
        colors = self.colors()
        edge = colors.copy()
        edge[:, :3] = np.clip(edge[:, :3] - 0.4, 0.0, 1.0)
        ax.scatter(pos[:, 0], pos[:, 1], s=(2 * radius) ** 2, c=colors, edgecolors=edge,
                   linewidths=1.5, zorder=3)
        for a in range(s):
            ax.text(pos[a, 0], pos[a, 1], f"{a}: {self.sets[a].size}", ha="center",
                    va="center", fontsize=7, zorder=4)
        if s:
            ax.set_xlim(pos[:, 0].min() - 1, pos[:, 0].max() + 1)
            ax.set_ylim(pos[:, 1].min() - 0.7, pos[:, 1].max() + 0.7)
        ax.set_axis_off()
        ax.set_title(f"Morse graph: {s} sets, {len(self.edges)} edges", fontsize=9)
        return ax

    def plot_sets(self, ax=None, dims: tuple[int, ...] = (0, 1)):
        """Draw the boxes of each Morse set projected on the coordinates ``dims``, in its
        node's colour (one ``PolyCollection``; attracting sets on top). A 1-D grid draws
        set ``a``'s boxes as intervals in row ``a``. Returns the axes."""
        import matplotlib.pyplot as plt
        from matplotlib.collections import PolyCollection

        grid, depth = self.boxes.grid, self.boxes.depth
        n = grid.ndim
        dims = (0,) if n == 1 and tuple(dims) == (0, 1) else tuple(int(d) for d in dims)
        want = 1 if n == 1 else 2
        if len(dims) != want or len(set(dims)) != want or not all(0 <= d < n for d in dims):
            raise ValueError(f"dims must be {want} distinct coordinates in [0, {n}), got {dims}")
        if ax is None:
            _, ax = plt.subplots(figsize=(5, 4))
        width = grid.width(depth)[list(dims)]
        colors = self.colors()
        order = [a for a in range(len(self)) if a not in set(self.attracting.tolist())]
        order += self.attracting.tolist()
        verts, faces = [], []
        for a in order:
            cells = grid.unravel(self.boxes.keys[self.sets[a]], depth)[:, list(dims)]
            cells = np.unique(cells, axis=0)
            lo = grid.lower[list(dims)] + cells * width
            if n == 1:  # intervals [lo, lo + w] x [a - 0.4, a + 0.4]
                lo = np.column_stack([lo[:, 0], np.full(len(lo), a - 0.4)])
                w = np.array([width[0], 0.8])
            else:
                w = width
            corners = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], dtype=np.float64) * w
            verts.append(lo[:, None, :] + corners[None])
            faces.append(np.repeat(colors[a][None], len(lo), axis=0))
        if verts:
            pc = PolyCollection(np.concatenate(verts), facecolors=np.concatenate(faces),
                                edgecolors=np.concatenate(faces), linewidths=0.3)
            ax.add_collection(pc)
        ax.set_xlim(grid.lower[dims[0]], grid.upper[dims[0]])
        if n == 1:
            ax.set_ylim(-0.7, max(len(self), 1) - 0.3)
            ax.set_ylabel("Morse set")
            ax.set_xlabel(f"x{dims[0]}")
        else:
            ax.set_ylim(grid.lower[dims[1]], grid.upper[dims[1]])
            ax.set_xlabel(f"x{dims[0]}")
            ax.set_ylabel(f"x{dims[1]}")
        return ax

    def to_dict(self) -> dict:
        """JSON-able summary: ``n_boxes``, ``depth``, ``grid``, ``n_sets``, ``sizes``,
        ``edges``, ``attracting``, ``repelling``, ``escape`` (None where NaN)."""
        return {
            "n_boxes": len(self.boxes),
            "depth": int(self.boxes.depth),
            "grid": self.boxes.grid.to_dict(),
            "n_sets": len(self),
            "sizes": self.sizes.tolist(),
            "edges": [[int(a), int(b)] for a, b in self.edges],
            "attracting": self.attracting.tolist(),
            "repelling": self.repelling.tolist(),
            "escape": [None if not np.isfinite(e) else float(e) for e in self.escape],
        }


# ----------------------------------------------------------------------------- builder


def morse_graph(T: TransferOperator, *, method: str = "auto") -> MorseGraph:
    """Morse graph of the box graph of ``T`` (edge ``i -> j`` iff ``T.counts[i, j] > 0``).

    Returns the Morse sets (recurrent strongly connected components), the transitive
    closure :attr:`MorseGraph.reach` of "a path leads from ``a`` to ``b``", its Hasse
    diagram :attr:`MorseGraph.edges`, the minimal (attracting) and maximal (repelling)
    sets, and each set's escape fraction per step. See the module docstring for the
    definitions.

    Args:
        T: the transfer operator.
        method: how reachability is computed (the result is the same): ``"sweep"``, one
            level-synchronous sweep of the condensation DAG; ``"bfs"``, one
            breadth-first search per Morse set; ``"auto"``, the sweep, switching to the
            searches once it has taken more than ``max(AUTO_MIN_ROUNDS, S (V + E) /
            AUTO_BFS)`` rounds (``V``, ``E``: nodes and edges of the condensation). The
            Ulam graphs tried need 15-50 rounds at 1e6 boxes; the switch is for deep
            DAGs with few sets (a slow drift through many transient boxes), where the
            searches are cheaper.
    """
    if not isinstance(T, TransferOperator):
        raise ValueError(f"expected a TransferOperator, got {type(T).__name__}")
    if method not in ("auto", "sweep", "bfs"):
        raise ValueError(f"method must be 'auto', 'sweep' or 'bfs', got {method!r}")
    n = len(T)
    A = T.counts
    if A.nnz and (A.data == 0).any():  # an explicitly stored zero is no edge
        A = A.copy()
        A.eliminate_zeros()
    if n == 0:
        empty = np.zeros((0, 0), dtype=bool)
        return _result(T, [], empty, empty, np.zeros(0))
    n_cls, label = connected_components(A, directed=True, connection="strong")
    rows = np.repeat(np.arange(n, dtype=np.int64), np.diff(A.indptr))
    cols = A.indices.astype(np.int64)
    size = np.bincount(label, minlength=n_cls)
    recurrent = size > 1
    recurrent[label[rows[rows == cols]]] = True
    sets, set_cls = _morse_sets(label, recurrent)
    if len(sets) > MAX_SETS:
        raise ValueError(
            f"{len(sets)} Morse sets exceed MAX_SETS = {MAX_SETS} (the reach matrix would "
            f"take {len(sets) ** 2 / 2**30:.1f} GiB): coarsen or restrict the collection"
        )
    set_of_cls = np.full(n_cls, -1, dtype=np.int64)
    set_of_cls[set_cls] = np.arange(len(sets))
    cross = label[rows] != label[cols]
    out = _structure(label[rows[cross]], label[cols[cross]], n_cls)
    direct = None
    if method != "bfs":
        work = len(sets) * (n_cls + out.nnz) // AUTO_BFS
        limit = None if method == "sweep" else max(AUTO_MIN_ROUNDS, work)
        direct = _direct_reach(out, set_of_cls, limit)
    if direct is None:
        direct = _direct_bfs(out, set_of_cls)
    escape = _escapes(T, rows, cols, A.data, set_of_cls[label], sets)
    return _result(T, sets, _closure(direct), direct, escape)


def _morse_sets(label: np.ndarray, recurrent: np.ndarray) -> tuple[list[np.ndarray], np.ndarray]:
    """Index arrays of the recurrent classes ordered by first box, and their class labels."""
    boxes = np.flatnonzero(recurrent[label])
    if boxes.size == 0:
        return [], np.zeros(0, dtype=np.int64)
    lab = label[boxes]
    order = np.argsort(lab, kind="stable")  # within a class the boxes stay sorted
    boxes, lab = boxes[order], lab[order]
    starts = np.flatnonzero(np.r_[True, lab[1:] != lab[:-1]])
    groups = np.split(boxes.astype(np.int64), starts[1:])
    by_first = np.argsort([g[0] for g in groups], kind="stable")
    return [groups[i] for i in by_first], lab[starts][by_first].astype(np.int64)


def _ranges(starts: np.ndarray, lens: np.ndarray) -> np.ndarray:
    """Concatenation of ``arange(s, s + l)`` over ``zip(starts, lens)``."""
    total = int(lens.sum())
    offs = np.cumsum(lens) - lens
    return np.repeat(np.asarray(starts, dtype=np.int64) - offs, lens) + np.arange(total)


def _unique(x: np.ndarray, counts: bool = False):
    """Sorted unique values of an int array (and their multiplicities): a sort and a
    mask, much faster than ``np.unique`` (hash based in numpy >= 2.3) on large input."""
    y = np.sort(x)
    first = np.flatnonzero(np.r_[True, y[1:] != y[:-1]]) if y.size else np.zeros(0, np.int64)
    if not counts:
        return y[first]
    return y[first], np.diff(np.r_[first, y.size])


def _structure(src: np.ndarray, dst: np.ndarray, n: int) -> sp.csr_matrix:
    """CSR adjacency ``(n, n)`` of the edges ``src -> dst``, duplicates merged (float64
    data, which scipy.sparse.csgraph takes without a copy)."""
    adj = sp.csr_matrix((np.ones(src.size), (src, dst)), shape=(n, n))
    adj.sum_duplicates()
    return adj


def _direct_reach(
    out: sp.csr_matrix, set_of_cls: np.ndarray, limit: int | None
) -> np.ndarray | None:
    """``(S, S)`` bool: set ``a`` reaches set ``b`` by a path of the condensation (the
    DAG ``out``) with no Morse set inside it; None if it took more than ``limit`` rounds.

    Every node exports a sorted list of set indices: a Morse node its own, a transient
    node ``v`` the union ``D(v)`` of its successors' exports. The transient nodes are
    swept from the sinks up by Kahn's algorithm, all nodes whose transient successors
    are done at once (one numpy round per level); a Morse set's direct successors are
    then the union of its successors' exports.
    """
    n_cls, s = set_of_cls.size, int((set_of_cls >= 0).sum())
    direct = np.zeros((s, s), dtype=bool)
    if s == 0:
        return direct
    inc = out.T.tocsr()
    outdeg, indeg = np.diff(out.indptr), np.diff(inc.indptr)
    morse = set_of_cls >= 0
    nodes = np.flatnonzero(morse)
    store = _Exports(n_cls, nodes, set_of_cls[nodes], s)
    e_src = np.repeat(np.arange(n_cls), outdeg)
    remaining = np.bincount(e_src[~morse[out.indices]], minlength=n_cls)
    frontier = np.flatnonzero(~morse & (remaining == 0))
    done = rounds = 0
    while frontier.size:
        rounds += 1
        if limit is not None and rounds > limit:
            return None
        store.put(frontier, *store.union(out, outdeg, frontier))
        done += frontier.size
        preds = inc.indices[_ranges(inc.indptr[frontier], indeg[frontier])]
        preds = preds[~morse[preds]]
        cand, hits = _unique(preds, counts=True)
        remaining[cand] -= hits
        frontier = cand[remaining[cand] == 0]
    if done != n_cls - s:  # cannot happen for a condensation
        raise RuntimeError("the condensation of the box graph has a cycle")
    owner, target = store.union(out, outdeg, nodes)
    direct[set_of_cls[nodes][owner], target] = True
    return direct


class _Exports:
    """Variable-length int64 lists, one per node, in one growing buffer."""

    def __init__(self, n: int, nodes: np.ndarray, values: np.ndarray, s: int) -> None:
        self.s = s
        self.start = np.zeros(n, dtype=np.int64)
        self.length = np.zeros(n, dtype=np.int64)
        self.data = np.empty(max(2 * n, 16), dtype=np.int64)
        self.start[nodes] = np.arange(nodes.size)
        self.length[nodes] = 1
        self.data[: nodes.size] = values
        self.fill = nodes.size

    def union(self, adj: sp.csr_matrix, deg: np.ndarray, nodes: np.ndarray):
        """For each of ``nodes`` the sorted union of its successors' lists, as the pairs
        ``(position in nodes, value)`` sorted by position, then value."""
        lens = deg[nodes]
        succ = adj.indices[_ranges(adj.indptr[nodes], lens)]
        el = self.length[succ]
        vals = self.data[_ranges(self.start[succ], el)]
        owner = np.repeat(np.repeat(np.arange(nodes.size), lens), el)
        key = _unique(owner * self.s + vals)
        return key // self.s, key % self.s

    def put(self, nodes: np.ndarray, owner: np.ndarray, vals: np.ndarray) -> None:
        """Store the lists given as sorted ``(position in nodes, value)`` pairs."""
        counts = np.bincount(owner, minlength=nodes.size)
        need = self.fill + vals.size
        if need > self.data.size:
            grown = np.empty(max(need, 2 * self.data.size), dtype=np.int64)
            grown[: self.fill] = self.data[: self.fill]
            self.data = grown
        self.data[self.fill : need] = vals
        self.start[nodes] = self.fill + np.cumsum(counts) - counts
        self.length[nodes] = counts
        self.fill = need


def _direct_bfs(out: sp.csr_matrix, set_of_cls: np.ndarray) -> np.ndarray:
    """The direct relation of :func:`_direct_reach` by one ``breadth_first_order``
    (scipy.sparse.csgraph) per Morse set, on the condensation with the Morse nodes' out
    edges cut (so a search stops at the first sets it meets) and one extra source node
    per set carrying that set's out edges."""
    v = set_of_cls.size
    s = int((set_of_cls >= 0).sum())
    e_src = np.repeat(np.arange(v), np.diff(out.indptr))
    from_set = set_of_cls[e_src] >= 0
    graph = _structure(
        np.r_[e_src[~from_set], v + set_of_cls[e_src[from_set]]],
        np.r_[out.indices[~from_set], out.indices[from_set]],
        v + s,
    )
    direct = np.zeros((s, s), dtype=bool)
    for a in range(s):
        order = breadth_first_order(graph, v + a, directed=True, return_predecessors=False)
        found = set_of_cls[order[1:]]  # order[0] is the extra source
        direct[a, found[found >= 0]] = True
    return direct


def _closure(direct: np.ndarray) -> np.ndarray:
    """Transitive closure of a DAG's adjacency ``(S, S)`` bool, by a level-synchronous
    Kahn sweep from the sinks: ``reach(a) = direct(a) OR (OR over b in direct(a) of
    reach(b))``."""
    s = direct.shape[0]
    reach = direct.copy()
    if s == 0:
        return reach
    src, dst = np.nonzero(direct)
    out, inc = _structure(src, dst, s), _structure(dst, src, s)
    outdeg, indeg = np.diff(out.indptr), np.diff(inc.indptr)
    remaining = outdeg.copy()
    frontier = np.flatnonzero(remaining == 0)
    done = frontier.size
    while frontier.size:
        preds = inc.indices[_ranges(inc.indptr[frontier], indeg[frontier])]
        cand, hits = _unique(preds, counts=True)
        remaining[cand] -= hits
        frontier = cand[remaining[cand] == 0]
        if frontier.size:
            lens = outdeg[frontier]
            succ = out.indices[_ranges(out.indptr[frontier], lens)]
            reach[frontier] |= np.logical_or.reduceat(reach[succ], np.cumsum(lens) - lens)
            done += frontier.size
    if done != s:  # cannot happen for a condensation
        raise RuntimeError("the Morse sets' reach relation has a cycle")
    return reach


def _hasse_edges(reach: np.ndarray, direct: np.ndarray) -> list[tuple[int, int]]:
    """Edges of the transitive reduction of ``reach``: the pairs ``a -> b`` of ``reach``
    with no ``c`` such that ``a`` reaches ``c`` and ``c`` reaches ``b``. Only the direct
    pairs need testing: on a path from ``a`` to ``b`` the first Morse set met is one
    that ``a`` reaches directly, and it is ``b`` for a Hasse edge."""
    a, b = np.nonzero(direct)
    keep = np.ones(a.size, dtype=bool)
    step = max(1, 2**24 // max(1, reach.shape[0]))
    for i in range(0, a.size, step):
        j = slice(i, i + step)
        keep[j] = ~(reach[a[j]] & reach[:, b[j]].T).any(axis=1)
    return sorted(zip(a[keep].tolist(), b[keep].tolist(), strict=True))


def _result(T: TransferOperator, sets: list[np.ndarray], reach: np.ndarray,
            direct: np.ndarray, escape: np.ndarray) -> MorseGraph:
    for a in sets:
        a.setflags(write=False)
    np.fill_diagonal(reach, False)
    for arr in (reach, escape):
        arr.setflags(write=False)
    return MorseGraph(
        boxes=T.boxes,
        sets=sets,
        edges=_hasse_edges(reach, direct),
        reach=reach,
        attracting=np.flatnonzero(~reach.any(axis=1)).astype(np.int64),
        repelling=np.flatnonzero(~reach.any(axis=0)).astype(np.int64),
        escape=escape,
    )


def _escapes(T: TransferOperator, rows: np.ndarray, cols: np.ndarray, data: np.ndarray,
             set_of_box: np.ndarray, sets: list[np.ndarray]) -> np.ndarray:
    """``(S,)`` ``1 - lambda_a``, ``lambda_a`` the Perron root of ``Q = C / k`` on set ``a``.

    A set whose inner row sums ``r_i = sum_{j in a} C_ij / k_i`` are all equal has
    ``lambda = r`` exactly (checked in integers); the others are solved
    (:func:`_perron_root`) and clipped to ``[min r, max r]``, which holds ``lambda``.
    """
    s = len(sets)
    escape = np.zeros(s)
    if s == 0:
        return escape
    n = len(T)
    k = T.n_points
    same = (set_of_box[rows] >= 0) & (set_of_box[rows] == set_of_box[cols])
    r, c, v = rows[same], cols[same], data[same].astype(np.int64)
    inner = np.bincount(r, weights=v, minlength=n).astype(np.int64)
    first = np.array([a[0] for a in sets], dtype=np.int64)
    members = np.concatenate(sets)
    owner = set_of_box[members]
    f = first[owner]
    uneven = np.bincount(owner[inner[members] * k[f] != inner[f] * k[members]], minlength=s)
    escape[:] = (k[first] - inner[first]) / k[first]
    local = np.zeros(n, dtype=np.int64)
    local[members] = np.concatenate([np.arange(a.size) for a in sets])
    order = np.argsort(set_of_box[r], kind="stable")
    bounds = np.searchsorted(set_of_box[r][order], np.arange(s + 1))
    for a in np.flatnonzero(uneven):
        e = order[bounds[a] : bounds[a + 1]]
        m = sets[a].size
        Q = sp.csr_matrix((v[e] / k[r[e]], (local[r[e]], local[c[e]])), shape=(m, m))
        lam = _perron_root(Q)
        ratio = inner[sets[a]] / k[sets[a]]
        escape[a] = 1.0 - np.clip(lam, ratio.min(), ratio.max()) if np.isfinite(lam) else lam
    return escape


def _perron_root(Q: sp.csr_matrix) -> float:
    """Perron root (spectral radius) ``lambda`` of an irreducible non-negative matrix.

    Up to :data:`DENSE_MAX` rows: dense ``eigvals``, the largest real part. Larger:
    Noda's iteration (inverse iteration with the Collatz-Wielandt shift). For
    ``x > 0``, ``min_i (Q x)_i / x_i <= lambda <= sigma = max_i (Q x)_i / x_i``; the
    next ``x`` solves ``(sigma I - Q) x' = x`` (sparse LU), and ``(sigma I - Q)^-1`` is
    a positive matrix with Perron root ``1 / (sigma - lambda)``, so ``x'`` stays
    positive and the bracket closes superlinearly, periodic ``Q`` included (where
    ARPACK on ``(I + Q) / 2`` stalls: the leading eigenvalues crowd together). Stops
    when the bracket is below ``1e-13`` relative; NaN and a RuntimeWarning if it does
    not get there.
    """
    m = Q.shape[0]
    if m <= DENSE_MAX:
        return float(np.linalg.eigvals(Q.toarray()).real.max())
    Qc = sp.csc_matrix(Q)
    eye = sp.identity(m, format="csc")
    x = np.ones(m)
    lo = hi = float("nan")
    for _ in range(NODA_ITERATIONS):
        ratio = (Qc @ x) / x
        lo, hi = float(ratio.min()), float(ratio.max())
        if hi - lo <= 1e-13 * hi:
            return 0.5 * (lo + hi)
        try:
            x_new = spla.splu(sp.csc_matrix(hi * eye - Qc)).solve(x)
        except RuntimeError:  # sigma I - Q singular: sigma = lambda to working precision
            return hi
        if not (np.all(np.isfinite(x_new)) and np.all(x_new > 0)):
            break
        x = x_new / x_new.max()
    warnings.warn(
        f"the Perron root of a Morse set of {m} boxes did not converge (bracket "
        f"[{lo:.16g}, {hi:.16g}]): its escape is NaN",
        RuntimeWarning,
        stacklevel=4,
    )
    return float("nan")
