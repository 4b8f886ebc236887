"""Parameter studies: design grids, initial states, regime classification, batched sweeps,
the momentum identity along a sweep, and the dimensionless scaling of the map."""

import math

import jax.numpy as jnp
import numpy as np
import pytest

import vibrojax as vj
from vibrojax import sweep
from vibrojax.measures import StepSamples


def test_designs_make_grids_and_validate():
    m, shape = sweep.designs(mass_ratio=[10.0, 20.0, 30.0])
    assert shape == (3,) and np.asarray(m.mass_ratio).shape == (3,)
    assert float(m.frequency) == 20e3
    m, shape = sweep.designs(mass_ratio=[10.0, 20.0], preload=[0.0, 5.0, 10.0])
    assert shape == (2, 3)
    np.testing.assert_array_equal(np.asarray(m.preload)[1], [0.0, 5.0, 10.0])
    np.testing.assert_array_equal(np.asarray(m.mass_ratio)[:, 2], [10.0, 20.0])
    with pytest.raises(ValueError, match="alpha1"):
        sweep.designs(alpha1=[0.5, 1.5])
    with pytest.raises(ValueError, match="unknown"):
        sweep.designs(mass=[1.0])
    with pytest.raises(ValueError, match="one or two"):
        sweep.designs()


def test_initial_states_are_valid_contact_states_for_every_design():
    m, _ = sweep.designs(frequency=[5e3, 20e3, 40e3])
    z = sweep.initial_states(m, 64, seed=1)
    assert z.shape == (64, 3, 4)
    for j, f in enumerate([5e3, 20e3, 40e3]):
        model = vj.FreeMassDrill(frequency=f)
        _, info = vj.impact_map(model, jnp.asarray(z[:, j]))
        assert not np.any(np.asarray(info.status) == vj.Status.INVALID)
        # the ball leaves the plunger: ydot <= plunger velocity, and lies below it
        w = model.u0 * model.omega
        assert np.all(z[:, j, 3] <= z[:, j, 2] + w * np.sin(z[:, j, 0]) + 1e-15)
        assert np.all(z[:, j, 1] - model.u0 * np.cos(z[:, j, 0]) >= 0.3e-3 - 1e-15)
    assert sweep.initial_states(vj.FreeMassDrill(), 5).shape == (5, 4)
    with pytest.raises(ValueError, match="positive"):
        sweep.initial_states(vj.FreeMassDrill(), 0)


def _samples(states, status, flight):
    n = states.shape[-2]
    zeros = np.zeros(states.shape[:-1])
    return StepSamples(states, np.broadcast_to(flight, zeros.shape), zeros, zeros, zeros, zeros,
                       zeros, np.broadcast_to(status, zeros.shape).astype(np.int32)[..., :n])


def test_classify_orbits_finds_periods_regimes_and_wraps_the_phase():
    model = vj.FreeMassDrill()
    rng = np.random.default_rng(0)
    K = 64
    cycle = np.array([[2 * np.pi - 1e-12, 1e-3, 0.1, -1.0], [1.0, 2e-3, 0.2, -2.0],
                      [3.0, 3e-3, -0.1, -0.5]])
    per3 = np.stack([cycle[k % 3] for k in range(K)])
    # every other return of the first state lies just across 2π (phase 1e-12 instead of
    # 2π − 1e-12): the same phase, so still a period-3 recurrence
    per3[::6, 0] = 1e-12
    rand = np.stack([rng.uniform(0, 2 * np.pi, K), rng.uniform(0, 5e-3, K),
                     rng.uniform(-1, 1, K), rng.uniform(-3, 0, K)], -1)
    states = np.stack([per3, rand, rand, per3, rand])
    status = np.zeros((5, K), np.int32)
    status[2, 10] = vj.Status.LANDED
    status[4, 3] = vj.Status.BUDGET
    flight = np.full((5, K), 1e-3)
    flight[3] = 1e-13  # time stops
    r = sweep.classify_orbits(model, _samples(states, status, flight), max_period=8)
    assert list(r.regime) == [sweep.Regime.PERIODIC, sweep.Regime.CHAOTIC, sweep.Regime.HOPPING,
                              sweep.Regime.STALLED, sweep.Regime.FAILED]
    assert r.period[0] == 3 and r.period[1] == 0
    fr = sweep.regime_fractions(sweep.Regimes(r.regime[:, None], r.period[:, None],
                                              r.spread[:, None]))
    assert fr["periodic"][0] == pytest.approx(0.2) and fr["period"][0] == 3
    with pytest.raises(ValueError, match="max_period"):
        sweep.classify_orbits(model, _samples(states[:, :10], status[:, :10], flight[:, :10]),
                              max_period=8)


