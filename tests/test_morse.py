"""Morse graphs of box graphs (vibrojax.morse) against brute-force references."""

import json
import math

import jax.numpy as jnp
import matplotlib
import numpy as np
import pytest
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from helpers import UNIT, logistic, tent

import vibrojax
from vibrojax.boxes import QuasiMonteCarlo, UniformGrid
from vibrojax.morse import MorseGraph, morse_graph

matplotlib.use("Agg")

METHODS = ("auto", "sweep", "bfs")


def cube(x):
    return x**3


# ------------------------------------------------------------------ brute-force references


def warshall(adj: np.ndarray) -> np.ndarray:
    """Paths of length >= 1: Warshall's triple loop (Floyd-Warshall on booleans)."""
    r = adj.astype(bool).copy()
    for k in range(len(r)):
        r |= r[:, [k]] & r[[k], :]
    return r


def squaring_closure(adj: np.ndarray) -> np.ndarray:
    """Paths of length >= 1 by repeated squaring of boolean matrices."""
    r = adj.astype(bool)
    while True:
        nxt = r | ((r.astype(float) @ r.astype(float)) > 0)
        if np.array_equal(nxt, r):
            return r
        r = nxt


def brute_morse(adj: np.ndarray, closure=squaring_closure):
    """Morse sets (recurrent classes, ordered by first box) and their reach matrix."""
    r = closure(adj)
    n = len(r)
    on_cycle = np.diag(r).copy()  # i lies on a cycle: class > 1 box or a self-loop
    seen = np.zeros(n, dtype=bool)
    sets = []
    for i in range(n):
        if on_cycle[i] and not seen[i]:
            members = np.flatnonzero((r[i] & r[:, i]) | (np.arange(n) == i))
            seen[members] = True
            sets.append(members)
    s = len(sets)
    reach = np.zeros((s, s), dtype=bool)
    for a in range(s):
        for b in range(s):
            reach[a, b] = a != b and r[np.ix_(sets[a], sets[b])].any()
    return sets, reach


def brute_hasse(reach: np.ndarray) -> set:
    s = len(reach)
    return {
        (a, b)
        for a in range(s)
        for b in range(s)
        if reach[a, b] and not any(reach[a, c] and reach[c, b] for c in range(s))
    }


def closure_of_edges(edges, s: int) -> np.ndarray:
    adj = np.zeros((s, s), dtype=bool)
    for a, b in edges:
        adj[a, b] = True
    return warshall(adj)


def operator(counts: np.ndarray | sp.spmatrix, n_points, depth: int | None = None,
             keys=None) -> vibrojax.TransferOperator:
    counts = sp.csr_matrix(counts)
    n = counts.shape[0]
    if keys is None:
        boxes = vibrojax.BoxSet.full(UNIT, depth)
    else:
        boxes = vibrojax.BoxSet(UNIT, depth, keys)
    assert len(boxes) == n
    return vibrojax.TransferOperator(boxes, counts, np.broadcast_to(n_points, (n,)).copy())


def check_against_brute(M: MorseGraph, adj: np.ndarray, closure=squaring_closure):
    sets, reach = brute_morse(adj, closure)
    assert len(M.sets) == len(sets)
    for got, want in zip(M.sets, sets, strict=True):
        np.testing.assert_array_equal(got, want)
        assert got.dtype == np.int64
    np.testing.assert_array_equal(M.reach, reach)
    assert set(M.edges) == brute_hasse(reach)
    assert M.edges == sorted(M.edges)
    np.testing.assert_array_equal(M.attracting, np.flatnonzero(~reach.any(axis=1)))
    np.testing.assert_array_equal(M.repelling, np.flatnonzero(~reach.any(axis=0)))
    # the edges generate the order, and none of them is redundant
    s = len(sets)
    np.testing.assert_array_equal(closure_of_edges(M.edges, s), reach)
    for e in M.edges:
        rest = [f for f in M.edges if f != e]
        assert not np.array_equal(closure_of_edges(rest, s), reach)


# ---------------------------------------------------------------------------- the tests


