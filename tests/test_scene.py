"""Scenes (vibrojax.scene): the pick of the simplest model, every refusal, the example scenes.

References independent of the code under test: the expected picks are written out by hand
from the vocabulary table; the fixed oscillator's stable period-1 motion (one impact on each
side per excitation period) is solved by scipy from its two scalar closed-form conditions
(its energy rate and, by central differences of that solution, its derivatives); the rod's
contact force before the first echo is the closed form Z v0 e^(−Zt/m); the momentum
identity of physics.md holds over every orbit window.
"""

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest
from scipy.optimize import fsolve

from vibrojax import cli
from vibrojax import scene as S

SCENES = Path(__file__).resolve().parents[1] / "experiments" / "scenes"
EXAMPLES = {"fixed_oscillator": "FixedOscillator",
            "fixed_oscillator_sensitivity": "FixedOscillator",
            "free_mass": "FreeMassDrill", "free_mass_time_series": "FreeMassDrill",
            "free_mass_sensitivity": "FreeMassDrill",
            "rod_drill": "RodDrill", "rod_strike": "RodDrill"}
RIGID = ["oscillator", "free_mass", "stem"]


def scene(bodies, params=None, analysis="time_series", **opts):
    sc = {"bodies": bodies, **opts}
    return {"scene": sc, "parameters": params or {}, "analysis": {"kind": analysis}}


# ------------------------------------------------------------------------------- the pick


@pytest.mark.parametrize("desc, expected", [
    (scene(RIGID), "FixedOscillator"),
    (scene(RIGID, oscillator="fixed"), "FixedOscillator"),
    (scene(RIGID, stem="rigid"), "FixedOscillator"),
    (scene(RIGID, {"standoff": 2e-4}), "FixedOscillator"),
    (scene(RIGID, {"u0": 5e-6, "alpha1": 0.8, "alpha2": 0.6, "gravity": 9.8}), "FixedOscillator"),
    (scene(RIGID, oscillator="free"), "FreeMassDrill"),
    (scene(RIGID, {"mass_ratio": 50.0}), "FreeMassDrill"),
    (scene(RIGID, {"preload": 0.0}, stem="rigid"), "FreeMassDrill"),
    (scene(RIGID, {"pinch_rule": "simultaneous"}), "FreeMassDrill"),
    (scene(RIGID, stem="elastic"), "RodDrill"),
    (scene(RIGID + ["rock"]), "RodDrill"),
    (scene(RIGID, {"length": 0.3}), "RodDrill"),
    (scene(["free_mass", "stem", "rock"], analysis="strike"), "RodDrill"),
    (scene(["free_mass", "stem", "rock"], {"rock_stiffness": 1e8}, analysis="strike"),
     "RodDrill"),
    (scene(RIGID + ["rock"], {"mass_ratio": 100.0}, oscillator="free"), "RodDrill"),
])
def test_pick_is_the_simplest_model(desc, expected):
    cls, reason = S.pick_model(desc)
    assert cls.__name__ == expected
    assert reason.startswith("the simplest that contains")
    for body in desc["scene"]["bodies"]:
        assert body in reason


def test_reason_names_the_parameter_that_refined_the_pick(capsys):
    _, reason = S.pick_model(scene(RIGID, {"mass_ratio": 50.0}))
    assert "mass_ratio needs oscillator = 'free'" in reason
    _, reason = S.pick_model(scene(RIGID, {"length": 0.3}))
    assert "length needs stem = 'elastic'" in reason


def test_contacts_either_order_and_implied():
    a = S.load_scene(scene(RIGID, contacts=["free_mass-oscillator", "stem-free_mass"]))
    b = S.load_scene(scene(RIGID))
    assert a.contacts == b.contacts == ("oscillator-free_mass", "free_mass-stem")
    c = S.load_scene(scene(RIGID + ["rock"]))
    assert c.contacts == S.CONTACTS