@pytest.mark.slow
def test_a_thousand_value_sweep_is_one_batched_call_and_matches_single_designs():
    mus = np.geomspace(5.0, 1000.0, 1000)
    m, _ = sweep.designs(mass_ratio=mus)
    z0 = sweep.initial_states(vj.FreeMassDrill(), 2, seed=4)
    b = sweep.bifurcation(m, z0, n_keep=4, discard=2, max_period=2)
    assert b.samples.states.shape == (2, 1000, 4, 4)
    assert b.regimes.regime.shape == (2, 1000)
    for j in (0, 617, 999):  # three steps in: before rounding differences grow (measures tests)
        one = vj.measures.step_samples(vj.FreeMassDrill(mass_ratio=float(mus[j])), z0, 1,
                                       discard=2)
        np.testing.assert_allclose(b.samples.states[:, j, 0], np.asarray(one.states)[:, 0],
                                   rtol=1e-9, atol=1e-15)


@pytest.mark.slow
def test_impulse_identity_holds_along_a_sweep():
    # physics.md: the mean impulse rate is (1+μ)g + μF_A/M for every design; over finite
    # orbits the boundary term [ẏ + μẋ]/T is what is left, so pooled over many orbits the
    # rate is within a few per cent and converges as 1/T.
    mus = np.array([5.0, 20.0, 80.0, 200.0, 600.0])
    m, _ = sweep.designs(mass_ratio=mus)
    z0 = sweep.initial_states(vj.FreeMassDrill(), 24, seed=2)[:, None, :]
    a = vj.time_averages(m, z0, 1500, discard=100)
    p = vj.measures.pool(a, axis=0)
    ident = (1 + mus) * 9.81 + mus * 10.0
    np.testing.assert_allclose(p["impulse_rate"][0], ident, rtol=0.02)
    exact = np.asarray(a.identity) * np.asarray(a.time) + np.asarray(a.boundary)
    np.testing.assert_allclose(np.asarray(a.impulse), exact, rtol=1e-9)


@pytest.mark.slow
def test_designs_with_equal_dimensionless_groups_have_the_same_dimensionless_orbit():
    # (A, ε, a) = (u0, g, F_A/M) / (ℓ, ℓΩ², ℓΩ²), ℓ = u0 + (g + |F_A/M|)/Ω², with μ, α1, α2:
    # u0 → λu0 with Ω → Ω/√λ keeps them; so does scaling u0, g and F_A/M together at fixed Ω.
    base = vj.FreeMassDrill()
    lam = 4.0
    twins = [vj.FreeMassDrill(u0=base.u0 * lam, frequency=base.frequency / math.sqrt(lam)),
             vj.FreeMassDrill(u0=base.u0 * 3, gravity=base.gravity * 3, preload=base.preload * 3)]
    z0 = sweep.initial_states(base, 8, seed=5)

    def units(model):
        ell, om, vel = (float(v) for v in model.scales())
        return np.array([1.0, ell, vel, vel]), om, vel

    sb = units(base)[0]

    def dimensionless(model, n):
        s, om, vel = units(model)
        a = vj.time_averages(model, jnp.asarray(z0 / sb * s), n)  # the same start, rescaled
        return np.asarray(a.final) / s, np.asarray(a.time) * om, np.asarray(a.energy) / vel**2

    zb, tb, eb = dimensionless(base, 3)
    for twin in twins:
        np.testing.assert_allclose(np.asarray(twin.dimensionless()),
                                   np.asarray(base.dimensionless()), rtol=1e-12)
        zt, tt, et = dimensionless(twin, 3)
        np.testing.assert_allclose(zt, zb, rtol=1e-8, atol=1e-10)
        np.testing.assert_allclose(tt, tb, rtol=1e-8)
        np.testing.assert_allclose(et, eb, rtol=1e-7, atol=1e-12)
    # a design with other groups does not give the same orbit
    zo, _, _ = dimensionless(vj.FreeMassDrill(u0=base.u0 * lam), 3)
    assert np.max(np.abs(zo - zb)) > 1e-3