def test_cube_three_morse_sets():
    # box width 1/341 with -1, 0, 1 at box centres: the boxes next to the repelling
    # fixed points +-1 then have no self-loop (their test points move out by 3x)
    grid = vibrojax.BoxGrid([-512.5 / 341], [511.5 / 341])
    boxes = vibrojax.BoxSet.full(grid, 10)
    pts = UniformGrid(8)
    T = vibrojax.transition_matrix(cube, boxes, pts, progress=False)
    M = morse_graph(T)
    centres = boxes.centers()[:, 0]
    assert [a.size for a in M.sets] == [1, 1, 1]
    np.testing.assert_allclose([centres[a[0]] for a in M.sets], [-1.0, 0.0, 1.0], atol=1e-12)
    assert M.edges == [(0, 1), (2, 1)]
    np.testing.assert_array_equal(M.attracting, [1])
    np.testing.assert_array_equal(M.repelling, [0, 2])
    # escape of a single box = fraction of its test points whose cube leaves the box
    w = 1 / 341
    for a, x0 in zip(M.sets, (-1.0, 0.0, 1.0), strict=True):
        u = (2 * np.arange(8) + 1) / 8 - 1
        x = centres[a[0]] + 0.5 * w * u
        stay = np.abs(x**3 - centres[a[0]]) < 0.5 * w
        assert M.escape[M.sets.index(a)] == pytest.approx(1 - stay.mean(), abs=1e-15), x0
    assert M.escape[1] == 0.0 and M.escape[0] == 0.75


def test_cube_symmetric_domain_splits_sets_at_box_edges():
    # [-1.5, 1.5]: 0 is a box edge, so the attractor 0 gives two Morse sets (one each
    # side), and near +-1 the neighbour box also maps partly into itself (outer
    # approximation): every set still lies within 1.5 boxes of -1, 0 or 1
    grid = vibrojax.BoxGrid([-1.5], [1.5])
    boxes = vibrojax.BoxSet.full(grid, 10)
    T = vibrojax.transition_matrix(cube, boxes, QuasiMonteCarlo(16), progress=False)
    M = morse_graph(T)
    w = 3 / 1024
    c = np.array([boxes.centers()[a, 0].mean() for a in M.sets])
    near = np.array([-1.0, 0.0, 1.0])[np.argmin(np.abs(c[:, None] - [-1, 0, 1]), axis=1)]
    assert np.all(np.abs(c - near) < 1.5 * w)
    np.testing.assert_array_equal(M.attracting, np.flatnonzero(near == 0))
    assert np.all(np.isin(near[M.repelling], [-1.0, 1.0]))
    at_zero = np.flatnonzero(near == 0)
    assert at_zero.size == 2  # [-w, 0] and [0, w]
    for a in range(len(M)):  # a set reaches a set at 0 only on its own side
        for b in at_zero:
            assert M.reach[a, b] == (np.sign(c[a]) == np.sign(c[b]) and a != b)
    assert not M.reach[np.ix_(np.flatnonzero(near == -1), np.flatnonzero(near == 1))].any()


def test_hand_built_graph():
    # a = {0} (self-loop) -> t = {1} -> b = {2, 3, 4} (cycle) -> c = {5, 6}, shortcut
    # a -> c; d = {13} isolated self-loop; transient 7 -> 0, 8 -> 9 -> 2, 14 -> 2,
    # 15 -> 13, 3 -> 11 -> 12 (dead end), 10 without edges; 10 test points per box
    C = np.zeros((16, 16), dtype=np.int64)
    for i, j, k in [(0, 0, 5), (0, 1, 3), (0, 5, 1), (1, 2, 10), (2, 3, 9), (3, 4, 8),
                    (3, 11, 1), (4, 2, 9), (4, 6, 1), (5, 6, 10), (6, 5, 10), (7, 0, 4),
                    (8, 9, 10), (9, 2, 10), (11, 12, 10), (13, 13, 10), (14, 2, 7),
                    (15, 13, 2)]:
        C[i, j] = k
    T = operator(C, 10, 4)
    adj = C > 0
    for method in METHODS:
        M = morse_graph(T, method=method)
        check_against_brute(M, adj, warshall)
        assert [a.tolist() for a in M.sets] == [[0], [2, 3, 4], [5, 6], [13]]
        assert M.edges == [(0, 1), (1, 2)]  # no shortcut a -> c in the reduction
        want = np.zeros((4, 4), dtype=bool)
        want[0, 1] = want[0, 2] = want[1, 2] = True
        np.testing.assert_array_equal(M.reach, want)
        np.testing.assert_array_equal(M.attracting, [2, 3])
        np.testing.assert_array_equal(M.repelling, [0, 3])
    # escapes: a keeps 5/10; b is a cycle keeping 0.9, 0.8, 0.9 of the mass of its
    # boxes, lambda = (0.9 * 0.8 * 0.9)^(1/3); c and d are closed
    np.testing.assert_allclose(M.escape, [0.5, 1 - (0.9 * 0.8 * 0.9) ** (1 / 3), 0.0, 0.0],
                               rtol=0, atol=1e-12)


