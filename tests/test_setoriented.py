"""Subdivision (relative attractor), continuation (unstable set) and checkpoints."""

import jax.numpy as jnp
import numpy as np
import pytest
from helpers import HENON_GRID, UNIT, henon, henon_batched, henon_orbit

from vibrojax.boxes import BoxGrid, BoxSet, MonteCarlo, QuasiMonteCarlo
from vibrojax.io import checkpointed_attractor, load_boxes, load_header, save_boxes
from vibrojax.setoriented import BoxMap, Map, relative_attractor, unstable_set


def test_henon_covering_contains_long_orbit():
    orbit = henon_orbit(100_000)
    points = QuasiMonteCarlo(128)
    boxes, sizes = None, {}
    for depth in (8, 12, 16):
        boxes = relative_attractor(henon, HENON_GRID, depth, points, start=boxes, progress=False)
        assert boxes.depth == depth
        missed = int((~boxes.contains(orbit)).sum())
        assert missed == 0, f"{missed} orbit points outside the covering at depth {depth}"
        sizes[depth] = len(boxes)
    # a covering that shrinks like a fractal: depth + 4 halves both box widths twice, so
    # N grows by 4**D with D the box-counting dimension, 1.26 for the Henon attractor
    # (Grassberger 1983); a space-filling covering would give D = 2.
    for d0, d1 in ((8, 12), (12, 16)):
        dim = np.log(sizes[d1] / sizes[d0]) / np.log(4.0)
        assert 1.1 < dim < 1.45, (d0, d1, dim)
    assert sizes[16] < 0.06 * 2**16


def test_periodic_dimension_wraps_images():
    # theta' = theta + omega (left unwrapped: the grid wraps it), r' = lam r + a cos theta.
    # Invariant circle r = g(theta) = A cos theta + B sin theta, attracting with factor lam:
    # r' - g(theta') = lam (r - g(theta)).
    lam, a = 0.5, 0.5
    omega = np.pi * (np.sqrt(5.0) - 1.0)  # golden rotation, > pi
    M = np.array([[np.cos(omega) - lam, np.sin(omega)], [-np.sin(omega), np.cos(omega) - lam]])
    A, B = np.linalg.solve(M, [a, 0.0])
    amp = np.hypot(A, B)

    def f(z):
        return jnp.stack([z[0] + omega, lam * z[1] + a * jnp.cos(z[0])])

    depth = 14
    grid = BoxGrid([0.0, -2.0], [2 * np.pi, 2.0], periodic=[True, False])
    boxes = relative_attractor(f, grid, depth, QuasiMonteCarlo(32), progress=False)
    # every theta column is covered, across the seam at 0 = 2 pi
    columns = np.unique(grid.unravel(boxes.keys, depth)[:, 0])
    assert columns.size == grid.cells(depth)[0]
    # deviation bound: a box kept at depth j contains an image point of deviation
    # <= lam D_{j-1}, so all its points deviate by <= lam D_{j-1} + 2 beta_j with
    # beta_j = r_r + max|g'| r_theta; D_0 = sup over the domain.
    D = 2.0 + amp
    for j in range(1, depth + 1):
        r = grid.width(j) / 2
        D = lam * D + 2 * (r[1] + amp * r[0])
    c = boxes.centers()
    dev = np.abs(c[:, 1] - (A * np.cos(c[:, 0]) + B * np.sin(c[:, 0])))
    assert dev.max() <= D
    assert len(boxes) < 0.05 * 2**depth
    theta = np.linspace(0.0, 2 * np.pi, 5001)[:-1]
    assert boxes.contains(np.stack([theta, A * np.cos(theta) + B * np.sin(theta)], 1)).all()
    # without wrapping, images with theta + omega > 2 pi leave the domain; as omega > pi,
    # after two steps no box is hit any more
    flat = BoxGrid([0.0, -2.0], [2 * np.pi, 2.0])
    assert len(relative_attractor(f, flat, 6, QuasiMonteCarlo(32), progress=False)) == 0