def test_match_attractors_follows_branches():
    prev = [np.array([0.1, 0.1]), np.array([0.8, 0.5])]
    cur = [np.array([0.82, 0.52]), np.array([0.4, 0.9]), np.array([0.12, 0.08])]
    assert sweep.match_attractors(prev, cur) == [1, None, 0]
    assert sweep.match_attractors([], cur) == [None, None, None]


# ------------------------------------------ synthetic orbit tails against a slow reference

def reference_classify(model, states, status, flight, max_period, tol, stall_time=1e-6):
    """classify_orbits' rule (its docstring) with Python loops, orbit by orbit: distances in
    units (1 rad, ℓ, ℓΩ, ℓΩ), ℓ = u0 + (g + |F_A/M|)/Ω², the phase difference wrapped by
    math.remainder; FAILED > STUCK > HOPPING > STALLED > PERIODIC/CHAOTIC; a period only
    for PERIODIC and HOPPING orbits. Returns (regime, period, spread) arrays."""
    batch = states.shape[:-2]

    def field(name, idx):
        return float(np.broadcast_to(np.asarray(getattr(model, name), np.float64), batch)[idx])

    regime, period, spread = (np.zeros(batch, np.int64), np.zeros(batch, np.int64),
                              np.zeros(batch))
    n = states.shape[-2]
    w = n - max_period
    for idx in np.ndindex(*batch):
        om = 2 * math.pi * field("frequency", idx)
        ell = field("u0", idx) + (field("gravity", idx) + abs(field("preload", idx))) / om**2
        unit = (1.0, ell, ell * om, ell * om)
        z = states[idx]
        dists = []
        for k in range(1, max_period + 1):
            worst = 0.0
            for j in range(w):
                d = z[j + k] - z[j]
                d[0] = math.remainder(d[0], 2 * math.pi)
                worst = max(worst, max(abs(d[c]) / unit[c] for c in range(4)))
            dists.append(worst)
        per = next((k for k, d in enumerate(dists, 1) if d <= tol), 0)
        st = {int(s) for s in status[idx]}
        if st & {int(vj.Status.BUDGET), int(vj.Status.INVALID)}:
            reg = sweep.Regime.FAILED
        elif int(vj.Status.STUCK) in st:
            reg = sweep.Regime.STUCK
        elif int(vj.Status.LANDED) in st:
            reg = sweep.Regime.HOPPING
        elif np.mean(flight[idx]) < stall_time / field("frequency", idx):
            reg = sweep.Regime.STALLED
        else:
            reg = sweep.Regime.PERIODIC if per else sweep.Regime.CHAOTIC
        regime[idx] = reg
        period[idx] = per if reg in (sweep.Regime.PERIODIC, sweep.Regime.HOPPING) else 0
        spread[idx] = min(dists)
    return regime, period, spread