def test_explicit_zero_is_no_edge():
    C = sp.csr_matrix((np.array([3, 0, 4]), (np.array([0, 0, 1]), np.array([0, 1, 1]))),
                      shape=(4, 4))
    assert C.nnz == 3
    M = morse_graph(operator(C, 5, 2))
    assert [a.tolist() for a in M.sets] == [[0], [1]]
    assert M.edges == [] and not M.reach.any()
    np.testing.assert_allclose(M.escape, [0.4, 0.2], atol=1e-15)


@pytest.mark.parametrize("seed", range(8))
def test_random_digraphs_match_brute_force(seed):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(50, 301))
    keys = np.sort(rng.choice(512, n, replace=False))
    deg = rng.poisson(1.2, n)
    src = np.repeat(np.arange(n), deg)
    local = rng.random(src.size) < 0.7
    dst = np.where(local, np.clip(src + rng.integers(-4, 5, src.size), 0, n - 1),
                   rng.integers(0, n, src.size))
    loops = np.flatnonzero(rng.random(n) < 0.15)
    src, dst = np.r_[src, loops], np.r_[dst, loops]
    C = sp.coo_matrix((rng.integers(1, 3, src.size), (src, dst)), shape=(n, n)).tocsr()
    T = operator(C, 40, 9, keys)
    adj = T.counts.toarray() > 0
    results = [morse_graph(T, method=m) for m in METHODS]
    check_against_brute(results[0], adj)
    for M in results[1:]:
        assert M.edges == results[0].edges
        np.testing.assert_array_equal(M.reach, results[0].reach)
    assert len(results[0]) >= 3  # the seeds give a non-trivial order


def test_deep_dag_switches_to_searches(monkeypatch):
    # a forward chain 300 boxes deep: method="auto" gives up the sweep (after 16 rounds
    # here) and runs the searches
    from vibrojax import morse

    calls = []
    bfs = morse._direct_bfs
    monkeypatch.setattr(morse, "AUTO_MIN_ROUNDS", 16)
    monkeypatch.setattr(morse, "_direct_bfs", lambda *a: calls.append(1) or bfs(*a))
    rng = np.random.default_rng(7)
    n = 300
    src = np.repeat(np.arange(n - 2), 2)
    dst = src + np.tile([1, 2], n - 2)
    loops = np.sort(rng.choice(n, 12, replace=False))
    back = rng.choice(n - 5, 4, replace=False)  # a few cycles i -> i+1 -> i+2 -> i
    src, dst = np.r_[src, loops, back + 2], np.r_[dst, loops, back]
    C = sp.coo_matrix((np.ones(src.size, dtype=np.int64), (src, dst)), shape=(n, n)).tocsr()
    T = operator(C, 10, 9, np.arange(n))
    adj = T.counts.toarray() > 0
    results = [morse_graph(T, method=m) for m in METHODS]
    assert len(calls) == 2  # auto and bfs
    check_against_brute(results[0], adj)
    for M in results[1:]:
        assert M.edges == results[0].edges
        np.testing.assert_array_equal(M.reach, results[0].reach)
    # a chain: the order is total, so the Hasse diagram is a path
    s = len(results[0])
    assert results[0].edges == [(a, a + 1) for a in range(s - 1)]


def test_rotation_by_half_period_two_cycles():
    grid = vibrojax.BoxGrid([0.0], [1.0], periodic=[True])
    boxes = vibrojax.BoxSet.full(grid, 5)
    T = vibrojax.transition_matrix(lambda x: x + 0.5, boxes, UniformGrid(3), progress=False)
    M = morse_graph(T)
    assert len(M) == 16
    for i, a in enumerate(M.sets):
        assert a.tolist() == [i, i + 16]
    assert M.edges == [] and not M.reach.any()
    np.testing.assert_array_equal(M.attracting, np.arange(16))
    np.testing.assert_array_equal(M.repelling, np.arange(16))
    np.testing.assert_array_equal(M.escape, 0.0)


def test_escape_of_a_large_leaky_cycle():
    # 400 boxes (above the dense limit): a cycle i -> i+1 keeping c_i = C / 1000;
    # a periodic matrix with Perron root (prod c_i)^(1/400)
    rng = np.random.default_rng(3)
    n = 400
    c = rng.integers(800, 1001, n)
    i = np.arange(n)
    C = sp.csr_matrix((c, (i, (i + 1) % n)), shape=(512, 512))
    M = morse_graph(operator(C, 1000, 9))
    assert len(M) == 1 and M.sets[0].size == n
    assert M.escape[0] == pytest.approx(1 - np.exp(np.mean(np.log(c / 1000))), abs=1e-12)
    # with chords i -> i+7: against a dense eigensolve
    chords = rng.integers(1, 100, n)
    C2 = C + sp.csr_matrix((chords, (i, (i + 7) % n)), shape=(512, 512))
    Q = (C2.toarray()[:n, :n] / 1100.0)
    lam = np.linalg.eigvals(Q).real.max()
    M2 = morse_graph(operator(C2, 1100, 9))
    assert M2.escape[0] == pytest.approx(1 - lam, abs=1e-12)


