"""Smoke runs of the design-study experiments at tiny sizes: they run, write valid PNGs and
the JSON they return, and what they record has the structure and invariants it must have
(fractions in [0, 1] summing to 1, the momentum identity's closed form, the Morse graph a
transitively reduced DAG with its sinks attracting); the full studies: README."""

import json
import sys
from pathlib import Path

import numpy as np
import pytest
from helpers import png_size

from vibrojax.sweep import Regime

REGIMES = {r.name.lower() for r in Regime}

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))


@pytest.mark.slow
def test_mass_study_smoke(tmp_path):
    import mass_study

    res = mass_study.main(["--values", "3", "--ics", "2", "--discard", "5", "--perf-values", "2",
                           "--perf-ics", "4", "--perf-discard", "5", "--perf-impacts", "200",
                           "--coverings", "0", "--out", str(tmp_path)])
    for name in ("mass_study_bifurcation.png", "mass_study_performance.png"):
        assert min(png_size(tmp_path / name)) > 0
    saved = json.loads((tmp_path / "mass_study.json").read_text())
    assert saved["sizes"]["values"] == 3
    assert json.dumps(saved["performance"]) == json.dumps(res["performance"])  # NaN-safe
    fr = res["bifurcation"]["regime_fractions"]
    assert set(fr) == REGIMES | {"period"}
    np.testing.assert_allclose(sum(np.asarray(fr[r]) for r in REGIMES), 1.0, atol=1e-12)
    base = res["base_model"]
    rows = res["performance"]["rows"]
    assert len(rows) == 2
    for row in rows:
        # physics.md: the impulse rate of any bounded motion is (1 + mu) g + mu F_A/M
        mu = row["value"]
        assert row["identity"] == pytest.approx(
            (1 + mu) * base["gravity"] + mu * base["preload"], rel=1e-12)
        # 4 orbits of 200 impacts: the boundary term keeps the rate within a few per cent
        assert abs(row["impulse_rate_pooled_rel_error"]) < 0.1
        assert set(row["regimes"]) <= REGIMES
        assert sum(r["fraction"] for r in row["regimes"].values()) == pytest.approx(1.0)
        for r in row["regimes"].values():
            lo, hi = r["fraction_ci"]  # a 95 % interval of a proportion of 4 orbits
            assert 0.0 <= lo <= r["fraction"] <= hi <= 1.0 and r["fraction"] * 4 % 1 == 0
            assert not r["energy_rate"][0] < 0.0  # (NaN where no time elapsed)


@pytest.mark.slow
def test_regime_map_smoke(tmp_path):
    import regime_map

    res = regime_map.main(["--n", "2", "--ics", "2", "--discard", "5", "--out", str(tmp_path)])
    assert set(res) == {"mu_frequency", "mu_preload"}
    saved = json.loads((tmp_path / "regime_map.json").read_text())
    assert set(saved) == set(res)
    for pair, r in res.items():
        assert min(png_size(tmp_path / f"regime_map_{pair}.png")) > 0
        assert r["shape"] == [2, 2] and r["ics"] == 2 and r["discard"] == 5
        assert r["parameters"][0] == "mass_ratio" and [len(v) for v in r["values"]] == [2, 2]
        assert saved[pair]["dominant"] == r["dominant"]
        assert saved[pair]["fractions"] == r["fractions"]
        # per design: the share of each regime among 2 starts, summing to 1; the dominant
        # regime is a most common one and its share is that fraction
        assert set(r["fractions"]) == REGIMES
        stack = np.stack([np.asarray(r["fractions"][reg.name.lower()]) for reg in Regime])
        assert stack.shape == (len(Regime), 2, 2)
        assert np.all((stack * 2) % 1 == 0) and np.all((stack >= 0) & (stack <= 1))
        np.testing.assert_allclose(stack.sum(0), 1.0, atol=1e-12)
        dom, share = np.asarray(r["dominant"]), np.asarray(r["dominant_share"])
        assert dom.shape == (2, 2) and np.all((dom >= 0) & (dom < len(Regime)))
        np.testing.assert_array_equal(np.take_along_axis(stack, dom[None], 0)[0], share)
        np.testing.assert_array_equal(share, stack.max(0))
        power = np.asarray(r["power_per_force_m_s"], np.float64)
        assert power.shape == (2, 2) and np.all(power[np.isfinite(power)] >= 0)


def test_morse_experiment_smoke(tmp_path):
    import morse

    res = morse.main(["--quick", "--out", str(tmp_path)])
    for name in ("henon_morse.png", "leslie_morse.png"):
        assert min(png_size(tmp_path / name)) > 0
    assert json.loads((tmp_path / "results.json").read_text()) == json.loads(json.dumps(res))
    # (no NaN in it: the Morse summaries write None for a NaN escape)
    assert res["depth"] == 14 and set(res["maps"]) == {"henon", "leslie"}
    for name, rows in res["maps"].items():
        # the outer modes keep every orbit point; every mode finds an attractor
        assert rows["outer, interval"]["outside"] == 0 and rows["outer, padded corners"][
            "outside"] == 0, name
        for row in rows.values():
            assert row["attractors"] and row["morse"]["n_sets"] >= len(row["attractors"])
            assert 0 <= row["outside"] <= row["orbit_points"] == 100_000
            # the attractors are disjoint sets of boxes of the covering
            assert sum(a["boxes"] for a in row["attractors"]) <= row["boxes"]
            shares = [a["orbit_share"] for a in row["attractors"]]
            assert all(0.0 <= s <= 1.0 for s in shares) and sum(shares) <= 1.0 + 1e-12
            _check_morse_dict(row["morse"], row["boxes"], 14)


def _check_morse_dict(m, n_boxes, depth):
    """A Morse graph's summary: disjoint sets of the covering's boxes, escape fractions in
    [0, 1], edges a DAG equal to its own transitive reduction (the Hasse diagram), the
    attracting sets its sinks and the repelling ones its sources."""
    n = m["n_sets"]
    assert m["n_boxes"] == n_boxes and m["depth"] == depth and n >= 1
    assert len(m["sizes"]) == len(m["escape"]) == n
    assert min(m["sizes"]) >= 1 and sum(m["sizes"]) <= n_boxes
    assert all(e is None or 0.0 <= e <= 1.0 for e in m["escape"])
    edges = {tuple(e) for e in m["edges"]}
    assert len(edges) == len(m["edges"]) and all(0 <= a < n and 0 <= b < n and a != b
                                                 for a, b in edges)
    reach = np.zeros((n, n), bool)  # paths of length >= 1, by Warshall's closure
    for a, b in edges:
        reach[a, b] = True
    for k in range(n):
        reach |= reach[:, k : k + 1] & reach[k : k + 1, :]
    assert not reach.diagonal().any()  # acyclic
    for a, b in edges:  # reduced: no edge is also a path through a third set
        assert not (reach[a] & reach[:, b]).any(), (a, b)
    assert m["attracting"] == [a for a in range(n) if not reach[a].any()]
    assert m["repelling"] == [b for b in range(n) if not reach[:, b].any()]
