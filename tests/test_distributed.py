"""Multi-process runs (jax.distributed over gloo, two local processes) give the one-process
results exactly; checkpoints survive all processes being killed; bad set-ups fail clearly."""

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from vibrojax import distributed, launch

ROOT = Path(__file__).resolve().parents[1]
WORKER = [sys.executable, str(ROOT / "tests" / "mp_worker.py")]


def _env():
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    for k in (distributed.COORDINATOR_ENV, distributed.NUM_PROCESSES_ENV,
              distributed.PROCESS_ID_ENV):
        env.pop(k, None)
    return env


def _run(n, *args, timeout=900):
    return launch.launch(WORKER + [str(a) for a in args], n, env=_env(), timeout=timeout)


@pytest.fixture(scope="module")
def one_and_two(tmp_path_factory):
    d = tmp_path_factory.mktemp("mp")
    for n in (1, 2):
        assert _run(n, "all", d / f"{n}.npz") == 0
    return np.load(d / "1.npz"), np.load(d / "2.npz")


def test_blocks_tile_the_items_in_process_order():
    for n in (0, 1, 2, 3, 7, 100, 1001):
        for p in (1, 2, 3, 8):
            blocks = [distributed.block(n, p, r) for r in range(p)]
            assert np.array_equal(np.concatenate([np.arange(n)[b] for b in blocks]), np.arange(n))
            sizes = [b.stop - b.start for b in blocks]
            assert max(sizes) - min(sizes) <= 1


def test_side_by_side_runs_the_calls_at_once_and_keeps_their_order():
    import threading

    import pytest

    barrier = threading.Barrier(3, timeout=30)  # passes only if all three run at once

    def call(i):
        barrier.wait()
        return i * i

    assert distributed.side_by_side([lambda i=i: call(i) for i in range(3)]) == [0, 1, 4]
    assert distributed.side_by_side([lambda: threading.current_thread()]) == [
        threading.current_thread()]  # one call: in this thread

    def boom():
        raise ValueError("block 1 failed")

    with pytest.raises(ValueError, match="block 1 failed"):
        distributed.side_by_side([lambda: 0, boom])


def test_one_process_run_is_the_identity():
    x = np.arange(5)
    assert distributed.process_count() == 1 and distributed.is_writer()
    assert distributed.share(5) == slice(0, 5)
    assert distributed.gather_concat(x) is not None and np.array_equal(distributed.gather_concat(x), x)
    assert np.array_equal(distributed.gather_sum(x), x)
    assert np.array_equal(distributed.split_map(lambda s: x[s] * 2, 5), 2 * x)


def test_two_processes_give_the_one_process_results(one_and_two):
    one, two = one_and_two
    assert int(one["processes"]) == 1 and int(two["processes"]) == 2
    names = set(one.files) - {"processes"}
    assert names == set(two.files) - {"processes"}
    # coverings and matrices of the Hénon map and the drill, an outer covering, a sweep
    # over 3 designs (split 1 + 2) and a 64-orbit ensemble (split 32 + 32)
    for prefix in ("henon_", "outer_", "drill_", "sweep_", "ensemble_"):
        assert any(k.startswith(prefix) for k in names)
    assert len(one["henon_keys"]) > 1000 and one["drill_triplets"].shape[1] > 100
    for k in sorted(names):
        np.testing.assert_array_equal(one[k], two[k], err_msg=k)


def test_checkpoint_survives_all_processes_killed(tmp_path, one_and_two):
    stem = tmp_path / "ck"
    killed = _run(2, "resume", tmp_path / "x.npz", stem, 8, "kill")
    assert killed != 0 and not (tmp_path / "x.npz").exists()
    from vibrojax.io import load_boxes

    assert load_boxes(stem).depth == 8
    assert _run(2, "resume", tmp_path / "done.npz", stem, 14) == 0
    done = np.load(tmp_path / "done.npz")
    assert int(done["depth"]) == 14 and load_boxes(stem).depth == 14
    np.testing.assert_array_equal(done["keys"], one_and_two[0]["henon_keys"])


def test_launcher_reports_failures_and_bad_arguments():
    assert launch.launch([sys.executable, "-c", "import sys; sys.exit(3)"], 2, env=_env()) == 3
    assert launch.launch([sys.executable, "-c", "pass"], 2, env=_env()) == 0
    with pytest.raises(ValueError, match="no command"):
        launch.launch([], 2)
    with pytest.raises(ValueError, match="positive integer"):
        launch.launch(["true"], 0)
    with pytest.raises(SystemExit):
        launch.main(["-n", "2"])


def _initialize(env_update, timeout=3):
    env = _env()
    env.update(env_update)
    code = f"from vibrojax import distributed; distributed.initialize(timeout={timeout})"
    return subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                          check=False,
                          timeout=120)


def test_missing_coordinator_times_out_naming_its_address():
    address = f"127.0.0.1:{launch.free_port()}"
    r = _initialize({distributed.COORDINATOR_ENV: address, distributed.NUM_PROCESSES_ENV: "2",
                     distributed.PROCESS_ID_ENV: "1"})
    assert r.returncode != 0 and address in r.stderr and "no coordinator answers" in r.stderr


def test_bad_process_settings_are_refused():
    r = _initialize({distributed.COORDINATOR_ENV: "127.0.0.1:1", distributed.NUM_PROCESSES_ENV: "2",
                     distributed.PROCESS_ID_ENV: "2"})
    assert r.returncode != 0 and "process id 2 is not in [0, 2)" in r.stderr
    r = _initialize({distributed.COORDINATOR_ENV: "localhost", distributed.NUM_PROCESSES_ENV: "2",
                     distributed.PROCESS_ID_ENV: "0"})
    assert r.returncode != 0 and "must be host:port" in r.stderr