def synthetic_tails(model, K=40, seed=0):
    """Eleven orbit tails of K steps whose regimes and periods are known by construction:
    hopping with a period-2 tail, periodic 3, hopping without a period, stuck / failed /
    stalled with a period-2 tail (no period reported), a period-2 tail with noise 1e-4 ℓ
    in x (periodic at tol 3e-4, chaotic at 1e-6), hopping on a fixed point (period 1),
    a period-4 tail whose phase wraps across 2π, and a period-2 tail with flights of 1 ns
    (20 times the stall limit of 1e-6 periods of 50 µs, 5e-11 s, yet below 1e-6 s), and
    a period-2 tail that leaves its cycle at step 30 (inside the compared window of n -
    max_period = 32 pairs: not periodic)."""
    rng = np.random.default_rng(seed)
    om = 2 * math.pi * float(model.frequency)
    ell = float(model.u0) + (float(model.gravity) + abs(float(model.preload))) / om**2

    def cycle(k):
        base = np.stack([rng.uniform(0.5, 5.5, k), rng.uniform(0, 5, k) * ell,
                         rng.uniform(-1, 1, k) * ell * om, rng.uniform(-2, 0, k) * ell * om], -1)
        return np.stack([base[j % k] for j in range(K)])

    rand = np.stack([rng.uniform(0, 2 * np.pi, K), rng.uniform(0, 5, K) * ell,
                     rng.uniform(-1, 1, K) * ell * om, rng.uniform(-2, 0, K) * ell * om], -1)
    noisy = cycle(2)
    noisy[:, 1] += 1e-4 * ell * rng.uniform(-1, 1, K)
    wrap = cycle(4)
    wrap[0::4, 0] = 2 * np.pi - 1e-9
    wrap[4::8, 0] = 1e-9  # the same phase, across 2π
    late = cycle(2)
    late[30:] = rand[30:]
    states = np.stack([cycle(2), cycle(3), rand, cycle(2), cycle(2), cycle(2), noisy,
                       cycle(1), wrap, cycle(2), late])
    status = np.zeros(states.shape[:2], np.int32)
    status[0, 5] = status[2, 30] = status[7, 0] = vj.Status.LANDED
    status[3, 12] = vj.Status.STUCK
    status[4, 7] = vj.Status.INVALID
    flight = np.full(states.shape[:2], 1e-4)
    flight[5] = 1e-12
    flight[9] = 1e-9
    return states, status, flight


def test_classify_orbits_keeps_the_period_of_a_hopping_orbit_against_a_slow_reference():
    # eleven hand-made tails (40 steps, max_period 8: ~30 ms of loops) cover every regime;
    # the hopping orbits keep the period of their recurring tail
    model = vj.FreeMassDrill()
    states, status, flight = synthetic_tails(model)
    R = sweep.Regime
    for tol, noisy in ((1e-6, R.CHAOTIC), (3e-4, R.PERIODIC)):
        r = sweep.classify_orbits(model, _samples(states, status, flight), max_period=8,
                                  tol=tol)
        assert list(r.regime) == [R.HOPPING, R.PERIODIC, R.HOPPING, R.STUCK, R.FAILED,
                                  R.STALLED, noisy, R.HOPPING, R.PERIODIC, R.PERIODIC,
                                  R.CHAOTIC]
        assert list(r.period) == [2, 3, 0, 0, 0, 0, 2 if noisy == R.PERIODIC else 0, 1, 4, 2,
                                  0]
        reg, per, spread = reference_classify(model, states, status, flight, 8, tol)
        np.testing.assert_array_equal(r.regime, reg)
        np.testing.assert_array_equal(r.period, per)
        np.testing.assert_allclose(r.spread, spread, rtol=1e-12, atol=1e-15)
    assert 0 < r.spread[6] <= 2e-4 and r.spread[2] > 0.1  # the noise, and no recurrence


def test_regime_fractions_by_hand():
    # 6 orbits (axis 0) x 2 designs. Design 0: periodic with periods 2, 2, 3, and three
    # hopping orbits of period 3 (not periodic ones: the most common periodic period is 2);
    # design 1: chaotic, stuck, failed, stalled and two hopping, no periodic orbit (period 0)
    R = sweep.Regime
    regime = np.array([[R.PERIODIC, R.CHAOTIC], [R.PERIODIC, R.STUCK], [R.PERIODIC, R.FAILED],
                       [R.HOPPING, R.STALLED], [R.HOPPING, R.HOPPING], [R.HOPPING, R.HOPPING]])
    period = np.array([[2, 0], [2, 0], [3, 0], [3, 0], [3, 5], [3, 5]])
    fr = sweep.regime_fractions(sweep.Regimes(regime, period, np.zeros((6, 2))))
    want = {"periodic": [3 / 6, 0], "chaotic": [0, 1 / 6], "hopping": [3 / 6, 2 / 6],
            "stuck": [0, 1 / 6], "failed": [0, 1 / 6], "stalled": [0, 1 / 6]}
    assert set(fr) == set(want) | {"period"}
    for k, v in want.items():
        np.testing.assert_allclose(fr[k], v, atol=1e-15, err_msg=k)
    np.testing.assert_array_equal(fr["period"], [2, 0])
    # over axis 1 (designs as the samples): orbit 0 has one periodic design of period 2
    fr1 = sweep.regime_fractions(sweep.Regimes(regime, period, np.zeros((6, 2))), axis=1)
    np.testing.assert_allclose(fr1["periodic"], [0.5, 0.5, 0.5, 0, 0, 0])
    np.testing.assert_array_equal(fr1["period"], [2, 2, 3, 0, 0, 0])


