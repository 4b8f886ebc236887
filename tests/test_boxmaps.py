"""Box maps as a choice: sampled, adaptive and outer; attractors found by default.

Independent references: orbits of the maps iterated with numpy (vibrojax.maps.orbit_points),
dense point samples of boxes, finite-difference Jacobians, hand-built box graphs.
"""

import numpy as np
import pytest
import scipy.sparse as sp
from helpers import UNIT, henon_np, logistic

import vibrojax as vj
from vibrojax import maps
from vibrojax.boxes import (
    Adaptive,
    BoxGrid,
    BoxSet,
    MonteCarlo,
    Outer,
    QuasiMonteCarlo,
    strategy_from_dict,
)
from vibrojax.setoriented import OuterBoxMap, box_map, map_test_points
from vibrojax.transfer import FEED_LIMIT, TransferOperator

HENON_M = [[2.8, 0.0], [0.0, 0.0]]  # |d2 f_i / dx_j^2|: only d2 f_0 / dx^2 = -2a


@pytest.fixture(scope="module")
def henon_orbit():
    return maps.orbit_points("henon")


@pytest.fixture(scope="module")
def leslie_orbit():
    return maps.orbit_points("leslie")


def _rect_bounds(bm: OuterBoxMap, boxes: BoxSet):
    """The coordinate bounds of the hit cells of each box's image rectangle."""
    first, ext, _ = bm.rects(boxes)
    w = boxes.grid.width(boxes.depth)
    return boxes.grid.lower + first * w, boxes.grid.lower + (first + ext) * w, ext


@pytest.mark.parametrize(
    "mode", [Outer(curvature=HENON_M), Outer(k=3, curvature=HENON_M), Outer("interval")]
)
def test_rigorous_bounds_enclose_dense_samples(mode):
    # the hit cells of each rectangle must contain the images of 2000 points of the box
    grid = maps.henon_grid()
    rng = np.random.default_rng(3)
    for depth in (6, 10, 16):
        boxes = BoxSet(grid, depth, rng.choice(1 << depth, min(64, 1 << depth), replace=False))
        lo, hi, ext = _rect_bounds(box_map(maps.henon, grid, mode), boxes)
        c, r = boxes.centers(), boxes.radius
        x = c[:, None, :] + r * rng.uniform(-1, 1, (len(boxes), 2000, 2))
        y = henon_np(x)
        inside_domain = np.all((y >= grid.lower) & (y < grid.upper), axis=-1)
        ok = np.all((y >= lo[:, None]) & (y <= hi[:, None]), axis=-1)
        assert np.all(ok | ~inside_domain), depth
        assert np.all(ext[np.any(inside_domain, axis=1)] > 0)


def test_padded_corners_pad_by_one_box():
    # a translation: the corner images span exactly the shifted box, the padding adds one
    # box width on each side, so 3 x 3 cells are hit (the shift is a whole box + a half)
    grid = BoxGrid([0.0, 0.0], [1.0, 1.0])
    depth = 8
    w = grid.width(depth)

    def shift(z):
        return z + 1.5 * w

    boxes = BoxSet(grid, depth, [grid.key(np.array([[0.3, 0.3]]), depth)[0]])
    first, ext, out = box_map(shift, grid, Outer()).rects(boxes)
    j = grid.unravel(boxes.keys, depth)[0]
    np.testing.assert_array_equal(ext[0], [4, 4])  # [j+0.5, j+2.5] +- 1 -> cells j .. j+3
    np.testing.assert_array_equal(first[0], j)
    assert not out[0]
    lo, hi, _ = _rect_bounds(box_map(shift, grid, Outer(pad=0.0)), boxes)
    assert np.all(lo <= boxes.centers()[0] - w / 2 + 1.5 * w)
    assert np.all(hi >= boxes.centers()[0] + w / 2 + 1.5 * w)


