"""Mutants of vibrojax/models/rod.py (scripts/mutant_sets/README.md): one or more per public
function, each killed by fast tests that check a value against an independent computation."""

ROD = "vibrojax/models/rod.py"
T = "tests/test_rod.py::"
LUNDBERG_ODE = T + "test_lundberg_fraction_against_the_integrated_bit_rock_ode"
BOOKKEEPING = T + "test_rock_energy_bookkeeping_against_the_bilinear_law_by_hand"
PRE_ECHO = T + "test_strike_before_the_front_reaches_the_bit"
REST = T + "test_rest_state_is_a_quiet_rod_on_fresh_rock"
PULSES = T + "test_exponential_pulse_integrals_against_quadrature"


def _mutant(name, breaks, old, new, tests):
    """One mutant of vibrojax/models/rod.py (the fields of scripts/mutants.py's `Mutant`)."""
    return {"name": name, "breaks": breaks, "file": ROD, "old": old, "new": new,
            "tests": tests}


MUTANTS = [
    _mutant("rod-lundberg-factor-two",
            "lundberg_fraction loses the factor 2 of 2(1 − e^(−α))²/α (the bit force is "
            "twice the incident wave's)",
            "return 2.0 * (-np.expm1(-a)) ** 2 / a",
            "return (-np.expm1(-a)) ** 2 / a",
            (LUNDBERG_ODE,)),
    _mutant("rod-stored-energy-without-gamma",
            "rock_stored_energy F²/(2k) instead of F²/(2γk): the unloading ratio left out",
            "state.bit_force**2 / (2.0 * rod.unloading_ratio * rod.rock_stiffness)",
            "state.bit_force**2 / (2.0 * rod.rock_stiffness)",
            (BOOKKEEPING,)),
    _mutant("rod-energy-down-waves-only",
            "rod_energy counts only the down-going waves, Zτ Σ d² (the echoes' energy lost)",
            "(jnp.sum(state.down**2) + jnp.sum(state.up**2))",
            "jnp.sum(state.down**2)",
            (BOOKKEEPING,)),
    _mutant("rod-surface-without-gamma",
            "rock_surface steps back F_max/k instead of F_max/(γk) from the deepest point",
            "state.f_max / (rod.unloading_ratio * rod.rock_stiffness))",
            "state.f_max / rod.rock_stiffness)",
            (BOOKKEEPING,)),
    _mutant("rod-rest-state-bit-off-rock",
            "rest_state leaves the rock surface 1 µm below the bit (not touching fresh rock)",
            "bit_u=z, bit_force=z, surface=z, u_max=z,",
            "bit_u=z, bit_force=z, surface=z + 1e-6, u_max=z,",
            (REST, BOOKKEEPING)),
    _mutant("rod-strike-restitution-sign",
            "strike's restitution +V/v0 instead of −V/v0 (a rebound reads as negative)",
            "restitution=-v / v0",
            "restitution=v / v0",
            (PRE_ECHO,)),
    _mutant("rod-drive-dissipated-includes-stored",
            "drive reports the rock's whole work as dissipated (the stored energy not "
            "subtracted)",
            "input_energy=e_in, rock_energy=rock, rock_dissipated=rock - stored,",
            "input_energy=e_in, rock_energy=rock, rock_dissipated=rock,",
            (BOOKKEEPING,)),
    _mutant("rod-exponential-pulse-decay-per-step",
            "exponential_pulses carries the force to the next step with e^(−2τ/θ), not "
            "e^(−τ/θ)",
            "r = math.exp(-tau / th)",
            "r = math.exp(-2.0 * tau / th)",
            (PULSES,)),
    _mutant("rod-rectangular-pulse-square",
            "rectangular_pulses' ∫F² uses h·overlap instead of h²·overlap",
            "i2[k] += h * h * ov",
            "i2[k] += h * ov",
            (PULSES, BOOKKEEPING)),
    _mutant("rod-rigid-pulse-decay",
            "rigid_pulse_decay θ = (m/Z)(1 + α2)/(1 − α2²): the pulse no longer carries "
            "the rigid impact's energy",
            "return float(rod.ball_mass / rod.impedance) * (1 + alpha2) / (1 - alpha2)",
            "return float(rod.ball_mass / rod.impedance) * (1 + alpha2) / (1 - alpha2 * alpha2)",
            (T + "test_rigid_pulse_gives_the_rigid_impact_energy",)),
    _mutant("rod-deflector-impacts-bounce-time",
            "deflector_impacts places each later bounce v/g after the previous one, not "
            "2v/g",
            "t = t + 2.0 * v / g",
            "t = t + v / g",
            (T + "test_deflector_impacts_of_a_hand_built_rattling_leg",)),
    _mutant("rod-coupled-restitution-sign",
            "coupled_simulate takes the rod's restitution as +w/D (a rebound reads as 0)",
            "e = -float(v_end) / float(D)",
            "e = float(v_end) / float(D)",
            (T + "test_two_way_coupling_reaches_the_rigid_map",)),
]
