"""experiments/design_optimisation.py: the design optimiser on the drill's smoothed chain.

References outside the code under test: closed-form objectives with known maxima (interior
and at a corner of the bounds) for the projected adam loop; central finite differences for
the coordinate map and for the drill objective's gradient; the momentum identity of
physics.md for the pressing force and the long-orbit impulse rates. The full-size study
and its numbers: README."""

import itertools
import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest
from helpers import png_size

import vibrojax as vj
from vibrojax import drill_analysis as da

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))

import design_optimisation as do

U_START = do.to_unit({"mass_ratio": 200.0, "preload": 10.0, "frequency": 20e3})


class Fake:
    """What ``optimise`` needs of an evaluation, for analytic objectives."""

    def __init__(self, value, grad_u):
        self.value, self.grad_u = float(value), np.asarray(grad_u, float)
        self.escape, self.boxes, self.seconds = 0.0, 0, 0.0


def test_coordinates_map_the_bounds_and_their_jacobian_is_the_finite_difference():
    lo = {k: b.lower for k, b in do.BOUNDS.items()}
    hi = {k: b.upper for k, b in do.BOUNDS.items()}
    np.testing.assert_allclose(do.to_unit(lo), 0.0, atol=1e-15)
    np.testing.assert_allclose(do.to_unit(hi), 1.0, atol=1e-15)
    # the seed's design: log(200/50)/log(8) = 2/3, (10-5)/35 = 1/7, (20-15)/10 = 1/2
    np.testing.assert_allclose(U_START, [2.0 / 3.0, 1.0 / 7.0, 0.5], rtol=1e-14)
    rng = np.random.default_rng(0)
    for u in rng.uniform(0.05, 0.95, (5, 3)):
        p = do.to_params(u)
        np.testing.assert_allclose(do.to_unit(p), u, rtol=1e-13)
        assert p["mass_ratio"] == pytest.approx(50.0 * 8.0 ** u[0], rel=1e-14)
        h = 1e-6
        fd = [(do.to_params(u + h * e)[k] - do.to_params(u - h * e)[k]) / (2 * h)
              for k, e in zip(do.PARAMS, np.eye(3), strict=True)]
        np.testing.assert_allclose(do.unit_jacobian(u), fd, rtol=1e-8)
        m = do.design(u)
        assert (float(m.mass_ratio), float(m.preload), float(m.frequency)) == tuple(p.values())
        assert (m.u0, m.alpha1, m.alpha2) == (10e-6, 0.9, 0.7)  # the rest: the seed's
        F, dF = do.pressing_force(p, 9.81)
        assert F == pytest.approx(da.impulse_identity(m), rel=1e-14)  # (1+mu) g + mu F_A/M
        fdF = [(do.pressing_force({**p, k: p[k] + 1e-4}, 9.81)[0]
                - do.pressing_force({**p, k: p[k] - 1e-4}, 9.81)[0]) / 2e-4 for k in do.PARAMS]
        np.testing.assert_allclose(dF, fdF, rtol=1e-8, atol=1e-9)
    with pytest.raises(ValueError, match="preload"):
        do.to_unit({**lo, "preload": 4.0})
    with pytest.raises(ValueError, match="mass_ratio"):
        do.to_unit({**hi, "mass_ratio": 401.0})


@pytest.mark.parametrize("argv, what", [
    (["--scan", "1"], "--scan"), (["--depth", "0"], "--depth"), (["--steps", "-1"], "--steps"),
    (["--smoothing", "0"], "--smoothing"), (["--lr", "-0.1"], "--lr"),
    (["--orbits", "2", "--impacts", "0"], "--impacts"), (["--noise-u", "0"], "--noise-u"),
])
def test_bad_settings_are_refused(argv, what):
    with pytest.raises(ValueError, match=what):
        do.config(do.parser().parse_args(argv))


def test_projected_adam_finds_an_interior_maximum():
    """J(u) = exp(-sum w_k (u_k - c_k)^2): the maximum is at c (inside the bounds)."""
    c, w = np.array([0.3, 0.6, 0.8]), np.array([4.0, 2.0, 1.0])

    def obj(u):
        J = math.exp(-np.sum(w * (u - c) ** 2))
        return Fake(J, -2.0 * w * (u - c) * J)

    hist = do.optimise(U_START, obj, steps=150, lr=0.05, log=lambda s: None)
    assert len(hist) == 151
    best = max(hist, key=lambda e: e.value)
    assert best.value > 0.999 and hist[-1].value > 0.999
    assert hist[-1].value > hist[0].value


