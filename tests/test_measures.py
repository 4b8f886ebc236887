"""Drilling measures: time averages, blows and removal, batches of designs, pooling."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import SEED_Z0

import vibrojax as vj
from vibrojax import drill_analysis as da
from vibrojax import measures as M
from vibrojax.boxes import BoxGrid, BoxSet, MonteCarlo

SEED_STATE = np.array(SEED_Z0)  # an array: the batch functions take (..., 4)


def _states(model, n, seed=0):
    return vj.sweep.initial_states(model, n, seed=seed)


@pytest.mark.slow
def test_time_averages_are_the_sums_of_an_orbit():
    # Independent path: simulate() runs the map lane by lane; sums taken here with numpy.
    model = vj.FreeMassDrill()
    n, discard = 300, 25
    a = vj.time_averages(model, SEED_STATE, n, discard=discard)
    o = vj.simulate(model, SEED_STATE, n=n + discard)
    sl = slice(discard, discard + n)
    T = o.times[discard + n] - o.times[discard]
    np.testing.assert_allclose(float(a.time), T, rtol=1e-12)
    np.testing.assert_allclose(float(a.energy_rate), o.info.deflector_energy[sl].sum() / T,
                               rtol=1e-10)
    np.testing.assert_allclose(float(a.impact_rate), o.info.deflector_hits[sl].sum() / T,
                               rtol=1e-12)
    landed = np.isin(o.status[sl], [vj.Status.LANDED, vj.Status.STUCK])
    assert float(a.landed_fraction) == pytest.approx(landed.mean(), abs=1e-15)
    np.testing.assert_allclose(np.asarray(a.final), o.states[discard + n], rtol=1e-9, atol=1e-15)
    assert float(a.plunger_rate) == pytest.approx(n / T, rel=1e-12)


def test_impulse_rate_is_the_momentum_identity_with_its_boundary_term():
    # physics.md: Σ impulses = ((1+μ)g + μF_A/M) T + [ẏ⁺ + μẋ⁺], exactly, for any orbit.
    model = vj.FreeMassDrill(mass_ratio=jnp.array([10.0, 50.0, 200.0]))
    z0 = _states(vj.FreeMassDrill(), 6)[:, None, :]
    a = vj.time_averages(model, z0, 400, discard=10)
    mu = np.array([10.0, 50.0, 200.0])
    ident = (1 + mu) * 9.81 + mu * 10.0
    np.testing.assert_allclose(np.asarray(a.identity), np.broadcast_to(ident, (6, 3)))
    ok = np.asarray(a.time) > 1e-3  # orbits that stall (see sweep.Regime.STALLED) excluded
    lhs = np.asarray(a.impulse)[ok]
    rhs = (np.asarray(a.identity) * np.asarray(a.time) + np.asarray(a.boundary))[ok]
    np.testing.assert_allclose(lhs, rhs, rtol=1e-9)
    assert np.all(np.asarray(a.failed) == 0)


@pytest.mark.slow
def test_a_batch_of_designs_equals_one_design_at_a_time():
    # (3 steps: the map expands rounding differences by up to ~1e4 per step, so a vmapped
    # and a plain call, which round differently, separate within ~8 steps)
    z0 = _states(vj.FreeMassDrill(), 2, seed=3)
    m2, shape = vj.sweep.designs(mass_ratio=[20.0, 200.0], frequency=[18e3, 20e3, 22e3])
    g = vj.time_averages(m2, z0[:, None, None, :], 3)
    assert shape == (2, 3) and g.time.shape == (2, 2, 3)
    for i, j, mu, f in ((0, 0, 20.0, 18e3), (1, 2, 200.0, 22e3)):
        one = vj.time_averages(vj.FreeMassDrill(mass_ratio=mu, frequency=f), z0, 3)
        for name in ("time", "energy", "impulse", "final"):
            np.testing.assert_allclose(np.asarray(getattr(g, name))[:, i, j],
                                       np.asarray(getattr(one, name)), rtol=1e-9, atol=1e-15)


def test_design_axes_are_found_wherever_they_broadcast():
    mus = jnp.array([10.0, 20.0, 30.0])
    for zshape, B, D, E in (((5, 1), (5, 3), 3, 5), ((3,), (3,), 3, 1), ((2, 5, 3), (2, 5, 3), 3, 10)):
        models, b, perm, d, e = M.design_batch(vj.FreeMassDrill(mass_ratio=mus), zshape)
        assert (tuple(b), d, e) == (B, D, E)
        np.testing.assert_array_equal(np.asarray(models.mass_ratio), mus)
        assert np.asarray(models.u0).shape == (3,)
        z = jnp.arange(np.prod(B) * 4, dtype=float).reshape(B + (4,))
        back = M._from_designs(M._to_designs(z, b, perm, d, e), b, perm)
        np.testing.assert_array_equal(np.asarray(back), np.asarray(z))
        # design index d of the (D, E) layout holds mass_ratio[d]
        lab = jnp.broadcast_to(mus, B)[..., None] * jnp.ones(4)
        np.testing.assert_array_equal(np.asarray(M._to_designs(lab, b, perm, d, e))[:, :, 0],
                                      np.repeat(np.asarray(mus)[:, None], e, axis=1))


def _reference_blows(model, z, info, removal):
    """Blows of one step without a pinch, from first principles: the ball leaves the
    plunger at height U with velocity ẏ (Eq. 7) and hits the deflector at v₁ = √(ẏ² + 2gU);
    each bounce returns at α2 times the previous speed."""
    U = z[1] - model.u0 * math.cos(z[0])
    v = math.sqrt(z[3] ** 2 + 2 * model.gravity * U)
    a2 = model.alpha2
    energies = [0.5 * (1 - a2**2) * (a2**k * v) ** 2 for k in range(int(info["hits"]))]
    eth = removal.threshold / removal.ball_mass
    above = [e for e in energies if e > eth]
    return energies, len(above), sum(e - eth for e in above) / removal.specific_energy


def test_blows_match_the_bounce_sequence_of_free_flight():
    model = vj.FreeMassDrill()
    # the oscillator thrown up (ẋ > 0) so that the ball rattles on the deflector
    z = vj.sweep.initial_states(model, 400, height=(1e-3, 5e-3), separation=0.5)
    up = np.random.default_rng(0).uniform(0.5, 2.0, len(z))
    z[:, 2] += up
    z[:, 3] += up - np.random.default_rng(1).uniform(0.0, 2.0, len(z))
    _, info = vj.impact_map(model, jnp.asarray(z))
    info = vj.ImpactInfo(*(np.asarray(x) for x in info))
    sel = np.flatnonzero(~np.isfinite(info.pinch_time) & (info.deflector_hits > 0)
                         & (info.carry_time == 0))
    assert len(sel) > 50 and (info.deflector_hits[sel] > 1).sum() > 5
    removal = vj.RemovalModel(threshold=2e-4)
    b = M.blows(model, jnp.asarray(z), vj.ImpactInfo(*(jnp.asarray(x) for x in info)), removal)
    for i in sel:
        energies, n_above, removed = _reference_blows(
            model, z[i], {"hits": info.deflector_hits[i]}, removal)
        assert float(b.first[i]) == pytest.approx(energies[0], rel=1e-8)
        assert sum(energies) == pytest.approx(float(info.deflector_energy[i]), rel=1e-8)
        assert float(b.above[i]) == n_above
        assert float(b.removed[i]) == pytest.approx(removed, rel=1e-7, abs=1e-30)


@pytest.mark.parametrize("first,count,r,eth", [
    (1.0, 5.0, 0.49, 0.2), (1.0, np.inf, 0.49, 0.2), (1.0, np.inf, 0.49, 0.0),
    (1.0, 3.0, 0.0, 0.5), (0.1, 4.0, 0.81, 0.2), (2.0, 7.0, 0.81, 0.3), (1.0, 0.0, 0.5, 0.1),
])
def test_threshold_counting_against_enumeration(first, count, r, eth):
    K, over = M._above_threshold(jnp.float64(first), jnp.float64(count), jnp.float64(r),
                                 jnp.float64(eth))
    ks = range(int(min(count, 2000)))
    e = [first * r**k for k in ks]
    above = [x for x in e if x > eth]
    if eth == 0 and math.isinf(count) and r > 0:
        assert math.isinf(float(K))
        assert float(over) == pytest.approx(first / (1 - r), rel=1e-12)
    else:
        assert float(K) == len(above)
        assert float(over) == pytest.approx(sum(x - eth for x in above), rel=1e-12, abs=1e-15)


@pytest.mark.slow
def test_pool_is_the_ratio_of_sums_with_a_delta_method_interval():
    model = vj.FreeMassDrill()
    acc = model.u0 * model.omega**2
    th = (model.gravity + model.preload) / acc
    rng = np.random.default_rng(2)
    phi = rng.uniform(0, 2 * np.pi, 200)
    phi = phi[np.cos(phi) >= th]
    a = vj.time_averages(model, np.asarray(da.release_states(model, jnp.asarray(phi))), 6)
    p = M.pool(a)
    E, T = np.asarray(a.energy), np.asarray(a.time)
    assert p["energy_rate"][0] == pytest.approx(E.sum() / T.sum(), rel=1e-12)
    boot = [(E[i].sum() / T[i].sum()) for i in
            (rng.integers(0, len(E), len(E)) for _ in range(2000))]
    assert p["energy_rate"][1] == pytest.approx(1.96 * np.std(boot), rel=0.25)


@pytest.mark.slow
def test_invariant_measure_average_agrees_with_orbit_time_averages():
    # The hopping regime (ball at rest, oscillator hopping), a map of the release phase. With
    # a preload of 2e4 m/s^2 the hops are short and the map mildly expanding, so a 1-D Ulam
    # matrix resolves it; its error is measured by the momentum residual (the impulse rate's
    # distance from the exact identity), and the energy rate must agree within ten times that.
    # (For the seed's preload the release map expands by ~1e4 per hop; see README.)
    model = vj.FreeMassDrill(preload=2e4)
    acc = model.u0 * model.omega**2
    th = (model.gravity + model.preload) / acc
    rng = np.random.default_rng(1)
    phi = rng.uniform(0, 2 * np.pi, 4000)
    phi = phi[np.cos(phi) >= th][:1000]
    assert len(phi) == 1000
    a = vj.time_averages(model, np.asarray(da.release_states(model, jnp.asarray(phi))), 200,
                         discard=30)
    p = M.pool(a)
    T = vj.transition_matrix(da.release_map(model),
                             BoxSet.full(BoxGrid([0.0], [2 * np.pi], periodic=[True]), 10),
                             MonteCarlo(32), progress=False)
    atts = vj.attractors(T)
    mu = vj.invariant_measure(T, max(atts, key=len))
    r = da.drilling_rates(T, mu)
    resid = abs(r["impulse_rate"] / da.impulse_identity(model) - 1)
    assert resid < 1e-4
    err = abs(r["energy_rate"] / p["energy_rate"][0] - 1)
    assert err <= 10 * resid + p["energy_rate"][1] / p["energy_rate"][0]


def test_bad_input_raises():
    model = vj.FreeMassDrill()
    with pytest.raises(ValueError, match="shape"):
        vj.time_averages(model, np.zeros(3), 10)
    with pytest.raises(ValueError, match="n_impacts"):
        vj.time_averages(model, SEED_STATE, 0)
    with pytest.raises(ValueError, match="discard"):
        vj.time_averages(model, SEED_STATE, 5, discard=-1)
    with pytest.raises(ValueError, match="broadcast"):
        vj.time_averages(vj.FreeMassDrill(mass_ratio=jnp.ones(3) * 50), np.zeros((4, 4)), 5)
    with pytest.raises(ValueError, match="threshold"):
        vj.RemovalModel(threshold=-1.0)
    with pytest.raises(ValueError, match="ball_mass"):
        vj.RemovalModel(ball_mass=0.0)


# ------------------------------------------- user-facing values against independent references
def test_impulse_identity_by_hand():
    # (1 + μ) g + μ F_A/M from the model's fields: 51·9.81 + 50·25 = 500.31 + 1250 = 1750.31,
    # and with arrays of μ (broadcast): 11·3.7 + 10·(−2) = 20.7, 201·3.7 + 200·(−2) = 343.7.
    assert float(M.impulse_identity(vj.FreeMassDrill(mass_ratio=50.0, gravity=9.81,
                                                      preload=25.0))) == pytest.approx(1750.31)
    got = M.impulse_identity(vj.FreeMassDrill(mass_ratio=jnp.array([10.0, 200.0]), gravity=3.7,
                                              preload=-2.0))
    np.testing.assert_allclose(np.asarray(got), [20.7, 343.7], rtol=1e-14)


def _hand_info(steps):
    """An ImpactInfo of hand-set steps: dicts of the fields that matter to `blows`."""
    def col(name, default, dtype=np.float64):
        return jnp.asarray(np.array([st.get(name, default) for st in steps], dtype))
    return vj.ImpactInfo(
        flight_time=col("flight_time", 1e-3), deflector_hits=col("hits", 0, np.int32),
        deflector_impulse=col("impulse", 0.0), deflector_energy=col("E", 0.0),
        status=col("status", int(vj.Status.OK), np.int32), impact_speed=col("speed", 1.0),
        rest_time=col("rest", np.inf), pinch_time=col("pinch", np.inf),
        carry_time=col("carry", 0.0), iterations=col("iterations", 1, np.int32))


def test_blow_split_and_threshold_on_hand_built_steps():
    """Blows of hand-built steps against the module's rule worked by hand (α2 = 0.7, r = α2²
    = 0.49, g = 9.81, φ = π/2 so the ball leaves the plunger at U = x; threshold 2e-4 J on a
    2 g ball, e_th = 0.1 J/kg; w = 1e8 J/m³).

    Rest then pinch (a ball that started free): the free flight from (U, ẏ) reaches the
    deflector at v₁² = ẏ² + 2gU and the Zeno sequence of bounces takes all of ½v₁² =
    ½ẏ² (the throw's share) + gU (gravity's share), first blow ½(1 − r)v₁², count inf; the
    pinch blow is the rest, E − ½ẏ² − gU, and is removal (e − e_th)/w when above e_th. A
    pinch without a rest, or after a carried start, lumps the step's E into one blow. A
    free step of n hits has blows first·rᵏ with first = E(1 − r)/(1 − rⁿ)."""
    model = vj.FreeMassDrill()
    g, r = 9.81, 0.49
    assert (model.gravity, model.alpha2) == (g, 0.7)
    half_pi = math.pi / 2
    rest = {"rest": 4e-3, "pinch": 7e-3, "hits": 12, "status": int(vj.Status.LANDED)}
    steps = [
        # A: dropped from rest at U = 2 mm: ½v₁² = gU = 0.01962 (gravity's only); pinch 0.5
        ((half_pi, 2e-3, 0.3, 0.0), {**rest, "E": 0.01962 + 0.5}),
        # A2: the same E from U = 4 mm: gravity takes 0.01962 more, the pinch 0.48038
        ((half_pi, 4e-3, 0.3, 0.0), {**rest, "E": 0.01962 + 0.5}),
        # B: thrown down at 0.8 m/s from U = 1 mm: ½v₁² = 0.32 + 0.00981; pinch 0.05 < e_th;
        # first blow 0.51·0.32981 = 0.1682031 > e_th, the next 0.0824195 below
        ((half_pi, 1e-3, 0.0, -0.8), {**rest, "status": int(vj.Status.PINCH),
                                          "E": 0.32 + 0.00981 + 0.05}),
        # B2: thrown up at 0.8 m/s: the same speed at the deflector, the same blows
        ((half_pi, 1e-3, 0.0, 0.8), {**rest, "status": int(vj.Status.PINCH),
                                         "E": 0.32 + 0.00981 + 0.05}),
        # C: pinch without a rest: E = 0.3 lumped, one blow above e_th
        ((half_pi, 1e-3, 0.0, -0.8), {"pinch": 2e-3, "hits": 3, "E": 0.3}),
        # D: a carried start, then rest and pinch: E = 0.07 lumped, below e_th
        ((half_pi, 1e-3, 0.0, 0.0), {**rest, "carry": 1e-5, "E": 0.07}),
        # E: free flight, 6 hits, first blow 1: 1, .49, .2401, .117649 above e_th, .0576 not
        ((half_pi, 1e-3, 0.0, -1.0), {"hits": 6, "E": (1 - r**6) / (1 - r)}),
        # F: nothing hit the deflector
        ((half_pi, 1e-3, 0.0, -1.0), {"hits": 0, "E": 0.0}),
    ]
    z = jnp.asarray([s[0] for s in steps])
    info = _hand_info([s[1] for s in steps])
    removal = vj.RemovalModel(ball_mass=2e-3, threshold=2e-4, specific_energy=1e8)
    blows = jax.jit(M.blows)  # one compilation for the three removal models (0.8 s, not 5)
    b = blows(model, z, info, removal)
    first_b = 0.51 * 0.32981
    expect = {
        "first": [0.51 * 0.01962, 0.51 * 0.03924, first_b, first_b, 0, 0, 1.0, 0],
        "count": [np.inf, np.inf, np.inf, np.inf, 0, 0, 6, 0],
        "pinch": [0.5, 0.48038, 0.05, 0.05, 0.3, 0.07, 0, 0],
        "lumped": [False, False, False, False, True, True, False, False],
        "above": [1, 1, 1, 1, 1, 0, 4, 0],
        "removed": np.array([0.4, 0.38038, first_b - 0.1, first_b - 0.1, 0.2, 0,
                             1 + 0.49 + 0.2401 + 0.117649 - 4 * 0.1, 0]) / 1e8}
    for name, want in expect.items():
        np.testing.assert_allclose(np.asarray(getattr(b, name)), want, rtol=1e-12, atol=1e-15,
                                   err_msg=name)
    # Gravity's share of the flight: the pinch blows of A and A2 differ by g·ΔU exactly.
    assert float(b.pinch[0] - b.pinch[1]) == pytest.approx(g * 2e-3, rel=1e-12)
    # The threshold in J converts per unit ball mass: a 1 g ball, e_th = 0.2 J/kg, drops the
    # 0.1682 first blows of B/B2 and the 0.117649 blow of E.
    b1 = blows(model, z, info, vj.RemovalModel(ball_mass=1e-3, threshold=2e-4,
                                               specific_energy=1e8))
    np.testing.assert_array_equal(np.asarray(b1.above), [1, 1, 0, 0, 1, 0, 3, 0])
    # e_th = 0 (allowed): every blow counts, the Zeno sequences' infinitely many included.
    b0 = blows(model, z, info, vj.RemovalModel(threshold=0.0, specific_energy=1e8))
    np.testing.assert_array_equal(np.asarray(b0.above), [np.inf] * 4 + [1, 1, 6, 0])
    np.testing.assert_allclose(np.asarray(b0.removed)[4:],
                               np.array([0.3, 0.07, (1 - r**6) / (1 - r), 0]) / 1e8, rtol=1e-12)


def _pinch_blows_reference(model, z, E, eth):
    """Blows of one step that ends in a pinch after the ball came to rest, from scratch: the
    ball's free flight from (U, ẏ) deposits the bounces ½(1 − α2²)v₁²α2^(2k) (k = 0, 1, …,
    v₁² = ẏ² + 2gU), the pinch the remainder E − ½v₁². (number above e_th, Σ (e − e_th))."""
    U = max(z[1] - model.u0 * math.cos(z[0]), 0.0)
    v1sq = z[3] ** 2 + 2 * model.gravity * U
    r = model.alpha2**2
    e, count, over = 0.5 * (1 - r) * v1sq, 0, 0.0
    while e > eth:
        count, over, e = count + 1, over + e - eth, e * r
    pinch = E - 0.5 * v1sq
    if pinch > eth:
        count, over = count + 1, over + pinch - eth
    return count, over


def test_time_averages_and_pool_recomputed_from_step_samples():
    """time_averages' sums and rates (time, energy, impulse, removal, blows above threshold,
    landings) and pool's pooled values against numpy over step_samples of the same orbits.

    The orbits: the oscillator released from the resting ball at the pool test's ~100
    phases (the same call, so time_averages compiles once for both), 6 steps each: every
    step a hop, a pinch on the resting ball and a plastic landing (LANDED). The ball rests on
    the deflector (U = 0, ẏ = 0), so each step's deflector energy E (spread 3e-4 … 470 J/kg)
    is one pinch blow; e_th = 100 J/kg puts blows on both sides. ~600 steps of one design
    suffice: the sums are exact to rounding, so a per-step or per-orbit fault shows at any
    size; only step_samples adds a compilation."""
    model = vj.FreeMassDrill()
    acc = model.u0 * model.omega**2
    th = (model.gravity + model.preload) / acc
    rng = np.random.default_rng(2)
    phi = rng.uniform(0, 2 * np.pi, 200)
    phi = phi[np.cos(phi) >= th]
    z0 = np.asarray(da.release_states(model, jnp.asarray(phi)))
    removal = vj.RemovalModel(ball_mass=1e-3, threshold=0.1, specific_energy=2e8)
    eth = 0.1 / 1e-3
    a = vj.time_averages(model, z0, 6, removal=removal)
    s = M.step_samples(model, z0, 6)
    zs = np.asarray(s.states)
    np.testing.assert_array_equal(zs[:, 0], z0)  # the state each step starts from
    status = np.asarray(s.status)
    assert np.all(status == vj.Status.LANDED)
    ft, E = np.asarray(s.flight_time), np.asarray(s.deflector_energy)
    imp = np.asarray(s.deflector_impulse)
    ref = np.array([[_pinch_blows_reference(model, zs[o, j], E[o, j], eth) for j in range(6)]
                    for o in range(len(z0))])  # (orbits, steps, 2)
    above, removed = ref[..., 0].sum(axis=1), ref[..., 1].sum(axis=1) / 2e8
    assert 0.2 < np.mean(ref[..., 0]) < 0.8  # blows on both sides of the threshold
    T = ft.sum(axis=1)
    for name, want in (("time", T), ("energy", E.sum(axis=1)), ("impulse", imp.sum(axis=1)),
                       ("above", above), ("removed", removed), ("steps", np.full(len(T), 6)),
                       ("landed", np.full(len(T), 6)), ("failed", np.zeros(len(T))),
                       ("lumped", np.zeros(len(T))), ("first_landing", np.zeros(len(T))),
                       ("energy_rate", E.sum(axis=1) / T), ("impulse_rate", imp.sum(axis=1) / T),
                       ("removal_rate", removed / T), ("blow_rate", above / T),
                       ("plunger_rate", 6 / T), ("mean_flight_time", T / 6),
                       ("landed_fraction", np.ones(len(T)))):
        np.testing.assert_allclose(np.asarray(getattr(a, name)), want, rtol=1e-12,
                                   atol=1e-300, err_msg=name)
    p = M.pool(a)
    for name, q in (("energy_rate", E), ("impulse_rate", imp), ("removal_rate", removed),
                    ("blow_rate", above), ("plunger_rate", np.full(len(T), 6))):
        assert p[name][0] == pytest.approx(q.sum() / T.sum(), rel=1e-12), name
    assert p["landed_fraction"][0] == 1.0