def test_tent_map_escape_is_one_third():
    # open tent map of slope 3 on [0, 1]: mass 2/3 stays per step (escape rate log 3/2);
    # with 6 evenly spaced test points per dyadic box the Ulam matrix is exact and has
    # the uniform left eigenvector with eigenvalue 2/3; the saddle's Morse set is large
    boxes = vibrojax.BoxSet.full(UNIT, 12)
    T = vibrojax.transition_matrix(tent, boxes, UniformGrid(6), progress=False)
    M = morse_graph(T)
    assert len(M) == 1 and M.sets[0].size > 256
    assert M.escape[0] == pytest.approx(1 / 3, abs=1e-12)
    np.testing.assert_array_equal(M.attracting, [0])


def test_product_map_order():
    # (x, y) -> (x^3, y^3) with -1, 0, 1 at box centres (64 x 64 boxes of width 1/21):
    # nine single-box sets, (a1, a2) reaches (b1, b2) iff each coordinate stays or goes
    # from +-1 to 0
    grid = vibrojax.BoxGrid([-32.5 / 21] * 2, [31.5 / 21] * 2)
    boxes = vibrojax.BoxSet.full(grid, 12)
    T = vibrojax.transition_matrix(cube, boxes, UniformGrid(4), progress=False)
    M = morse_graph(T)
    assert len(M) == 9 and all(a.size == 1 for a in M.sets)
    pos = np.rint(np.array([boxes.centers()[a[0]] for a in M.sets])).astype(int)
    assert sorted(map(tuple, pos)) == [(i, j) for i in (-1, 0, 1) for j in (-1, 0, 1)]

    def leq(p, q):  # p reaches q or p == q
        return all(pi == qi or (pi != 0 and qi == 0) for pi, qi in zip(p, q, strict=True))

    want = np.array([[a != b and leq(pos[a], pos[b]) for b in range(9)] for a in range(9)])
    np.testing.assert_array_equal(M.reach, want)
    assert len(M.edges) == 12
    assert set(M.edges) == brute_hasse(want)
    assert [tuple(pos[a]) for a in M.attracting] == [(0, 0)]
    assert sorted(tuple(pos[a]) for a in M.repelling) == [(-1, -1), (-1, 1), (1, -1), (1, 1)]
    np.testing.assert_array_equal(M.layers()[np.abs(pos).sum(axis=1) == 2], 0)
    np.testing.assert_array_equal(M.layers()[np.abs(pos).sum(axis=1) == 0], 2)
    ax = M.plot_sets(dims=(1, 0))
    assert len(ax.collections) == 1
    assert len(ax.collections[0].get_paths()) == 9


def test_plots_and_summary():
    import matplotlib.pyplot as plt

    grid = vibrojax.BoxGrid([-512.5 / 341], [511.5 / 341])
    T = vibrojax.transition_matrix(cube, vibrojax.BoxSet.full(grid, 10), UniformGrid(8),
                                   progress=False)
    M = morse_graph(T)
    _, ax = plt.subplots()
    assert M.plot(ax=ax) is ax
    labels = [t for t in ax.texts if t.get_text()]  # the edges are empty annotations
    assert [t.get_text() for t in labels] == ["0: 1", "1: 1", "2: 1"]
    assert [t.get_position()[1] for t in labels] == [0, -1, 0]  # the attractor one layer down
    assert len(ax.texts) - len(labels) == len(M.edges)
    assert M.plot_sets() is not None
    d = json.loads(json.dumps(M.to_dict()))
    assert d["n_sets"] == 3 and d["sizes"] == [1, 1, 1]
    assert d["edges"] == [[0, 1], [2, 1]] and d["attracting"] == [1]
    assert d["escape"] == [0.75, 0.0, 0.75]
    assert M.set_boxes(1).keys.tolist() == [int(T.boxes.keys[M.sets[1][0]])]
    with pytest.raises(ValueError, match="dims"):
        M.plot_sets(dims=(1,))
    plt.close("all")


