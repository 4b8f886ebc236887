"""Coverage of every confidence interval the package reports.

For each interval: data simulated with numpy (fixed seeds) from a law with a known truth,
the package's nominal 95 % interval computed in each of ``REPS`` = 2000 replications
(1000 for the bootstrap, more where that is cheap or needed), and
:func:`assert_covers` asserts that it holds the truth in 93–97 % of them and that it
misses on either side in at most 4 % (a two-sided interval misses 2.5 % on each side;
a conservative one less). The intervals:

- ``measures.pool`` (delta-method ratio Σq/ΣT for six rates, the landed fraction's
  normal interval) and ``scene.pooled_rate`` (the same delta method);
- the Student-t intervals ``classify.mean_confidence_interval`` (also the Lyapunov
  interval of ``classify``) and ``scene._mean_ci``; the Wilson interval ``scene._wilson``;
- in ``transient``: ``censored_exponential_fit`` (chi-square rate and mean intervals),
  and through ``lifetime_statistics`` the Clopper–Pearson interval of the absorbed
  fraction, the bootstrap interval of the mean lifetime and the tail's escape-rate
  interval; the delta-method ``_ratio`` through ``regime_rates``;
- ``kaplan_meier``, a curve: a hand example with ties, the empirical survival function
  when nothing is censored, and the Greenwood interval around it (computed here) on
  censored data.

Sizes: with 2000 replications the binomial SE of a coverage of 95 % is 0.49 %, so the
band 93–97 % is ±4 SE; an interval narrowed by √2 (83 %) lies 15 SE below it, one with a
one-sided quantile (90 %) 4 SE, one with a standard error off by √n (≈ 100 % or ≈ 0 %)
far outside. The SE of a tail's miss fraction at 2.5 % is 0.35 %, so 4 % is 4 SE above
it, and an interval shifted off its estimate by a sixth of its half-width misses 4.8 %
on one side.
"""

import math

import numpy as np
import pytest

import vibrojax as vj
from vibrojax import classify, scene
from vibrojax import measures as M
from vibrojax import transient as tr

REPS = 2000
BAND = (0.93, 0.97)
TAIL = 0.04


def assert_covers(lo, hi, truth, what: str, tail: float = TAIL) -> float:
    """Fraction of replications with lo ≤ truth ≤ hi in BAND, and the fractions where the
    interval lies wholly above / below the truth each at most ``tail``; returns the
    coverage. The assertion message reports the coverage and both misses."""
    lo, hi, truth = np.broadcast_arrays(*(np.asarray(x, np.float64) for x in (lo, hi, truth)))
    cover = float(np.mean((lo <= truth) & (truth <= hi)))
    above, below = float(np.mean(lo > truth)), float(np.mean(hi < truth))
    msg = (f"{what}: coverage {cover:.2%} of {lo.size} (want {BAND[0]:.0%}–{BAND[1]:.0%}); "
           f"interval above the truth {above:.2%}, below it {below:.2%} (want ≤ {tail:.1%})")
    assert BAND[0] <= cover <= BAND[1] and above <= tail and below <= tail, msg
    return cover


# ------------------------------------------------------------------ delta method, pooling


def _time_averages(**fields) -> M.TimeAverages:
    """A TimeAverages holding the given (reps, n) arrays, zeros elsewhere (pool reads
    only the sums, the time and the landed fraction)."""
    shape = next(iter(fields.values())).shape
    zero = np.zeros(shape)
    full = {f: fields.get(f, zero) for f in M.TimeAverages._fields}
    full["final"] = np.zeros(shape + (4,))
    return M.TimeAverages(**full)


