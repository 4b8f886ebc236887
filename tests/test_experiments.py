"""Smoke runs of the design-study experiments at tiny sizes: they run, write their PNG and
JSON, and what they record holds the momentum identity (the full studies: README)."""

import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))


def test_mass_study_smoke(tmp_path):
    import mass_study

    res = mass_study.main(["--values", "3", "--ics", "2", "--discard", "5", "--perf-values", "2",
                           "--perf-ics", "4", "--perf-discard", "5", "--perf-impacts", "200",
                           "--coverings", "0", "--out", str(tmp_path)])
    for name in ("mass_study.json", "mass_study_bifurcation.png", "mass_study_performance.png"):
        assert (tmp_path / name).stat().st_size > 0
    saved = json.loads((tmp_path / "mass_study.json").read_text())
    assert saved["sizes"]["values"] == 3
    for row in res["performance"]["rows"]:
        # 4 orbits of 200 impacts: the boundary term keeps the rate within a few per cent
        assert abs(row["impulse_rate_pooled_rel_error"]) < 0.1
        assert sum(r["fraction"] for r in row["regimes"].values()) == pytest.approx(1.0)


def test_regime_map_smoke(tmp_path):
    import regime_map

    res = regime_map.main(["--n", "2", "--ics", "2", "--discard", "5", "--out", str(tmp_path)])
    assert set(res) == {"mu_frequency", "mu_preload"}
    for pair in res:
        assert (tmp_path / f"regime_map_{pair}.png").stat().st_size > 0
        assert len(res[pair]["dominant"]) == 2


def test_morse_experiment_smoke(tmp_path):
    import morse

    res = morse.main(["--quick", "--out", str(tmp_path)])
    for name in ("results.json", "henon_morse.png", "leslie_morse.png"):
        assert (tmp_path / name).stat().st_size > 0
    for name, rows in res["maps"].items():
        # the outer modes keep every orbit point; every mode finds an attractor
        assert rows["outer, interval"]["outside"] == 0 and rows["outer, padded corners"][
            "outside"] == 0, name
        for row in rows.values():
            assert row["attractors"] and row["morse"]["n_sets"] >= len(row["attractors"])
