"""Ulam matrices, invariant measures, attractors, basins and escape."""

import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.sparse as sp
from helpers import HENON_GRID, UNIT, henon, henon_orbit, logistic, tent

import vibrojax as vj
from vibrojax.boxes import BoxGrid, BoxSet, MonteCarlo, QuasiMonteCarlo, UniformGrid
from vibrojax.io import load_transfer, save_transfer
from vibrojax.setoriented import relative_attractor
from vibrojax.transfer import (
    TransferOperator,
    attractors,
    basin_fractions,
    basins,
    conditionally_invariant_measure,
    density,
    escape_rate,
    invariant_measure,
    mean_lifetime,
    pipeline_throughput,
    transition_matrix,
)


def test_logistic_invariant_density_converges():
    # density 1 / (pi sqrt(x (1 - x))): box [a, b] has mass (2/pi)(asin sqrt b - asin sqrt a)
    errors = {}
    for depth in (6, 8, 10):
        boxes = BoxSet.full(UNIT, depth)
        T = transition_matrix(logistic, boxes, QuasiMonteCarlo(1024), progress=False)
        assert np.all(T.escape == 0)
        mu = invariant_measure(T)
        lo = boxes.centers()[:, 0] - boxes.radius[0]
        exact = (2 / np.pi) * (
            np.arcsin(np.sqrt(lo + 2 * boxes.radius[0])) - np.arcsin(np.sqrt(lo))
        )
        errors[2**depth] = np.abs(mu - exact).sum()
        np.testing.assert_allclose(density(T), mu * 2**depth)
    print("\nlogistic r=4, Ulam invariant measure vs exact, L1 error per resolution")
    print("  boxes   L1 error")
    for n, e in errors.items():
        print(f"  {n:5d}   {e:.4f}")
    e = list(errors.values())
    assert e[0] > e[1] > e[2]
    assert e[2] < 0.05


def two_well(x):
    # fixed points -1, 1 (|f'| = 0.26: stable) and 0 (f' = 2.26: unstable); on Q the
    # negative part is invariant and attracted to -1, the positive part to +1
    return x + 0.4 * jnp.sin(jnp.pi * x)


def test_two_attractors_and_basins():
    grid = BoxGrid([-1.2], [1.6])  # basin fractions 1.2/2.8 and 1.6/2.8
    depth = 10
    boxes = BoxSet.full(grid, depth)
    T = transition_matrix(two_well, boxes, 64, progress=False)
    atts = attractors(T)
    assert len(atts) == 2
    assert BoxSet(grid, depth, boxes.keys[atts[0]]).contains(np.array([[-1.0]])).all()
    assert BoxSet(grid, depth, boxes.keys[atts[1]]).contains(np.array([[1.0]])).all()
    prob = basins(T, atts)
    assert prob.shape == (len(boxes), 2)
    np.testing.assert_allclose(prob.sum(axis=1), 1.0, atol=1e-12)
    x = boxes.centers()[:, 0]
    w = boxes.radius[0]
    assert np.abs(prob[x < -w] - [1.0, 0.0]).max() < 1e-12
    assert np.abs(prob[x > w] - [0.0, 1.0]).max() < 1e-12
    frac = basin_fractions(prob, boxes)
    np.testing.assert_allclose(frac, [1.2 / 2.8, 1.6 / 2.8], atol=1.0 / 2**depth)
    # the invariant measure from Lebesgue start: the attractors weighted by their basins
    mu = invariant_measure(T)
    assert np.isclose(mu.sum(), 1.0)
    np.testing.assert_allclose([mu[a].sum() for a in atts], frac, atol=1e-12)
    np.testing.assert_allclose(invariant_measure(T, atts[1])[atts[1]].sum(), 1.0)
    with pytest.warns(RuntimeWarning, match="quasi-stationary"):
        invariant_measure(T, np.arange(10))  # mass leaves these boxes for the attractor


def test_escaped_mass_is_absorbed_nowhere():
    # x/2 below 0.6 (into the attractor at 0), 2x from 0.6 on (straight out of [0, 1))
    def f(x):
        return jnp.where(x < 0.6, 0.5 * x, 2.0 * x)

    depth = 6
    boxes = BoxSet.full(UNIT, depth)
    T = transition_matrix(f, boxes, UniformGrid(1000), progress=False)
    lo = boxes.centers()[:, 0] - boxes.radius[0]
    hi = lo + 2 * boxes.radius[0]
    frac_in = np.clip((0.6 - lo) / (hi - lo), 0.0, 1.0)  # share of each box below 0.6
    np.testing.assert_allclose(T.escape, 1.0 - frac_in, atol=1e-3)
    np.testing.assert_array_equal(np.asarray(T.counts.sum(axis=1)).ravel(), T.kept)
    assert np.all(T.n_points == 1000)
    kept_rows = T.kept > 0
    np.testing.assert_allclose(np.asarray(T.matrix.sum(axis=1)).ravel()[kept_rows], 1.0)
    np.testing.assert_allclose(
        np.asarray(T.substochastic.sum(axis=1)).ravel(), 1.0 - T.escape, atol=1e-12
    )
    atts = attractors(T)
    assert len(atts) == 1 and atts[0].tolist() == [0]
    prob = basins(T, atts)[:, 0]
    np.testing.assert_allclose(prob, frac_in, atol=1e-3)
    assert prob.sum() < len(boxes)  # the escaping boxes belong to no basin