def _orbit_sums(rng, shape):
    """Per-orbit times T (gamma, mean 1 s, CV 0.5) and sums q of six laws with known
    ratios E[q] / E[T]: a normal impulse with an intercept (a boundary term: the mean of
    the per-orbit ratios q/T is then 44, not 43), a gamma energy, Poisson counts, a
    skewed removed volume (T times a gamma) and a step count of 1 + Poisson."""
    T = rng.gamma(4.0, 0.25, shape)
    q = {
        "impulse": (3.0 + 40.0 * T + rng.normal(0.0, 2.0, shape), 43.0),
        "energy": (rng.gamma(8.0 * T, 0.375), 3.0),
        "hits": (rng.poisson(12.0 * T).astype(float), 12.0),
        "removed": (1e-6 * T * rng.gamma(4.0, 0.25, shape), 1e-6),
        "above": (rng.poisson(5.0 * T).astype(float), 5.0),
        "steps": (1.0 + rng.poisson(30.0 * T), 31.0),
    }
    return T, q


RATE_OF = {"impulse": "impulse_rate", "energy": "energy_rate", "hits": "impact_rate",
           "removed": "removal_rate", "above": "blow_rate", "steps": "plunger_rate"}


def test_pool_rates_cover_the_ratio_of_means():
    # 400 orbits a replication: the ratio estimator's bias and skew are O(1/n); at 100
    # orbits the skewed laws miss up to 4 % on one side, at 400 (measured over 20000
    # replications) coverage is 94.6–95.1 % with at most 3.2 % missed on a side
    rng = np.random.default_rng(20240601)
    T, q = _orbit_sums(rng, (REPS, 400))
    out = M.pool(_time_averages(time=T, **{k: v for k, (v, _) in q.items()}), axis=1)
    for field, (_, truth) in q.items():
        R, h = out[RATE_OF[field]]
        assert R.shape == (REPS,)
        assert_covers(R - h, R + h, truth, f"pool {RATE_OF[field]}")


def test_pool_landed_fraction_covers_its_mean():
    # per-orbit fractions Binomial(40, π)/40 with π ~ Beta(3, 7): mean 0.3 (mildly
    # skewed), 200 orbits a replication: the normal interval of a mean covers 94.7 %
    # there (measured over 40000 replications); 8000 replications (cheap, vectorized) put
    # the binomial SE at 0.24 %
    rng = np.random.default_rng(7001)
    shape = (8000, 200)
    lf = rng.binomial(40, rng.beta(3.0, 7.0, shape)) / 40.0
    m, h = M.pool(_time_averages(time=np.ones(shape), landed_fraction=lf), axis=1)[
        "landed_fraction"]
    assert_covers(m - h, m + h, 0.3, "pool landed_fraction")


def test_scene_pooled_rate_covers_the_ratio_of_means():
    # the delta method of scene.pooled_rate, 400 orbits a replication (as for pool)
    rng = np.random.default_rng(5151)
    T, q = _orbit_sums(rng, (REPS, 400))
    for field in ("impulse", "hits"):
        v, truth = q[field]
        ci = np.array([scene.pooled_rate(v[r], T[r])["ci95"] for r in range(REPS)])
        assert_covers(ci[:, 0], ci[:, 1], truth, f"scene.pooled_rate {field}")


def _regime(T, energy, impulse) -> tr.Lifetimes:
    """A Lifetimes of n orbits with times T and the two sums regime_rates intervals."""
    n = T.size
    z = np.zeros(n)
    return tr.Lifetimes(impacts=np.full(n, 10.0), time=T, censored=np.zeros(n, bool),
                        failed=np.zeros(n, bool), status=z, flight_time=T,
                        deflector_impulse=impulse, deflector_energy=energy,
                        deflector_hits=z, landings=z, initial_state=np.zeros((n, 4)),
                        final_state=np.zeros((n, 4)), max_impacts=10)


def test_regime_rates_cover_the_ratio_of_means():
    # transient._ratio (delta method) through regime_rates, 400 orbits a replication
    model = vj.FreeMassDrill()
    rng = np.random.default_rng(3131)
    T, q = _orbit_sums(rng, (REPS, 400))
    (eng, e_true), (imp, i_true) = q["energy"], q["impulse"]
    rates = [tr.regime_rates(model, _regime(T[r], eng[r], imp[r])) for r in range(REPS)]
    e_ci = np.array([r.energy_rate_ci for r in rates])
    i_ci = np.array([r.impulse_rate_ci for r in rates])
    assert_covers(e_ci[:, 0], e_ci[:, 1], e_true, "regime_rates energy_rate_ci")
    assert_covers(i_ci[:, 0], i_ci[:, 1], i_true, "regime_rates impulse_rate_ci")