def test_projected_adam_stops_on_the_bounds_at_a_corner_maximum():
    """log J = 2 u_0 + u_1 - u_2: the maximum over [0, 1]^3 is the corner (1, 1, 0); a
    constant gradient makes every adam step lr sign(grad), so with lr = 0.3 the iterates
    overshoot the bounds unless projected, and the last one is exactly the corner."""
    s = np.array([2.0, 1.0, -1.0])
    us = []

    def obj(u):
        us.append(np.array(u))
        J = math.exp(s @ u)
        return Fake(J, s * J)

    hist = do.optimise(np.array([0.5, 0.05, 0.95]), obj, steps=8, lr=0.3, log=lambda s: None)
    us = np.array(us)
    assert np.all((us >= 0.0) & (us <= 1.0))
    np.testing.assert_array_equal(us[-1], [1.0, 1.0, 0.0])
    np.testing.assert_allclose(us[1], [0.8, 0.35, 0.65], rtol=1e-6)  # one step of lr sign(g)
    v = [e.value for e in hist]
    assert all(b >= a for a, b in itertools.pairwise(v))
    assert v[-1] == pytest.approx(math.exp(3.0))


@pytest.mark.slow
def test_drill_objective_gradient_matches_central_differences():
    """On a tiny collection (all 64 boxes of the domain at depth 6, 4 test points each) the
    objective's gradient in u (linear_response's reverse pass chained through dθ/du)
    matches central differences of the objective itself, and adam's first step from the
    seed's design is lr sign(dJ/du). The restricted collection R(U, θ) is the same at all
    these designs (checked), so J is smooth there, but with so few test points one near
    grazing (whose derivative has a 1/sqrt singularity, physics.md) bends J on a scale of
    ~1e-5 in u: the one-sided differences at h = 1e-5 differ by a factor 2 in the preload,
    and the central differences converge to the gradient only below that (measured: at
    h = 1e-7 they agree to 2e-7 relative in all three parameters). At this size a step
    of 0.01 already lowers J (so the ascent is checked at the study's sizes: README)."""
    U = vj.BoxSet.full(da.drill_grid(do.DOMAIN["lower"], do.DOMAIN["upper"]), 6)
    cfg = {"objective": "power", "points": 4, "smoothing": 0.5, "chunk": 256,
           "gradient": "response", "min_kept": 0.0}  # a 64-box grid: keep what keeps mass
    e0 = do.evaluate(U_START, U, cfg, gradient=True)
    assert e0.value > 0 and 0.0 <= e0.escape < 1.0 and e0.boxes + e0.pruned <= len(U)
    np.testing.assert_allclose(e0.grad_u, e0.grad_params * do.unit_jacobian(U_START),
                               rtol=1e-14)
    F = do.pressing_force(e0.params, 9.81)[0]
    assert e0.power_per_force == pytest.approx(e0.value / F, rel=1e-14)
    h = 1e-7  # truncation < 1e-6 relative here; rounding eps J / h ~ 1e-6 J
    for k in range(3):
        ep = do.evaluate(U_START + h * np.eye(3)[k], U, cfg, gradient=True)
        em = do.evaluate(U_START - h * np.eye(3)[k], U, cfg, gradient=True)
        assert ep.boxes == em.boxes == e0.boxes
        fd = (ep.value - em.value) / (2 * h)
        assert e0.grad_u[k] == pytest.approx(fd, rel=1e-5, abs=1e-5 * abs(e0.value)), k
    hist = do.optimise(U_START, lambda u: do.evaluate(u, U, cfg, gradient=True), steps=1,
                       lr=0.01, log=lambda s: None)
    assert hist[0].value == e0.value and len(hist) == 2
    np.testing.assert_allclose(hist[1].u, U_START + 0.01 * np.sign(e0.grad_u), rtol=1e-6)


def test_parameter_noise_is_noise_u_in_the_normalised_coordinates():
    """The noise's standard deviation in θ is noise_u times dθ/du (by central differences
    of to_params, not unit_jacobian), on the three design parameters only."""
    model = do.design(U_START)
    sig = do.parameter_noise(U_START, model, 0.02)
    h = 1e-6
    for i, k in enumerate(do.PARAMS):
        e = h * np.eye(3)[i]
        dtheta = (do.to_params(U_START + e)[k] - do.to_params(U_START - e)[k]) / (2 * h)
        assert float(getattr(sig, k)) == pytest.approx(0.02 * dtheta, rel=1e-6), k
    for k in ("u0", "alpha1", "alpha2", "gravity"):
        assert float(getattr(sig, k)) == 0.0