def test_tent_map_escape_rate():
    # slope-3 tent map: the middle third leaves [0, 1] at every step, survival (2/3)^t,
    # and the conditionally invariant density is uniform
    boxes = BoxSet.full(UNIT, 10)
    T = transition_matrix(tent, boxes, QuasiMonteCarlo(512), progress=False)
    assert attractors(T) == []
    assert abs(escape_rate(T) - np.log(1.5)) < 1e-3
    assert abs(mean_lifetime(T) - 3.0) < 0.01
    nu = conditionally_invariant_measure(T)
    assert np.isclose(nu.sum(), 1.0) and np.all(nu >= 0)
    assert np.abs(nu - 1.0 / len(boxes)).sum() < 0.01
    with pytest.warns(RuntimeWarning, match="quasi-stationary"):
        invariant_measure(T)  # no closed class: all mass leaves in the end


def test_henon_ulam_measure_approaches_orbit_statistics():
    # natural measure from orbits: 200 orbits of 2000 steps after a 1000-step transient
    rng = np.random.default_rng(1)
    x, y = rng.uniform(-0.1, 0.1, 200), rng.uniform(-0.1, 0.1, 200)
    orbit = henon_orbit(2000, 1000, np.stack([x, y], 1)).reshape(-1, 2)

    def coarse_keys(x):  # the depth-8 boxes (64 x 64 grid) holding the points
        return np.asarray(HENON_GRID.key(jnp.asarray(x), 8))

    boxes, errors = None, []
    for depth in (12, 16):
        boxes = relative_attractor(
            henon, HENON_GRID, depth, QuasiMonteCarlo(128), start=boxes, progress=False
        )
        T = transition_matrix(henon, boxes, QuasiMonteCarlo(256), progress=False)
        # a covering made with test points leaks a little: no exactly closed class, but
        # the default rule (minimal recurrent class, leakage <= 10 %) finds the attractor
        assert attractors(T, 0.0) == [] and 0 < T.escape.mean() < 0.05
        (att,) = attractors(T)
        np.testing.assert_array_equal(att, attractors(T, max_escape=0.01)[0])
        assert boxes.select(att).contains(orbit).mean() > 0.99
        mu = invariant_measure(T)
        keys = np.concatenate([coarse_keys(orbit), coarse_keys(boxes.centers())])
        _, where = np.unique(keys, return_inverse=True)
        freq = np.bincount(where[: len(orbit)], minlength=where.max() + 1) / len(orbit)
        ulam = np.bincount(where[len(orbit) :], mu, minlength=where.max() + 1)
        errors.append(np.abs(ulam - freq).sum())
    # Ulam's measure smears mass across the stable direction by about a box: it converges
    # to the natural measure, slowly (0.18 at depth 12, 0.09 at 16 on depth-8 boxes)
    assert errors[1] < errors[0] and errors[1] < 0.12


def test_periodic_class_measure():
    # rotation by half the circle: every box is in a 2-cycle, eigenvalues +1 and -1
    grid = BoxGrid([0.0], [1.0], periodic=[True])
    boxes = BoxSet.full(grid, 9)
    T = transition_matrix(lambda x: x + 0.5, boxes, 4, progress=False)
    atts = attractors(T)
    assert len(atts) == 256 and all(len(a) == 2 for a in atts)
    np.testing.assert_allclose(invariant_measure(T, atts[3])[atts[3]], [0.5, 0.5])
    np.testing.assert_allclose(invariant_measure(T), 1.0 / 512)  # uniform, all basins equal


def test_large_irreducible_class_uses_sparse_eigensolver():
    # doubling map on the circle: Ulam matrix of 1024 boxes, invariant measure uniform
    grid = BoxGrid([0.0], [1.0], periodic=[True])
    boxes = BoxSet.full(grid, 10)
    T = transition_matrix(lambda x: 2.0 * x, boxes, UniformGrid(4), progress=False)
    assert len(attractors(T)) == 1
    np.testing.assert_allclose(invariant_measure(T), 1.0 / 1024, rtol=1e-8)


