"""The set-oriented engine on the drill's impact map (seed Sec. 3.3).

One covering of the seed example's domain Q (vibrojax.drill_analysis.EXAMPLE_DOMAIN) at
depth 16 with 16 Monte Carlo points per box (about 20 000 boxes) is shared by the tests.
"""

import math
import os
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import SEED_Z0, png_size

import vibrojax as vj
from vibrojax import drill_analysis as da
from vibrojax.boxes import BoxGrid, BoxSet, MonteCarlo
from vibrojax.io import load_boxes, load_header, load_transfer, save_boxes, save_transfer
from vibrojax.transient import seed_like_states

DEPTH = 16
POINTS = MonteCarlo(16)
CHUNK = 2**15
ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def drill():
    model = vj.FreeMassDrill()
    f = da.box_map(model)
    boxes = vj.relative_attractor(f, da.drill_grid(), DEPTH, POINTS, progress=False, chunk=CHUNK)
    T = vj.transition_matrix(f, boxes, POINTS, progress=False, chunk=CHUNK)
    orbit = vj.simulate(model, SEED_Z0, t_end=3.0)
    return {"model": model, "f": f, "boxes": boxes, "T": T, "orbit": orbit}


def test_covering_contains_the_orbits_after_their_transient(drill):
    # Orbits of the seed's kind: some hundreds to thousands of bouncing impacts, then the
    # ball lies still and the oscillator hops. The transient is chaotic: its length and the
    # few boxes one orbit visits move with any change of rounding (0.1-2 s for the seed's
    # own orbit), so the fraction outside is taken over an ensemble: 64 orbits, 100
    # impacts dropped as the transient into A_Q, the next 1400 kept where they lie in Q.
    model, boxes = drill["model"], drill["boxes"]
    f = jax.jit(vj.impact_map)
    z = jnp.asarray(seed_like_states(64, seed=5, model=model))
    states, landed = [], []
    for i in range(1500):
        z, info = f(model, z)
        if i >= 100:
            states.append(np.asarray(z))
            landed.append(np.asarray(info.status) == int(vj.Status.LANDED))
    states, landed = np.concatenate(states), np.concatenate(landed)
    lo, hi = np.array(da.EXAMPLE_DOMAIN["lower"]), np.array(da.EXAMPLE_DOMAIN["upper"])
    in_q = np.all((states[:, 1:] >= lo) & (states[:, 1:] < hi), axis=1)
    assert in_q.mean() > 0.9 and landed.sum() > 1000  # bouncing and hopping states both
    inside = boxes.contains(states[in_q])
    # Not all: the selection keeps a box only if an image of one of the (16) random test
    # points of the boxes around it lands there, and boxes that the natural measure
    # hardly visits can be missed (0.2-0.4 % of single orbits' states measured before,
    # ordinary impacts in such boxes). Hence at most 1 %.
    missed = int((~inside).sum())
    assert missed <= 0.01 * inside.size, f"{missed} of {inside.size} orbit states outside"
    assert not inside[landed[in_q]].size or inside[landed[in_q]].mean() > 0.99
    assert len(boxes) < 0.5 * 2**DEPTH


