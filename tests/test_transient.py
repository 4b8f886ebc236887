"""Transient chaos and long-run regimes (vibrojax.transient).

References: synthetic exponential / geometric samples with known rates for the censored
statistics; a hand-computed Kaplan–Meier curve; ``vibrojax.simulate`` (one orbit at a
time, its own scan) for the batched lifetime counter and its sums; the momentum identity
of physics.md with its boundary term, and its finite-time bound from the parameters
alone, for the transient and the absorbed regime.
"""

import math

import jax.numpy as jnp
import numpy as np
import pytest

import vibrojax as vj
from vibrojax import drill_analysis as da
from vibrojax import transient as tr

MODEL = vj.FreeMassDrill()
ABSORBING = (int(vj.Status.LANDED), int(vj.Status.STUCK))
MAX_IMPACTS = 300
CHUNK = 32


def _synthetic(n, censored):
    """A Lifetimes holding only durations (the statistics read impacts, time, censored,
    failed and flight_time)."""
    n = np.asarray(n, np.float64)
    z = np.zeros_like(n)
    return tr.Lifetimes(impacts=n, time=n, censored=np.asarray(censored, bool),
                        failed=np.zeros(n.size, bool), status=z, flight_time=n,
                        deflector_impulse=z, deflector_energy=z, deflector_hits=z, landings=z,
                        initial_state=np.zeros((n.size, 4)), final_state=np.zeros((n.size, 4)),
                        max_impacts=int(n.max()))


# ------------------------------------------------------------------------ statistics


def test_censored_exponential_interval_covers_the_true_rate():
    rng = np.random.default_rng(7)
    rate, c, n, reps = 0.01, 150.0, 200, 400
    cover_rate = cover_mean = 0
    means = []
    for _ in range(reps):
        t = rng.exponential(1 / rate, n)
        fit = tr.censored_exponential_fit(np.minimum(t, c), t > c)
        cover_rate += fit.rate_ci[0] <= rate <= fit.rate_ci[1]
        cover_mean += fit.mean_ci[0] <= 1 / rate <= fit.mean_ci[1]
        means.append(fit.mean)
    # binomial(400, 0.95): ±3 sd is [0.917, 0.983]
    assert 0.917 <= cover_rate / reps <= 0.983
    assert 0.917 <= cover_mean / reps <= 0.983
    assert abs(np.mean(means) * rate - 1) < 0.03  # 22 % censored, MLE nearly unbiased


def test_censored_exponential_limits():
    t = np.array([3.0, 5.0, 10.0])
    fit = tr.censored_exponential_fit(t, np.zeros(3, bool))
    assert fit.mean == pytest.approx(6.0)  # no censoring: the sample mean
    none = tr.censored_exponential_fit(t, np.ones(3, bool))
    assert none.events == 0 and none.rate == 0 and math.isinf(none.mean)
    # zero events in exposure 18: rate < chi2(0.975; 2) / 36 = -ln(0.025) / 18
    assert none.rate_ci[1] == pytest.approx(-math.log(0.025) / 18)
    with pytest.raises(ValueError):
        tr.censored_exponential_fit([1.0, -1.0], [False, False])
    with pytest.raises(ValueError):
        tr.censored_exponential_fit([1.0], [False], level=1.5)


def test_kaplan_meier_hand_example():
    t, S = tr.kaplan_meier([1, 2, 2, 3, 4], [False, False, True, False, True])
    np.testing.assert_array_equal(t, [1, 2, 3])
    # 4/5; then 1 death of 4 at risk; then 1 of 2 at risk
    np.testing.assert_allclose(S, [0.8, 0.6, 0.3])