@pytest.mark.slow
def test_randomized_objective_gradient_on_the_tiny_collection():
    """The default (randomized) gradient on the same tiny collection: the same J (the mean
    is the noise-free chain's), finite standard errors, and noise on the three design
    parameters only (in u: dJ/du = dJ/dθ dθ/du entrywise, as for the pathwise one)."""
    U = vj.BoxSet.full(da.drill_grid(do.DOMAIN["lower"], do.DOMAIN["upper"]), 6)
    cfg = {"objective": "power", "points": 4, "smoothing": 0.5, "chunk": 256,
           "gradient": "randomized", "noise_u": do.NOISE_U, "min_kept": 0.0}
    e = do.evaluate(U_START, U, cfg, gradient=True)
    e_path = do.evaluate(U_START, U, {**cfg, "gradient": "response"}, gradient=True)
    assert e.value == pytest.approx(e_path.value, rel=1e-12)
    assert e_path.grad_stderr_u is None
    assert np.all(np.isfinite(e.grad_u)) and np.all(e.grad_stderr_u > 0)
    np.testing.assert_allclose(e.grad_u, e.grad_params * do.unit_jacobian(U_START), rtol=1e-12)


@pytest.mark.slow
def test_experiment_end_to_end_smoke(tmp_path):
    """The whole script at tiny sizes: it writes the JSON it returns and a PNG; every
    iterate stays within the bounds; the reported
    optimum is the best iterate; the scan and long orbits have their shapes and the
    orbits obey the momentum identity."""
    res = do.main(["--quick", "--depth", "8", "--cover-points", "4", "--points", "2",
                   "--steps", "2", "--scan", "2", "--orbits", "4", "--discard", "20",
                   "--impacts", "400", "--chunk", "256", "--out", str(tmp_path)])
    saved = json.loads((tmp_path / "results.json").read_text())
    assert json.dumps(saved, sort_keys=True) == json.dumps(
        json.loads(json.dumps(res, default=float)), sort_keys=True)
    assert min(png_size(tmp_path / "design_optimisation.png")) > 100
    hist = saved["history"]
    assert len(hist) == 3
    values = [h["value"] for h in hist]
    # no "the objective rises" here: at 2 test points per box the randomized gradient is
    # noise (the ascent itself is checked on analytic objectives above)
    for h in hist:
        assert all(0.0 <= x <= 1.0 for x in h["u"])
        for k, b in do.BOUNDS.items():
            assert b.lower <= h["params"][k] <= b.upper
        assert h["value"] == pytest.approx(h["power"], rel=1e-14)  # objective "power"
    assert saved["optimum"]["value"] == max(values)
    assert saved["improvement"] == pytest.approx(max(values) / values[0] - 1, rel=1e-12)
    sc = saved["scan"]
    assert np.asarray(sc["grid_value"]).shape == (2, 2) and len(sc["line_value"]) == 2
    assert sc["grid_max"] == np.max(sc["grid_value"])
    assert saved["covering"]["union_boxes"] == saved["covering"]["anchor_boxes"][0]
    assert len(vj.io.load_boxes(tmp_path / "covering.npz")) == saved["covering"]["union_boxes"]
    gc = saved["gradient_check"]
    assert gc["gradient_u"] == hist[0]["grad_u"] and len(gc["central_difference_u"]) == 3
    assert 0.0 <= saved["covering"]["optimum_covering_in_union"] <= 1.0
    rows = saved["long_orbits"]["rows"]
    assert len(rows) == 3 * 2 + 1 and rows[-1]["line"] == "start"
    for r in rows:
        assert r["failed_steps"] <= 1e-3 * 4 * 400 and 0.0 <= r["landed_fraction"] <= 1.0
        assert r["rate"] > 0 and r["rate_ci95"] >= 0
        # physics.md: pooled impulse rate = (1 + mu) g + mu F_A/M up to the boundary term,
        # a few per cent over 4 orbits of 400 impacts
        assert abs(r["impulse_rate_rel_error"]) < 0.1
