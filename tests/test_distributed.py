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


# ------------------------------------ several processes and devices, simulated in-process


def test_block_offsets_by_hand_and_against_a_direct_enumeration():
    # by hand: [r n / p, (r + 1) n / p) rounded down, so the longer blocks come last
    assert [distributed.block(10, 4, r) for r in range(4)] == [
        slice(0, 2), slice(2, 5), slice(5, 7), slice(7, 10)]
    assert [distributed.block(3, 5, r) for r in range(5)] == [
        slice(0, 0), slice(0, 1), slice(1, 1), slice(1, 2), slice(2, 3)]
    assert distributed.block(7, 1, 0) == slice(0, 7)
    # every (n, p) up to 40 x 12 (all residues of n mod p, n < p included; ~0.1 s): each
    # item is in exactly one block, and that block is the closed form of its owner, the
    # largest r with floor(r n / p) <= i, i.e. r < (i + 1) p / n: r = ((i + 1) p - 1) // n
    for n in range(41):
        for p in range(1, 13):
            owner = np.full(n, -1)
            for r in range(p):
                b = distributed.block(n, p, r)
                assert b.step is None and 0 <= b.start <= b.stop <= n
                mine = np.arange(n)[b]
                assert np.all(owner[mine] == -1)
                owner[mine] = r
            np.testing.assert_array_equal(owner, ((np.arange(n) + 1) * p - 1) // n)


class _FakeJax:
    """Stands for the jax module inside vibrojax.distributed: ``p`` processes whose index
    is the calling thread's, and fake local devices (device_put leaves arrays as they are);
    everything else is jax's own."""

    def __init__(self, p, devices=("cpu0",)):
        import threading

        self.p, self.devices, self.local = p, list(devices), threading.local()

    def process_count(self):
        return self.p

    def process_index(self):
        return self.local.rank

    def local_devices(self):
        return self.devices

    def device_put(self, x, device):
        return x

    def __getattr__(self, name):
        import jax

        return getattr(jax, name)


def _run_processes(monkeypatch, p, work, devices=("cpu0",)):
    """``work()`` in ``p`` threads, each one "process" of a p-process run: the all-gather is
    a barrier that stacks what each process gives (the arrays must have equal shapes, as
    for JAX's process_allgather, tiled=False). Returns the p results in process order."""
    import threading
    from concurrent.futures import ThreadPoolExecutor

    fake = _FakeJax(p, devices)
    slots = [None] * p
    barrier = threading.Barrier(p, timeout=30)

    def allgather(x):
        slots[fake.local.rank] = np.asarray(x)
        barrier.wait()
        shapes = {s.shape for s in slots}
        assert len(shapes) == 1, f"process_allgather needs equal shapes, got {shapes}"
        out = np.stack(slots)
        barrier.wait()
        return out

    monkeypatch.setattr(distributed, "jax", fake)
    monkeypatch.setattr(distributed, "_allgather", allgather)

    def as_rank(r):
        fake.local.rank = r
        return work()

    with ThreadPoolExecutor(p) as pool:
        return list(pool.map(as_rank, range(p)))


def test_share_is_this_process_block(monkeypatch):
    # three processes, 10 items: by hand [0, 3), [3, 6), [6, 10)
    got = _run_processes(monkeypatch, 3, lambda: distributed.share(10))
    assert got == [slice(0, 3), slice(3, 6), slice(6, 10)]
    got = _run_processes(monkeypatch, 4, lambda: distributed.share(2))
    assert got == [slice(0, 0), slice(0, 1), slice(1, 1), slice(1, 2)]


def test_gathers_over_simulated_processes(monkeypatch):
    # three processes holding 2, 0 and 3 rows: every process gets the rows in process
    # order (the empty one included: padding to equal shapes); sums and ORs elementwise
    rows = {0: np.array([[1, 2], [3, 4]]), 1: np.zeros((0, 2), int), 2: np.array([[5, 6],
                                                                                 [7, 8],
                                                                                 [9, 10]])}

    def work():
        r = distributed.jax.process_index()
        return (distributed.gather_concat(rows[r]),
                distributed.gather_sum(np.array([r, 10 * r], np.int64)),
                distributed.gather_any(np.array([r == 1, False, r >= 0])),
                distributed.gather_concat(np.zeros((0, 3))))

    for cat, tot, anyv, empty in _run_processes(monkeypatch, 3, work):
        np.testing.assert_array_equal(cat, np.concatenate([rows[0], rows[2]]))
        assert cat.dtype == rows[0].dtype
        np.testing.assert_array_equal(tot, [0 + 1 + 2, 0 + 10 + 20])
        np.testing.assert_array_equal(anyv, [True, False, True])
        assert empty.shape == (0, 3)


def test_split_map_over_simulated_processes_and_devices(monkeypatch):
    # 7 items over 2 processes ([0, 3), [3, 7)) with 2 devices each: the device parts of
    # process 1 must start at its block's offset 3 ([3, 5), [5, 7)), not at 0; every
    # process gets the whole result in item order
    import threading

    calls, lock = [], threading.Lock()

    def fn(items, device=None):
        with lock:
            calls.append((distributed.jax.process_index(), items.start, items.stop, device))
        x = np.arange(items.start, items.stop)
        return {"x": x * 10, "y": np.stack([x, -x], axis=1)}

    want = fn(slice(0, 7))
    calls.clear()
    for devices in (False, True):
        out = _run_processes(monkeypatch, 2, lambda d=devices: distributed.split_map(
            fn, 7, devices=d), devices=("d0", "d1"))
        for res in out:
            np.testing.assert_array_equal(np.asarray(res["x"]), want["x"])
            np.testing.assert_array_equal(np.asarray(res["y"]), want["y"])
    assert sorted(calls) == sorted([(0, 0, 3, None), (1, 3, 7, None),
                                    (0, 0, 1, "d0"), (0, 1, 3, "d1"),
                                    (1, 3, 5, "d0"), (1, 5, 7, "d1")])
    # more processes than items: the empty ones run fn on the first item and drop it
    calls.clear()
    out = _run_processes(monkeypatch, 3, lambda: distributed.split_map(fn, 2))
    for res in out:
        np.testing.assert_array_equal(np.asarray(res["x"]), [0, 10])
    assert sorted(calls) == [(0, 0, 1, None), (1, 0, 1, None), (2, 1, 2, None)]


def test_over_devices_offsets_the_device_blocks_by_the_part(monkeypatch):
    # the part [5, 12) on 3 devices: blocks of 7 by hand [0, 2), [2, 4), [4, 7), so
    # [5, 7) on d0, [7, 9) on d1, [9, 12) on d2 (the last one dispatched first); 2 items
    # on 3 devices use 2 of them; 1 item runs on device None
    monkeypatch.setattr(distributed, "jax", _FakeJax(1, ("d0", "d1", "d2")))
    calls = []

    def fn(items, device):
        calls.append((items.start, items.stop, device))
        return np.arange(items.start, items.stop) ** 2

    np.testing.assert_array_equal(distributed._over_devices(fn, slice(5, 12)),
                                  np.arange(5, 12) ** 2)
    assert calls == [(9, 12, "d2"), (7, 9, "d1"), (5, 7, "d0")]
    calls.clear()
    np.testing.assert_array_equal(distributed._over_devices(fn, slice(3, 5)), [9, 16])
    assert calls == [(4, 5, "d1"), (3, 4, "d0")]
    calls.clear()
    np.testing.assert_array_equal(distributed._over_devices(fn, slice(8, 9)), [64])
    assert calls == [(8, 9, None)]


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


@pytest.mark.slow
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


@pytest.mark.slow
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


@pytest.mark.slow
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
