"""Benchmarks (``scripts/bench``, or ``python benchmarks/bench.py [args]`` from the repo root):
speed against accuracy of the impact map.

First the speed table (``--speed-only`` alone), one run on the same 2²⁰ states for every
row: the hand-written compiled scalar loop (benchmarks/scalar_baseline.py, numba, both
cores; left out without numba), ``impact_map`` on the batch in float64, ``jax.vmap`` of it
over single states, the batch in float32, each on one JAX device, then the batch in
float64 and float32 sharded over all the process's CPU devices (one per core by default:
``--cpu-devices``, `vibrojax.distributed.use_cores`), each with its ratios and accuracy;
then the batched design's ceiling (`bench_ceiling`: the flight loop alone, and the bare
certified step for the scalar loop's mean iteration count, on one device and on all);
then the transition-matrix pipeline (on all devices, as the engine runs) against the bare
map on its own test points (results/bench/speed.{md,json}).

For float64 and float32 and a few iteration budgets, maps a batch of about a
million states spread over the region the attractor occupies, and measures maps
per second and the error against a float64 high-budget reference: impact time
(relative to the flight time), next state, and the fraction of lanes whose
contact sequence (status, deflector-impact count) differs. Also a profile of
where the time goes (setup, certified iterations, retry tiers, finish).

Prints a table and writes results/bench/impact_map.{md,json}; the parameter-sweep
throughput (sweep.{md,json}); and, when cmgdb is installed (or with ``--engine`` alone),
the set-oriented engine on the Hénon and Leslie maps in every box-map mode beside
CMGDB's Morse graph at the same depths (engine.{md,json}). ``--response`` alone: the
gradient cost of ``vibrojax.response.linear_response`` on the drill (the power into the
stem of the μ = 2 design, experiments/drill_response.py), forward only against forward
plus the gradient by all seven model fields, pathwise and randomized, at depths 12 and 14
(response.{md,json}). Tests never assert timings;
numbers are for the machine the bench ran on (printed in the header).

A program outside the package (as diffrax's and optimistix's ``benchmarks/``): it switches
float64 on for itself; importing ``vibrojax`` never does. It uses public names only, the
impact map's phases from :mod:`vibrojax.internal`.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import platform
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp
import numpy as np
from jax import lax
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from vibrojax import Map, distributed, maps
from vibrojax.drill_analysis import attractor_region_states, box_map
from vibrojax.internal import flight_legs, legs, map_constants, run_legs, start_legs
from vibrojax.models.free_mass import CHUNK, DEFAULT_RETRY, FreeMassDrill, Status, impact_map


def _time(fn, *args, repeats=3):
    jax.block_until_ready(fn(*args))
    best = np.inf
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn(*args))
        best = min(best, time.perf_counter() - t)
    return best


def _errors(z, info, zr, ir):
    st, sr = np.asarray(info.status), np.asarray(ir.status)
    same = (st == sr) & (np.asarray(info.deflector_hits) == np.asarray(ir.deflector_hits))
    ok = same & (sr != Status.INVALID)
    T, Tr = np.asarray(info.flight_time, np.float64), np.asarray(ir.flight_time)
    rel_t = np.abs(T - Tr)[ok] / np.maximum(Tr[ok], 1e-300)
    z, zr = np.asarray(z, np.float64), np.asarray(zr)
    dphi = np.abs((z[:, 0] - zr[:, 0] + np.pi) % (2 * np.pi) - np.pi)[ok]
    dstate = np.max(np.abs(z[:, 1:] - zr[:, 1:]) / (np.abs(zr[:, 1:]) + [1e-3, 1.0, 1.0]),
                    axis=1)[ok]
    # pinches (the reference separates, lands or sticks): the status must agree in every lane
    pinch = np.isin(sr, [Status.PINCH, Status.LANDED, Status.STUCK])
    return {
        "seq_diff_frac": float(1 - same.mean()),
        "pinch_lanes": int(pinch.sum()), "pinch_status_diff": int((st != sr)[pinch].sum()),
        "budget_frac": float((st == Status.BUDGET).mean()),
        "t_rel_max": float(rel_t.max()), "t_rel_median": float(np.median(rel_t)),
        "t_rel_p999": float(np.quantile(rel_t, 0.999)),
        "phase_abs_max": float(dphi.max()), "phase_abs_p99": float(np.quantile(dphi, 0.99)),
        "state_rel_max": float(dstate.max()),
    }


def bench_impact_map(n: int = 2**20, budgets=(6, 8, 10, 16), repeats: int = 3):
    model = FreeMassDrill()
    z64 = jnp.asarray(attractor_region_states(n))
    # Reference: float64, a budget 4x the largest benched, and deep retry tiers.
    ref = impact_map(model, z64, budget=48, retry=((1024, 1 / 8), (16384, 1 / 256)))
    if np.any(np.asarray(ref[1].status) == Status.BUDGET):
        raise RuntimeError("bench reference left lanes unresolved")
    rows = []
    for dtype in (jnp.float64, jnp.float32):
        z = z64.astype(dtype)
        for b in budgets:
            f = jax.jit(lambda z, b=b: impact_map(model, z, budget=b))
            dt = _time(f, z, repeats=repeats)
            zn, info = f(z)
            it = np.asarray(info.iterations)
            unfinished = np.asarray(impact_map(model, z, budget=b, retry=())[1].status)
            row = {"dtype": jnp.dtype(dtype).name, "budget": b, "retry": str(DEFAULT_RETRY),
                   "n": n, "seconds": dt, "maps_per_s": n / dt,
                   "mean_iterations": float(it.mean()),
                   "within_budget": float((unfinished != Status.BUDGET).mean())}
            row.update(_errors(zn, info, *ref))
            rows.append(row)
            print(_fmt_row(row), flush=True)
    return rows


SPEED_HEADER = ("| implementation | Mmaps/s | × scalar loop | × batched float64 | iters | "
                "t rel max | t rel median | phase max | seq diff | BUDGET |\n"
                "|---|---|---|---|---|---|---|---|---|---|")


def bench_speed(n: int = 2**20, repeats: int = 3) -> list[dict]:
    """One run, the same ``n`` states for every row (the attractor's region, float64): the
    compiled scalar loop (benchmarks/scalar_baseline.py: numba, both cores, early exit per
    lane; left out when numba is not installed), ``impact_map`` on the batch in float64,
    ``jax.vmap`` of it over single states, the batch in float32 (one device each), and
    with several local devices the batch in both dtypes under a ``shard_map`` over them,
    each with its accuracy against the float64 reference at budget 48 with deep retry
    tiers; then the whole transition-matrix pipeline against the bare map on its own test
    points."""
    import types

    import scalar_baseline

    model = FreeMassDrill()
    z64 = jnp.asarray(attractor_region_states(n))
    ref = impact_map(model, z64, budget=48, retry=((1024, 1 / 8), (16384, 1 / 256)))
    rows = []

    def row(name, seconds, zn, info):
        r = {"implementation": name, "n": n, "seconds": seconds, "maps_per_s": n / seconds,
             "mean_iterations": float(np.mean(np.asarray(info.iterations)))}
        r.update(_errors(zn, info, *ref))
        rows.append(r)

    if scalar_baseline.available():
        f = scalar_baseline.make_scalar_map(model)
        z = np.asarray(z64)
        f(z[:64])  # compile
        dt = min(_timed(lambda: f(z)) for _ in range(repeats))
        zs, status, flight, hits, iters = f(z)
        row("scalar loop (numba, early exit, all cores)", dt, zs, types.SimpleNamespace(
            status=status, deflector_hits=hits, flight_time=flight, iterations=iters))
    else:
        print("(numba not installed: no scalar baseline; pip install numba)")
    one = lambda z: impact_map(model, z)
    runs = [("impact_map, batch, float64", jax.jit(one), z64),
            ("jax.vmap(impact_map), float64", jax.jit(jax.vmap(one)), z64),
            ("impact_map, batch, float32", jax.jit(one), z64.astype(jnp.float32))]
    devices = jax.local_devices()
    if len(devices) > 1:  # one device per core (use_cores): each maps its rows in chunks
        mesh = Mesh(np.array(devices), ("d",))
        rows_ = NamedSharding(mesh, P("d"))
        sharded = jax.jit(jax.shard_map(one, mesh=mesh, in_specs=P("d"), out_specs=P("d"),
                                        check_vma=False))
        for dt in (jnp.float64, jnp.float32):
            name = f"impact_map, batch, {jnp.dtype(dt).name}, {len(devices)} CPU devices (shard_map)"
            runs.append((name, sharded, jax.device_put(z64.astype(dt), rows_)))
    for name, fn, z in runs:
        row(name, _time(fn, z, repeats=repeats), *fn(z))
    base = rows[0]["maps_per_s"] if scalar_baseline.available() else None
    b64 = next(r for r in rows if r["implementation"].endswith("batch, float64"))["maps_per_s"]
    for r in rows:
        r["vs_scalar"] = r["maps_per_s"] / base if base else None
        r["vs_batched"] = r["maps_per_s"] / b64
    return rows


CEILING_HEADER = ("| what runs (float64, the speed table's states) | devices | Mmaps/s | "
                  "× scalar loop | × impact_map on as many devices |\n|---|---|---|---|---|")


def bench_ceiling(speed: list[dict], n: int = 2**20, repeats: int = 3) -> list[dict]:
    """What the batched design can reach at most, beside the speed table's rows: the lean
    flight loop alone at the default budget (no start cases, general pass, retry tiers,
    pinches or finish), and the bare certified step (`events.safe_step`, `shift_trig`,
    `taylor_shift` and the phase wrap, staged as the map stages them, without the
    convergence tests, bounces, rest test or masks) for the scalar loop's mean iteration
    count on every lane, on one device and over all of them. A map that did nothing but
    its certified steps could be no faster than the second."""
    from vibrojax import events

    devices = jax.local_devices()
    n = n // (CHUNK * len(devices)) * CHUNK * len(devices)  # whole chunks on every device
    if n == 0:
        print(f"(no ceiling rows: fewer states than {CHUNK} per device)")
        return []
    model = FreeMassDrill()
    z64 = jnp.asarray(attractor_region_states(n))
    k = map_constants(model, z64.dtype)
    ell, _, vel = model.scales()
    scalar = next((r for r in speed if r["implementation"].startswith("scalar")), None)
    iters = round(scalar["mean_iterations"] if scalar else 7.0)
    c2, amp = k.c2[0], k.amp[0]  # the flight leg's

    def start(z):
        zd = jnp.stack([z[:, 0], z[:, 1] / ell, z[:, 2] / vel, z[:, 3] / vel], axis=-1)
        return start_legs(k, zd)[0]

    def flight(z):
        c = flight_legs(k, start(z), 8, 8)
        return c.g0, c.g1, c.s

    def bare(z):
        c = start(z)

        def step(i, st):
            g0, g1, cph, sph, ph = st
            one = 1 + jnp.minimum(i, 0)  # 1, opaque to the compiler (events.materialize)
            h = events.materialize(events.safe_step, (g0, g1, c2, amp, cph, sph), one)
            trig = events.materialize(events.shift_trig, (h,), one)
            g0, g1, cph, sph = events.materialize(
                events.taylor_shift, (g0, g1, c2, amp, cph, sph, h, trig), one)
            ph = ph + h
            return g0, g1, cph, sph, jnp.where(ph >= 2 * np.pi, ph - 2 * np.pi, ph)

        return lax.fori_loop(0, iters, step, (c.g0, c.g1, c.cph, c.sph, c.ph))[:3]

    def chunked(fn):  # as impact_map runs a batch: chunks of CHUNK lanes, one after another
        return lambda z: lax.map(fn, z.reshape(-1, CHUNK, 4))

    mesh = Mesh(np.array(devices), ("d",))
    rows = []
    for nd in sorted({1, len(devices)}):
        if nd == 1:
            wrap, z = jax.jit, z64
        else:
            wrap = lambda f: jax.jit(jax.shard_map(f, mesh=mesh, in_specs=P("d"), out_specs=P("d"),
                                                   check_vma=False))
            z = jax.device_put(z64, NamedSharding(mesh, P("d")))
        full = next(r for r in speed if r["implementation"].endswith(
            "batch, float64" if nd == 1 else f"float64, {nd} CPU devices (shard_map)"))
        for name, fn in (("flight loop alone, budget 8", flight),
                         (f"bare certified step × {iters}, nothing else", bare)):
            dt = _time(wrap(chunked(fn)), z, repeats=repeats)
            rows.append({"what": name, "devices": nd, "maps_per_s": n / dt,
                         "vs_scalar": n / dt / scalar["maps_per_s"] if scalar else None,
                         "vs_impact_map": n / dt / full["maps_per_s"]})
    return rows


def _fmt_ceiling(r):
    vs = f"{r['vs_scalar']:.2f}" if r.get("vs_scalar") else "–"
    return (f"| {r['what']} | {r['devices']} | {r['maps_per_s'] / 1e6:.3f} | {vs} | "
            f"{r['vs_impact_map']:.2f} |")


def _timed(fn):
    t = time.perf_counter()
    fn()
    return time.perf_counter() - t


def _fmt_speed(r):
    vs = f"{r['vs_scalar']:.2f}" if r.get("vs_scalar") else "–"
    return (f"| {r['implementation']} | {r['maps_per_s'] / 1e6:.3f} | {vs} | "
            f"{r['vs_batched']:.2f} | {r['mean_iterations']:.2f} | {r['t_rel_max']:.2e} | "
            f"{r['t_rel_median']:.2e} | {r['phase_abs_max']:.2e} | {r['seq_diff_frac']:.2e} | "
            f"{r['budget_frac']:.1e} |")


def profile(n: int = 2**20, budget: int = 8):
    """Seconds spent in setup, the flight loop (the budget's iterations over the whole
    batch), the general pass with the retry tiers, and the finish; and the general leg
    machine's cost per lane and iteration for comparison (the loop the map ran before the
    flight loop)."""
    model = FreeMassDrill()
    z = jnp.asarray(attractor_region_states(n))
    k = map_constants(model, z.dtype)
    ell, _, vel = model.scales()
    zd = jnp.stack([z[:, 0], z[:, 1] / ell, z[:, 2] / vel, z[:, 3] / vel], axis=-1)
    start = lambda zd: start_legs(k, zd)[0]
    t_init = _time(jax.jit(start), zd)
    t_loop = _time(jax.jit(lambda zd: flight_legs(k, start(zd), budget, budget)), zd) - t_init
    t_general = _time(jax.jit(lambda zd: run_legs(k, start(zd), budget)), zd) - t_init
    t_legs = _time(jax.jit(lambda zd: legs(k, start(zd), budget, DEFAULT_RETRY)), zd) - t_init
    t_full = _time(jax.jit(lambda z: impact_map(model, z, budget=budget)), z)
    return {"n": n, "budget": budget, "setup_s": t_init, "flight_loop_s": t_loop,
            "ns_per_lane_iteration": t_loop / (n * budget) * 1e9,
            "general_machine_ns_per_lane_iteration": t_general / (n * budget) * 1e9,
            "general_pass_and_retry_s": t_legs - t_loop,
            "finish_s": t_full - t_init - t_legs, "total_s": t_full}


def _fmt_row(r):
    return (f"| {r['dtype']:7s} | {r['budget']:6d} | {r['maps_per_s'] / 1e6:8.3f} | "
            f"{r['mean_iterations']:6.2f} | {r['within_budget']:7.4f} | {r['t_rel_max']:9.2e} | "
            f"{r['t_rel_median']:9.2e} | {r['t_rel_p999']:9.2e} | {r['phase_abs_p99']:9.2e} | "
            f"{r['phase_abs_max']:9.2e} | {r['state_rel_max']:9.2e} | "
            f"{r['seq_diff_frac']:8.2e} | {r['budget_frac']:8.1e} | "
            f"{r['pinch_status_diff']:4d}/{r['pinch_lanes']:<5d} |")


HEADER = ("| dtype   | budget | Mmaps/s  | iters  | in bud. | t rel max | t rel med | "
          "t rel p999 | phase p99 | phase max | state max | seq diff | BUDGET   | pinch diff |\n"
          "|---------|--------|----------|--------|---------|-----------|-----------|"
          "-----------|-----------|-----------|-----------|----------|----------|------------|")


SWEEP_HEADER = ("| how | designs | starts | impacts | first call s | warm s | "
                "maps/s = designs·starts·impacts/s (warm) |\n|---|---|---|---|---|---|---|")


def bench_sweep(values: int = 1000, ics: int = 8, impacts: int = 1000, loop: int = 10):
    """Throughput of a parameter sweep: ``values`` mass ratios × ``ics`` starts ×
    ``impacts`` map steps with `vibrojax.time_averages` as one batched call, against
    the same work done one design at a time (``loop`` designs timed, per design)."""
    from vibrojax.measures import time_averages
    from vibrojax.sweep import designs, initial_states

    m, _ = designs(mass_ratio=np.geomspace(5.0, 1000.0, values))
    z0 = jnp.asarray(initial_states(FreeMassDrill(), ics)[:, None, :])
    rows = []
    t0 = time.perf_counter()
    jax.block_until_ready(time_averages(m, z0, impacts).energy)
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    jax.block_until_ready(time_averages(m, z0, impacts).energy)
    warm = time.perf_counter() - t0
    rows.append({"how": "batched (vmap over designs)", "designs": values, "starts": ics,
                 "impacts": impacts, "first_s": first, "warm_s": warm,
                 "rate": values * ics * impacts / warm})
    zs = z0[:, 0]
    mus = np.geomspace(5.0, 1000.0, loop)
    t0 = time.perf_counter()
    jax.block_until_ready(time_averages(FreeMassDrill(mass_ratio=float(mus[0])), zs,
                                        impacts).energy)
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    for mu in mus:
        jax.block_until_ready(time_averages(FreeMassDrill(mass_ratio=float(mu)), zs,
                                            impacts).energy)
    warm = time.perf_counter() - t0
    rows.append({"how": "one design at a time", "designs": loop, "starts": ics,
                 "impacts": impacts, "first_s": first, "warm_s": warm,
                 "rate": loop * ics * impacts / warm})
    return rows


def _fmt_sweep(r):
    return (f"| {r['how']} | {r['designs']} | {r['starts']} | {r['impacts']} | "
            f"{r['first_s']:.1f} | {r['warm_s']:.2f} | {r['rate'] / 1e6:.3f} M |")


def main(argv=None):
    ap = argparse.ArgumentParser(description="vibrojax benchmarks")
    ap.add_argument("--n", type=int, default=2**20, help="states per batch")
    ap.add_argument("--budgets", default="6,8,10,16")
    ap.add_argument("--out", default="results/bench")
    ap.add_argument("--skip-pipeline", action="store_true")
    ap.add_argument("--speed-only", action="store_true",
                    help="only the speed table (scalar loop, batched, vmap, float32, pipeline)")
    ap.add_argument("--sweep-only", action="store_true",
                    help="only the parameter-sweep throughput (1000 designs)")
    ap.add_argument("--skip-sweep", action="store_true")
    ap.add_argument("--engine", action="store_true",
                    help="only the set-oriented engine on Henon and Leslie beside CMGDB")
    ap.add_argument("--skip-engine", action="store_true",
                    help="leave out the engine comparison (run by default when cmgdb is "
                         "installed)")
    ap.add_argument("--depths", default="14,20,24", help="depths of --engine [14,20,24]")
    ap.add_argument("--processes", action="store_true",
                    help="only the engine in 1 and 2 local processes (vibrojax.launch)")
    ap.add_argument("--response", action="store_true",
                    help="only the gradient cost of linear_response on the drill")
    ap.add_argument("--response-depths", default="12,14",
                    help="covering depths of --response [12,14]")
    ap.add_argument("--cpu-devices", type=int, default=None,
                    help="JAX CPU devices in this process (vibrojax.distributed.use_cores; "
                         "default: one per core). The speed table times the map on one "
                         "device and sharded over all of them")
    ap.add_argument("--mp-worker", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    distributed.use_cores(args.cpu_devices)  # before JAX runs anything
    if args.mp_worker:
        _mp_worker(args.mp_worker)
        return
    os.makedirs(args.out, exist_ok=True)
    machine = f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, " \
              f"jax {jax.__version__} on {jax.devices()[0].platform} " \
              f"({len(jax.local_devices())} devices)"
    if args.engine:
        _engine(args, machine)
        return
    if args.processes:
        _processes(args, machine)
        return
    if args.response:
        _response(args, machine)
        return
    if not args.skip_sweep:
        print(f"parameter sweep (mass ratio 5..1000), machine: {machine}")
        print(SWEEP_HEADER)
        srows = bench_sweep()
        for r in srows:
            print(_fmt_sweep(r))
        with open(f"{args.out}/sweep.json", "w") as fh:
            json.dump({"machine": machine, "sweep": srows}, fh, indent=1)
        with open(f"{args.out}/sweep.md", "w") as fh:
            fh.write(f"machine: {machine}\n\n{SWEEP_HEADER}\n"
                     + "\n".join(_fmt_sweep(r) for r in srows) + "\n")
        print(f"written: {args.out}/sweep.md, {args.out}/sweep.json\n")
        if args.sweep_only:
            return
    print(f"impact map speed, one run on {args.n} states, machine: {machine}")
    print("errors against float64 with budget 48 and retry tiers to 16384; t rel: |Δt|/flight time")
    print(SPEED_HEADER)
    speed = bench_speed(args.n)
    for r in speed:
        print(_fmt_speed(r), flush=True)
    ceiling = bench_ceiling(speed, args.n)
    print(f"\nthe batched design's ceiling (bench_ceiling), same run and states:\n{CEILING_HEADER}")
    for r in ceiling:
        print(_fmt_ceiling(r), flush=True)
    pipe = None
    if not args.skip_pipeline:
        pipe = _pipeline()
        print(f"| pipeline (transition_matrix on the drill, depth 12, 256 points per box) | "
              f"{pipe['pipeline_points_per_s'] / 1e6:.3f} | | | | | | | | | "
              f"(bare map on the same test points {pipe['map_points_per_s'] / 1e6:.3f} M/s: "
              f"pipeline / map = {pipe['ratio']:.2f})")
    with open(f"{args.out}/speed.json", "w") as fh:
        json.dump({"machine": machine, "speed": speed, "ceiling": ceiling, "pipeline": pipe}, fh,
                  indent=1)
    with open(f"{args.out}/speed.md", "w") as fh:
        fh.write(f"machine: {machine}, {args.n} states\n\n{SPEED_HEADER}\n"
                 + "\n".join(_fmt_speed(r) for r in speed) + "\n")
        fh.write(f"\nthe batched design's ceiling:\n\n{CEILING_HEADER}\n"
                 + "\n".join(_fmt_ceiling(r) for r in ceiling) + "\n")
        if pipe:
            fh.write(f"\npipeline: {pipe['pipeline_points_per_s'] / 1e6:.3f} M test points/s, "
                     f"bare map on the same points {pipe['map_points_per_s'] / 1e6:.3f} M/s, "
                     f"ratio {pipe['ratio']:.2f}\n")
    print(f"written: {args.out}/speed.md, {args.out}/speed.json\n")
    if args.speed_only:
        return
    print(f"impact map: {args.n} states, machine: {machine}")
    print("errors against float64 with budget 48 and retry tiers to 16384; t rel: |Δt|/flight time")
    print(HEADER)
    rows = bench_impact_map(args.n, tuple(int(b) for b in args.budgets.split(",")))
    prof = profile(args.n)
    print("\nprofile (float64, budget 8):", json.dumps(prof, indent=1))
    result = {"machine": machine, "impact_map": rows, "profile": prof}
    with open(f"{args.out}/impact_map.json", "w") as fh:
        json.dump(result, fh, indent=1)
    with open(f"{args.out}/impact_map.md", "w") as fh:
        fh.write(f"machine: {machine}\n\n{HEADER}\n" + "\n".join(_fmt_row(r) for r in rows) + "\n")
        fh.write("\nprofile (float64, budget 8): " + json.dumps(prof) + "\n")
    print(f"\nwritten: {args.out}/impact_map.md, {args.out}/impact_map.json")
    if not args.skip_engine and importlib.util.find_spec("CMGDB") is not None:
        _engine(args, machine)


RESPONSE_HEADER = ("| design | depth | smoothing | boxes | test points | forward, s | "
                   "pathwise gradient, s (ratio) | randomized gradient, s (ratio) |\n"
                   "|---|---|---|---|---|---|---|---|")


def bench_response(depths=(12, 14), smoothing: float = 0.15, points: int = 8) -> list[dict]:
    """Warm wall time (best of 3) of ``linear_response`` of the power into the stem on the
    main attractor's covering of the μ = 2 design (experiments/drill_response.py:
    ``covering``, ``trim``, ``cost``): forward only, and with the gradient by all seven
    fields, pathwise and randomized."""
    import sys

    sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..",
                                    "experiments"))
    import drill_response as dr

    from vibrojax.drill_analysis import drill_grid

    model = FreeMassDrill(mass_ratio=2.0)
    grid = drill_grid(dr.BOUNCING_DOMAIN["lower"], dr.BOUNCING_DOMAIN["upper"])
    rows = []
    for d in depths:
        boxes = dr.covering(model, grid, d)
        rows.append(dr.cost(dr.Config("bouncing (mu = 2)", model, grid, d, smoothing, points),
                            boxes))
    return rows


def _fmt_response(r: dict) -> str:
    return (f"| {r['design']} | {r['depth']} | {r['smoothing']} | {r['boxes']} | "
            f"{r['test_points']} | {r['forward_s']:.2f} | {r['pathwise_s']:.2f} "
            f"({r['pathwise_ratio']:.2f}) | {r['randomized_s']:.2f} "
            f"({r['randomized_ratio']:.2f}) |")


def _response(args, machine: str) -> None:
    print(f"gradient cost of linear_response on the drill, machine: {machine}")
    print(RESPONSE_HEADER)
    rows = bench_response(tuple(int(d) for d in args.response_depths.split(",")))
    for r in rows:
        print(_fmt_response(r), flush=True)
    with open(f"{args.out}/response.json", "w") as fh:
        json.dump({"machine": machine, "response": rows}, fh, indent=1)
    with open(f"{args.out}/response.md", "w") as fh:
        fh.write(f"machine: {machine}\n\n{RESPONSE_HEADER}\n"
                 + "\n".join(_fmt_response(r) for r in rows) + "\n")
    print(f"written: {args.out}/response.md, {args.out}/response.json")


MP_HEADER = ("| processes | drill covering depth 14 (16 points), s | its transition matrix "
             "(256 points), s | matrix test points/s | per process | launch wall, s |\n"
             "|---|---|---|---|---|---|")


def _mp_worker(path: str) -> None:
    """One process of the --processes benchmark: warm timings of the drill's covering at
    depth 14 and of its transition matrix; process 0 writes them to ``path``."""
    from vibrojax import distributed
    from vibrojax.drill_analysis import drill_grid
    from vibrojax.setoriented import relative_attractor
    from vibrojax.transfer import transition_matrix

    distributed.initialize()
    drill = box_map(FreeMassDrill())
    boxes = relative_attractor(drill, drill_grid(), 14, 16, progress=False)

    def covering():
        return relative_attractor(drill, drill_grid(), 14, 16, progress=False)

    def matrix():
        return transition_matrix(drill, boxes, 256, progress=False)

    times = {}
    for name, fn in (("covering_s", covering), ("matrix_s", matrix)):
        fn()  # compile
        distributed.sync(name)
        t0 = time.perf_counter()
        fn()
        distributed.sync(name + "_done")
        times[name] = time.perf_counter() - t0
    if distributed.is_writer():
        with open(path, "w") as fh:
            json.dump({**times, "boxes": len(boxes), "matrix_points": len(boxes) * 256,
                       "processes": distributed.process_count()}, fh)


def _processes(args, machine: str) -> None:
    import sys
    import tempfile

    from vibrojax import launch

    print(f"the engine in 1 and 2 local processes (gloo), machine: {machine}")
    print(MP_HEADER)
    rows = []
    for n in (1, 2):
        with tempfile.TemporaryDirectory() as d:
            out = os.path.join(d, "times.json")
            t0 = time.perf_counter()
            rc = launch.launch([sys.executable, __file__, "--mp-worker", out], n, prefix=True)
            wall = time.perf_counter() - t0
            if rc != 0:
                raise RuntimeError(f"the {n}-process benchmark failed (exit status {rc})")
            with open(out) as fh:
                r = json.load(fh)
        r["wall_s"] = wall
        r["points_per_s"] = r["matrix_points"] / r["matrix_s"]
        rows.append(r)
        print(_fmt_mp(r), flush=True)
    with open(f"{args.out}/processes.json", "w") as fh:
        json.dump({"machine": machine, "processes": rows}, fh, indent=1)
    with open(f"{args.out}/processes.md", "w") as fh:
        fh.write(f"machine: {machine}\n\n{MP_HEADER}\n" + "\n".join(_fmt_mp(r) for r in rows)
                 + "\n")
    print(f"written: {args.out}/processes.md, {args.out}/processes.json")


def _fmt_mp(r) -> str:
    return (f"| {r['processes']} | {r['covering_s']:.2f} | {r['matrix_s']:.2f} | "
            f"{r['points_per_s'] / 1e3:.0f} k | {r['points_per_s'] / r['processes'] / 1e3:.0f} k | "
            f"{r['wall_s']:.0f} |")


def _engine(args, machine: str) -> None:
    print(f"\nset-oriented engine beside CMGDB, machine: {machine}")
    print(ENGINE_HEADER)
    rows = bench_engine(tuple(int(d) for d in args.depths.split(",")))
    with open(f"{args.out}/engine.json", "w") as fh:
        json.dump({"machine": machine, "engine": rows}, fh, indent=1)
    with open(f"{args.out}/engine.md", "w") as fh:
        fh.write(f"machine: {machine}\n\n{ENGINE_HEADER}\n"
                 + "\n".join(_fmt_engine(r) for r in rows) + "\n")
    print(f"written: {args.out}/engine.md, {args.out}/engine.json")


ENGINE_HEADER = ("| map | depth | CMGDB padded corners, s | CMGDB attracting sets | mode | boxes | "
                 "first call, s | warm, s | CMGDB / warm | orbit points outside (of 1e5) | "
                 "attractors (default) |\n|---|---|---|---|---|---|---|---|---|---|---|")


def _cmgdb_time(name: str, depth: int) -> tuple[float, int, int] | None:
    """CMGDB's Morse graph of the map at ``depth`` (subdiv_min = subdiv_max = depth) with its
    padded corner box map, vectorised (``BoxMapBatch``): seconds, Morse sets, attracting
    (minimal) sets. None when cmgdb is not installed."""
    try:
        import CMGDB
    except ImportError:
        return None
    lo, hi = (maps.HENON_DOMAIN if name == "henon" else maps.LESLIE_DOMAIN)

    def f(X):
        X = np.asarray(X)
        if name == "henon":
            return np.stack([1 - 1.4 * X[:, 0] ** 2 + X[:, 1], 0.3 * X[:, 0]], 1)
        s = (19.6 * X[:, 0] + 23.68 * X[:, 1]) * np.exp(-0.1 * (X[:, 0] + X[:, 1]))
        return np.stack([s, 0.7 * X[:, 0]], 1)

    def F(rect):
        return CMGDB.BoxMapBatch(f, np.asarray([rect]), padding=True)[0].tolist()

    model = CMGDB.Model(depth, depth, list(lo), list(hi), F)
    model.set_batch_map(lambda R: CMGDB.BoxMapBatch(f, R, padding=True))
    t = time.perf_counter()
    mg, _ = CMGDB.ComputeMorseGraph(model)
    t = time.perf_counter() - t
    nv = mg.num_vertices()
    return t, nv, sum(1 for v in range(nv) if not list(mg.adjacencies(v)))


def bench_engine(depths=(14, 20, 24), names=("henon", "leslie"), modes=None) -> list[dict]:
    """Covering (``relative_attractor``) plus transition matrix / box graph of the Hénon
    and Leslie maps in each box-map mode, beside CMGDB's Morse graph (padded corners) at
    the same depth when ``cmgdb`` is installed: first call (with compilation) and warm
    call, orbit points outside the covering, attractors found by default."""
    from vibrojax.boxes import Adaptive, Outer
    from vibrojax.setoriented import relative_attractor
    from vibrojax.transfer import attractors, transition_matrix

    modes = modes or {"sampled (64 Monte Carlo)": 64, "adaptive (<= 64)": Adaptive(64),
                      "outer, padded corners": Outer(), "outer, interval": Outer("interval")}
    rows = []
    for name in names:
        f = maps.henon if name == "henon" else maps.leslie
        grid = maps.henon_grid() if name == "henon" else maps.leslie_grid()
        orbit = maps.orbit_points(name)
        for depth in depths:
            cm = _cmgdb_time(name, depth)
            for label, mode in modes.items():
                times = []
                for _ in range(2):
                    t = time.perf_counter()
                    boxes = relative_attractor(f, grid, depth, mode, progress=False)
                    T = transition_matrix(f, boxes, mode, progress=False)
                    times.append(time.perf_counter() - t)
                rows.append({
                    "map": name, "depth": depth, "mode": label, "boxes": len(boxes),
                    "cmgdb_s": None if cm is None else cm[0],
                    "cmgdb_sets": None if cm is None else cm[1],
                    "cmgdb_attracting": None if cm is None else cm[2],
                    "first_s": times[0], "warm_s": times[1],
                    "outside": int((~boxes.contains(orbit)).sum()),
                    "attractors": len(attractors(T)),
                })
                print(_fmt_engine(rows[-1]), flush=True)
    return rows


def _fmt_engine(r: dict) -> str:
    cm = "n/a" if r["cmgdb_s"] is None else f"{r['cmgdb_s']:.3f}"
    ratio = "n/a" if r["cmgdb_s"] is None else f"{r['cmgdb_s'] / r['warm_s']:.1f}"
    att = "n/a" if r["cmgdb_attracting"] is None else str(r["cmgdb_attracting"])
    return (f"| {r['map']} | {r['depth']} | {cm} | {att} | {r['mode']} | {r['boxes']} | "
            f"{r['first_s']:.2f} | {r['warm_s']:.3f} | {ratio} | {r['outside']} | "
            f"{r['attractors']} |")


def _pipeline():
    """Whole-pipeline throughput on the drill (transition matrix incl. lookup/counting)."""
    from vibrojax.boxes import BoxGrid, BoxSet
    from vibrojax.transfer import pipeline_throughput

    model = FreeMassDrill()
    # Images only, NaN on BUDGET / INVALID, impact_map's default budget and retry tiers;
    # every test point of a box mapped (no admissible part), as the README's figure was measured.
    f = Map(box_map(model, observables=False).fn, batched=True)
    grid = BoxGrid([0.0, 0.0, -0.4, -3.5], [2 * np.pi, 5e-3, 0.4, 1.5],
                   periodic=[True, False, False, False])
    boxes = BoxSet.full(grid, 12)
    return pipeline_throughput(f, boxes, 256, 5)  # ~0.3 s a run; the VM jitters by 10 %


if __name__ == "__main__":
    main()
