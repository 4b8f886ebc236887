"""Mutants of vibrojax/sweep.py: the period of hopping orbits, the classification rule, the
regime fractions, bifurcation's plumbing, the initial states, attractor matching and the
rows of covering_study."""

F = "vibrojax/sweep.py"
T = "tests/test_sweep.py::"
CLASSIFY = T + "test_classify_orbits_keeps_the_period_of_a_hopping_orbit_against_a_slow_reference"
BIF = T + "test_bifurcation_classifies_what_step_samples_returns"
FRACTIONS = T + "test_regime_fractions_by_hand"
STATES = T + "test_initial_states_lie_in_their_documented_ranges_for_every_design"
MATCH = T + "test_match_attractors_against_brute_force_assignment"
COVERING = T + "test_covering_study_rows_from_a_hand_built_operator"

MUTANTS = [
    {"name": "sweep-hopping-period-dropped",
     "breaks": "classify_orbits keeps the period of PERIODIC orbits only: a hopping orbit's "
               "recurring tail reports period 0",
     "file": F,
     "old": "period = np.where(np.isin(regime, [Regime.PERIODIC, Regime.HOPPING]), period, 0)",
     "new": "period = np.where(regime == Regime.PERIODIC, period, 0)", "tests": (CLASSIFY, BIF)},
    {"name": "sweep-recurrence-fewer-pairs",
     "breaks": "recurrence tested on n - 2 max_period pairs, not the n - max_period the "
               "tail allows",
     "file": F, "old": "w = n - max_period  # compare", "new": "w = n - 2 * max_period  # compare",
     "tests": (CLASSIFY,)},
    {"name": "sweep-stall-in-seconds",
     "breaks": "the stall limit taken in seconds instead of excitation periods",
     "file": F, "old": "mean(-1) < stall_time * period_s", "new": "mean(-1) < stall_time",
     "tests": (CLASSIFY,)},
    {"name": "sweep-fractions-count-hopping-periods",
     "breaks": "regime_fractions' most common period counts the hopping orbits' periods",
     "file": F, "old": "per = np.where(r == Regime.PERIODIC, regimes.period, 0)",
     "new": "per = np.asarray(regimes.period)", "tests": (FRACTIONS,)},
    {"name": "sweep-fractions-period-off-by-one",
     "breaks": "regime_fractions reports the most common period minus one",
     "file": F, "old": "(np.argmax(counts, -1) + 1)", "new": "(np.argmax(counts, -1))",
     "tests": (FRACTIONS,)},
    {"name": "sweep-bifurcation-tol-dropped",
     "breaks": "bifurcation classifies with the default tol, not its own",
     "file": F, "old": "classify_orbits(model, s, max_period=max_period, tol=tol)",
     "new": "classify_orbits(model, s, max_period=max_period)", "tests": (BIF,)},
    {"name": "sweep-bifurcation-no-broadcast",
     "breaks": "bifurcation passes shared (E, 4) initial states without the designs' axes",
     "file": F, "old": "zb = z0.reshape((z0.shape[0],) + (1,) * len(shape) + (4,))",
     "new": "zb = z0",
     "tests": (BIF,)},
    {"name": "sweep-initial-states-upward",
     "breaks": "initial states: the ball leaves the plunger upward (invalid contact states)",
     "file": F, "old": "ydot = u0 * om * np.sin(phi) - delta",
     "new": "ydot = u0 * om * np.sin(phi) + delta",
     "tests": (STATES,)},
    {"name": "sweep-initial-states-height",
     "breaks": "initial states: plunger height measured with the tip's displacement's sign "
               "flipped",
     "file": F, "old": "x = gap + u0 * np.cos(phi)", "new": "x = gap - u0 * np.cos(phi)",
     "tests": (STATES,)},
    {"name": "sweep-designs-grid-transposed",
     "breaks": "two-parameter designs laid out with the first parameter on the second axis",
     "file": F, "old": 'indexing="ij"', "new": 'indexing="xy"',
     "tests": (T + "test_designs_make_grids_and_validate",)},
    {"name": "sweep-match-l1-distance",
     "breaks": "attractors matched on the L1 distance instead of the Euclidean one",
     "file": F, "old": "np.linalg.norm(np.asarray(p) - np.asarray(c))",
     "new": "np.abs(np.asarray(p) - np.asarray(c)).sum()", "tests": (MATCH,)},
    {"name": "sweep-covering-period-dropped",
     "breaks": "covering_study drops the classification's period (every row period 0)",
     "file": F, "old": "[(a.members, a.kind, a.period, a.lyapunov) for a in found]",
     "new": "[(a.members, a.kind, 0, a.lyapunov) for a in found]", "tests": (COVERING,)},
    {"name": "sweep-covering-branch-index",
     "breaks": "covering_study labels a matched attractor with its predecessor's index, not "
               "its predecessor's branch",
     "file": F, "old": "labels.append(prev_labels[m])", "new": "labels.append(m)",
     "tests": (COVERING,)},
    {"name": "sweep-covering-leak-unweighted",
     "breaks": "covering_study's leak averaged over all boxes, not under the attractor's "
               "measure",
     "file": F, "old": '"leak": float(T.escape @ mu),', "new": '"leak": float(T.escape.mean()),',
     "tests": (COVERING,)},
]