@pytest.mark.parametrize("mode", [Outer(curvature=HENON_M), Outer(), Outer("interval")])
def test_outer_covering_of_henon_keeps_every_orbit_point(mode, henon_orbit):
    boxes = None
    sampled = {}
    for depth in (14, 16, 18, 20):
        boxes = vj.relative_attractor(maps.henon, maps.henon_grid(), depth, mode, start=boxes,
                                      progress=False)
        assert boxes.contains(henon_orbit).all(), depth
        if mode.curvature is not None:
            s = vj.relative_attractor(maps.henon, maps.henon_grid(), depth, QuasiMonteCarlo(16),
                                      progress=False)
            sampled[depth] = int((~s.contains(henon_orbit)).sum())
    # the sampled covering of the same depth does lose points (why the outer mode exists)
    if sampled:
        assert sampled[20] > 0


@pytest.mark.parametrize("mode", [Outer(), Outer("interval")])
def test_outer_covering_of_leslie_keeps_every_orbit_point(mode, leslie_orbit):
    boxes = None
    for depth in (14, 16, 18):
        boxes = vj.relative_attractor(maps.leslie, maps.leslie_grid(), depth, mode,
                                      start=boxes, progress=False)
        assert boxes.contains(leslie_orbit).all(), depth


@pytest.mark.slow
@pytest.mark.parametrize("name", ["henon", "leslie"])
def test_outer_coverings_keep_every_orbit_point_to_depth_26(name):
    f, grid = (maps.henon, maps.henon_grid()) if name == "henon" else (
        maps.leslie, maps.leslie_grid())
    orbit = maps.orbit_points(name)
    for mode in (Outer(), Outer("interval")):
        boxes = None
        for depth in (20, 22, 24, 26):
            boxes = vj.relative_attractor(f, grid, depth, mode, start=boxes, progress=False)
            assert boxes.contains(orbit).all(), (mode, depth)


def test_logistic_outer_covering_is_the_whole_interval():
    # r = 4: the relative attractor of [0, 1] is [0, 1]; |f''| = 8
    for mode in (Outer(curvature=8.0), Outer("interval")):
        boxes = None
        for depth in (4, 8, 12, 16, 18):
            boxes = vj.relative_attractor(logistic, UNIT, depth, mode, start=boxes,
                                          progress=False)
            assert len(boxes) == 2**depth, (mode, depth)
    thin = vj.relative_attractor(logistic, UNIT, 18, MonteCarlo(4), progress=False)
    assert len(thin) < 2**18  # the sampled covering thins (boxes near the fold are missed)


def test_outer_box_graph_edges_are_the_cells_met():
    grid = maps.henon_grid()
    boxes = vj.relative_attractor(maps.henon, grid, 10, Outer(), progress=False)
    T = vj.transition_matrix(maps.henon, boxes, Outer(), progress=False)
    lo, hi, ext = _rect_bounds(box_map(maps.henon, grid, Outer()), boxes)
    c = boxes.centers()
    for i in range(0, len(boxes), 7):  # brute force: every box whose centre is in the rect
        inside = np.all((c > lo[i]) & (c < hi[i]), axis=1)
        np.testing.assert_array_equal(np.sort(T.counts[i].indices), np.flatnonzero(inside))
    assert set(np.unique(T.counts.data)) == {1}
    np.testing.assert_array_equal(T.n_points >= np.prod(ext, axis=1), True)
    assert len(vj.attractors(T)) == 1


