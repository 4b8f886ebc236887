"""Faults in the confidence intervals (killed by tests/test_confidence_intervals.py).

For every interval function: the interval narrowed by √2 (nominal 95 % becomes ≈ 83 %),
and where the function has them, a standard error off by √n, a variance off by n, a
one-sided quantile (95 % for 97.5 %, α for α/2), a wrong degree of freedom, and a
wrong-side fault (the interval not centred on the estimate, or off to one side).
"""

T = "tests/test_confidence_intervals.py::"
POOL = (T + "test_pool_rates_cover_the_ratio_of_means",)
LANDED = (T + "test_pool_landed_fraction_covers_its_mean",)
SCENE_RATE = (T + "test_scene_pooled_rate_covers_the_ratio_of_means",)
SCENE_MEAN = (T + "test_scene_mean_ci_covers_the_mean",)
WILSON = (T + "test_scene_wilson_covers_the_fraction",)
CLASSIFY = (T + "test_classify_mean_confidence_interval_covers_the_mean",)
CHI2 = (T + "test_censored_exponential_fit_covers_rate_and_mean",)
CHI2_FEW = (T + "test_censored_exponential_fit_with_few_events",)
CP = (T + "test_absorbed_fraction_clopper_pearson_covers",)
TAIL = (T + "test_tail_escape_rate_interval_covers_kappa",)
BOOT = (T + "test_bootstrap_interval_covers_the_mean_lifetime",)
RATIO = (T + "test_regime_rates_cover_the_ratio_of_means",)
KM_HAND = (T + "test_kaplan_meier_hand_example_with_ties",)
KM_GREENWOOD = (T + "test_kaplan_meier_greenwood_interval_covers_the_true_survival",)



def _m(**fields) -> dict:
    """One mutant: the fields of ``Mutant`` in scripts/mutants.py."""
    return fields


ME, SC, CL, TR = ("vibrojax/measures.py", "vibrojax/scene.py", "vibrojax/classify.py",
                  "vibrojax/transient.py")

