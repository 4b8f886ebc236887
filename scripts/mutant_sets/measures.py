"""Mutants of vibrojax/measures.py (scripts/mutant_sets/README.md): one or more per public
function, each killed by fast tests that check a value against an independent computation.
(The pooled interval's width is another set's.)"""

MEAS = "vibrojax/measures.py"
T = "tests/test_measures.py::"
HAND = T + "test_blow_split_and_threshold_on_hand_built_steps"
SAMPLES = T + "test_time_averages_and_pool_recomputed_from_step_samples"


def _mutant(name, breaks, old, new, tests):
    """One mutant of vibrojax/measures.py (the fields of scripts/mutants.py's `Mutant`)."""
    return {"name": name, "breaks": breaks, "file": MEAS, "old": old, "new": new,
            "tests": tests}


MUTANTS = [
    _mutant("measures-blow-gravity-share",
            "blows: the free flight's energy ½ẏ² + ½gU instead of ½ẏ² + gU (gravity's "
            "share halved) in the rest-then-pinch split",
            "v1sq = z[..., 3] ** 2 + 2.0 * model.gravity * U",
            "v1sq = z[..., 3] ** 2 + model.gravity * U",
            (HAND,)),
    _mutant("measures-pinch-threshold-not-subtracted",
            "blows: a pinch blow above the threshold removes e/w instead of (e − e_th)/w",
            "jnp.where(pinch_above, pinch - eth, 0.0)",
            "jnp.where(pinch_above, pinch, 0.0)",
            (HAND,)),
    _mutant("measures-rest-first-blow-whole-flight",
            "blows: the first bounce of a rest sequence takes all of ½v₁² instead of "
            "½(1 − α2²)v₁²",
            "first_rest = jnp.where(started_free, 0.5 * (1.0 - r) * v1sq, 0.0)",
            "first_rest = jnp.where(started_free, 0.5 * v1sq, 0.0)",
            (HAND,)),
    _mutant("measures-removal-threshold-per-mass",
            "RemovalModel's threshold (J) used as J/kg: not divided by the ball mass",
            "eth = jnp.asarray(removal.threshold, dt) / jnp.asarray(removal.ball_mass, dt)",
            "eth = jnp.asarray(removal.threshold, dt)",
            (HAND,)),
    _mutant("measures-removal-zero-threshold-rejected",
            "RemovalModel rejects threshold = 0 (every blow counts), which is allowed",
            "math.isfinite(self.threshold) and self.threshold >= 0",
            "math.isfinite(self.threshold) and self.threshold > 0",
            (HAND,)),
    _mutant("measures-removal-rate-per-step",
            "time_averages: removal_rate per map step instead of per second",
            "removal_rate=sums.removed * inv,",
            "removal_rate=sums.removed / n_impacts,",
            (SAMPLES,)),
    _mutant("measures-blow-rate-is-impact-rate",
            "time_averages: blow_rate counts every explicit deflector impact, not the blows "
            "above the threshold",
            "blow_rate=sums.above * inv,",
            "blow_rate=sums.hits * inv,",
            (SAMPLES,)),
    _mutant("measures-first-landing-off-by-one",
            "time_averages: first_landing one step late",
            "first_land = jnp.where((first_land < 0) & landed, i, first_land)",
            "first_land = jnp.where((first_land < 0) & landed, i + 1, first_land)",
            (SAMPLES,)),
    _mutant("measures-pool-mean-of-ratios",
            "pool's pooled rate is the mean of per-orbit rates, not Σ q / Σ T",
            "R = Q / TT\n",
            "R = np.mean(q / T, axis=axis)\n",
            (SAMPLES,)),
    _mutant("measures-step-samples-end-states",
            "step_samples records the state each step ends in, not the one it starts from",
            "return zn, (z, info)",
            "return zn, (zn, info)",
            (SAMPLES,)),
    _mutant("measures-impulse-identity-ball-weight",
            "impulse_identity μg + μF_A/M: the ball's own weight left out of (1 + μ)g",
            "return (1.0 + mu) * model.gravity + mu * model.preload",
            "return mu * model.gravity + mu * model.preload",
            (T + "test_impulse_identity_by_hand",)),
    _mutant("measures-design-axes-size-one",
            "design_batch takes axes where every field has size 1 as design axes",
            "design = [i for i in range(len(B)) if Pp[i] > 1]",
            "design = [i for i in range(len(B)) if Pp[i] >= 1]",
            (T + "test_design_axes_are_found_wherever_they_broadcast",)),
]