def test_bad_input_and_empty():
    with pytest.raises(ValueError, match="TransferOperator"):
        morse_graph(sp.csr_matrix((4, 4)))
    T = operator(sp.csr_matrix((4, 4), dtype=np.int64), 3, 2)
    with pytest.raises(ValueError, match="method"):
        morse_graph(T, method="dfs")
    M = morse_graph(T)  # no edges at all: no Morse set
    assert len(M) == 0 and M.edges == [] and M.reach.shape == (0, 0)
    assert json.dumps(M.to_dict())
    E = vibrojax.TransferOperator(vibrojax.BoxSet(UNIT, 3, []), sp.csr_matrix((0, 0)),
                                  np.zeros(0, dtype=np.int64))
    assert len(morse_graph(E)) == 0


# ------------------------------------------- escape with uneven test points, hand-checked


def dense_escapes(C, k, sets) -> np.ndarray:
    """Reference for MorseGraph.escape: 1 - spectral radius (max |eigenvalue|, numpy's
    dense eigvals) of Q_aa = C_aa / k_a, each row divided by its own box's test points
    (so mass that leaves the collection counts as escaped)."""
    C = C.toarray() if sp.issparse(C) else np.asarray(C)
    k = np.asarray(k, dtype=np.float64)
    return np.array([1.0 - np.abs(np.linalg.eigvals(C[np.ix_(a, a)] / k[a][:, None])).max()
                     for a in sets])


def uneven_operator():
    """16 boxes, test points per box from 4 to 20, mass leaving the collection:

    - A = {0, 1}: 0 -> 1 keeps 4/10, 1 -> 0 keeps 4/20 (the same inner count 4, different
      ratios); lambda^2 = 0.4 * 0.2, escape 1 - sqrt(0.08); 1 also feeds transient 2 -> 3;
    - B = {3, 4}: ratios 2/8 = 1/4 = 0.25 on both rows (equal ratios, unequal counts):
      lambda = 0.25 exactly, escape 0.75; both rows feed C;
    - C = {5}: self-loop 3 of 7 test points, 2 more to transient 6, 2 leave the
      collection: escape 4/7 (not 2/5, the loss within the kept mass only);
    - D = {7, 8, 9}: 7 -> 8 (6/10), 8 -> 9 (6/12), 9 -> 7 (3/9), chord 8 -> 7 (4/12);
      det(lambda I - Q) = lambda^3 - q78 q87 lambda - q78 q89 q97 = lambda^3 - 0.2 lambda -
      0.1 (the two cycles' products), escape 1 - its largest real root; 9 feeds dead end 10.
    """
    k = np.array([10, 20, 5, 8, 4, 7, 3, 10, 12, 9, 6, 1, 1, 1, 1, 1])
    C = np.zeros((16, 16), dtype=np.int64)
    for i, j, c in [(0, 1, 4), (1, 0, 4), (1, 2, 6), (2, 3, 5), (3, 4, 2), (3, 5, 6),
                    (4, 3, 1), (4, 5, 3), (5, 5, 3), (5, 6, 2), (7, 8, 6), (8, 9, 6),
                    (9, 7, 3), (8, 7, 4), (9, 10, 5)]:
        C[i, j] = c
    return C, k


def test_escape_of_hand_built_sets_with_uneven_test_points():
    # 16 boxes, four sets of 1-3 boxes: each escape by hand (see uneven_operator), and all
    # against the dense eigensolve; every path of _escapes is met (a single box, equal row
    # ratios with unequal counts, equal counts with unequal ratios, a chord)
    C, k = uneven_operator()
    T = operator(C, k, 4)
    lam_d = np.roots([1.0, 0.0, -0.2, -0.1]).real.max()
    want = [1 - math.sqrt(0.4 * 0.2), 0.75, 4 / 7, 1 - lam_d]
    for method in METHODS:
        M = morse_graph(T, method=method)
        assert [a.tolist() for a in M.sets] == [[0, 1], [3, 4], [5], [7, 8, 9]]
        assert M.edges == [(0, 1), (1, 2)] and M.reach[0, 2]
        np.testing.assert_allclose(M.escape, want, rtol=0, atol=1e-13)
        np.testing.assert_allclose(M.escape, dense_escapes(C, k, M.sets), rtol=0, atol=1e-13)
    assert abs(lam_d - 0.6044) < 1e-3  # the cubic's root, as a sanity check of the hand value
    # what the user reads: to_dict's escapes are the same numbers, in the sets' order
    np.testing.assert_allclose(M.to_dict()["escape"], want, atol=1e-13)
    assert M.to_dict()["sizes"] == [2, 2, 1, 3]