def test_scene_is_frozen_and_toml_equals_dict(tmp_path):
    p = tmp_path / "s.toml"
    p.write_text('[scene]\nbodies = ["oscillator", "free_mass", "stem"]\noscillator = "fixed"\n'
                 '[parameters]\nstandoff = 2e-4\n[analysis]\nkind = "attractor"\ndepth = 9\n')
    a = S.load_scene(p)
    b = S.load_scene({"scene": {"bodies": RIGID, "oscillator": "fixed"},
                      "parameters": {"standoff": 2e-4},
                      "analysis": {"kind": "attractor", "depth": 9}})
    assert dataclasses.replace(a, source=None, name="x") == dataclasses.replace(b, name="x")
    assert a.model == "FixedOscillator" and a.settings["depth"] == 9
    with pytest.raises(dataclasses.FrozenInstanceError):
        a.model = "RodDrill"
    with pytest.raises(TypeError):
        a.parameters["standoff"] = 1.0
    assert S.build_models(a)["model"].standoff == 2e-4


# ------------------------------------------------------------------------------- refusals


@pytest.mark.parametrize("desc, words", [
    (scene(["oscillator", "piston", "stem"]), ["unknown body", "'piston'"]),
    (scene(RIGID, contacts=["oscillator-stem"]), ["unknown contact", "'oscillator-stem'"]),
    (scene(RIGID, contacts=["stem-rock"]), ["'stem-rock'", "'rock'", "does not name"]),
    (scene(RIGID, {"stiffnes": 1.0}), ["unknown parameter", "'stiffnes'", "FixedOscillator",
                                        "standoff"]),
    (scene(RIGID, {"stiffnes": 1.0}, oscillator="free"),
     ["'stiffnes'", "FreeMassDrill", "mass_ratio"]),
    (scene(RIGID, analysis="strike", stem="elastic"), ["'strike'", "'rock'"]),
    (scene(RIGID + ["rock"], analysis="attractor"), ["analysis 'attractor'", "RodDrill",
                                                     "not supported"]),
    (scene(RIGID + ["rock"], analysis="basins"), ["'basins'", "RodDrill"]),
    (scene(RIGID + ["rock"], analysis="sensitivity"), ["'sensitivity'", "RodDrill"]),
    (scene(RIGID, analysis="strike"), ["'strike'", "FixedOscillator"]),
    (scene(RIGID, analysis="spectrum"), ["unknown analysis", "'spectrum'"]),
    (scene(RIGID, oscillator="wobbly"), ["oscillator = 'wobbly'", "'fixed'"]),
    (scene(["free_mass", "stem"], oscillator="fixed"), ["option oscillator", "'oscillator'"]),
    (scene(RIGID, {"rock_stiffness": 1e8}), ["'rock_stiffness'", "'rock'", "does not name"]),
    (scene(RIGID, {"standoff": 1e-4}, oscillator="free"),
     ["'standoff'", "oscillator = 'fixed'", "'free'"]),
    (scene(RIGID, {"standoff": 1e-4, "mass_ratio": 10.0}), ["'standoff'", "'mass_ratio'"]),
    (scene(RIGID, {"alpha1": 0.5}, contacts=["free_mass-stem"]),
     ["'alpha1'", "'oscillator-free_mass'"]),
    (scene(RIGID + ["rock"], oscillator="fixed"), ["no model contains", "oscillator (fixed)",
                                                   "rock"]),
    (scene(["free_mass", "stem"], analysis="performance"), ["'performance'", "'oscillator'"]),
    (scene(RIGID, {"u0": "ten"}), ["u0", "'ten'", "number"]),
])
def test_refusals_name_the_offending_item(desc, words):
    with pytest.raises(ValueError) as e:
        S.load_scene(desc)
    for w in words:
        assert w in str(e.value), (w, str(e.value))


@pytest.mark.parametrize("analysis, words", [
    ({"kind": "attractor", "dpeth": 3}, ["'dpeth'", "depth"]),
    ({"kind": "attractor", "depth": 2.5}, ["depth", "integer"]),
    ({"kind": "performance", "coupling": "one_way"}, ["'coupling'", "RodDrill"]),
    ({"kind": "sensitivity", "wrt": ["mass_ratio"]}, ["'mass_ratio'", "standoff"]),
    ({"kind": "sensitivity", "observable": "power"}, ["observable", "'power'"]),
    ({"kind": "attractor", "lower": [0.0, 1.0]}, ["lower", "1 numbers"]),
])
def test_refusals_of_analysis_options(analysis, words):
    with pytest.raises(ValueError) as e:
        S.load_scene({"scene": {"bodies": RIGID}, "analysis": analysis})
    for w in words:
        assert w in str(e.value), (w, str(e.value))