def _max_sin(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """max of sin over [lo, hi] (hi - lo < 2 pi)."""
    m = np.maximum(np.sin(lo), np.sin(hi))
    k = np.ceil((lo - np.pi / 2) / (2 * np.pi))  # a maximum pi/2 + 2 pi k inside?
    return np.where(np.pi / 2 + 2 * np.pi * k <= hi, 1.0, m)


def test_every_box_meets_the_admissible_states(drill):
    # images are post-contact states: ball not moving into the plunger, ydot <= xdot +
    # u0 Omega sin(phi), and above the deflector, x >= u0 cos(phi). Every kept box is hit
    # by an image, so it must meet both half-spaces, up to its size.
    model, boxes = drill["model"], drill["boxes"]
    c, r = boxes.centers(), boxes.radius
    w = float(model.u0) * float(model.omega)
    lo, hi = c[:, 0] - r[0], c[:, 0] + r[0]
    slack = (c[:, 2] + r[2]) + w * _max_sin(lo, hi) - (c[:, 3] - r[3])
    assert slack.min() >= 0.0
    min_cos = -_max_sin(lo - np.pi / 2, hi - np.pi / 2)  # -cos(p) = sin(p - pi/2)
    assert np.all((c[:, 1] + r[1]) - float(model.u0) * min_cos >= 0.0)
    # the constraint is active: the covering reaches the line ydot = xdot + u0 Omega sin
    assert np.quantile(slack, 0.01) < 2 * (r[2] + r[3] + w)


def test_invariant_measure_gives_the_momentum_identity(drill):
    # Under an invariant measure E[impulse] / E[flight time] = (1 + mu) g + mu F_A/M
    # (physics.md). Per step impulse = R T + (P' - P) with P = ydot + mu xdot, so for the
    # Ulam measure the rate differs from R by exactly the residual (E[P'] - E[P]) / E[T]:
    # that equality checks the bookkeeping of every impulse to rounding. The residual is
    # the resolution error; a priori it is only bounded by the spread of P over a box
    # divided by E[T] (more than 100 % here: mu r_xdot = 31 m/s against R E[T] = 4.6
    # m/s), because the heavy oscillator's velocity moves by ~0.03 m/s per impact, much
    # less than a box (0.31 m/s here). Measured with 32 points/box: +5.6 % at depth 12,
    # -1.6 % at 18, -0.1 % at 20; here (depth 16, 16 points) +1.7 %, and -2.7 %, -2.1 %
    # with two other test-point seeds. The tolerance, 8 %, is three times that spread.
    model, T, orbit = drill["model"], drill["T"], drill["orbit"]
    R = da.impulse_identity(model)
    # R against the map's own impulses along the fixture's orbit: sum J = R sum T + dP
    Z, mu_ = orbit.states, float(model.mass_ratio)
    dP = (Z[-1, 3] + mu_ * Z[-1, 2]) - (Z[0, 3] + mu_ * Z[0, 2])
    J, Tf = np.asarray(orbit.info.deflector_impulse), np.asarray(orbit.info.flight_time)
    assert math.isclose(J.sum(), R * Tf.sum() + dP, rel_tol=1e-9)
    atts = vj.attractors(T, max_escape=0.01)
    main = max(atts, key=len)
    assert len(main) > 0.5 * len(T)
    mu = vj.invariant_measure(T, main)
    rates = da.drilling_rates(T, mu)
    assert abs(rates["impulse_rate"] - R - rates["momentum_residual"]) < 1e-9 * R
    assert abs(rates["impulse_rate"] / R - 1.0) < 0.08, rates
    assert 1e-4 < rates["mean_flight_time_s"] < 1e-2
    # the other closed classes are chatter boxes: microsecond steps, few test points
    for a in atts:
        if a is not main:
            assert T.mean("flight_time", _uniform(T, a)) < 1e-5


def _uniform(T, a):
    w = np.zeros(len(T))
    w[a] = 1.0
    return w


@pytest.mark.slow
def test_hopping_regime_meets_the_identity_within_its_rigorous_bound():
    # Ball at rest, oscillator hopping: a map of the release phase (one dimension, so
    # the boxes are fine). There P = mu xdot = -mu u0 Omega sin(phi) is Lipschitz in phi
    # with constant mu u0 Omega, so |rate - R| <= 2 mu u0 Omega r_phi / E[T] (r_phi the
    # box half width) for the Ulam measure of a closed class.
    model = vj.FreeMassDrill()
    grid = BoxGrid([0.0], [2 * np.pi], periodic=[True])
    f = da.release_map(model)
    boxes = BoxSet.full(grid, 10)
    T = vj.transition_matrix(f, boxes, MonteCarlo(32), progress=False)
    atts = vj.attractors(T)
    assert len(atts) == 1
    mu = vj.invariant_measure(T, atts[0])
    rates = da.drilling_rates(T, mu)
    R = da.impulse_identity(model)
    bound = 2 * 200 * model.u0 * model.omega * boxes.radius[0] / rates["mean_flight_time_s"]
    assert abs(rates["impulse_rate"] - R) <= bound
    assert abs(rates["impulse_rate"] - R - rates["momentum_residual"]) < 1e-9 * R
    assert rates["landing_probability_per_step"] == 1.0
    assert 0.05 < rates["mean_flight_time_s"] < 0.15  # hops of a tenth of a second


@pytest.mark.slow
def test_transient_escape_rate_is_finite(drill):
    model, boxes = drill["model"], drill["boxes"]
    fs = da.box_map(model, absorb_landing=True, observables=False)
    Ts = vj.transition_matrix(fs, boxes, POINTS, progress=False, chunk=CHUNK)
    closed = vj.attractors(Ts, 0.0)  # chatter artefacts only: nothing bounces for ever
    T = drill["T"]
    for a in closed:
        assert T.mean("flight_time", _uniform(T, a)) < 1e-5
    kappa = vj.escape_rate(Ts, closed)
    life = vj.mean_lifetime(Ts, closed)
    assert 0 < kappa < 0.05 and math.isclose(life, 1 / (1 - math.exp(-kappa)), rel_tol=1e-9)
    nu = vj.conditionally_invariant_measure(Ts, closed)
    assert math.isclose(nu.sum(), 1.0) and np.all(nu >= 0)


def test_drill_covering_round_trip_with_model_in_meta(drill, tmp_path):
    model, boxes, T = drill["model"], drill["boxes"], drill["T"]
    meta = {"model": model.to_dict(), "domain": boxes.grid.to_dict()}
    save_boxes(tmp_path / "cov", boxes, meta, points=POINTS)
    assert load_boxes(tmp_path / "cov") == boxes
    header = load_header(tmp_path / "cov")
    assert vj.FreeMassDrill(**header["meta"]["model"]) == model
    assert header["depth"] == DEPTH and header["points"] == POINTS.to_dict()
    assert BoxGrid.from_dict(header["domain"]) == da.drill_grid()
    save_transfer(tmp_path / "T", T, meta)
    U = load_transfer(tmp_path / "T")
    assert U.boxes == boxes and (U.counts != T.counts).nnz == 0
    for name in da.OBSERVABLES:
        np.testing.assert_array_equal(U.observables[name], T.observables[name])


def _cli(*args, cwd, cache):
    # a persistent compilation cache lets 'matrix' reuse the kernel 'attractor' compiled
    env = dict(os.environ, JAX_ENABLE_X64="1", JAX_PLATFORMS="cpu",
               JAX_COMPILATION_CACHE_DIR=str(cache), JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0")
    return subprocess.run([sys.executable, "-m", "vibrojax", *args], env=env, cwd=cwd,
                          capture_output=True, text=True, timeout=300, check=False)


@pytest.mark.slow
def test_cli_end_to_end(tmp_path):
    out, cache = tmp_path / "cli", tmp_path / "jax_cache"
    r = _cli("attractor", "--depth", "6", "--points", "4", "--chunk", "512", "--out", str(out),
             "--no-progress", cwd=ROOT, cache=cache)
    assert r.returncode == 0, r.stderr
    written = [Path(p) for p in r.stdout.split()]
    assert {p.name for p in written} == {"covering.npz", "covering_fig8.png", "covering_fig9.png"}
    assert all(min(png_size(p)) > 0 for p in written if p.suffix == ".png")
    assert (out / "covering.json").exists()
    cov = load_boxes(out / "covering")
    assert cov.depth == 6 and cov.grid == da.drill_grid() and 0 < len(cov) < 2**6
    assert load_header(out / "covering")["points"] == MonteCarlo(4, seed=0).to_dict()
    r = _cli("matrix", str(out / "covering.npz"), "--chunk", "512", "--no-progress", cwd=ROOT,
             cache=cache)
    assert r.returncode == 0, r.stderr
    assert Path(r.stdout.split()[0]) == out / "transfer.npz"
    T = load_transfer(out / "transfer")
    assert load_header(out / "transfer")["meta"]["model"] == vj.FreeMassDrill().to_dict()
    assert T.boxes == cov and "deflector_impulse" in T.observables
    np.testing.assert_array_equal(T.n_points, 4)  # the covering's 4 points per box
    assert np.all(T.escape >= 0) and np.all(T.escape <= 1)
    np.testing.assert_array_equal(np.asarray(T.counts.sum(axis=1)).ravel(), T.kept)
    r = _cli("basins", str(out / "transfer.npz"), "--project", "ydot", "x", cwd=ROOT, cache=cache)
    assert r.returncode == 0, r.stderr
    names = {Path(p).name for p in r.stdout.split()}
    assert names == {"basins.npz", "basins.json", "basins.png"}
    assert min(png_size(out / "basins.png")) > 0
    assert load_header(out / "covering")["meta"]["domain_choice"] == "example"


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["matrix", "{tmp}/missing.npz"], "no such covering file"),
        (["basins", "{tmp}/missing.npz"], "no such transfer file"),
        (["attractor", "--domain", "0", "1", "2", "1", "0", "1"], "lower < upper for xdot"),
        (["attractor", "--domain", "0", "1", "2"], "takes 6 numbers"),
        (["attractor", "--domain", "0", "1", "a", "3", "0", "1"], "not numbers"),
        (["attractor", "--alpha1", "1.5"], "alpha1"),
        (["matrix", "{tmp}/foreign.npz"], "not a vibrojax result file"),
    ],
)
def test_cli_reports_bad_input(tmp_path, capsys, args, message):
    from vibrojax.cli import main

    (tmp_path / "foreign.npz").write_bytes(b"not a zip file")
    assert main([a.format(tmp=tmp_path) for a in args] + []) == 2
    assert message in capsys.readouterr().err