@pytest.mark.parametrize("seed", range(3))
def test_escape_of_random_digraphs_with_uneven_test_points(seed):
    # random box graphs (50-300 boxes, sets of 1 to ~dozens of boxes) whose boxes have
    # 0-4 test points more than they keep, against the dense eigensolve of each brute-force
    # set; three seeds give ~40 sets with every path of _escapes (well under a second)
    rng = np.random.default_rng(100 + seed)
    n = int(rng.integers(50, 301))
    deg = rng.poisson(1.3, n)
    src = np.repeat(np.arange(n), deg)
    dst = np.clip(src + rng.integers(-3, 4, src.size), 0, n - 1)
    loops = np.flatnonzero(rng.random(n) < 0.2)
    src, dst = np.r_[src, loops], np.r_[dst, loops]
    C = sp.coo_matrix((rng.integers(1, 6, src.size), (src, dst)), shape=(n, n)).tocsr()
    C.sum_duplicates()
    kept = np.asarray(C.sum(axis=1)).ravel()
    k = np.maximum(kept + rng.integers(0, 5, n), 1)
    T = operator(C, k, 9, np.arange(n))
    M = morse_graph(T)
    sets, _ = brute_morse(C.toarray() > 0)
    assert [a.tolist() for a in M.sets] == [a.tolist() for a in sets]
    assert sum(a.size > 1 for a in sets) >= 3 and sum(a.size == 1 for a in sets) >= 3
    np.testing.assert_allclose(M.escape, dense_escapes(C, k, sets), rtol=0, atol=1e-12)


def perron_by_bisection(Q: sp.spmatrix, steps: int = 60) -> float:
    """Perron root of an irreducible non-negative Q by bisection on the M-matrix test:
    lambda > rho(Q) iff the solution of (lambda I - Q) x = 1 is positive (then
    max (Q x)_i / x_i < lambda; below rho no positive solution exists). Starts from the
    row-sum bracket; one sparse solve per step (a method unlike Noda's shifted iteration,
    and no dense eigensolve, which a loaded machine's threaded BLAS makes slow at 300)."""
    Q = sp.csc_matrix(Q)
    rows = np.asarray(Q.sum(axis=1)).ravel()
    lo, hi = float(rows.min()), float(rows.max())
    eye = sp.identity(Q.shape[0], format="csc")
    for _ in range(steps):
        mid = 0.5 * (lo + hi)
        x = spla.spsolve(mid * eye - Q, np.ones(Q.shape[0]))
        lo, hi = (lo, mid) if np.all(x > 0) else (mid, hi)
    return 0.5 * (lo + hi)


def test_escape_of_a_large_set_with_uneven_test_points():
    # 300 boxes (above DENSE_MAX: Noda's iteration) on a cycle with chords, each box with
    # its own number of test points (some leave the collection), against the Perron root by
    # bisection (60 sparse solves of 300 unknowns: ~0.1 s)
    rng = np.random.default_rng(11)
    n = 300
    i = np.arange(n)
    C = sp.csr_matrix((np.r_[rng.integers(50, 100, n), rng.integers(1, 40, n)],
                       (np.r_[i, i], np.r_[(i + 1) % n, (i + 7) % n])), shape=(n, n))
    k = np.asarray(C.sum(axis=1)).ravel() + rng.integers(0, 60, n)
    M = morse_graph(operator(C, k, 9, np.arange(n)))
    assert len(M) == 1 and M.sets[0].size == n
    lam = perron_by_bisection(sp.diags(1.0 / k) @ C)
    assert M.escape[0] == pytest.approx(1 - lam, abs=1e-12)
    assert 0.05 < M.escape[0] < 0.5  # the mass leaving the collection does count


def test_unconverged_escape_is_nan_and_none_in_the_summary(monkeypatch):
    # one Noda iteration cannot close the bracket on the 300-box set: the escape is NaN
    # (with a warning) and to_dict reports it as None, the other sets' escapes unchanged
    from vibrojax import morse

    monkeypatch.setattr(morse, "NODA_ITERATIONS", 1)
    rng = np.random.default_rng(11)
    n = 300
    i = np.arange(n)
    C = sp.lil_matrix((512, 512), dtype=np.int64)
    C[i, (i + 1) % n] = rng.integers(50, 100, n)
    C[i, (i + 7) % n] = rng.integers(1, 40, n)
    C[400, 400] = 3  # a second set: a single box keeping 3 of its 4 test points
    k = np.full(512, 4)
    k[:n] = np.asarray(C.sum(axis=1)).ravel()[:n] + 10
    with pytest.warns(RuntimeWarning, match="did not converge"):
        M = morse_graph(operator(C.tocsr(), k, 9))
    assert np.isnan(M.escape[0]) and M.escape[1] == 0.25
    assert json.loads(json.dumps(M.to_dict()))["escape"] == [None, 0.25]