def test_bad_files_and_values(tmp_path):
    with pytest.raises(ValueError, match="no such file"):
        S.load_scene(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[scene\nbodies = 1")
    with pytest.raises(ValueError, match="not valid TOML"):
        S.load_scene(bad)
    with pytest.raises(ValueError, match="unknown table 'parameter'"):
        S.load_scene({"scene": {"bodies": RIGID}, "parameter": {}, "analysis": {"kind": "basins"}})
    # a value outside the model's range: the model's own message names the field
    sc = S.load_scene(scene(RIGID, {"standoff": 5e-6}))
    with pytest.raises(ValueError, match="standoff"):
        S.build_models(sc)


def test_examples_load_and_pick():
    found = {p.stem for p in SCENES.glob("*.toml")}
    assert set(EXAMPLES) <= found
    assert {"FixedOscillator", "FreeMassDrill", "RodDrill"} == {
        S.load_scene(SCENES / f"{n}.toml").model for n in found}
    for name, model in EXAMPLES.items():
        sc = S.load_scene(SCENES / f"{name}.toml")
        assert sc.model == model, name
        assert sc.analysis in S.MODELS[[m.name for m in S.MODELS].index(model)].analyses


# ------------------------------------------------------------------ the references


def _period1_residual(x, u0, f, d, a1, a2, g):
    """Period-1 motion of the fixed oscillator: the ball leaves the tip at phase φ with ẏ = v,
    falls to the deflector (speed D), rebounds at α2 D and meets the tip one period later at
    the same height with the impact law (1 + α1) p − α1 ẏ⁻ = v, p = u0Ω sin φ."""
    phi, v = x
    om, per = 2 * math.pi * f, 1 / f
    h0 = d - u0 * math.cos(phi)
    D = math.sqrt(v * v + 2 * g * h0)
    s = per - (v + D) / g
    return [(a2 * D * s - 0.5 * g * s * s - h0) / h0,
            (1 + a1) * u0 * om * math.sin(phi) - a1 * (a2 * D - g * s) - v]


def period1_energy_rate(u0=10e-6, f=20e3, d=100e-6, a1=0.9, a2=0.7, g=9.81):
    x = fsolve(_period1_residual, [4.0, -5.0], args=(u0, f, d, a1, a2, g), xtol=1e-13)
    assert np.max(np.abs(_period1_residual(x, u0, f, d, a1, a2, g))) < 1e-10
    D2 = x[1] ** 2 + 2 * g * (d - u0 * math.cos(x[0]))
    return 0.5 * (1 - a2 * a2) * D2 * f


def period1_gradient(name, rel=1e-6):
    base = {"u0": 10e-6, "d": 100e-6, "a1": 0.9, "a2": 0.7}
    h = rel * base[name]
    hi, lo = dict(base), dict(base)
    hi[name] += h
    lo[name] -= h
    return (period1_energy_rate(**hi) - period1_energy_rate(**lo)) / (2 * h)


# --------------------------------------------------------------- the examples, quick


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """Each example's quick run, once per module (the runs share compiled kernels)."""
    cache = {}
    root = tmp_path_factory.mktemp("scenes")

    def get(name):
        if name not in cache:
            out = root / name
            res = S.run_scene(SCENES / f"{name}.toml", out, quick=True, verbose=False)
            cache[name] = (res, out)
        return cache[name]
    return get


def _files(res, out, png):
    assert (out / "results.json").is_file() and (out / png).stat().st_size > 10_000
    assert json.loads((out / "results.json").read_text())["model"] == res["model"]
    assert res["quick"] is True


def test_fixed_oscillator_attractor_example(runs):
    """The quick covering holds the period-1 motion: one plunger impact per excitation period
    and its energy rate, both from the scipy reference, within the coarse depth's error."""
    res, out = runs("fixed_oscillator")
    _files(res, out, "attractor.png")
    r = res["results"]
    assert 0 < r["boxes"] < 2 ** res["settings"]["depth"]
    real = [a for a in r["attractors"] if not a["chatter"]]
    assert len(real) == 1
    a = real[0]
    assert a["impact_rate_per_s"] == pytest.approx(20e3, rel=5e-3)
    assert a["deflector_hit_rate_per_s"] == pytest.approx(20e3, rel=5e-3)
    assert a["energy_rate_W_per_kg"] == pytest.approx(period1_energy_rate(), rel=0.02)


def test_rod_strike_example(runs):
    """One strike: energy balance to rounding; before the first echo the step-mean contact
    force is the mean of Z v0 e^(−Zt/m) over each step (closed form)."""
    res, out = runs("rod_strike")
    _files(res, out, "strike.png")
    r = res["results"]
    assert abs(r["energy_balance_residual_J"]) < 1e-12 * r["input_energy_J"]
    assert 0 < r["fraction"] < 1 and 0 <= r["restitution"] < 1
    Z, m, tau, v0 = r["impedance_kg_per_s"], res["ball_mass_kg"], r["cell_time_s"], r["v0"]
    t = np.asarray(r["early_times_s"])
    mean = Z * v0 * (m / (Z * tau)) * np.exp(-Z * t / m) * -np.expm1(-Z * tau / m)
    np.testing.assert_allclose(r["early_top_force_N"], mean, rtol=1e-9)


@pytest.mark.slow
def test_free_mass_performance_example(runs):
    """Ensemble rates with intervals; the momentum identity of physics.md over every orbit's
    window (Σ impulses = ((1+μ)g + μF_A/M)T + [ẏ + μẋ]) to rounding."""
    res, out = runs("free_mass")
    _files(res, out, "performance.png")
    r = res["results"]
    assert r["orbits"] == 16 and r["failed_orbits"] == 0
    assert r["momentum_residual_max"] < 1e-10
    for k in ("impact_rate_per_s", "impulse_rate_N_per_kg", "energy_rate_W_per_kg"):
        v, (lo, hi) = r[k]["value"], r[k]["ci95"]
        assert 0 < lo < v < hi
    assert r["energy_rate_W"]["value"] == pytest.approx(
        r["energy_rate_W_per_kg"]["value"] * res["ball_mass_kg"], rel=1e-12)
    f = r["rested_fraction"]
    assert 0 <= f["value"] <= 1 and f["ci95"][0] <= f["value"] <= f["ci95"][1]


@pytest.mark.slow
def test_free_mass_time_series_example(runs):
    res, out = runs("free_mass_time_series")
    _files(res, out, "time_series.png")
    r = res["results"]
    assert r["steps"] > 10 and r["time_s"] >= 0.02  # quick: t_end capped at 20 ms
    assert set(r["status_counts"]) <= {"OK", "GRAZING", "STICKING", "CARRIED", "PINCH",
                                       "LANDED"}
    assert abs(r["momentum_residual"]) < 1e-10 * r["deflector_impulse"]
    assert 0 < r["mean_oscillator_height_m"] < 0.01


def test_cli_scene(tmp_path, capsys):
    rc = cli.main(["scene", str(SCENES / "rod_strike.toml"), "--quick", "--out", str(tmp_path)])
    assert rc == 0
    printed = capsys.readouterr().out
    assert "model: RodDrill (the simplest that contains" in printed
    assert str(tmp_path / "results.json") in printed and (tmp_path / "strike.png").is_file()
    bad = tmp_path / "bad.toml"
    bad.write_text('[scene]\nbodies = ["oscillator", "free_mass", "stem", "rock"]\n'
                   '[analysis]\nkind = "attractor"\n')
    assert cli.main(["scene", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "analysis 'attractor'" in err and "RodDrill" in err


@pytest.mark.slow
def test_fixed_oscillator_sensitivity_example(runs):
    """The gradient of the energy rate on the period-1 motion against the scipy reference's
    central differences (quick: depth 10, 8 points; a few per cent), and against central
    differences of the smoothed average itself (to their truncation error)."""
    res, out = runs("fixed_oscillator_sensitivity")
    _files(res, out, "sensitivity.png")
    r = res["results"]
    assert r["model_mode"] == "forward"
    assert r["mean"] == pytest.approx(period1_energy_rate(), rel=0.01)
    names = {"alpha2": "a2", "standoff": "d", "alpha1": "a1", "u0": "u0"}
    assert set(r["gradient"]) == {"alpha2", "standoff"}  # quick: the first two of wrt
    for k, g in r["gradient"].items():
        assert g == pytest.approx(period1_gradient(names[k]), rel=0.05), k
        assert g == pytest.approx(r["finite_differences"][k], rel=1e-5), k


@pytest.mark.slow
def test_free_mass_sensitivity_example(tmp_path):
    """The drill's impulse-rate gradient (randomized parameters) against the momentum
    identity of physics.md: d/d(preload, gravity, alpha2) = (mu, 1 + mu, 0) exactly. At the
    example's full size (depth 12, 8 points: about 40 s) each must lie within 4 of its
    standard errors, which must be small enough to tell mu from 0 (pathwise gradients of
    such chains are off by one to two orders of magnitude: README, "Derivatives")."""
    res = S.run_scene(SCENES / "free_mass_sensitivity.toml", tmp_path, verbose=False)
    assert (tmp_path / "results.json").is_file() and (tmp_path / "sensitivity.png").is_file()
    r = res["results"]
    assert r["estimator"] == "randomized" and r["parameter_smoothing"] == 0.05
    mu = 2.0
    assert r["mean"] == pytest.approx((1 + mu) * 9.81 + mu * 10.0, rel=0.01)
    for k, exact in {"preload": mu, "gravity": 1 + mu, "alpha2": 0.0}.items():
        se = r["gradient_stderr"][k]
        assert abs(r["gradient"][k] - exact) < 4 * se, (k, r["gradient"][k], se)
    assert r["gradient_stderr"]["preload"] < mu / 4


@pytest.mark.slow
def test_rod_drill_example(runs):
    """Both couplings: positive rates; two-way, the rock takes at most what the blows bring."""
    res, out = runs("rod_drill")
    _files(res, out, "performance.png")
    for side in ("one_way", "two_way"):
        r = res["results"][side]
        assert r["orbits"] == 2 and r["impact_rate_per_s"]["value"] > 0
    rows = res["results"]["two_way"]["per_orbit"]
    for row in rows:
        assert 0 <= row["rock_energy"] <= row["ball_energy"] * (1 + 1e-9) + 1e-15
    one = res["results"]["one_way"]
    assert one["blow_rate_per_s"]["value"] > 0 and one["rock_power_W"]["value"] > 0


@pytest.mark.slow
def test_fixed_oscillator_basins_and_performance(tmp_path):
    """Basins: fractions and escape add to one; performance from uniform states after a long
    discard: the ball's momentum balance over every window to rounding (the survivors mix the
    period-1 motion with the slowly leaking chaotic saddle, so their rates have no closed
    form)."""
    base = {"bodies": RIGID, "oscillator": "fixed"}
    b = S.run_scene({"scene": base, "analysis": {"kind": "basins"}}, tmp_path / "b",
                    quick=True, verbose=False)["results"]
    assert sum(b["fractions"]) + b["escape_fraction"] == pytest.approx(1.0, abs=1e-12)
    assert all(0 <= x <= 1 for x in b["fractions"]) and max(b["fractions"]) > 0.1
    p = S.run_scene({"scene": base, "analysis": {"kind": "performance", "initial": "uniform",
                                                 "orbits": 64, "discard": 3000, "steps": 200}},
                    tmp_path / "p", verbose=False)["results"]
    assert p["momentum_residual_max"] < 1e-9
    assert p["impact_rate_per_s"]["value"] > 0
    assert p["plunger_impulse_rate_N_per_kg"]["value"] < 0


# ------------------------------------------- the user-facing numbers, on hand-made input


def _window(**over):
    """Four orbits' window sums (no map run): times 1, 2, 0 and 1 s (the third window is
    empty: it counts as an orbit but not in the rates), impulses 2, 6, 0, 4 m/s, ..."""
    w = {"time": np.array([1.0, 2.0, 0.0, 1.0]), "steps": np.array([10.0, 30.0, 0.0, 20.0]),
         "impulse": np.array([2.0, 6.0, 0.0, 4.0]), "energy": np.array([1.0, 1.0, 0.0, 2.0]),
         "hits": np.array([5.0, 5.0, 0.0, 10.0]), "plunger_impulse": np.zeros(4),
         "rested": np.array([False, True, True, False]),
         "failed": np.array([False, False, False, True]),
         "momentum_residual": np.array([1e-12, np.nan, 3e-12, 2e-12]), "seconds": 0.25}
    w.update(over)
    return S.Window(**w)


def _wilson_by_hand(k, n, z=1.96):
    p = k / n
    c = (p + z * z / (2 * n)) / (1 + z * z / n)
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return [c - h, c + h]


def test_ensemble_rates_of_a_hand_made_window():
    # ratios of sums over the three orbits with a window (4 s): 60 contacts, 12 m/s, 4 J/kg
    # and 20 hits; SI rates are the per-kg ones times the 3 g ball, intervals included
    r = S.ensemble_rates(_window(), 3e-3)
    for key, value in (("impact_rate_per_s", 15.0), ("impulse_rate_N_per_kg", 3.0),
                       ("energy_rate_W_per_kg", 1.0), ("deflector_hit_rate_per_s", 5.0)):
        assert r[key]["value"] == pytest.approx(value, rel=1e-14) and r[key]["orbits"] == 3
        lo, hi = r[key]["ci95"]
        assert lo < value < hi
    for si, per_kg in (("impulse_rate_N", "impulse_rate_N_per_kg"),
                       ("energy_rate_W", "energy_rate_W_per_kg")):
        assert r[si]["value"] == pytest.approx(3e-3 * r[per_kg]["value"], rel=1e-14)
        np.testing.assert_allclose(r[si]["ci95"], 3e-3 * np.array(r[per_kg]["ci95"]),
                                   rtol=1e-14)
        assert r[si]["orbits"] == 3
    assert "plunger_impulse_rate_N_per_kg" not in r  # the free oscillator has none
    assert r["orbits"] == 4 and r["failed_orbits"] == 1
    assert r["rested_fraction"]["value"] == 0.5
    np.testing.assert_allclose(r["rested_fraction"]["ci95"], _wilson_by_hand(2, 4), rtol=1e-14)
    assert r["mean_window_s"] == 1.0 and r["mean_window_steps"] == 15.0
    assert r["momentum_residual_max"] == 3e-12  # the NaN (no window) left out
    assert r["loop_seconds"] == 0.25
    # the fixed oscillator's plunger impulse (-4 m/s over 4 s) gets its own rate
    p = S.ensemble_rates(_window(plunger_impulse=np.array([-1.0, -2.0, 0.0, -1.0])), 3e-3)
    assert p["plunger_impulse_rate_N_per_kg"]["value"] == pytest.approx(-1.0, rel=1e-14)
    # no orbit with a window: no rates, and None (not 0) in the SI ones too
    e = S.ensemble_rates(_window(time=np.zeros(4), momentum_residual=np.full(4, np.nan)), 3e-3)
    assert e["impulse_rate_N"] == {"value": None, "ci95": [None, None], "orbits": 0}
    assert e["momentum_residual_max"] is None and e["mean_window_s"] == 0.0


def test_rod_rates_of_hand_made_rows():
    # three two-way rows (3 s, 60 contacts, 12 blows, 0.8 J and 0.04 N s into the rock,
    # 2 J of blows, 0.6 s of wall time); the third orbit struck nothing
    rows = [{"time": 0.5, "steps": 10, "blows": 4, "rock_energy": 0.2, "rock_impulse": 0.01,
             "ball_energy": 1.0, "restitution": 0.3, "seconds": 0.1},
            {"time": 1.5, "steps": 20, "blows": 8, "rock_energy": 0.6, "rock_impulse": 0.03,
             "ball_energy": 1.0, "restitution": 0.5, "seconds": 0.3},
            {"time": 1.0, "steps": 30, "blows": 0, "rock_energy": 0.0, "rock_impulse": 0.0,
             "ball_energy": 0.0, "restitution": math.nan, "seconds": 0.2}]
    r = S.rod_rates(rows)
    for key, value, orbits in (("impact_rate_per_s", 20.0, 3), ("blow_rate_per_s", 4.0, 3),
                               ("rock_power_W", 0.8 / 3, 3), ("rock_impulse_rate_N", 0.04 / 3, 3),
                               ("rock_fraction_per_blow", 0.4, 2)):  # 0.8 J of 2 J of blows
        assert r[key]["value"] == pytest.approx(value, rel=1e-13), key
        assert r[key]["orbits"] == orbits, key
    assert r["orbits"] == 3 and r["mean_window_s"] == pytest.approx(1.0, rel=1e-15)
    assert r["steps_per_s_sequential"] == pytest.approx(100.0, rel=1e-13)
    assert r["restitution"]["mean"] == pytest.approx(0.4, rel=1e-14)
    assert r["restitution"]["n"] == 2
    # one-way rows carry no restitution
    one = S.rod_rates([{k: v for k, v in row.items() if k != "restitution"} for row in rows])
    assert "restitution" not in one and one["blow_rate_per_s"]["value"] == pytest.approx(4.0)


def _orbit(n, **info):
    """An orbit of n steps (no map run): times 0, 1, ..., states numbered by step, and
    ImpactInfo arrays of length n that say nothing but what is given."""
    from vibrojax.models.free_mass import FreeMassDrill, ImpactInfo
    from vibrojax.simulate import Orbit

    base = {f: np.zeros(n) for f in ImpactInfo._fields}
    base.update(rest_time=np.full(n, np.inf), pinch_time=np.full(n, np.inf),
                status=np.zeros(n, np.int32), flight_time=np.arange(n) + 0.5)
    for k, v in info.items():
        base[k] = base[k].copy()
        for i, x in v.items():
            base[k][i] = x
    states = np.repeat(np.arange(n + 1.0)[:, None], 4, axis=1)
    return Orbit(np.arange(n + 1.0), states, ImpactInfo(**base), FreeMassDrill())


def test_bouncing_part_stops_before_the_first_rest():
    from vibrojax.models.free_mass import Status

    cases = [({}, 8),  # never at rest: the whole orbit
             ({"rest_time": {3: 1e-4}}, 3),  # at rest in step 3: steps 0-2 kept
             ({"pinch_time": {5: 2e-5}, "rest_time": {6: 0.0}}, 5),
             ({"status": {4: Status.LANDED, 6: Status.PINCH}}, 4),
             ({"status": {2: Status.STICKING, 3: Status.PINCH}}, 3),  # sticking is not rest
             ({"rest_time": {0: 0.0}}, 1)]  # at rest at once: one step is kept
    for info, k in cases:
        orbit = _orbit(8, **info)
        b = S.bouncing_part(orbit)
        assert len(b) == k, info
        np.testing.assert_array_equal(b.times, np.arange(k + 1.0))
        np.testing.assert_array_equal(b.states[:, 0], np.arange(k + 1.0))
        np.testing.assert_array_equal(b.info.flight_time, np.arange(k) + 0.5)
        assert len(b.info.status) == k and b.model is orbit.model


def test_to_json_by_hand():
    v = {"a": np.array([1.0, np.nan, 2.5]), 3: (np.int64(7), np.float32(0.5), -np.inf),
         "flag": np.bool_(True), "n": np.int32(4), "s": "text", "none": None,
         "nested": [{"x": float("nan")}, np.array([[1, 2]], np.int64)], "t": True}
    out = S.to_json(v)
    assert out == {"a": [1.0, None, 2.5], "3": [7, 0.5, None], "flag": True, "n": 4,
                   "s": "text", "none": None, "nested": [{"x": None}, [[1, 2]]], "t": True}
    assert type(out["flag"]) is bool and type(out["t"]) is bool
    assert type(out["n"]) is int and type(out["3"][0]) is int and type(out["3"][1]) is float
    assert json.loads(json.dumps(out, allow_nan=False)) == out


def test_build_models_puts_each_parameter_on_its_model():
    fo = S.build_models(scene(RIGID, {"standoff": 2e-4, "alpha2": 0.6}))
    assert type(fo["model"]).__name__ == "FixedOscillator"
    assert fo["model"].standoff == 2e-4 and fo["model"].alpha2 == 0.6
    assert fo["ball_mass"] == S.DEFAULT_BALL_MASS == 3e-3
    fm = S.build_models(scene(RIGID, {"mass_ratio": 50.0, "ball_mass": 5e-3}))
    assert type(fm["model"]).__name__ == "FreeMassDrill"
    assert fm["model"].mass_ratio == 50.0 and fm["ball_mass"] == 5e-3
    rod = S.build_models(scene(RIGID + ["rock"], {"mass_ratio": 80.0, "u0": 8e-6,
                                                  "length": 0.3, "ball_mass": 4e-3}))
    assert type(rod["model"]).__name__ == "RodDrill"
    assert rod["model"].length == 0.3 and rod["model"].ball_mass == 4e-3
    assert rod["model"].n_cells == 200  # the scene's default, not the rod's 400
    assert rod["drill"].mass_ratio == 80.0 and rod["drill"].u0 == 8e-6
    assert rod["ball_mass"] == 4e-3
    n = S.build_models(scene(RIGID + ["rock"], {"n_cells": 50}))
    assert n["model"].n_cells == 50