def test_adaptive_grid_follows_the_jacobian():
    import jax
    import jax.numpy as jnp

    grid = maps.henon_grid()
    depth = 12
    boxes = BoxSet(grid, depth, np.arange(0, 1 << depth, 37))
    pts = Adaptive(64)
    dt = vj.boxes.device_key_dtype()
    args = (jnp.asarray(grid.shifts(depth), dt), jnp.asarray(grid.cells(depth), dt),
            jnp.asarray(grid.width(depth)), jnp.asarray(depth, dt))
    x, used = jax.jit(lambda k: map_test_points(maps.henon, grid, pts, k, *args))(
        jnp.asarray(boxes.keys, dt))
    x, used = np.asarray(x), np.asarray(used)
    w = grid.width(depth)
    c = boxes.centers()
    # the formula with a central-difference Jacobian (independent of jax.jvp)
    h = 1e-6
    J = np.zeros((len(c), 2, 2))
    for j in range(2):
        e = np.zeros(2)
        e[j] = h
        J[:, :, j] = (henon_np(c + e) - henon_np(c - e)) / (2 * h)
    stretch = 3.0 * np.max(np.abs(J) * w[None, None, :] / w[None, :, None], axis=1)
    m = np.clip(1 + np.ceil(stretch - 1e-9), 2, 64)
    shrink = np.minimum(1, (64 / m.prod(1)) ** 0.5)
    m = np.maximum(np.floor(m * shrink[:, None] + 1e-9), 2)
    np.testing.assert_array_equal(used.sum(1), m.prod(1))
    # the used points are the lattice linspace(-1, 1, m_j) of each box, corners included
    for b in range(0, len(boxes), 11):
        u = (x[b, used[b]] - c[b]) / (w / 2)
        for j in range(2):
            np.testing.assert_allclose(np.unique(u[:, j].round(12)),
                                       np.linspace(-1, 1, int(m[b, j])), atol=1e-9)
    # unused slots are not test points: the transition matrix counts only the lattice
    T = vj.transition_matrix(maps.henon, boxes, pts, progress=False)
    np.testing.assert_array_equal(T.n_points, m.prod(1))


def test_box_map_modes_validate_and_round_trip(tmp_path):
    for mode in (Adaptive(32, min_per_dim=3, density=2.0), Outer(), Outer(k=3, curvature=2.0),
                 Outer("interval")):
        assert strategy_from_dict(mode.to_dict()) == mode
    with pytest.raises(ValueError, match="bound"):
        Outer("hull")
    with pytest.raises(ValueError, match="curvature"):
        Outer("interval", curvature=1.0)
    with pytest.raises(ValueError, match="pad"):
        Outer(pad=-1.0)
    with pytest.raises(ValueError, match="density"):
        Adaptive(density=0.0)
    with pytest.raises(ValueError, match="exceeds max_points"):
        Adaptive(8, min_per_dim=3).count(2)

    batched = vj.Map(lambda z: z, batched=True)
    with pytest.raises(ValueError, match="point map"):
        box_map(batched, maps.henon_grid(), Outer("interval"))
    # a checkpointed outer covering resumes to the same result
    grid = maps.henon_grid()
    full = vj.relative_attractor(maps.henon, grid, 12, Outer(), progress=False)
    vj.io.checkpointed_attractor(tmp_path / "c", maps.henon, grid, 8, Outer(), progress=False)
    again = vj.io.checkpointed_attractor(tmp_path / "c", maps.henon, grid, 12, Outer(),
                                         progress=False)
    assert again == full
    with pytest.raises(ValueError, match="test points"):
        vj.io.checkpointed_attractor(tmp_path / "c", maps.henon, grid, 12, 16, progress=False)


# ------------------------------------------------------------------ attractors by default


def test_default_attractors_henon_and_leslie(henon_orbit, leslie_orbit):
    for name, f, grid, orbit, count in (
        ("henon", maps.henon, maps.henon_grid(), henon_orbit, 1),
        ("leslie", maps.leslie, maps.leslie_grid(), leslie_orbit, 2),
    ):
        boxes = None
        for depth in (14, 16, 18):
            boxes = vj.relative_attractor(f, grid, depth, 64, start=boxes, progress=False)
            T = vj.transition_matrix(f, boxes, 64, progress=False)
            atts = vj.attractors(T)
            assert len(atts) == count, (name, depth)
            share = [boxes.select(a).contains(orbit).mean() for a in atts]
            # the attractors hold the orbits (a few points fall in boxes the covering lost)
            assert sum(share) > 0.99, (name, depth, share)
            assert min(share) > 0.01, (name, depth, share)