def test_transfer_round_trip_and_validation(tmp_path):
    boxes = BoxSet.full(UNIT, 5)
    T = transition_matrix(logistic, boxes, MonteCarlo(50, seed=9), progress=False)
    save_transfer(tmp_path / "T", T, meta={"r": 4.0})
    U = load_transfer(tmp_path / "T")
    assert U.boxes == T.boxes and U.points == T.points
    assert (U.counts != T.counts).nnz == 0
    np.testing.assert_array_equal(U.n_points, T.n_points)
    np.testing.assert_array_equal(U.escape, T.escape)
    with pytest.raises(ValueError, match="do not fit"):
        TransferOperator(boxes, sp.csr_matrix((3, 3)), np.ones(3))
    with pytest.raises(ValueError, match="row sums"):
        TransferOperator(boxes, 5 * sp.identity(32), np.ones(32))
    with pytest.raises(ValueError, match="overlap"):
        basins(T, [np.array([0, 1]), np.array([1])])


THROUGHPUT_KEYS = {"pipeline_points_per_s", "map_points_per_s", "ratio", "n_points", "n_boxes",
                   "points_per_box", "boxes_per_call", "n_devices", "batched"}


def _check_throughput(f, batched):
    """pipeline_throughput on 256 boxes x 64 points: the counts it reports, ratio = pipeline
    / map, and rates that fit the wall time: each of the 3 timed runs of the pipeline and
    of the bare map took n_points / rate at least, all inside the call (no assertion on
    which is faster: tests do not compare wall-clock times)."""
    boxes = BoxSet.full(UNIT, 8)
    t0 = time.perf_counter()
    r = pipeline_throughput(f, boxes, 64, repeats=3)
    wall = time.perf_counter() - t0
    assert set(r) == THROUGHPUT_KEYS
    assert (r["n_points"], r["n_boxes"], r["points_per_box"]) == (256 * 64, 256, 64)
    assert r["n_devices"] == jax.device_count() and r["batched"] == float(batched)
    pipe, raw = r["pipeline_points_per_s"], r["map_points_per_s"]
    assert np.isfinite(pipe) and np.isfinite(raw)
    assert r["ratio"] == pytest.approx(pipe / raw, rel=1e-12)
    assert 3 * (r["n_points"] / pipe + r["n_points"] / raw) <= wall


def test_pipeline_throughput_reports_rates():
    _check_throughput(logistic, batched=False)


def _half_line(x):
    """Identity on the state space [0.1, inf), NaN outside it (like the drill's map)."""
    return jnp.where(x < 0.1, jnp.nan, x)


def test_admissible_points_are_drawn_and_counted_inside_the_state_space():
    from vibrojax.boxes import device_key_dtype
    from vibrojax.setoriented import map_test_points

    f = vj.Map(_half_line, batched=True)
    boxes = BoxSet.full(UNIT, 4)  # box 0 = [0, 1/16) outside, box 1 = [1/16, 1/8) cut
    plain = transition_matrix(f, boxes, MonteCarlo(40), progress=False)
    assert plain.escape[0] == 1.0 and 0.3 < plain.escape[1] < 0.9
    f = vj.Map(_half_line, batched=True, admissible=lambda z: z[:, 0] >= 0.1)
    T = transition_matrix(f, boxes, MonteCarlo(40), progress=False)
    np.testing.assert_array_equal(T.n_points, 40)  # box 0: nominal count, no image
    assert T.escape[0] == 1.0 and np.all(T.escape[1:] == 0.0)
    assert attractors(T) == [np.array([i]) for i in range(1, 16)]
    # box 1's points come from its admissible part; interior boxes keep their Monte
    # Carlo points exactly
    dt = device_key_dtype()
    args = (UNIT.shifts(4).astype(dt), UNIT.cells(4).astype(dt), UNIT.width(4),
            np.asarray(4, dtype=dt))
    x, inside = jax.jit(lambda k: map_test_points(f, UNIT, MonteCarlo(40), k, *args))(
        jnp.asarray(boxes.keys, dtype=dt))
    x, inside = np.asarray(x)[..., 0], np.asarray(inside)
    assert not inside[0].any() and inside[1:].all()
    assert np.all((x[1] >= 0.1) & (x[1] < 0.125))
    np.testing.assert_array_equal(x[5:], MonteCarlo(40)(boxes)[5:, :, 0])


