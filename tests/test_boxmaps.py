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


@pytest.mark.slow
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


# --- the curvature bound of Outer(curvature=M), and the boxes the outer maps enclose -----


def test_interpolation_error_is_the_multilinear_bound_by_hand():
    # e_i = sum_j M_ij h_j^2 / 8, h_j = w_j / (k - 1) the lattice cell widths
    M = [[2.0, 0.5], [0.25, 3.0]]
    w = np.array([0.2, 0.05])
    e2 = Outer(curvature=M).interpolation_error(w)
    np.testing.assert_allclose(e2, [0.01 + 0.00015625, 0.00125 + 0.0009375], rtol=1e-14)
    np.testing.assert_allclose(Outer(k=3, curvature=M).interpolation_error(w), e2 / 4,
                               rtol=1e-14)  # cells of half the width
    np.testing.assert_allclose(Outer(curvature=2.0).interpolation_error(w),
                               [2 * 0.0425 / 8] * 2, rtol=1e-14)
    np.testing.assert_array_equal(Outer().interpolation_error(w), [0.0, 0.0])


def _sq_range(a, b, c):
    """Exact range of (t - c)^2 over t in [a, b] (numpy rows)."""
    lo2, hi2 = (a - c) ** 2, (b - c) ** 2
    return np.where((a <= c) & (c <= b), 0.0, np.minimum(lo2, hi2)), np.maximum(lo2, hi2)


@pytest.mark.parametrize("depth", [20, 21])
def test_curvature_padding_is_tight_at_a_vertex_and_holds_the_exact_image(depth):
    # f = (p0 + c0 (x - x0)^2 + c1 (y - y0)^2, p1 + b (x - x0)^2), M = [[2 c0, 2 c1], [2 b, 0]]
    # exact. On the box centred at the vertex (x0, y0) the corner images all equal
    # p + e and the image reaches down to p: the bound e_i = sum_j M_ij w_j^2 / 8 is attained,
    # so a padding with the width of the wrong depth, half the width or M transposed loses
    # cells, and a larger one gives more cells than the 31 x 5 counted here by hand.
    grid = BoxGrid([0.0, 0.0], [1.0, 1.0])
    w0, w1 = grid.width(depth)
    c0, c1, b = 40 / w0, 20 * w0 / w1**2, 8 * w1 / w0**2  # e0 = (10 + 5) w0, e1 = 2 w1
    x0, y0 = 0.5 + w0 / 2, 0.5 + w1 / 2
    p0, p1 = 0.25 + w0 / 2, 0.25 + w1 / 2  # centres of cells

    def f(z, xp=np):  # numpy for the reference, jax.numpy for the engine
        return xp.stack([p0 + c0 * (z[..., 0] - x0) ** 2 + c1 * (z[..., 1] - y0) ** 2,
                         p1 + b * (z[..., 0] - x0) ** 2], axis=-1)

    M = [[2 * c0, 2 * c1], [2 * b, 0.0]]
    mode = Outer(curvature=M)
    e = np.array([c0 * w0**2 / 4 + c1 * w1**2 / 4, b * w0**2 / 4])
    np.testing.assert_allclose(mode.interpolation_error(np.array([w0, w1])), e, rtol=1e-12)
    np.testing.assert_allclose(e, [15 * w0, 2 * w1], rtol=1e-12)
    off = np.array([(i, j) for i in range(-2, 3) for j in range(-2, 3)], float)
    boxes = BoxSet(grid, depth, grid.key(np.array([x0, y0]) + off * [w0, w1], depth))
    import jax.numpy as jnp

    first, ext, out = box_map(lambda z: f(z, jnp), grid, mode).rects(boxes)
    assert not out.any()
    lo = grid.lower + first * [w0, w1]
    hi = grid.lower + (first + ext) * [w0, w1]
    a = boxes.centers() - boxes.radius
    bb = a + [w0, w1]
    # the exact image of each box lies in its rectangle
    qx, Qx = _sq_range(a[:, 0], bb[:, 0], x0)
    qy, Qy = _sq_range(a[:, 1], bb[:, 1], y0)
    exact_lo = np.stack([p0 + c0 * qx + c1 * qy, p1 + b * qx], 1)
    exact_hi = np.stack([p0 + c0 * Qx + c1 * Qy, p1 + b * Qx], 1)
    assert np.all(lo <= exact_lo) and np.all(exact_hi <= hi)
    # ... and the rectangle is no wider than the corner images padded by e (+ rounding)
    corners = f(np.stack([np.stack([np.where(s, bb[:, 0], a[:, 0]), np.where(t, bb[:, 1], a[:, 1])],
                                   -1) for s in (0, 1) for t in (0, 1)], 1))
    cmin, cmax = corners.min(1), corners.max(1)
    tol = 1e-6 * np.array([w0, w1])
    assert np.all(first >= np.floor((cmin - e - tol) / [w0, w1]))
    assert np.all(first + ext - 1 <= np.floor((cmax + e + tol) / [w0, w1]))
    # the vertex box: corners at p + e, image [p, p + e]: exactly the cells of [p, p + 2e]
    v = int(np.flatnonzero(np.all(off == 0, axis=1))[0])
    np.testing.assert_allclose(cmin[v], [p0 + e[0], p1 + e[1]], rtol=1e-12)
    np.testing.assert_array_equal(first[v], np.floor(np.array([p0, p1]) / [w0, w1]))
    np.testing.assert_array_equal(ext[v], [31, 5])


@pytest.mark.parametrize(
    "mode", [Outer("interval"), Outer(curvature=0.0), Outer(k=3, curvature=0.0)])
def test_rigorous_outer_maps_enclose_the_exact_box_of_a_steep_map(mode):
    # f(x) = 0.5 + 1e6 (x - x0) at depth 40: one ulp of x is ~1e-10 of image, ~100 cells.
    # The engine places a box as centre -+ radius, rounded inward about half the time; the
    # rectangles of 796 of 1994 boxes missed part of the exact image until the bounds (and
    # the lattice) were moved out by 8 eps (|lower| + |upper|). Exact: Fractions.
    from fractions import Fraction as Fr

    K, depth, x0 = 1e6, 40, 0.6180339887
    grid = BoxGrid([0.1], [0.95])
    W = (Fr(0.95) - Fr(0.1)) / (1 << depth)
    j0 = int((Fr(x0) - Fr(0.1)) / W)
    keys = np.unique(j0 + np.random.default_rng(0).integers(-300000, 300000, 600))
    first, ext, _ = box_map(lambda z: 0.5 + K * (z - x0), grid, mode).rects(
        BoxSet(grid, depth, keys))
    for j, a, n in zip(keys, first[:, 0], ext[:, 0]):
        e0 = Fr(0.1) + int(j) * W
        lo, hi = Fr(0.5) + Fr(K) * (e0 - Fr(x0)), Fr(0.5) + Fr(K) * (e0 + W - Fr(x0))
        c0 = Fr(0.1) + int(a) * W
        assert c0 <= lo and hi <= c0 + int(n) * W, j
