"""Results do not depend on the number of devices the test points (or a sweep's designs)
are sharded over."""

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from helpers import HENON_GRID

SCRIPT = textwrap.dedent(
    """
    import sys
    import jax
    import jax.numpy as jnp
    import numpy as np
    from vibrojax.boxes import BoxGrid, MonteCarlo
    from vibrojax.setoriented import BoxMap, Map, relative_attractor
    from vibrojax.transfer import transition_matrix

    def henon(z):
        return jnp.stack([1.0 - 1.4 * z[0] ** 2 + z[1], 0.3 * z[0]])

    devices = int(sys.argv[2])
    assert jax.device_count() == devices, jax.devices()
    grid = BoxGrid([-1.5, -0.4], [1.5, 0.4])
    # 1010 points / 20 per box = 51 boxes per call: 51 on one device, 52 on two
    chunk, pts = 1010, MonteCarlo(20, seed=5)
    assert BoxMap(henon, grid, pts, chunk=chunk).batch == (51 if devices == 1 else 52)
    boxes = relative_attractor(henon, grid, 11, pts, progress=False, chunk=chunk)
    T = transition_matrix(henon, boxes, pts, progress=False, chunk=chunk)
    c = T.counts.tocoo()

    # a batched map (each device gets its own rows) with a state-space constraint and
    # observables: the same boxes, counts and box means
    def hb(z):
        y = jnp.stack([1.0 - 1.4 * z[:, 0] ** 2 + z[:, 1], 0.3 * z[:, 0]], axis=-1)
        return y, z[:, :1] ** 2

    hb = Map(hb, batched=True, observables=("x2",), admissible=lambda z: z[:, 1] > -0.3)
    bb = relative_attractor(hb, grid, 11, pts, progress=False, chunk=chunk)
    U = transition_matrix(hb, bb, pts, progress=False, chunk=chunk)
    u = U.counts.tocoo()

    # the drill's impact map (batched, loops that start from constants: the shard_map
    # must not ask for them to be marked as varying), calls of 16384 test points: 8192 per
    # device on two, chunks of CHUNK lanes on either
    from vibrojax import BoxSet, FreeMassDrill
    from vibrojax.drill_analysis import box_map as drill_map
    from vibrojax.models.free_mass import CHUNK
    assert CHUNK < 8192
    dgrid = BoxGrid([0.0, 0.0, -0.4, -3.5], [2 * np.pi, 5e-3, 0.4, 1.5],
                    periodic=[True, False, False, False])
    D = transition_matrix(drill_map(FreeMassDrill()), BoxSet.full(dgrid, 9),
                          MonteCarlo(32, seed=2), progress=False, chunk=16384)
    d = D.counts.tocoo()

    # a sweep: five designs, two on one device and three on the other (split_map's
    # device parts: each a plain program, so the same orbits as on one device)
    from vibrojax.measures import step_samples, time_averages
    from vibrojax.sweep import designs, initial_states
    sm, _ = designs(mass_ratio=[2.0, 20.0, 200.0, 500.0, 1000.0])
    sz = jnp.asarray(initial_states(FreeMassDrill(), 3, seed=1))[:, None]
    ta = time_averages(sm, sz, 40)
    ss = step_samples(sm, sz, 4, discard=30)

    # an ensemble: 90 orbits, 45 on each device, each block in its own host loop; after
    # 400 impacts some landed (their lanes are repacked) and some still bounce
    import vibrojax.transient as transient
    from vibrojax.transient import ensemble_lifetimes, seed_like_states
    transient.SPLIT_ORBITS = 2  # split even this small ensemble
    loops, run_all = [], transient.distributed.side_by_side
    transient.distributed.side_by_side = lambda calls: loops.append(len(calls)) or run_all(calls)
    ens = ensemble_lifetimes(FreeMassDrill(), seed_like_states(90, seed=4), 400, chunk=50)
    transient.distributed.side_by_side = run_all
    assert loops == [devices], loops  # one host loop per device
    np.savez(sys.argv[1], senergy=ta.energy, stime=ta.time, sfinal=ta.final,
             eimpacts=ens.impacts, efinal=ens.final_state, eimpulse=ens.deflector_impulse,
             ecensored=ens.censored,
             sstates=ss.states, sstatus=ss.status,
             keys=boxes.keys, row=c.row, col=c.col, data=c.data,
             bkeys=bb.keys, brow=u.row, bcol=u.col, bdata=u.data, bn=U.n_points,
             bx2=U.observables["x2"], drow=d.row, dcol=d.col, ddata=d.data, dn=D.n_points,
             dimpulse=D.observables["deflector_impulse"])
    """
)


def run(tmp_path: Path, devices: int) -> dict:
    env = dict(os.environ)
    env["JAX_ENABLE_X64"] = "1"
    env["JAX_PLATFORMS"] = "cpu"
    env["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={devices}"
    out = tmp_path / f"out{devices}.npz"
    subprocess.run(
        [sys.executable, "-c", SCRIPT, str(out), str(devices)],
        env=env,
        check=True,
        cwd=Path(__file__).resolve().parents[1],
        timeout=300,
    )
    with np.load(out) as z:
        return {k: z[k] for k in z.files}


@pytest.mark.slow
def test_one_and_two_devices_agree(tmp_path):
    one = run(tmp_path, 1)
    two = run(tmp_path, 2)
    assert one["keys"].size > 100 and one["data"].sum() > 0.95 * 20 * one["keys"].size
    assert one["bkeys"].size > 100
    # the drill's matrix: most test points admissible and mapped into the domain
    assert one["ddata"].sum() > 0.5 * 32 * 2**9 and np.isfinite(one["dimpulse"]).sum() > 100
    # the sweep: every orbit ran, most hit the deflector (on one device as on two, below)
    assert one["stime"].shape == (3, 5) and np.all(one["stime"] > 0)
    assert (one["senergy"] > 0).sum() >= 10 and one["sstates"].shape == (3, 5, 4, 4)
    # the ensemble: some orbits landed within the 400 impacts, some did not
    assert 0 < one["ecensored"].sum() < 90 and np.all(one["eimpacts"] >= 1)
    # x2 is the mean of x^2 over a box's admissible test points (y > -0.3): NaN where the
    # box has none (y <= -0.3; -0.3 is a box edge), else between min and max of x^2 there
    w = HENON_GRID.width(11)
    lo = HENON_GRID.lower + HENON_GRID.unravel(one["bkeys"], 11) * w
    hi = lo + w
    x2 = one["bx2"]
    none = hi[:, 1] <= -0.3 + 1e-9
    assert none.any() and (~none).any()
    assert np.isnan(x2[none]).all() and np.isfinite(x2[~none]).all()
    a, b = lo[~none, 0], hi[~none, 0]
    least = np.where((a <= 0) & (b >= 0), 0.0, np.minimum(a * a, b * b))
    assert np.all(x2[~none] >= least - 1e-12) and np.all(x2[~none] <= np.maximum(a * a, b * b))
    for k in one:
        np.testing.assert_array_equal(one[k], two[k], err_msg=k)