def test_bifurcation_classifies_what_step_samples_returns(monkeypatch):
    # step_samples replaced by the synthetic tails (no compile): bifurcation must pass it
    # the initial states broadcast over the designs, report the swept values, and classify
    # with its own max_period and tol (the hopping period included)
    m, _ = sweep.designs(mass_ratio=[5.0, 50.0])
    tails = [synthetic_tails(vj.FreeMassDrill(mass_ratio=mu), seed=s)
             for s, mu in enumerate((5.0, 50.0))]
    states, status, flight = (np.stack([t[i] for t in tails], axis=1) for i in range(3))
    calls = []

    def fake_step_samples(model, z, n_keep, discard, budget=8):
        calls.append((np.asarray(z), n_keep, discard, budget))
        assert n_keep == states.shape[-2]
        return _samples(states, status, flight)

    monkeypatch.setattr(sweep, "step_samples", fake_step_samples)
    z0 = sweep.initial_states(vj.FreeMassDrill(), 9, seed=3)
    b = sweep.bifurcation(m, z0, n_keep=40, discard=7, max_period=8, tol=3e-4, budget=5)
    (z, n_keep, discard, budget), = calls
    assert z.shape == (9, 1, 4) and (n_keep, discard, budget) == (40, 7, 5)
    np.testing.assert_array_equal(z[:, 0], z0)
    assert set(b.values) == {"mass_ratio"}
    np.testing.assert_array_equal(b.values["mass_ratio"], [5.0, 50.0])
    np.testing.assert_array_equal(b.samples.states, states)
    reg, per, spread = reference_classify(m, states, status, flight, 8, 3e-4)
    np.testing.assert_array_equal(b.regimes.regime, reg)
    np.testing.assert_array_equal(b.regimes.period, per)
    np.testing.assert_allclose(b.regimes.spread, spread, rtol=1e-12, atol=1e-15)
    assert b.regimes.regime[0, 1] == sweep.Regime.HOPPING and b.regimes.period[0, 1] == 2
    # per-design initial states (E, *S, 4) go through unchanged; other shapes are refused
    zs = np.stack([z0, z0 + 1e-4], axis=1)
    sweep.bifurcation(m, zs, n_keep=40, discard=7, max_period=8)
    np.testing.assert_array_equal(calls[-1][0], zs)
    with pytest.raises(ValueError, match="z0 must have shape"):
        sweep.bifurcation(m, np.zeros((9, 3, 4)), n_keep=40, max_period=8)