# ---------------------------------------------------- the MorseGraph's methods, by hand


def diamond_operator():
    """8 boxes of [0, 1): A = {0} -> B = {1, 2} -> (transient 3) -> C = {4} <- D =
    {5, 6, 7}. Hasse edges A -> B, B -> C, D -> C; layers A 0, B 1, D 0, C 2 (its
    longest path from a source, through B, not the shorter one from D)."""
    C = np.zeros((8, 8), dtype=np.int64)
    for i, j in [(0, 0), (0, 1), (1, 2), (2, 1), (2, 3), (3, 4), (4, 4), (5, 6), (6, 7),
                 (7, 5), (5, 4)]:
        C[i, j] = 1
    return operator(C, 4, 3)


def test_sizes_layers_boxes_and_colours_of_a_hand_built_graph():
    M = morse_graph(diamond_operator())
    assert len(M) == 4 and [a.tolist() for a in M.sets] == [[0], [1, 2], [4], [5, 6, 7]]
    assert M.edges == [(0, 1), (1, 2), (3, 2)]
    np.testing.assert_array_equal(M.sizes, [1, 2, 1, 3])
    np.testing.assert_array_equal(M.layers(), [0, 1, 2, 0])
    np.testing.assert_array_equal(M.attracting, [2])
    np.testing.assert_array_equal(M.repelling, [0, 3])
    assert repr(M) == "MorseGraph(4 sets over 8 boxes, 3 edges, attracting=[2])"
    for a, keys in enumerate([[0], [1, 2], [4], [5, 6, 7]]):  # full grid: key = index
        assert M.set_boxes(a).keys.tolist() == keys and M.set_boxes(a).depth == 3
    for bad in (-1, 4):
        with pytest.raises(ValueError, match="out of range"):
            M.set_boxes(bad)
    # colours: tab10's a-th colour, the non-attracting sets' paled towards white
    tab = np.array([matplotlib.colormaps["tab10"](a) for a in range(4)])
    want = tab.copy()
    want[[0, 1, 3], :3] = 0.6 + 0.4 * tab[[0, 1, 3], :3]
    np.testing.assert_allclose(M.colors(), want, atol=1e-15)


def test_plot_and_plot_sets_of_a_hand_built_graph():
    import matplotlib.pyplot as plt

    M = morse_graph(diamond_operator())
    _, ax = plt.subplots()
    M.plot(ax=ax)
    # layer 0 holds A and D side by side, B one layer down, C two
    labels = {t.get_text(): t.get_position() for t in ax.texts if t.get_text()}
    assert labels == {"0: 1": (-0.5, 0), "1: 2": (0, -1), "2: 1": (0, -2), "3: 3": (0.5, 0)}
    arrows = sorted((tuple(t.xyann), tuple(t.xy)) for t in ax.texts if not t.get_text())
    assert arrows == sorted([((-0.5, 0), (0, -1)), ((0, -1), (0, -2)), ((0.5, 0), (0, -2))])
    assert ax.get_title() == "Morse graph: 4 sets, 3 edges"
    # 1-D plot_sets: set a's boxes as [lo, lo + 1/8] x [a - 0.4, a + 0.4], the attracting
    # set drawn last, each in its node's colour
    _, ax = plt.subplots()
    M.plot_sets(ax=ax)
    (pc,) = ax.collections
    rects = [(p.vertices[:4].min(axis=0), p.vertices[:4].max(axis=0)) for p in pc.get_paths()]
    order = [(0, 0), (1, 1), (1, 2), (3, 5), (3, 6), (3, 7), (2, 4)]  # (set, box)
    assert len(rects) == len(order)
    for (lo, hi), (a, box) in zip(rects, order, strict=True):
        np.testing.assert_allclose(lo, [box / 8, a - 0.4], atol=1e-12)
        np.testing.assert_allclose(hi, [(box + 1) / 8, a + 0.4], atol=1e-12)
    np.testing.assert_allclose(pc.get_facecolors(), M.colors()[[a for a, _ in order]],
                               atol=1e-12)
    plt.close("all")


def sine_drift(m):
    """x + 0.3 sin(2 pi m x) / (2 pi m) on the circle: 2m fixed points j / (2m), stable
    (f' = 0.7) at odd j, unstable (f' = 1.3) at even j."""
    return lambda x: x + 0.3 * jnp.sin(2 * jnp.pi * m * x) / (2 * jnp.pi * m)