def test_tail_fit_recovers_a_geometric_escape_rate():
    """Initial fast escapes (uniform in 1..50) then a shifted geometric tail."""
    p, reps, cover = 0.002, 200, 0
    rng = np.random.default_rng(3)
    for _ in range(reps):
        fast = rng.random(600) < 0.3
        n = np.where(fast, rng.integers(1, 51, 600), 100 + rng.geometric(p, 600))
        cens = n > 3000
        n = np.minimum(n, 3000)
        past = n > 200
        fit = tr.censored_exponential_fit(n[past] - 200, cens[past])
        cover += fit.rate_ci[0] <= p <= fit.rate_ci[1]
    assert 0.90 <= cover / reps <= 0.99  # ±3 sd of binomial(200, 0.95), O(p) slack
    s = tr.lifetime_statistics(_synthetic(n, cens), tail_start=200, bootstrap=200)
    kappa = -math.log1p(-p)
    lo, hi = s.escape_rate_per_impact_ci
    assert lo < s.escape_rate_per_impact < hi and hi - lo < kappa
    assert s.orbits == 600 and s.absorbed == int((~cens).sum())
    assert s.mean_impacts_boot_ci[0] < s.impacts.mean < s.mean_impacts_boot_ci[1]
    # median from the survival curve equals the sample median (nothing censored below it)
    assert s.median_impacts == np.sort(n)[299]


# ------------------------------------------------------------------------ initial states


def test_initial_states():
    z = tr.seed_like_states(200, seed=1)
    assert z.shape == (200, 4)
    assert bool(np.all(np.asarray(da.admissible(MODEL)(jnp.asarray(z)))))
    assert np.all((z[:, 1] >= 0.5e-3) & (z[:, 1] <= 4e-3))
    r = tr.rounding_perturbations(50)
    assert np.array_equal(r[0], tr.SEED_STATE)
    assert np.unique(r[:, 1]).size == 50
    assert np.max(np.abs(r[:, 1] - 1e-3)) <= 49 * np.spacing(1e-3)
    np.testing.assert_array_equal(r[:, [0, 2, 3]], np.tile(np.array(tr.SEED_STATE)[[0, 2, 3]],
                                                           (50, 1)))
    with pytest.raises(ValueError):
        tr.seed_like_states(0)
    with pytest.raises(ValueError):
        tr.seed_like_states(4, x_range=(1e-6, 1e-3))  # below u0: ball under the deflector


def test_stack_release_phase():
    a = (MODEL.gravity + MODEL.preload) / (MODEL.u0 * MODEL.omega**2)
    assert tr.stack_release_phase(MODEL) == pytest.approx(2 * math.pi - math.acos(a))
    assert tr.stack_release_phase(vj.FreeMassDrill(u0=1e-12)) is None


# ------------------------------------------------------------------------ batched orbits


def _first_absorbing(orbit):
    k = np.flatnonzero(np.isin(orbit.status, ABSORBING))
    return int(k[0]) if k.size else None


def _check_against_simulate(r, i, z0):
    """Lane i of r against simulate from z0: same first-landing step, same sums."""
    o = vj.simulate(MODEL, z0, n=MAX_IMPACTS)
    k = _first_absorbing(o)
    if r.censored[i]:
        assert k is None and r.impacts[i] == MAX_IMPACTS
        k = MAX_IMPACTS - 1
    else:
        assert r.impacts[i] == k + 1  # the same first-landing step, exactly
        assert r.time[i] == pytest.approx(o.times[k] + o.info.pinch_time[k], rel=1e-12)
    assert r.flight_time[i] == pytest.approx(o.times[k + 1] - o.times[0], rel=1e-12)
    for name in ("deflector_impulse", "deflector_energy"):
        assert getattr(r, name)[i] == pytest.approx(
            np.sum(getattr(o.info, name)[: k + 1]), rel=1e-12)
    assert r.deflector_hits[i] == np.sum(o.info.deflector_hits[: k + 1])
    np.testing.assert_allclose(r.final_state[i], o.states[k + 1], rtol=1e-12, atol=1e-18)