MUTANTS = [
    # --- measures.pool ------------------------------------------------------------------
    _m(name="ci-pool-narrow", breaks="pool: rate half-widths 1.96/√2 SE (≈ 83 %)",
         file=ME, old="out[name] = (R, 1.96 * np.sqrt(var))",
         new="out[name] = (R, 1.96 / 2 ** 0.5 * np.sqrt(var))", tests=POOL),
    _m(name="ci-pool-one-sided", breaks="pool: rate half-widths 1.645 SE (one-sided 95 %)",
         file=ME, old="out[name] = (R, 1.96 * np.sqrt(var))",
         new="out[name] = (R, 1.645 * np.sqrt(var))", tests=POOL),
    _m(name="ci-pool-var-over-n", breaks="pool: ratio variance missing its factor n (SE/√n)",
         file=ME, old="/ max(n - 1, 1) * n / TT**2", new="/ max(n - 1, 1) / TT**2",
         tests=POOL),
    _m(name="ci-pool-var-times-n", breaks="pool: ratio variance × n (SE × √n)",
         file=ME, old="/ max(n - 1, 1) * n / TT**2", new="/ max(n - 1, 1) * n * n / TT**2",
         tests=POOL),
    _m(name="ci-pool-mean-of-ratios",
         breaks="pool: interval centred on the mean of per-orbit ratios, not Σq/ΣT",
         file=ME, old="R = Q / TT", new="R = (q / T).mean(axis=axis)", tests=POOL),
    _m(name="ci-pool-landed-sqrt-n", breaks="pool: landed-fraction SE s, not s/√n",
         file=ME, old="lf.std(axis=axis, ddof=1) / math.sqrt(n)",
         new="lf.std(axis=axis, ddof=1)", tests=LANDED),
    _m(name="ci-pool-landed-narrow", breaks="pool: landed-fraction half-width 1.96/√2 SE",
         file=ME, old='out["landed_fraction"] = (m, 1.96 * s)',
         new='out["landed_fraction"] = (m, 1.96 / 2 ** 0.5 * s)', tests=LANDED),
    # --- scene.pooled_rate --------------------------------------------------------------
    _m(name="ci-scene-rate-narrow", breaks="scene.pooled_rate: half-width 1.96/√2 SE",
         file=SC, old="h = 1.96 * math.sqrt(var)", new="h = 1.96 / 2 ** 0.5 * math.sqrt(var)",
         tests=SCENE_RATE),
    _m(name="ci-scene-rate-var-times-n", breaks="scene.pooled_rate: variance × n",
         file=SC, old="/ (n - 1) * n / T.sum() ** 2", new="/ (n - 1) * n * n / T.sum() ** 2",
         tests=SCENE_RATE),
    _m(name="ci-scene-rate-var-over-n", breaks="scene.pooled_rate: variance missing n (SE/√n)",
         file=SC, old="/ (n - 1) * n / T.sum() ** 2", new="/ (n - 1) / T.sum() ** 2",
         tests=SCENE_RATE),
    _m(name="ci-scene-rate-one-side",
         breaks="scene.pooled_rate: interval [R − 2h, R] beside the estimate",
         file=SC, old='"ci95": [R - h, R + h]', new='"ci95": [R - 2 * h, R]', tests=SCENE_RATE),
    # --- scene._mean_ci -----------------------------------------------------------------
    _m(name="ci-scene-mean-narrow", breaks="scene._mean_ci: half-width /√2",
         file=SC, old="x.std(ddof=1) / math.sqrt(x.size))",
         new="x.std(ddof=1) / math.sqrt(2 * x.size))", tests=SCENE_MEAN),
    _m(name="ci-scene-mean-sqrt-n", breaks="scene._mean_ci: SE s, not s/√n",
         file=SC, old="x.std(ddof=1) / math.sqrt(x.size))", new="x.std(ddof=1))",
         tests=SCENE_MEAN),
    _m(name="ci-scene-mean-one-sided", breaks="scene._mean_ci: t quantile 0.95, not 0.975",
         file=SC, old="stats.t.ppf(0.975, x.size - 1)", new="stats.t.ppf(0.95, x.size - 1)",
         tests=SCENE_MEAN),
    _m(name="ci-scene-mean-normal", breaks="scene._mean_ci: normal quantile for Student t",
         file=SC, old="stats.t.ppf(0.975, x.size - 1)", new="stats.norm.ppf(0.975)",
         tests=SCENE_MEAN),
    _m(name="ci-scene-mean-one-side", breaks="scene._mean_ci: interval [m, m + 2h]",
         file=SC, old='"ci95": [m - h, m + h]', new='"ci95": [m, m + 2 * h]', tests=SCENE_MEAN),
    # --- scene._wilson ------------------------------------------------------------------
    _m(name="ci-wilson-narrow", breaks="scene._wilson: half-width /√2",
         file=SC, old="half = z * math.sqrt(", new="half = z / 2 ** 0.5 * math.sqrt(",
         tests=WILSON),
    _m(name="ci-wilson-sqrt-n", breaks="scene._wilson: p(1 − p) not divided by n",
         file=SC, old="p * (1 - p) / n + z * z", new="p * (1 - p) + z * z", tests=WILSON),
    _m(name="ci-wilson-one-sided", breaks="scene._wilson: default z = 1.645 (one-sided)",
         file=SC, old="z: float = 1.96", new="z: float = 1.645", tests=WILSON),
    _m(name="ci-wilson-centre-sign", breaks="scene._wilson: centre (p − z²/2n)/den",
         file=SC, old="mid = (p + z * z / (2 * n)) / den",
         new="mid = (p - z * z / (2 * n)) / den", tests=WILSON),
    # --- classify.mean_confidence_interval (also lyapunov_ci) ---------------------------
    _m(name="ci-classify-narrow", breaks="mean_confidence_interval: half-width /√2",
         file=CL, old="t * float(v.std(ddof=1)) / math.sqrt(v.size)",
         new="t * float(v.std(ddof=1)) / math.sqrt(2 * v.size)", tests=CLASSIFY),
    _m(name="ci-classify-sqrt-n", breaks="mean_confidence_interval: SE s, not s/√n",
         file=CL, old="t * float(v.std(ddof=1)) / math.sqrt(v.size)",
         new="t * float(v.std(ddof=1))", tests=CLASSIFY),
    _m(name="ci-classify-one-sided",
         breaks="mean_confidence_interval: t quantile at level, not 0.5 + level/2",
         file=CL, old="scipy.stats.t.ppf(0.5 + level / 2.0, v.size - 1)",
         new="scipy.stats.t.ppf(level, v.size - 1)", tests=CLASSIFY),
    _m(name="ci-classify-normal",
         breaks="mean_confidence_interval: normal quantile for Student t",
         file=CL, old="scipy.stats.t.ppf(0.5 + level / 2.0, v.size - 1)",
         new="scipy.stats.norm.ppf(0.5 + level / 2.0)", tests=CLASSIFY),
    # --- transient.censored_exponential_fit ---------------------------------------------
    _m(name="ci-chi2-narrow", breaks="censored fit: rate interval shrunk by √2 about d/S",
         file=TR, old="    rate = d / S\n",
         new=("    rate = d / S\n"
              "    lo, hi = rate + (lo - rate) / 2 ** 0.5, rate + (hi - rate) / 2 ** 0.5\n"),
         tests=CHI2),
    _m(name="ci-chi2-one-sided", breaks="censored fit: χ² quantiles at α, 1 − α (not α/2)",
         file=TR, old="    a = 1.0 - level\n    lo = stats.chi2",
         new="    a = 2 * (1.0 - level)\n    lo = stats.chi2", tests=CHI2),
    _m(name="ci-chi2-lower-dof", breaks="censored fit: lower end with the upper's 2d + 2 dof",
         file=TR, old="stats.chi2.ppf(a / 2, 2 * d)", new="stats.chi2.ppf(a / 2, 2 * d + 2)",
         tests=CHI2_FEW),
    _m(name="ci-chi2-lower-dof-d", breaks="censored fit: lower end with d dof, not 2d",
         file=TR, old="stats.chi2.ppf(a / 2, 2 * d)", new="stats.chi2.ppf(a / 2, d)",
         tests=CHI2_FEW),
    _m(name="ci-chi2-lower-dof-minus-2", breaks="censored fit: lower end with 2d − 2 dof",
         file=TR, old="stats.chi2.ppf(a / 2, 2 * d)", new="stats.chi2.ppf(a / 2, 2 * d - 2)",
         tests=CHI2_FEW),
    _m(name="ci-chi2-upper-dof-d", breaks="censored fit: upper end with d + 1 dof, not 2d + 2",
         file=TR, old="stats.chi2.ppf(1 - a / 2, 2 * d + 2)",
         new="stats.chi2.ppf(1 - a / 2, d + 1)",
         tests=CHI2),
    _m(name="ci-chi2-mean-swapped", breaks="censored fit: mean_ci (1/lo, 1/hi): inverted",
         file=TR, old="(inv(hi), inv(lo))", new="(inv(lo), inv(hi))", tests=CHI2),
    # --- transient._clopper_pearson (absorbed_fraction_ci) ------------------------------
    _m(name="ci-cp-one-sided", breaks="Clopper–Pearson: beta quantiles at α, 1 − α",
         file=TR, old="    a = 1.0 - level\n    lo = stats.beta",
         new="    a = 2 * (1.0 - level)\n    lo = stats.beta", tests=CP),
    _m(name="ci-cp-narrow", breaks="Clopper–Pearson: interval shrunk by √2 about k/n",
         file=TR, old="    return float(lo), float(hi)\n",
         new=("    f = k / n\n"
              "    return float(f + (lo - f) / 2 ** 0.5), float(f + (hi - f) / 2 ** 0.5)\n"),
         tests=CP),
    # --- lifetime_statistics: bootstrap and tail ----------------------------------------
    _m(name="ci-boot-one-sided", breaks="bootstrap: quantiles α, 1 − α (not α/2)",
         file=TR, old="for p in (a / 2, 1 - a / 2))", new="for p in (a, 1 - a))", tests=BOOT),
    _m(name="ci-boot-narrow",
         breaks="bootstrap: quantiles 8.3 %, 91.7 % (the normal-equivalent width /√2)",
         file=TR, old="for p in (a / 2, 1 - a / 2))", new="for p in (0.083, 0.917))",
         tests=BOOT),
    _m(name="ci-boot-ignores-censoring",
         breaks="bootstrap of the plain mean of N (censored counted as lifetimes): off-centre",
         file=TR, old="n[i].sum(axis=1) / np.maximum(k, 1)", new="n[i].mean(axis=1) + 0 * k",
         tests=BOOT),
    _m(name="ci-boot-no-replacement", breaks="bootstrap resamples are permutations (no spread)",
         file=TR, old="i = rng.integers(0, E, (min(step, boot.size - b0), E))",
         new="i = np.broadcast_to(np.arange(E), (min(step, boot.size - b0), E))",
         tests=BOOT),
    _m(name="ci-tail-excess-not-taken", breaks="tail fit of N, not of N − tail_start",
         file=TR, old="censored_exponential_fit(n[past] - tail_start, c[past], level)",
         new="censored_exponential_fit(n[past], c[past], level)", tests=TAIL),
    _m(name="ci-tail-upper-at-estimate", breaks="escape-rate interval [κ(lo), κ(p̂)]",
         file=TR, old="(kap(tail.rate_ci[0]), kap(tail.rate_ci[1]))",
         new="(kap(tail.rate_ci[0]), kap(tail.rate))", tests=TAIL),
    # --- transient._ratio (regime_rates) ------------------------------------------------
    _m(name="ci-ratio-narrow", breaks="_ratio: half-width z/√2 SE",
         file=TR, old="z = stats.norm.ppf(0.5 + level / 2)",
         new="z = stats.norm.ppf(0.5 + level / 2) / 2 ** 0.5", tests=RATIO),
    _m(name="ci-ratio-one-sided", breaks="_ratio: normal quantile at level, not 0.5 + level/2",
         file=TR, old="z = stats.norm.ppf(0.5 + level / 2)", new="z = stats.norm.ppf(level)",
         tests=RATIO),
    _m(name="ci-ratio-var-times-n", breaks="_ratio: variance not divided by n (SE × √n)",
         file=TR, old="np.sum(resid**2) / (n - 1) / n)", new="np.sum(resid**2) / (n - 1))",
         tests=RATIO),
    _m(name="ci-ratio-var-over-n", breaks="_ratio: variance divided by n twice (SE/√n)",
         file=TR, old="np.sum(resid**2) / (n - 1) / n)", new="np.sum(resid**2) / (n - 1) / n / n)",
         tests=RATIO),
    _m(name="ci-ratio-den-sum", breaks="_ratio: SE divided by Σ den, not its mean",
         file=TR, old="/ float(den.mean())", new="/ float(den.sum())", tests=RATIO),
    _m(name="ci-ratio-one-side", breaks="_ratio: interval [r − 2z·se, r] beside the estimate",
         file=TR, old="return r, (r - z * se, r + z * se)", new="return r, (r - 2 * z * se, r)",
         tests=RATIO),
    # --- transient.kaplan_meier ---------------------------------------------------------
    _m(name="ci-km-risk-set-after-ties",
         breaks="Kaplan–Meier: risk set excludes the durations tied with the event time",
         file=TR, old='at_risk = t.size - np.searchsorted(ts, ev, side="left")',
         new='at_risk = t.size - np.searchsorted(ts, ev, side="right")', tests=KM_HAND),
    _m(name="ci-km-censored-as-deaths",
         breaks="Kaplan–Meier: censored durations counted as deaths",
         file=TR, old="te = np.sort(t[~c])", new="te = np.sort(t)",
         tests=KM_HAND),  # only where a censored duration ties an event time
    _m(name="ci-km-censored-stay-at-risk",
         breaks="Kaplan–Meier: censored durations never leave the risk sets",
         file=TR, old="ts = np.sort(t)\n", new="ts = np.sort(t[~c])\n",
         tests=KM_HAND + KM_GREENWOOD),
]