@pytest.mark.slow
def test_timing_large_graphs():
    # run with: pytest -q tests/test_morse.py --runslow -k timing -s
    import time

    import matplotlib.pyplot as plt

    def best(T, method):
        times = []
        for _ in range(3):
            t0 = time.perf_counter()
            M = morse_graph(T, method=method)
            times.append(time.perf_counter() - t0)
        return M, min(times)

    m = 100
    grid = vibrojax.BoxGrid([0.0], [1.0], periodic=[True])
    boxes = vibrojax.BoxSet.full(grid, 20)
    T = vibrojax.transition_matrix(sine_drift(m), boxes, UniformGrid(4), progress=False)
    print(f"\n1-D sine drift m={m}: {len(T)} boxes, {T.counts.nnz} transitions")
    res = {}
    for method in METHODS:
        res[method], dt = best(T, method)
        print(f"  method={method:5s} {len(res[method])} sets, {len(res[method].edges)} edges, "
              f"best of 3: {dt:.3f} s")
        assert dt < 5.0
    M = res["auto"]
    for other in ("sweep", "bfs"):
        assert res[other].edges == M.edges
    # every set sits within 5 boxes of a fixed point j / 2m (a box at distance e from a
    # fixed point of multiplier q maps partly into itself while |q - 1| e < w: e < 3.3 w
    # for q = 1.3); attracting ones at stable, repelling ones at unstable fixed points,
    # and every stable one has an attracting set. Sampling artefact: where the unstable
    # fixed point is near a box centre, all 4 test points stay in its box (1.3 * 3/8 w
    # < w / 2), and the box graph has an attracting single box there
    w = 1 / len(boxes)
    c = np.array([boxes.centers()[a, 0].mean() for a in M.sets])
    j = np.rint(c * 2 * m).astype(int)
    assert np.all(np.abs(c - j / (2 * m)) < 5 * w)
    assert np.all(j[M.repelling] % 2 == 0)
    stable = j[M.attracting] % 2 == 1
    assert set((j[M.attracting[stable]] % (2 * m)).tolist()) == set(range(1, 2 * m, 2))
    for a in M.attracting[~stable]:
        (i,) = M.sets[a]
        assert T.counts[i, i] == T.n_points[i] and T.counts[i].nnz == 1
        assert np.abs(c[a] - j[a] / (2 * m)) < 0.5 * w * (1 - 1.3 * 3 / 8) / (1.3 - 1) + 1e-12
    print(f"  {len(M.attracting)} attracting sets, {np.sum(~stable)} of them sampling "
          f"artefacts at unstable fixed points")

    # a deep DAG with few sets: a random forward chain of 1e6 boxes
    rng = np.random.default_rng(0)
    n = 10**6
    src = np.repeat(np.arange(n), 3)
    dst = src + rng.integers(1, 8, src.size)
    keep = dst < n
    cyc = rng.choice(n - 10, 300, replace=False)
    src, dst = np.r_[src[keep], cyc + 3], np.r_[dst[keep], cyc]
    C = sp.csr_matrix((np.ones(src.size, dtype=np.int64), (src, dst)), shape=(n, n))
    Tc = vibrojax.TransferOperator(vibrojax.BoxSet(UNIT, 20, np.arange(n)), C,
                                   np.full(n, 100))
    Mc, dt = best(Tc, "auto")
    print(f"forward chain: {n} boxes, {len(Mc)} sets, auto best of 3: {dt:.3f} s")
    assert Mc.edges == [(a, a + 1) for a in range(len(Mc) - 1)]  # a total order
    assert dt < 5.0

    # plot_sets on one Morse set of 131072 boxes (product of two logistic maps)
    grid2 = vibrojax.BoxGrid([0.0, 0.0], [1.0, 1.0])
    boxes2 = vibrojax.BoxSet.full(grid2, 17)
    T2 = vibrojax.transition_matrix(logistic, boxes2, UniformGrid(4), progress=False)
    M2 = morse_graph(T2)
    # one closed set (every box keeps its mass in the unit square)
    assert len(M2) == 1 and M2.sets[0].size > len(boxes2) // 2 and M2.escape[0] == 0.0
    fig, ax = plt.subplots()
    t0 = time.perf_counter()
    M2.plot_sets(ax=ax)
    fig.canvas.draw()
    dt = time.perf_counter() - t0
    print(f"plot_sets + draw, a set of {M2.sets[0].size} boxes: {dt:.3f} s")
    plt.close(fig)
    assert dt < 10.0