@pytest.mark.slow
def test_default_attractors_henon_and_leslie_to_depth_24(henon_orbit, leslie_orbit):
    for f, grid, orbit, count in ((maps.henon, maps.henon_grid(), henon_orbit, 1),
                                  (maps.leslie, maps.leslie_grid(), leslie_orbit, 2)):
        boxes = None
        for depth in (20, 22, 24):
            boxes = vj.relative_attractor(f, grid, depth, 64, start=boxes, progress=False)
            atts = vj.attractors(vj.transition_matrix(f, boxes, 64, progress=False))
            assert len(atts) == count, depth
            assert sum(boxes.select(a).contains(orbit).mean() for a in atts) > 0.99


def _operator(counts: np.ndarray, n_points: np.ndarray) -> TransferOperator:
    n = counts.shape[0]
    depth = int(np.ceil(np.log2(n)))
    boxes = BoxSet(UNIT, depth, np.arange(n))
    return TransferOperator(boxes, sp.csr_matrix(counts), n_points)


def test_leak_and_feed_rules_on_hand_built_graphs():
    k = 1000
    # boxes 0-1: a 2-cycle losing 0.3 % per step (0.1 % to box 4, 0.2 % outside);
    # boxes 2-3: a 2-cycle losing 1 % per step, all of it to box 0 (a slow transient);
    # box 4: a single box mapping into itself (an artefact catching some leak);
    # box 5: a 2-cycle with box 6 that loses 20 % per step (too leaky)
    C = np.zeros((7, 7), int)
    C[0, 1] = C[1, 0] = k - 3
    C[0, 4] = C[1, 4] = 1
    C[2, 3] = C[3, 2] = k - 10
    C[2, 0] = C[3, 0] = 10
    C[4, 4] = k
    C[5, 6] = C[6, 5] = 800
    T = _operator(C, np.full(7, k))
    atts = vj.attractors(T)
    # 0-1 passes a third of its loss to the artefact box 4 (< FEED_LIMIT): an attractor;
    # 2-3 passes all of its loss on: a transient set
    assert [a.tolist() for a in atts] == [[0, 1], [4]]
    assert FEED_LIMIT == 0.5
    # two thirds of the loss into box 4: the 2-cycle feeds it, and only box 4 is left
    C2 = C.copy()
    C2[0, 4] = C2[1, 4] = 2
    assert [a.tolist() for a in vj.attractors(_operator(C2, np.full(7, k)))] == [[4]]
    # exactly closed classes only
    assert [a.tolist() for a in vj.attractors(T, 0.0)] == [[4]]
    # a threshold above the 5-6 leak accepts it
    assert [a.tolist() for a in vj.attractors(T, 0.25)] == [[0, 1], [4], [5, 6]]
    # touching classes merged on request (boxes 4, 5, 6 are neighbours on the line)
    merged = vj.attractors(T, 0.25, merge_touching=True)
    assert [a.tolist() for a in merged] == [[0, 1], [4, 5, 6]]


# ------------------------------------------------------------------ Morse graphs vs CMGDB

# Reference data from CMGDB 1.5.2 (pip install cmgdb), independent C++ code, at depth 20
# (subdiv_min = subdiv_max = 20, same domains): Morse set sizes and the number of
# attracting (minimal) sets. Padded corners: CMGDB.Model(20, 20, lo, hi, F) with
# model.set_batch_map(lambda R: CMGDB.BoxMapBatch(f, R, padding=True)) and
# CMGDB.ComputeMorseGraph(model); interval: CMGDB.MorseGraphIntvalMap(20, 20, lo, hi,
# [19.6, 23.68], file), its built-in interval-arithmetic Leslie map.
CMGDB_DEPTH20 = {
    ("henon", "corners"): ([2, 14, 45104], 1),
    ("leslie", "corners"): ([1, 3, 45, 427, 1261, 64417], 1),
    ("leslie", "interval"): ([1, 3, 4, 236, 1608, 55100], 2),
}