def test_initial_states_lie_in_their_documented_ranges_for_every_design():
    # 4000 states x 3 designs (milliseconds): plunger height in `height`, oscillator at
    # rest, ball leaving the tip downward at most `separation` faster; the same random
    # numbers for every design (phase, height and separation agree across designs)
    m, _ = sweep.designs(u0=[5e-6, 10e-6, 20e-6])
    z = sweep.initial_states(m, 4000, seed=9, height=(1e-3, 2e-3), separation=0.02)
    assert z.shape == (4000, 3, 4) and z.dtype == np.float64
    u0 = np.array([5e-6, 10e-6, 20e-6])
    om = 2 * math.pi * 20e3
    phi, x, xdot, ydot = np.moveaxis(z, -1, 0)
    gap = x - u0 * np.cos(phi)
    delta = u0 * om * np.sin(phi) - ydot
    assert np.all((0 <= phi) & (phi < 2 * math.pi)) and np.all(xdot == 0)
    assert np.all((1e-3 <= gap) & (gap <= 2e-3)) and np.all((0 <= delta) & (delta <= 0.02))
    for q in (phi, gap, delta):
        np.testing.assert_allclose(q, q[:, :1].repeat(3, axis=1), rtol=1e-9, atol=1e-15)
    # uniform draws: the means within 5 standard errors of the midpoints
    for q, lo, hi in ((phi[:, 0], 0, 2 * math.pi), (gap[:, 0], 1e-3, 2e-3),
                      (delta[:, 0], 0, 0.02)):
        assert abs(q.mean() - (lo + hi) / 2) < 5 * (hi - lo) / math.sqrt(12 * 4000)
    np.testing.assert_array_equal(sweep.initial_states(m, 4000, seed=9, height=(1e-3, 2e-3),
                                                       separation=0.02), z)


def test_match_attractors_against_brute_force_assignment():
    # random features (5-D, 2-5 attractors per side; 200 cases, ~0.1 s): the matching must
    # be the assignment of least total Euclidean distance over all injective maps
    # (enumerated), with pairs farther than max_distance then dropped
    import itertools

    rng = np.random.default_rng(4)
    for _ in range(200):
        prev = list(rng.uniform(0, 1, (int(rng.integers(2, 6)), 5)) * 0.5)
        cur = list(rng.uniform(0, 1, (int(rng.integers(2, 6)), 5)) * 0.5)
        dist = np.array([[math.dist(p, c) for p in prev] for c in cur])
        best, best_cost = None, math.inf
        k = min(len(prev), len(cur))
        for rows in itertools.combinations(range(len(cur)), k):
            for cols in itertools.permutations(range(len(prev)), k):
                cost = sum(dist[r, c] for r, c in zip(rows, cols, strict=True))
                if cost < best_cost - 1e-12:
                    best, best_cost = dict(zip(rows, cols, strict=True)), cost
        want = [best[r] if r in best and dist[r, best[r]] <= 0.3 else None
                for r in range(len(cur))]
        assert sweep.match_attractors(prev, cur, max_distance=0.3) == want
    # Euclidean, not another norm: (0.1, 0.1, 0.1) apart is 0.173 <= 0.2
    assert sweep.match_attractors([np.zeros(3)], [np.full(3, 0.1)]) == [0]


