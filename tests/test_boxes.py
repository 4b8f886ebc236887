"""Box grids, box sets, test points and their files."""

import json

import jax.numpy as jnp
import numpy as np
import pytest

from vibrojax.boxes import (
    BoxFaces,
    BoxGrid,
    BoxSet,
    MonteCarlo,
    QuasiMonteCarlo,
    UniformGrid,
    as_strategy,
    strategy_from_dict,
)
from vibrojax.io import load_boxes, load_header, load_transfer, result_paths, save_boxes

GRID = BoxGrid([-1.0, 0.0, 2.0], [1.0, 3.0, 2.5])


def brute_key(grid: BoxGrid, depth: int, x: np.ndarray) -> np.ndarray:
    """Independent lookup: per-dimension cell index by comparison with all cell edges."""
    cells = [2 ** ((depth + grid.ndim - 1 - i) // grid.ndim) for i in range(grid.ndim)]
    keys = np.zeros(len(x), dtype=np.int64)
    inside = np.ones(len(x), dtype=bool)
    for i, c in enumerate(cells):
        edges = np.linspace(grid.lower[i], grid.upper[i], c + 1)
        j = np.searchsorted(edges, x[:, i], side="right") - 1
        inside &= (j >= 0) & (j < c)
        keys = keys * c + np.clip(j, 0, c - 1)
    return np.where(inside, keys, -1)


def test_cyclic_bisection_counts():
    # depth d splits dimension (d - 1) mod n last: dims 0,1,2,0,1,2,...
    assert GRID.cells(0).tolist() == [1, 1, 1]
    assert GRID.cells(1).tolist() == [2, 1, 1]
    assert GRID.cells(2).tolist() == [2, 2, 1]
    assert GRID.cells(3).tolist() == [2, 2, 2]
    assert GRID.cells(7).tolist() == [8, 4, 4]
    for d in range(20):
        assert np.prod(GRID.cells(d)) == 2**d


@pytest.mark.parametrize("depth", [0, 1, 5, 9, 13])
def test_key_matches_brute_force(depth):
    rng = np.random.default_rng(depth)
    x = rng.uniform([-1.2, -0.3, 1.9], [1.2, 3.3, 2.6], size=(4000, 3))
    keys = np.asarray(GRID.key(jnp.asarray(x), depth))
    np.testing.assert_array_equal(keys, brute_key(GRID, depth, x))
    inside = keys >= 0
    # the centre of the box found is within one radius of the point in every dimension
    c = GRID.centers(keys[inside], depth)
    assert np.all(np.abs(c - x[inside]) <= GRID.width(depth) / 2 + 1e-12)


def test_key_edges_nonfinite_and_periodic():
    g = BoxGrid([0.0, 0.0], [1.0, 2.0], periodic=[True, False])
    d = 4  # 4 x 4 cells of 0.25 x 0.5
    x = jnp.array(
        [
            [0.0, 0.0],  # lower corner: first box
            [0.999, 1.999],  # last box
            [1.0, 0.1],  # upper edge of a periodic dimension wraps to 0
            [-0.1, 0.1],  # wraps to 0.9
            [7.3, 0.1],  # wraps to 0.3
            [0.5, 2.0],  # upper edge of a non-periodic dimension: outside
            [0.5, -1e-12],
            [np.nan, 0.5],
            [0.5, np.inf],
            [np.inf, 0.5],
        ]
    )
    k = np.asarray(g.key(x, d))
    assert k[0] == 0 and k[1] == 15
    idx = g.unravel(k[2:5], d)
    assert idx[:, 0].tolist() == [0, 3, 1]
    assert k[5:].tolist() == [-1] * 5


def test_point_just_below_upper_edge_is_inside():
    # (x - lower) / width rounds up to the cell count here: without care, x looks outside
    lo, hi = -6.48688758794882, 2.146269846326547
    g = BoxGrid([lo], [hi])
    x = np.nextafter(hi, -np.inf)
    assert np.floor((x - lo) / g.width(1)[0]) == 2
    assert int(g.key(jnp.array([[x]]), 1)[0]) == 1


def test_subdivide_children_tile_parents():
    b = BoxSet(GRID, 4, [0, 3, 7, 12])
    for _ in range(5):
        c = b.subdivide()
        assert c.depth == b.depth + 1 and len(c) == 2 * len(b)
        # each child's centre lies in exactly one parent, each parent has two children
        parent = b.index_of(np.asarray(GRID.key(jnp.asarray(c.centers()), b.depth)))
        assert np.all(parent >= 0)
        assert np.bincount(parent, minlength=len(b)).tolist() == [2] * len(b)
        # children split the parent along dimension (depth mod n) only
        split = b.depth % GRID.ndim
        assert np.allclose(c.radius[split] * 2, b.radius[split])
        assert np.allclose(np.delete(c.radius, split), np.delete(b.radius, split))
        b = c


def test_full_set_ops_and_index_of():
    full = BoxSet.full(GRID, 6)
    assert len(full) == 64 and full == GRID.full(6)
    a = BoxSet(GRID, 6, [5, 1, 9, 1, 33])
    b = BoxSet(GRID, 6, [9, 2, 33, 40])
    assert a.keys.tolist() == [1, 5, 9, 33]
    assert (a | b).keys.tolist() == [1, 2, 5, 9, 33, 40]
    assert (a & b).keys.tolist() == [9, 33]
    assert (a - b).keys.tolist() == [1, 5]
    assert a.index_of([33, 2, 1, -1, 100]).tolist() == [3, -1, 0, -1, -1]
    assert BoxSet(GRID, 6, []).index_of([3]).tolist() == [-1]
    assert np.isclose(full.volume(), np.prod(GRID.upper - GRID.lower))
    x = a.centers() + 0.99 * a.radius * np.array([1, -1, 1])
    assert a.contains(x).all() and not (full - a).contains(x).any()
    assert not a.contains(np.array([[5.0, 0.0, 2.0]])).any()


def test_from_points():
    x = np.array([[0.1, 0.1, 2.1], [0.1, 0.1, 2.1], [9.0, 0.0, 2.0]])
    b = BoxSet.from_points(GRID, 9, x)
    assert len(b) == 1 and b.contains(x[:1]).all()


def test_invalid_inputs():
    with pytest.raises(ValueError, match="lower < upper"):
        BoxGrid([0.0, 1.0], [1.0, 1.0])
    with pytest.raises(ValueError, match="equal length"):
        BoxGrid([0.0, 0.0], [1.0])
    with pytest.raises(ValueError, match="finite"):
        BoxGrid([0.0], [np.inf])
    with pytest.raises(ValueError, match="periodic"):
        BoxGrid([0.0, 0.0], [1.0, 1.0], periodic=[True])
    with pytest.raises(ValueError, match="depth"):
        BoxSet.full(GRID, -1)
    with pytest.raises(ValueError, match="depth"):
        BoxSet(GRID, 2.5, [0])
    with pytest.raises(ValueError, match="out of range"):
        BoxSet(GRID, 3, [8])
    other = BoxGrid([-1.0, 0.0, 2.0], [1.0, 3.0, 2.6])
    with pytest.raises(ValueError, match="differ in grid or depth"):
        BoxSet(GRID, 3, [1]) | BoxSet(other, 3, [1])
    with pytest.raises(ValueError, match="differ in grid or depth"):
        BoxSet(GRID, 3, [1]) & BoxSet(GRID, 4, [1])
    with pytest.raises(ValueError, match="shape"):
        BoxSet(GRID, 3, [1]).contains(np.zeros((4, 2)))
    with pytest.raises(ValueError, match="points must be"):
        as_strategy(2.5)
    with pytest.raises(ValueError, match="k must be"):
        MonteCarlo(0)
    with pytest.raises(ValueError, match="k must be"):
        BoxFaces(1)


@pytest.mark.parametrize(
    "strategy, k",
    [
        (UniformGrid(3), 27),
        (UniformGrid((1, 2, 3)), 6),
        (MonteCarlo(17, seed=3), 17),
        (QuasiMonteCarlo(16), 16),
        (BoxFaces(3), 26),
        (BoxFaces(2), 8),
    ],
)
def test_strategies_place_points_in_their_box(strategy, k):
    b = BoxSet(GRID, 7, [0, 5, 77, 127])
    p = strategy(b)
    assert p.shape == (4, k, 3) and strategy.count(3) == k
    rel = (p - b.centers()[:, None, :]) / b.radius
    assert np.all(np.abs(rel) <= 1 + 1e-12)
    # templates repeat the same relative points in every box, Monte Carlo draws anew
    n_distinct = len(np.unique(rel.reshape(-1, 3).round(12), axis=0))
    assert n_distinct == (4 * k if isinstance(strategy, MonteCarlo) else k)
    if isinstance(strategy, BoxFaces):  # every point on the boundary
        assert np.all(np.isclose(np.abs(rel), 1).any(axis=-1))
    assert strategy_from_dict(json.loads(json.dumps(strategy.to_dict()))) == strategy


def test_monte_carlo_points_depend_on_box_only():
    s = MonteCarlo(5, seed=1)
    a = s(BoxSet(GRID, 8, [3, 100, 200]))
    b = s(BoxSet(GRID, 8, [100, 201, 255]))
    np.testing.assert_array_equal(a[1], b[0])  # box 100, whatever its companions
    assert not np.allclose(a[2] - a[2].mean(0), b[1] - b[1].mean(0))  # neighbours differ
    c = MonteCarlo(5, seed=2)(BoxSet(GRID, 8, [100, 201, 255]))
    assert not np.allclose(c[0], b[0])
    assert as_strategy(7) == MonteCarlo(7)


def test_save_load_boxes_round_trip(tmp_path):
    g = BoxGrid([0.0, -2.0], [6.28, 2.0], periodic=[True, False])
    b = BoxSet(g, 11, [0, 17, 2047, 1000])
    meta = {"mass_ratio": 200.0, "name": "drill"}
    path = save_boxes(tmp_path / "cover", b, meta, points=QuasiMonteCarlo(8))
    assert path == tmp_path / "cover.npz"
    assert load_boxes(tmp_path / "cover.npz") == b
    head = load_header(tmp_path / "cover")
    side = json.loads(result_paths(tmp_path / "cover")[1].read_text())
    assert head == side
    assert head["meta"] == meta and head["depth"] == 11 and head["n_boxes"] == 4
    assert head["domain"]["periodic"] == [True, False]
    assert head["points"] == {"kind": "quasi_monte_carlo", "k": 8, "seed": 0}
    assert isinstance(head["vibrojax_version"], str)
    empty = BoxSet(g, 3, [])
    save_boxes(tmp_path / "empty", empty)
    assert load_boxes(tmp_path / "empty") == empty


def test_bad_files(tmp_path):
    (tmp_path / "junk.npz").write_bytes(b"not a zip file")
    with pytest.raises(ValueError, match="not a vibrojax result"):
        load_boxes(tmp_path / "junk")
    np.savez(tmp_path / "plain.npz", keys=np.arange(3))
    with pytest.raises(ValueError, match="not a vibrojax result"):
        load_boxes(tmp_path / "plain.npz")
    save_boxes(tmp_path / "b", BoxSet(GRID, 2, [1]))
    with pytest.raises(ValueError, match="expected one of"):
        load_transfer(tmp_path / "b")
    with pytest.raises(FileNotFoundError):
        load_boxes(tmp_path / "missing")
    with pytest.raises(ValueError, match="JSON"):
        save_boxes(tmp_path / "c", BoxSet(GRID, 2, [1]), meta={"x": object()})