@pytest.mark.parametrize("name,bound", list(CMGDB_DEPTH20))
def test_morse_sets_equal_cmgdb_at_depth_20(name, bound):
    f, grid = (maps.henon, maps.henon_grid()) if name == "henon" else (
        maps.leslie, maps.leslie_grid())
    mode = Outer(bound)
    boxes = vj.relative_attractor(f, grid, 20, mode, progress=False)
    M = vj.morse_graph(vj.transition_matrix(f, boxes, mode, progress=False))
    sizes, attracting = CMGDB_DEPTH20[(name, bound)]
    # the same boxes: each Morse set of CMGDB's full-grid computation is one of ours
    assert sorted(len(s) for s in M.sets) == sizes
    if bound == "interval":  # both rigorous: Leslie's two attractors
        assert len(M.attracting) == attracting
    else:
        # CMGDB orders one pair differently (its minimal set is the saddle box on Henon,
        # one of the two attractors on Leslie): here both of those are minimal
        assert len(M.attracting) == attracting + 1


def test_outer_map_wraps_periodic_dimensions():
    # theta' = theta + omega, r' = lam r + a cos theta (tests/test_setoriented.py): an
    # attracting invariant circle r = A cos theta + B sin theta; |d2 r'/d theta^2| <= a
    lam, a = 0.5, 0.5
    omega = np.pi * (np.sqrt(5.0) - 1.0)
    M = np.array([[np.cos(omega) - lam, np.sin(omega)], [-np.sin(omega), np.cos(omega) - lam]])
    A, B = np.linalg.solve(M, [a, 0.0])

    def f(z):
        import jax.numpy as jnp

        return jnp.stack([z[0] + omega, lam * z[1] + a * jnp.cos(z[0])])

    grid = BoxGrid([0.0, -2.0], [2 * np.pi, 2.0], periodic=[True, False])
    mode = Outer(curvature=[[0.0, 0.0], [a, 0.0]])
    boxes = vj.relative_attractor(f, grid, 12, mode, progress=False)
    theta = np.linspace(0.0, 2 * np.pi, 5001)[:-1]
    assert boxes.contains(np.stack([theta, A * np.cos(theta) + B * np.sin(theta)], 1)).all()
    assert np.unique(grid.unravel(boxes.keys, 12)[:, 0]).size == grid.cells(12)[0]
    # the box graph's edges are the cells of each rectangle, the angle taken cyclically
    T = vj.transition_matrix(f, boxes, mode, progress=False)
    first, ext, _ = box_map(f, grid, mode).rects(boxes)
    J = grid.unravel(boxes.keys, 12)
    cells = grid.cells(12)
    for i in range(0, len(boxes), 13):
        d0 = (J[:, 0] - first[i, 0]) % cells[0]
        inside = (d0 < ext[i, 0]) & (J[:, 1] >= first[i, 1]) & (J[:, 1] < first[i, 1] + ext[i, 1])
        np.testing.assert_array_equal(np.sort(T.counts[i].indices), np.flatnonzero(inside))
    # one attractor, holding the circle (the other boxes of the covering are transient)
    (att,) = vj.attractors(T)
    circle = np.stack([theta, A * np.cos(theta) + B * np.sin(theta)], 1)
    assert boxes.select(att).contains(circle).all()


def test_attractor_of_a_slowly_mixing_cycle():
    # a cycle of 400 boxes keeping 99 % per step: the leading eigenvalues of its Ulam
    # matrix crowd on a circle (ARPACK on the lazy matrix stalls; Noda's iteration is the
    # fallback): the Perron root is exactly 0.99, so the class is an attractor
    n, k = 400, 1000
    C = sp.csr_matrix((np.full(n, 990), (np.arange(n), (np.arange(n) + 1) % n)), shape=(n, n))
    T = _operator(C.toarray(), np.full(n, k))
    (att,) = vj.attractors(T)
    assert att.tolist() == list(range(n))
    assert vj.attractors(T, 0.009) == []  # loses 1 % > 0.9 %
    np.testing.assert_allclose(vj.invariant_measure(T, att), 1.0 / n, rtol=1e-9)