def test_observables_are_averaged_per_box():
    def with_values(z):
        y = _half_line(z)
        return y, jnp.concatenate([z, jnp.ones_like(z)], axis=1)

    f = vj.Map(with_values, batched=True, admissible=lambda z: z[:, 0] >= 0.1,
               observables=("x", "one"))
    boxes = BoxSet.full(UNIT, 5)
    T = transition_matrix(f, boxes, QuasiMonteCarlo(64), progress=False)
    c = boxes.centers()[:, 0]
    assert np.isnan(T.observables["x"][:3]).all() and T.observed[:3].sum() == 0
    assert 0.1 <= T.observables["x"][3] < 0.125  # the admissible part of [3/32, 4/32)
    np.testing.assert_allclose(T.observables["x"][4:], c[4:], atol=0.2 / 32)
    np.testing.assert_array_equal(T.observables["one"][4:], 1.0)
    assert T.mean("one", np.ones(len(T))) == 1.0
    with pytest.raises(ValueError, match="no observable"):
        T.mean("y", np.ones(len(T)))


def test_observables_survive_save_and_load(tmp_path):
    f = vj.Map(lambda z: (0.5 * z, z ** 2), observables=("x2",))
    boxes = BoxSet.full(UNIT, 6)
    T = transition_matrix(f, boxes, UniformGrid(8), progress=False)
    save_transfer(tmp_path / "T", T)
    U = load_transfer(tmp_path / "T")
    np.testing.assert_array_equal(U.observables["x2"], T.observables["x2"])
    np.testing.assert_array_equal(U.observed, T.observed)
    np.testing.assert_allclose(T.observables["x2"], boxes.centers()[:, 0] ** 2, atol=1e-3)


def test_pipeline_throughput_of_a_batched_map():
    _check_throughput(vj.Map(logistic, batched=True), batched=True)


def test_row_triplets_count_each_rows_targets():
    """The host-side counting of transition_matrix against a per-row Counter: targets in
    [0, size) counted, the escape code (size) and only it dropped, rows in order."""
    from collections import Counter

    from vibrojax.transfer import _row_triplets

    rng = np.random.default_rng(3)
    size = 37
    pos = rng.integers(0, size + 1, (50, 64))  # size: escaped
    pos[7] = size  # a row that escapes entirely
    pos[8] = 5  # a row with one target
    r, t, c = _row_triplets(pos, size)
    want = sorted((i, int(v), n) for i in range(pos.shape[0])
                  for v, n in Counter(pos[i].tolist()).items() if v < size)
    assert sorted(zip(r.tolist(), t.tolist(), c.tolist())) == want
    assert np.all(np.diff(r) >= 0) and 7 not in r and (c[r == 8] == 64).all()


def test_dense_and_sorted_key_lookups_count_alike(monkeypatch):
    """The dense key -> position table (depths up to DENSE_LOOKUP_DEPTH) and the binary
    search in the sorted keys give the same counts, escapes and point numbers, on a
    sparse covering whose images also land in boxes outside it, outside the domain and
    (admissible part) outside the state space."""
    from vibrojax import transfer

    cover = relative_attractor(henon, HENON_GRID, 12, 32, progress=False)
    part = BoxSet(HENON_GRID, 12, cover.keys[::2])  # every other box: many images miss
    f = vj.Map(lambda z: jax.vmap(henon)(z), batched=True,
               admissible=lambda z: z[:, 0] > -0.9)
    results = {}
    for depth in (transfer.DENSE_LOOKUP_DEPTH, -1):
        monkeypatch.setattr(transfer, "DENSE_LOOKUP_DEPTH", depth)
        assert transfer._locator(part)[1] == (depth >= 12)
        results[depth] = transition_matrix(f, part, 64, progress=False)
    a, b = results.values()
    assert 0.05 < a.escape.mean() < 0.95 and a.escape.max() == 1.0
    assert (a.counts != b.counts).nnz == 0 and a.counts.nnz > len(part)
    np.testing.assert_array_equal(a.n_points, b.n_points)
    np.testing.assert_array_equal(a.escape, b.escape)


def test_targets_locate_keys_in_the_collection_both_ways(monkeypatch):
    """Each image key's position (a dict as the reference): keys of the collection, the
    first and last key of the grid among them, keys not in it, escaped (-1) and
    inadmissible (-2) points; per box the inadmissible ones are counted."""
    from vibrojax import transfer

    keys = np.array([0, 3, 5, 15])
    boxes = BoxSet(UNIT, 4, keys)
    tk = np.array([[0, 3, 5, 15, 1, -1], [-2, 2, 15, -2, 0, 14]])
    where = {int(k): i for i, k in enumerate(keys)}
    for depth in (transfer.DENSE_LOOKUP_DEPTH, -1):
        monkeypatch.setattr(transfer, "DENSE_LOOKUP_DEPTH", depth)
        table, dense, missing = transfer._locator(boxes)
        pos, bad = (np.asarray(a) for a in transfer._targets(table, jnp.asarray(tk), dense))
        np.testing.assert_array_equal(pos, [[where.get(int(k), missing) for k in row] for row in tk])
        np.testing.assert_array_equal(bad, [0, 2])
        assert dense == (depth >= 4) and missing >= len(keys)