def test_unstable_set_of_saddle():
    # (x, y) -> (2x, y/2 + x^2): saddle at 0 with unstable manifold y = g(x) = 2 x^2 / 7,
    # and y' - g(x') = (y - g(x)) / 2.
    def f(z):
        return jnp.stack([2.0 * z[0], 0.5 * z[1] + z[0] ** 2])

    depth = 14
    grid = BoxGrid([-1.1, -0.45], [1.0, 0.55])  # the origin lies inside a box
    boxes = unstable_set(f, grid, depth, np.zeros((1, 2)), QuasiMonteCarlo(16), progress=False)
    assert boxes.contains(np.zeros((1, 2))).all()
    columns = np.unique(grid.unravel(boxes.keys, depth)[:, 0])
    assert columns.size == grid.cells(depth)[0]  # both branches, out to the domain edges
    # the seed box deviates by <= 2 beta; a box hit by an image of a box deviating by <= D
    # deviates by <= D / 2 + 2 beta, so every box deviates by <= 4 beta
    r = boxes.radius
    beta = r[1] + (4 / 7) * 1.1 * r[0]
    c = boxes.centers()
    assert np.all(np.abs(c[:, 1] - 2 * c[:, 0] ** 2 / 7) <= 4 * beta)
    x = np.linspace(-1.1, 1.0, 3001)[:-1]
    assert boxes.contains(np.stack([x, 2 * x**2 / 7], 1)).all()
    seed = BoxSet.from_points(grid, depth, np.zeros((1, 2)))
    assert unstable_set(f, grid, depth, seed, QuasiMonteCarlo(16), progress=False) == boxes


def test_nonfinite_and_outside_images_are_dropped():
    # NaN on [0, 1/4), inf on [1/4, 1/2), outside the domain on [1/2, 3/4), identity after
    def f(x):
        return jnp.where(
            x < 0.25, jnp.nan, jnp.where(x < 0.5, jnp.inf, jnp.where(x < 0.75, x + 5.0, x))
        )

    boxes = relative_attractor(f, UNIT, 6, 4, progress=False)
    np.testing.assert_allclose(boxes.centers()[:, 0], (np.arange(48, 64) + 0.5) / 64)


def test_resume_from_checkpoint_gives_identical_boxes(tmp_path):
    ck = tmp_path / "ck"
    pts = MonteCarlo(30, seed=4)
    straight = relative_attractor(henon, HENON_GRID, 10, pts, progress=False, chunk=3000)
    first = checkpointed_attractor(ck, henon, HENON_GRID, 6, pts, progress=False)
    assert load_boxes(ck) == first and load_header(ck)["depth"] == 6
    resumed = checkpointed_attractor(ck, henon, HENON_GRID, 10, pts, progress=False)
    assert resumed == straight
    assert load_boxes(ck) == straight
    # the run really starts from the file: a tampered checkpoint changes the result
    header = load_header(ck)
    six = relative_attractor(henon, HENON_GRID, 6, pts, progress=False)
    save_boxes(ck, six.select(np.arange(len(six)) % 2 == 0), header["meta"], points=pts)
    tampered = checkpointed_attractor(ck, henon, HENON_GRID, 10, pts, progress=False)
    assert len(tampered) < len(straight) and len(tampered - straight) == 0


def test_stale_checkpoints_are_refused(tmp_path):
    ck = tmp_path / "ck"
    checkpointed_attractor(ck, henon, HENON_GRID, 5, 10, progress=False)
    with pytest.raises(ValueError, match="test points"):
        checkpointed_attractor(ck, henon, HENON_GRID, 7, 11, progress=False)
    with pytest.raises(ValueError, match="domain"):
        checkpointed_attractor(ck, henon, BoxGrid([-2, -1], [2, 1]), 7, 10, progress=False)
    with pytest.raises(ValueError, match="different box collection"):
        start = BoxSet.full(HENON_GRID, 2)
        checkpointed_attractor(ck, henon, HENON_GRID, 7, 10, start=start, progress=False)
    with pytest.raises(ValueError, match="beyond the requested"):
        checkpointed_attractor(ck, henon, HENON_GRID, 4, 10, progress=False)
    save_boxes(tmp_path / "other", BoxSet.full(HENON_GRID, 3), points=MonteCarlo(10))
    with pytest.raises(ValueError, match="not written by relative_attractor"):
        checkpointed_attractor(tmp_path / "other", henon, HENON_GRID, 7, 10)