def test_covering_study_rows_from_a_hand_built_operator(monkeypatch):
    # The covering, its transfer operator and the classification replaced by a hand-built
    # 16-box operator (numpy only, no compile; the attractors, basins, measures and rates
    # are the package's own): closed classes X = {0, 1} (a 2-cycle whose box 1 loses 1 of
    # its 10 test points out of the covering), Z = {8} and Y = {15} (fixed boxes);
    # transients 2-7 -> 0, 9-12 -> 8, 13-14 -> 15: basins of 8, 5 and 3 of the 16 equal
    # boxes. Three designs; the fake classification calls X periodic of period 2, Y
    # chaotic, Z periodic of period 1 (design 1) or an artefact (designs 0 and 2), in a
    # changing order, so the branch labels must follow the attractors, not the order.
    from types import SimpleNamespace

    import scipy.sparse as sp

    import vibrojax.classify as C
    import vibrojax.drill_analysis as da
    import vibrojax.setoriented as so
    import vibrojax.transfer as tr

    domain = {"lower": [0.0, -0.1, -1.0], "upper": [1e-3, 0.1, 1.0]}
    boxes = vj.BoxSet.full(da.drill_grid(domain["lower"], domain["upper"]), 4)
    counts = np.zeros((16, 16), np.int64)
    counts[0, 1], counts[1, 0], counts[8, 8], counts[15, 15] = 10, 9, 10, 10
    counts[2:8, 0], counts[9:13, 8], counts[13:15, 15] = 10, 10, 10
    i = np.arange(16.0)
    obs = {"flight_time": 1e-4 * (1 + i), "deflector_impulse": 1e-3 * (1 + i) ** 2,
           "deflector_energy": 1e-2 * (1 + i), "deflector_hits": i % 3,
           "landed": 0.5 * (i == 1), "momentum_in": 0.1 * i, "momentum_out": 0.1 * i + 0.01}
    T = vj.TransferOperator(boxes, sp.csr_matrix(counts), np.full(16, 10), observables=obs)
    box = {"X": [0, 1], "Z": [8], "Y": [15]}
    kinds = {2.0: [("X", "periodic", 2), ("Y", "chaotic", 0), ("Z", "artefact", 0)],
             3.0: [("Z", "periodic", 1), ("Y", "chaotic", 0), ("X", "periodic", 2)],
             4.0: [("Y", "chaotic", 0), ("Z", "artefact", 0), ("X", "periodic", 2)]}

    def classify(T_, atts, mu, prob=None, scale=None, points=None):
        assert T_ is T and prob.shape == (16, 3) and points == 8
        return [SimpleNamespace(members=(next(j for j, a in enumerate(atts) if box[n][0] in a),),
                                kind=kind, period=per, lyapunov=-0.5 if per else 0.2)
                for n, kind, per in kinds[mu]]

    monkeypatch.setattr(da, "box_map", lambda model: ("map", float(model.mass_ratio)))
    monkeypatch.setattr(so, "relative_attractor", lambda f, grid, depth, points: boxes)
    monkeypatch.setattr(tr, "transition_matrix", lambda f, b, points: T)
    monkeypatch.setattr(C, "drill_point_map", lambda model: float(model.mass_ratio))
    monkeypatch.setattr(C, "drill_scale", lambda model: None)
    monkeypatch.setattr(C, "classify_attractors", classify)
    models = [vj.FreeMassDrill(mass_ratio=mu) for mu in (2.0, 3.0, 4.0)]
    out = sweep.covering_study(models, depth=4, points=8, domain=domain)

    def want(name, kind, per, model):
        b = box[name]  # the invariant measure is uniform on each class (a cycle, a loop)
        mean = {k: float(np.mean(v[b])) for k, v in obs.items()}
        tau = mean["flight_time"]
        mu = float(model.mass_ratio)
        return {"boxes": len(b), "closed_classes": 1, "kind": kind, "period": per,
                "leak": 0.05 if name == "X" else 0.0,  # (0 + 1/10) / 2 for X
                "lyapunov_per_step": -0.5 if per else 0.2,
                "basin_fraction": {"X": 8 / 16, "Z": 5 / 16, "Y": 3 / 16}[name],
                "impulse_identity": (1 + mu) * float(model.gravity) + mu * float(model.preload),
                "mean_flight_time_s": tau, "impulse_rate": mean["deflector_impulse"] / tau,
                "energy_rate": mean["deflector_energy"] / tau,
                "deflector_hit_rate": mean["deflector_hits"] / tau,
                "landing_probability_per_step": mean["landed"],
                "momentum_residual": 0.01 / tau}

    branches = {2.0: [0, 1], 3.0: [2, 1, 0], 4.0: [1, 0]}  # X 0, Y 1, Z 2 throughout
    assert len(out) == 3
    for res, model in zip(out, models, strict=True):
        mu = float(model.mass_ratio)
        assert res["model"] == model.to_dict() and res["domain"] == domain
        assert (res["depth"], res["covering_boxes"], res["closed_classes"]) == (4, 16, 3)
        rows = [k for k in kinds[mu] if k[1] != "artefact"]
        assert res["artefacts"] == 3 - len(rows)
        assert [r["branch"] for r in res["attractors"]] == branches[mu]
        for got, (name, kind, per) in zip(res["attractors"], rows, strict=True):
            exp = want(name, kind, per, model)
            assert set(got) == set(exp) | {"branch"}
            for k, v in exp.items():
                assert got[k] == (pytest.approx(v, rel=1e-12, abs=1e-15)
                                  if isinstance(v, float) else v), (mu, name, k)