@pytest.mark.slow
def test_lifetime_counter_matches_simulate_on_single_orbits():
    """One orbit at a time the ensemble's kernel and simulate evaluate the same map on a
    batch of one, so their orbits agree to the last bit over hundreds of steps (batches
    of other shapes round differently, and orbits separate by ~30x per impact)."""
    z0 = tr.seed_like_states(12, seed=11)
    runs = [tr.ensemble_lifetimes(MODEL, z[None], MAX_IMPACTS, chunk=CHUNK) for z in z0]
    landed = sum(int(not r.censored[0]) for r in runs)
    assert 2 <= landed < len(runs)  # both outcomes are exercised
    for r, z in zip(runs, z0, strict=True):
        _check_against_simulate(r, 0, z)


@pytest.fixture(scope="module")
def ens():
    """72 lanes (more than MIN_BUCKET, so the live ones are repacked into 64): 40 stack
    release states, which land in their first step, and 32 orbits of the seed's kind."""
    phr = tr.stack_release_phase(MODEL)
    rel = np.asarray(da.release_states(MODEL, jnp.asarray(phr + np.linspace(0, 0.5, 40))))
    z0 = np.concatenate([rel, tr.seed_like_states(32, seed=11)])
    return z0, tr.ensemble_lifetimes(MODEL, z0, MAX_IMPACTS, chunk=CHUNK)


def test_batched_lifetimes(ens):
    z0, r = ens
    assert not r.failed.any()
    assert np.all(r.impacts[:40] == 1) and not r.censored[:40].any()
    for i in (0, 17, 39):  # one step is deterministic: simulate agrees to rounding
        o = vj.simulate(MODEL, z0[i], n=1)
        assert o.status[0] == int(vj.Status.LANDED)
        assert r.flight_time[i] == pytest.approx(o.info.flight_time[0], rel=1e-9)
        assert r.deflector_energy[i] == pytest.approx(o.info.deflector_energy[0], rel=1e-9)
    seed_kind = slice(40, None)
    assert np.all(np.isin(r.status[seed_kind][~r.censored[seed_kind]], ABSORBING))
    assert np.all(r.impacts[seed_kind][r.censored[seed_kind]] == MAX_IMPACTS)
    assert np.all(r.landings == ~r.censored)
    assert np.all((r.time <= r.flight_time) & (r.time > r.flight_time - 1 / MODEL.frequency))


def _balance(model, r):
    """Σ impulse and (1+μ)gT + μ(F_A/M)T + [ẏ + μẋ] per orbit (physics.md)."""
    mu = float(model.mass_ratio)
    P = lambda z: z[:, 3] + mu * z[:, 2]
    rhs = da.impulse_identity(model) * r.flight_time + P(r.final_state) - P(r.initial_state)
    return r.deflector_impulse, rhs


def test_transient_sums_hold_the_momentum_identity(ens):
    _, r = ens
    lhs, rhs = _balance(MODEL, r)
    np.testing.assert_allclose(lhs, rhs, rtol=1e-10)
    rates = tr.regime_rates(MODEL, r)
    assert abs(rates.identity_residual) < 1e-9 * rates.impulse_identity
    assert rates.landing_fraction == pytest.approx((~r.censored).sum() / r.impacts.sum())


@pytest.mark.slow
def test_absorbed_regime_identity(ens):
    _, r = ens
    idx = np.flatnonzero(~r.censored)[:8]
    a = tr.absorbing_regime(MODEL, r.final_state[idx], 400, chunk=CHUNK)
    assert np.all(a.impacts == 400) and not a.failed.any()
    assert np.all(a.landings == 400)  # μ = 200: every hop ends in a plastic landing
    assert np.all(a.deflector_hits == 0)  # the ball lies still: no free bounces
    lhs, rhs = _balance(MODEL, a)
    np.testing.assert_allclose(lhs, rhs, rtol=1e-10)
    rates = tr.regime_rates(MODEL, a)
    ident = da.impulse_identity(MODEL)
    assert abs(rates.identity_residual) < 1e-9 * ident
    # finite-time tolerance from the parameters alone: release states have ẏ = 0 and
    # |ẋ| ≤ u0Ω, so |[ẏ + μẋ]| ≤ 2μu0Ω per orbit
    bound = 2 * MODEL.mass_ratio * MODEL.u0 * MODEL.omega * idx.size / a.flight_time.sum()
    assert abs(rates.impulse_rate - ident) <= bound
    assert bound < 0.01 * ident  # 8 orbits × 400 hops resolve the identity to < 1 %