# ------------------------------------------------------------------------ Student t, Wilson


def _normal_samples(seed, n):
    """REPS normal samples of n values (mean 2.5, sd 0.7), each with a NaN appended (the
    intervals drop non-finite values). n = 6: the t quantile 2.571 against z = 1.96 is
    the difference between 95 % and 89 %."""
    x = np.random.default_rng(seed).normal(2.5, 0.7, (REPS, n))
    return np.concatenate([x, np.full((REPS, 1), np.nan)], axis=1), 2.5


def test_classify_mean_confidence_interval_covers_the_mean():
    x, truth = _normal_samples(616, 6)
    mh = np.array([classify.mean_confidence_interval(v) for v in x])
    assert_covers(mh[:, 0] - mh[:, 1], mh[:, 0] + mh[:, 1], truth,
                  "classify.mean_confidence_interval")


def test_scene_mean_ci_covers_the_mean():
    x, truth = _normal_samples(626, 6)
    res = [scene._mean_ci(v) for v in x]
    assert all(r["n"] == 6 for r in res)
    ci = np.array([r["ci95"] for r in res])
    m = np.array([r["mean"] for r in res])
    np.testing.assert_allclose(ci.mean(axis=1), m, rtol=1e-12)  # centred on the mean
    assert_covers(ci[:, 0], ci[:, 1], truth, "scene._mean_ci")


def test_scene_wilson_covers_the_fraction():
    # p uniform on [0.05, 0.95] (averaging the binomial's oscillating coverage), 200 trials:
    # the exact mean coverage of the Wilson interval there is 95.0 %, 2.5 % missed on each
    # side; with the sign of z²/2n in its centre flipped it is 89 %, 10 % on one side
    rng = np.random.default_rng(9090)
    n = 200
    p = rng.uniform(0.05, 0.95, REPS)
    k = rng.binomial(n, p)
    ci = np.array([scene._wilson(int(kk), n) for kk in k])
    assert_covers(ci[:, 0], ci[:, 1], p, "scene._wilson")


# ------------------------------------------------------------------- censored lifetimes


def test_censored_exponential_fit_covers_rate_and_mean():
    # exponential lifetimes (rate 0.5) censored at independent exponential times (mean 4):
    # 1/3 censored, ~133 events a replication; at that many events the chi-square
    # interval is near nominal (measured over 40000 replications 95.5 %, the +2 dof of
    # its upper end conservative by O(1/√d))
    rng = np.random.default_rng(4242)
    rate, E = 0.5, 200
    t = rng.exponential(1 / rate, (REPS, E))
    c = rng.exponential(4.0, (REPS, E))
    fits = [tr.censored_exponential_fit(np.minimum(t[r], c[r]), t[r] > c[r])
            for r in range(REPS)]
    rci = np.array([f.rate_ci for f in fits])
    mci = np.array([f.mean_ci for f in fits])
    assert_covers(rci[:, 0], rci[:, 1], rate, "censored_exponential_fit rate_ci")
    assert_covers(mci[:, 0], mci[:, 1], 1 / rate, "censored_exponential_fit mean_ci")