def test_cli_refuses_model_flags_that_contradict_the_covering(tmp_path, capsys):
    from vibrojax.cli import main

    save_boxes(tmp_path / "cov", BoxSet.full(da.drill_grid(), 2),
               {"model": vj.FreeMassDrill().to_dict()}, points=MonteCarlo(2))
    assert main(["matrix", str(tmp_path / "cov.npz"), "--mass-ratio", "10"]) == 2
    assert "differ" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["attractor", "--depth", "-1"])


def test_release_states_are_fixed_by_their_construction():
    model = vj.FreeMassDrill()
    z = da.release_states(model, jnp.asarray([5.0, 6.0]))
    assert np.asarray(da.admissible(model)(z)).all()
    np.testing.assert_allclose(np.asarray(z)[:, 3], 0.0)


@pytest.mark.slow
def test_deeper_covering_tightens_containment_and_identity():
    # depth 18, 32 points per box (the default of experiments/attractor.py), ~90 s:
    # 13 of 6356 orbit states missed there, impulse rate -1.6 % off the identity
    model = vj.FreeMassDrill()
    f = da.box_map(model)
    pts = MonteCarlo(32)
    boxes = vj.relative_attractor(f, da.drill_grid(), 18, pts, progress=False)
    orbit = vj.simulate(model, SEED_Z0, t_end=3.0)
    states = orbit.states[100:]
    assert (~boxes.contains(states)).sum() <= 0.005 * len(states)
    T = vj.transition_matrix(f, boxes, pts, progress=False)
    main = max(vj.attractors(T, max_escape=0.01), key=len)
    rates = da.drilling_rates(T, vj.invariant_measure(T, main))
    assert abs(rates["impulse_rate"] / da.impulse_identity(model) - 1.0) < 0.03


def test_suggested_domain_holds_the_orbit(drill):
    model = drill["model"]
    dom = da.suggest_domain(model, t_end=3.0)
    grid = da.drill_grid(dom["lower"], dom["upper"])
    s = drill["orbit"].states
    assert np.all((s[:, 1:] >= grid.lower[1:]) & (s[:, 1:] < grid.upper[1:]))
    assert dom["lower"][0] == -model.u0 and dom["upper"][1] > model.u0 * model.omega