def test_map_options_are_checked():
    with pytest.raises(ValueError, match="fn must be callable"):
        Map(3)
    with pytest.raises(ValueError, match="batched must be a bool"):
        Map(henon, batched=1)
    with pytest.raises(ValueError, match="admissible must be callable"):
        Map(henon, admissible=True)
    with pytest.raises(ValueError, match="observables must be a tuple of names"):
        Map(henon, observables="x")
    with pytest.raises(ValueError, match="oversample"):
        Map(henon, oversample=0)
    with pytest.raises(ValueError, match="expected a Map or a callable"):
        BoxMap("henon", HENON_GRID, 4)
    # equal maps are one kernel-cache key; a plain callable is a point map
    assert Map(henon) == Map(henon) and hash(Map(henon)) == hash(Map(henon))
    assert BoxMap(henon, HENON_GRID, 4).f == Map(henon)
    with pytest.raises(ValueError, match="observables .* must return"):
        BoxMap(Map(henon, observables=("x",)), HENON_GRID, 4)


def test_invalid_arguments():
    with pytest.raises(ValueError, match="map shape"):
        BoxMap(lambda z: z[:1], HENON_GRID, 4)
    with pytest.raises(ValueError, match="chunk"):
        BoxMap(henon, HENON_GRID, 4, chunk=0)
    with pytest.raises(ValueError, match="beyond the requested"):
        relative_attractor(henon, HENON_GRID, 2, 4, start=BoxSet.full(HENON_GRID, 3))
    with pytest.raises(ValueError, match="start must be"):
        relative_attractor(henon, HENON_GRID, 4, 4, start=BoxSet.full(UNIT, 1))
    with pytest.raises(ValueError, match="seed_boxes"):
        unstable_set(henon, HENON_GRID, 6, BoxSet.full(HENON_GRID, 5), 4)


def test_batched_map_gives_the_same_boxes_as_the_point_map():
    from vibrojax.transfer import transition_matrix

    pts = MonteCarlo(24, seed=3)
    point = relative_attractor(henon, HENON_GRID, 14, pts, progress=False, chunk=5000)
    batched = relative_attractor(henon_batched, HENON_GRID, 14, pts, progress=False, chunk=5000)
    assert point == batched and len(point) > 1000
    T = transition_matrix(henon, point, pts, progress=False, chunk=7000)
    U = transition_matrix(henon_batched, point, pts, progress=False, chunk=7000)
    assert (T.counts != U.counts).nnz == 0
    # the batched map really gets (B, n) chunks, and small collections smaller batches
    shapes = []

    def spy_rows(z):
        shapes.append(z.shape)
        return henon_batched(z)

    spy = Map(spy_rows, batched=True)
    bm = BoxMap(spy, HENON_GRID, pts, chunk=24 * 64 * 1024)
    assert bm.batched and bm.batch == 65536
    assert bm.batch_for(5) == 1024 and bm.batch_for(1025) == 8192 and bm.batch_for(8193) == 65536
    assert BoxMap(spy, HENON_GRID, pts, chunk=24 * 640).batch_for(5) == 640  # too small
    list(bm.image_chunks(BoxSet.full(HENON_GRID, 3)))
    assert (1024 * 24, 2) in shapes


def test_batched_map_shape_is_checked():
    bad = Map(lambda z: z[:, :1], batched=True)
    with pytest.raises(ValueError, match="batched map must map shape"):
        BoxMap(bad, HENON_GRID, 4)