def test_censored_exponential_fit_with_few_events():
    # 6 uncensored lifetimes: 2·rate·S ~ χ²(12) exactly, so the lower end χ²(2.5 %; 2d)/2S
    # misses exactly 2.5 % and the upper χ²(97.5 %; 2d + 2)/2S 1.0 % (conservative):
    # coverage 96.5 %. With the lower end's dof 2d + 2 it misses 6.6 % (coverage 92.4 %),
    # with 2d − 2 dof 0.6 % (98.4 %), with d never (99.0 %). The exact lower tail allows a
    # tighter bound on it, 3.5 %: 4 SE above 2.5 % at 4000 replications (SE 0.25 %; the
    # coverage's SE is 0.29 %, so 96.5 % is 1.8 SE inside the band).
    rng = np.random.default_rng(88)
    rate, E, reps = 2.0, 6, 4000
    t = rng.exponential(1 / rate, (reps, E))
    fits = [tr.censored_exponential_fit(t[r], np.zeros(E, bool)) for r in range(reps)]
    assert all(f.events == E for f in fits)
    rci = np.array([f.rate_ci for f in fits])
    assert_covers(rci[:, 0], rci[:, 1], rate, "censored_exponential_fit rate_ci, d = 6",
                  tail=0.035)


P_ESCAPE, MAX_IMPACTS, TAU = 0.05, 40, 0.02


def _lifetimes(rng, E) -> tr.Lifetimes:
    """E orbits with geometric lifetimes N (escape probability P_ESCAPE per impact),
    censored after MAX_IMPACTS, and exponential flight times (mean TAU) per impact: the
    lifetime in seconds is then exponential with rate P_ESCAPE / TAU (a geometric sum of
    exponentials), censored at the independent time of the MAX_IMPACTS-th impact."""
    N = rng.geometric(P_ESCAPE, E)
    cens = N > MAX_IMPACTS
    n = np.minimum(N, MAX_IMPACTS).astype(np.float64)
    t = rng.gamma(n, TAU)
    z = np.zeros(E)
    return tr.Lifetimes(impacts=n, time=t, censored=cens, failed=np.zeros(E, bool),
                        status=z, flight_time=t, deflector_impulse=z, deflector_energy=z,
                        deflector_hits=z, landings=z, initial_state=np.zeros((E, 4)),
                        final_state=np.zeros((E, 4)), max_impacts=MAX_IMPACTS)


@pytest.fixture(scope="module")
def lifetime_stats():
    """lifetime_statistics of REPS ensembles of 400 orbits (13 % censored, ~350 events,
    ~150 of them in the tail past the median), without the bootstrap (tested below)."""
    rng = np.random.default_rng(2718)
    return [tr.lifetime_statistics(_lifetimes(rng, 400), bootstrap=0) for _ in range(REPS)]


def test_lifetime_fits_cover_the_escape_probability_and_rate(lifetime_stats):
    # in impacts d/S is the MLE of the escape probability p, the Poisson interval holds
    # to O(p) (conservative by 1/(1 − p) in variance); in seconds the law is exponential
    n = np.array([s.impacts.rate_ci for s in lifetime_stats])
    m = np.array([s.impacts.mean_ci for s in lifetime_stats])
    t = np.array([s.seconds.rate_ci for s in lifetime_stats])
    assert_covers(n[:, 0], n[:, 1], P_ESCAPE, "lifetime_statistics impacts.rate_ci")
    assert_covers(m[:, 0], m[:, 1], 1 / P_ESCAPE, "lifetime_statistics impacts.mean_ci")
    assert_covers(t[:, 0], t[:, 1], P_ESCAPE / TAU, "lifetime_statistics seconds.rate_ci")


def test_absorbed_fraction_clopper_pearson_covers(lifetime_stats):
    # 400 orbits, P(absorbed) = 1 − 0.95^40 = 0.871: the exact coverage of Clopper–Pearson
    # there is 95.6 % (conservative), 2.4 % / 2.0 % missed on the two sides; with the
    # one-sided quantiles (α for α/2) 91.4 %, 4.8 % / 3.8 % (at 200 orbits 92.8 %)
    truth = 1 - (1 - P_ESCAPE) ** MAX_IMPACTS
    ci = np.array([s.absorbed_fraction_ci for s in lifetime_stats])
    f = np.array([s.absorbed_fraction for s in lifetime_stats])
    assert np.all((ci[:, 0] <= f) & (f <= ci[:, 1]))
    assert_covers(ci[:, 0], ci[:, 1], truth, "lifetime_statistics absorbed_fraction_ci")