@pytest.mark.slow
def test_hop_excursions_end_at_the_first_return():
    """Single excursions (a batch of one, bit-identical to simulate, as above)."""
    phr = tr.stack_release_phase(MODEL)
    for seed in range(3):
        e = tr.hop_excursions(MODEL, 1, spread=1e-9, chunk=CHUNK, seed=seed)
        assert not e.censored[0] and e.landings[0] == e.impacts[0]
        o = vj.simulate(MODEL, e.initial_state[0], n=int(e.impacts[0]) + 4)
        off = np.abs(np.mod(o.states[1:, 0] - phr + math.pi, 2 * math.pi) - math.pi)
        first = int(np.flatnonzero(off <= tr.RETURN_TOL)[0])
        assert e.impacts[0] == first + 1
        assert e.deflector_energy[0] == pytest.approx(
            np.sum(o.info.deflector_energy[: first + 1]), rel=1e-12)
        assert e.flight_time[0] == pytest.approx(o.times[first + 1] - o.times[0], rel=1e-12)
        rates = tr.regime_rates(MODEL, e)
        assert abs(rates.identity_residual) < 1e-9 * rates.impulse_identity


def test_bad_input():
    with pytest.raises(ValueError):
        tr.ensemble_lifetimes(MODEL, np.zeros(4), 10)
    with pytest.raises(ValueError):
        tr.ensemble_lifetimes(MODEL, np.full((2, 4), np.nan), 10)
    with pytest.raises(ValueError):
        tr.ensemble_lifetimes(MODEL, tr.seed_like_states(2), 0)
    with pytest.raises(ValueError):
        tr.absorbing_regime(MODEL, tr.seed_like_states(2), 0)
    with pytest.raises(ValueError):
        tr.chain_lifetimes(MODEL, [4], coordinates="polar")
    with pytest.raises(ValueError):
        tr.chain_lifetimes(MODEL, [6, 4])
    with pytest.raises(ValueError):
        tr.gap_grid(log_gap=(-2.0, -14.0))


# ------------------------------------------------------------------------ gap coordinates


def test_gap_coordinates_conjugate_the_box_map():
    z = tr.seed_like_states(16, seed=5)
    w = tr.to_gap_coordinates(MODEL, jnp.asarray(z))
    np.testing.assert_allclose(np.asarray(w[:, 1]),
                               np.log10(z[:, 1] - MODEL.u0 * np.cos(z[:, 0])), rtol=1e-14)
    np.testing.assert_allclose(np.asarray(tr.from_gap_coordinates(MODEL, w)), z, rtol=1e-13,
                               atol=1e-18)
    g = tr.gap_map(MODEL, absorb_landing=False)
    img, vals = g(w)
    zn, info = vj.impact_map(MODEL, jnp.asarray(z))
    zn = np.asarray(zn)
    ok = np.isfinite(np.asarray(img[:, 1]))
    assert ok.sum() >= 12
    np.testing.assert_allclose(np.asarray(img)[ok, 1],
                               np.log10(zn[ok, 1] - MODEL.u0 * np.cos(zn[ok, 0])), rtol=1e-9)
    np.testing.assert_allclose(np.asarray(vals)[ok, 0], np.asarray(info.flight_time)[ok], rtol=1e-9)
    assert bool(np.all(np.asarray(g.admissible(w))))
