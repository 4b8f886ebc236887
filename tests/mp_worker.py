"""The program tests/test_distributed.py runs in 1 and 2 processes (vibrojax.launch).

``python tests/mp_worker.py all OUT.npz``: Hénon covering, transition matrix and outer
covering; the drill's covering and transition matrix at a small depth; a design sweep and an
orbit ensemble. Process 0 writes every result to OUT.npz.

``python tests/mp_worker.py resume OUT.npz STEM DEPTH [KILL]``: a checkpointed Hénon
covering to DEPTH; with KILL every process kills itself (SIGKILL) once the covering is done,
as a crash after that depth would.
"""

import os
import signal
import sys

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp
import numpy as np

import vibrojax as vj
from vibrojax import distributed, transient
from vibrojax import drill_analysis as da


def henon(z):
    return jnp.stack([1.0 - 1.4 * z[0] ** 2 + z[1], 0.3 * z[0]])


HENON_GRID = vj.BoxGrid([-1.5, -0.4], [1.5, 0.4])


def _matrix(prefix: str, T, out: dict) -> None:
    c = T.counts.tocoo()
    order = np.lexsort((c.col, c.row))
    out[f"{prefix}_keys"] = T.boxes.keys
    out[f"{prefix}_triplets"] = np.stack([c.row[order], c.col[order], c.data[order]])
    out[f"{prefix}_n_points"] = T.n_points
    for name, v in T.observables.items():
        out[f"{prefix}_obs_{name}"] = v


def run_all(path: str) -> None:
    out = {"processes": np.asarray(distributed.process_count())}
    pts = vj.MonteCarlo(16, seed=2)
    # 101 boxes per call: the collections never split evenly over the processes' calls
    boxes = vj.relative_attractor(henon, HENON_GRID, 14, pts, progress=False, chunk=1616)
    _matrix("henon", vj.transition_matrix(henon, boxes, pts, progress=False, chunk=1616), out)
    outer = vj.relative_attractor(henon, HENON_GRID, 10, vj.Outer(), progress=False)
    out["outer_keys"] = outer.keys
    model = vj.FreeMassDrill()
    f = da.box_map(model)
    grid = da.drill_grid()
    drill = vj.relative_attractor(f, grid, 8, 4, progress=False)
    _matrix("drill", vj.transition_matrix(f, drill, 4, progress=False), out)
    designs = vj.FreeMassDrill(mass_ratio=jnp.asarray([2.0, 5.0, 10.0]))  # 3 designs, 2 processes
    z0 = np.broadcast_to(np.asarray(vj.sweep.initial_states(model, 4, seed=1))[:, None],
                         (4, 3, 4))
    avg = vj.time_averages(designs, z0, 40, discard=5)
    for name in ("impulse_rate", "energy_rate", "time", "final"):
        out[f"sweep_{name}"] = np.asarray(getattr(avg, name))
    ens = vj.ensemble_lifetimes(model, transient.seed_like_states(64, seed=3), 150)
    for name in ("impacts", "time", "deflector_impulse", "final_state"):
        out[f"ensemble_{name}"] = np.asarray(getattr(ens, name))
    if distributed.is_writer():
        np.savez(path, **out)


def run_resume(path: str, stem: str, depth: int, kill: bool) -> None:
    pts = vj.MonteCarlo(16, seed=2)
    boxes = vj.io.checkpointed_attractor(stem, henon, HENON_GRID, depth, pts, progress=False)
    if kill:
        os.kill(os.getpid(), signal.SIGKILL)
    if distributed.is_writer():
        np.savez(path, keys=boxes.keys, depth=boxes.depth)


if __name__ == "__main__":
    distributed.initialize(timeout=60)
    task = sys.argv[1]
    if task == "all":
        run_all(sys.argv[2])
    elif task == "resume":
        run_resume(sys.argv[2], sys.argv[3], int(sys.argv[4]), len(sys.argv) > 5)
    else:
        raise SystemExit(f"unknown task {task!r}")