def test_tail_escape_rate_interval_covers_kappa(lifetime_stats):
    # geometric lifetimes are memoryless: past the median the excess is geometric with the
    # same p, so κ = −log(1 − p) per impact is the truth for every tail_start
    kappa = -math.log1p(-P_ESCAPE)
    ci = np.array([s.escape_rate_per_impact_ci for s in lifetime_stats])
    assert_covers(ci[:, 0], ci[:, 1], kappa, "lifetime_statistics escape_rate_per_impact_ci")


def test_bootstrap_interval_covers_the_mean_lifetime():
    # Σ N / d estimates E[min(N, M)] / P(N ≤ M) = 1/p exactly for geometric N. 1000
    # ensembles (binomial SE 0.69 %) of 200 orbits, 300 resamples each: measured over 4000
    # replications the percentile interval covers 94.6 %, 2.6 % / 2.8 % missed on the
    # sides (at 100 orbits 94.2 %, 3.8 % on one side: the ratio's skew)
    rng = np.random.default_rng(1618)
    reps = 1000
    ci = np.array([tr.lifetime_statistics(_lifetimes(rng, 200), bootstrap=300,
                                          seed=r).mean_impacts_boot_ci for r in range(reps)])
    assert_covers(ci[:, 0], ci[:, 1], 1 / P_ESCAPE, "lifetime_statistics mean_impacts_boot_ci")


# -------------------------------------------------------------------------- Kaplan–Meier


def test_kaplan_meier_hand_example_with_ties():
    # t = 1: 1 of 8 dies; t = 2: 2 of 7 die, the censored 2 leaves after them; t = 3
    # censored only (no step); t = 4: 2 of the 3 left (4, 4, 6) die
    t, S = tr.kaplan_meier([2, 1, 2, 4, 2, 3, 4, 6], [False, False, True, False, False,
                                                       True, False, True])
    np.testing.assert_array_equal(t, [1, 2, 4])
    np.testing.assert_allclose(S, [7 / 8, 7 / 8 * 5 / 7, 7 / 8 * 5 / 7 * 1 / 3], rtol=1e-15)


def test_kaplan_meier_is_the_empirical_survival_without_censoring():
    rng = np.random.default_rng(31)
    d = rng.geometric(0.2, 300).astype(float)  # many ties
    t, S = tr.kaplan_meier(d, np.zeros(d.size, bool))
    np.testing.assert_array_equal(t, np.unique(d))
    np.testing.assert_allclose(S, [(d > x).mean() for x in t], rtol=0, atol=1e-14)


def test_kaplan_meier_greenwood_interval_covers_the_true_survival():
    # exponential lifetimes (rate 1), exponential censoring (rate 0.5, 1/3 censored), 200
    # orbits: at t0 = ln 2 (S = 1/2, ~86 events before it) the KM estimate ± 1.96 Greenwood
    # SE (computed here from the risk sets) is within ±1 % of nominal
    rng = np.random.default_rng(1234)
    E, t0 = 200, math.log(2.0)
    life = rng.exponential(1.0, (REPS, E))
    cens_t = rng.exponential(2.0, (REPS, E))
    d, c = np.minimum(life, cens_t), life > cens_t
    S0, se = np.empty(REPS), np.empty(REPS)
    for r in range(REPS):
        t, S = tr.kaplan_meier(d[r], c[r])
        j = np.searchsorted(t, t0, side="right")  # events at or before t0
        S0[r] = S[j - 1] if j else 1.0
        order = np.argsort(d[r])
        ds, cs = d[r][order], c[r][order]
        risk = E - np.arange(E)  # continuous times: no ties, risk set of the i-th smallest
        ev = ~cs & (ds <= t0)
        se[r] = S0[r] * math.sqrt(np.sum(1.0 / (risk[ev] * (risk[ev] - 1.0))))
    assert_covers(S0 - 1.96 * se, S0 + 1.96 * se, 0.5, "kaplan_meier ± Greenwood at ln 2")
