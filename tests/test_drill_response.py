"""experiments/drill_response.py, quick: the drill's randomized linear response against the
momentum identity of physics.md (its exact derivatives), end to end. Slow (about 3 min):
the default suite checks the same estimator on the drill through
tests/test_scene.py::test_free_mass_sensitivity_example."""

import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))


@pytest.mark.slow
def test_quick_run_against_the_momentum_identity(tmp_path):
    import drill_response as dr

    res = dr.main(["--quick", "--out", str(tmp_path)])
    saved = json.loads((tmp_path / "results.json").read_text())
    assert saved["chains"][0]["design"] == res["chains"][0]["design"]
    assert (tmp_path / "table.md").read_text().startswith("## Impulse rate")
    c = res["chains"][0]
    q = c["quantities"]["deflector_impulse"]
    exact = c["identity_gradient"]
    for f in ("preload", "gravity", "mass_ratio", "alpha1", "alpha2"):
        assert abs(q["randomized"][f] - exact[f]) < 4 * q["stderr"][f], f
    assert q["stderr"]["preload"] < 0.25 * exact["preload"]
    # the exact decomposition: grad(impulse) - grad(momentum change) = identity's gradient
    assert max(abs(v) for v in c["decomposition_error"]["grad"].values()) < 1e-4
    assert abs(c["impulse_mean_rel_error"]) < 0.01
