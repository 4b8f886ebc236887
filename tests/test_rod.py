"""The elastic drill stem `vibrojax.models.rod` against results that hold without it.

Checked, each against a closed form, a quadrature or a conservation law computed here:
wave travel time L/c and echo time 2L/c (a free bit end releases the ball at exactly 2L/c
with Saint-Venant's speed v0 e^(−2ρAL/m)); the contact force Z v0 e^(−Zt/m) of a mass on a
long rod before the echo (to rounding), the compressive echo from a rigid end and the rock
force against a linear spring (continuum solutions, O(τ²) convergence); Lundberg's
transmitted fraction 2(1 − e^(−α))²/α of a rectangular pulse (to rounding for cell-aligned
pulses, O(τ) otherwise, maximum 0.8145 near α ≈ 1.26); the energy and momentum balances to
rounding for every rock law; the discretization energy O(τ²); convergence of the strike's
outputs as N grows; the rigid-deflector limit of a short stiff stem (restitution α2 for
γ = 1/α2², the map's deflector impulse and energy); the one-way pulse integrals against
quadrature; the deflector impacts of an orbit against `vibrojax.reconstruct`; the two-way
coupling against the rigid map in the short-stiff-stem limit; input validation.
"""

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import SEED_Z0
from scipy.integrate import quad, solve_ivp
from scipy.optimize import minimize_scalar

import vibrojax as vj
from vibrojax.models.rod import (
    BIT_FREE,
    BIT_UNLOADING,
    RodDrill,
    coupled_simulate,
    deflector_impacts,
    drive,
    exponential_pulses,
    lundberg_fraction,
    rectangular_pulses,
    rest_state,
    rigid_pulse_decay,
    rock_stored_energy,
    rock_surface,
    rod_energy,
    strike,
)
from vibrojax.simulate import Orbit

INF = float("inf")
NS = (50, 100, 200, 400)  # the resolutions used throughout (one compilation each)


def lundberg(alpha):
    """Lundberg (1973): fraction of a rectangular pulse's energy a rock spring with no
    energy return absorbs, α = kT/Z."""
    return 2.0 * (1.0 - math.exp(-alpha)) ** 2 / alpha


def cell_means(f, tau, k0, k1, t0=0.0):
    """Means of f over [t0 + kτ, t0 + (k+1)τ), k0 ≤ k < k1, by adaptive quadrature."""
    return np.array([quad(f, t0 + k * tau, t0 + (k + 1) * tau, epsabs=0, epsrel=1e-13)[0] / tau
                     for k in range(k0, k1)])


# ---------------------------------------------------------------------------- validation
@pytest.mark.parametrize("field,value", [
    ("length", 0.0), ("area", -1.0), ("young", float("nan")), ("density", INF),
    ("ball_mass", 0.0), ("rock_stiffness", 0.0), ("unloading_ratio", 0.5), ("n_cells", 0),
    ("n_cells", 2.0), ("reindex", 1)])
def test_bad_parameters_raise(field, value):
    with pytest.raises(ValueError, match=f"RodDrill.{field}"):
        RodDrill(**{field: value})


def test_bad_calls_raise():
    rod = RodDrill(n_cells=50)
    with pytest.raises(ValueError, match="v0"):
        strike(rod, -1.0, duration=1e-4)
    with pytest.raises(ValueError, match="duration"):
        strike(rod, 1.0, duration=0.0)
    with pytest.raises(ValueError, match="decay"):
        drive(rod, [0.0], [1e-3], duration=1e-4)
    with pytest.raises(ValueError, match="shape"):
        drive(rod, [0.0], [1e-3], duration=1e-4, shape="triangle")
    with pytest.raises(ValueError, match="impulses"):
        drive(rod, [0.0], [-1e-3], duration=1e-4, decay=1e-6)
    with pytest.raises(ValueError, match="sorted"):
        drive(rod, [2e-6, 1e-6], [1e-3, 1e-3], duration=1e-4, decay=1e-6)
    with pytest.raises(ValueError, match="overlap"):
        drive(rod, [0.0, 1e-6], [1e-3, 1e-3], duration=1e-4, shape="rectangular", width=2e-6)
    with pytest.raises(ValueError, match="alpha2"):
        rigid_pulse_decay(rod, 1.0)
    assert RodDrill(unloading_ratio=INF).unloading_ratio == INF  # no energy returned: allowed
    assert RodDrill(**RodDrill(n_cells=7).to_dict()) == RodDrill(n_cells=7)


# ------------------------------------------------------------------ waves, echoes, forces
@pytest.mark.parametrize("n", [50, 100])
def test_travel_time_and_free_end_echo(n):
    """The front reaches the bit after exactly L/c; with a (nearly) free bit (k = 1 N/m) the
    tensile echo reaches the top at 2L/c and releases the ball then, at its speed
    v0 e^(−2ρAL/m) (a mass on a free rod, Saint-Venant)."""
    rod = RodDrill(n_cells=n, rock_stiffness=1.0, ball_mass=0.03)
    v0 = 2.0
    r = strike(rod, v0, duration=2.05 * float(rod.transit_time))
    assert np.all(r.bit_force[:n] == 0) and r.bit_force[n] > 0
    assert np.all(r.top_force[:2 * n] > 0) and np.all(r.top_force[2 * n:] == 0)
    assert r.contact_time == pytest.approx(2 * float(rod.transit_time), rel=1e-12)
    mr = float(rod.density * rod.area * rod.length)
    assert r.ball_velocity == pytest.approx(v0 * math.exp(-2 * mr / float(rod.ball_mass)),
                                            rel=1e-10)


@pytest.mark.parametrize("n", [50, 400])
def test_mass_on_long_rod_force_exact_before_echo(n):
    """Until the first echo (t < 2L/c) the ball–top force is Z v0 e^(−Zt/m): the step means
    agree to rounding at any N."""
    rod = RodDrill(n_cells=n, ball_mass=0.03)  # heavy enough to still push at 2L/c
    v0 = 3.0
    r = strike(rod, v0, duration=2.5 * float(rod.transit_time))
    Z, tau = float(rod.impedance), float(rod.cell_time)
    lam = Z / float(rod.ball_mass)
    k = np.arange(2 * n)
    ref = Z * v0 * (np.exp(-lam * k * tau) - np.exp(-lam * (k + 1) * tau)) / (lam * tau)
    np.testing.assert_allclose(r.top_force[:2 * n], ref, rtol=1e-12, atol=1e-12 * Z * v0)
    assert abs(r.top_force[2 * n] - ref[-1]) > 1e-3 * Z * v0  # the echo changes it


def _echo_force(s, Z, lam, v0, v1):
    """Ball–top force after a rigid end's echo, s = t − 2L/c (see below)."""
    return Z * math.exp(-lam * s) * (v1 + 2 * v0 - 2 * lam * v0 * s)


def _spring_force(s, Z, v0, beta, nu):
    """Rock force of the pulse Z v0 e^(−βs) on a linear spring, s = t − L/c (see below)."""
    return 2 * Z * v0 * nu * (math.exp(-beta * s) - math.exp(-nu * s)) / (nu - beta)


def test_rigid_end_echo_converges():
    """A rigid bit reflects the pulse as compression: for 0 ≤ s = t − 2L/c until the contact
    opens, m V' = −Z(V + 2v0 e^(−λs)), so the force is Z e^(−λs)(V1 + 2v0 − 2λv0 s),
    V1 = v0 e^(−2λL/c), λ = Z/m. The step means converge to it as O(τ²); the contact opens
    where that force vanishes."""
    v0, errs = 2.0, []
    for n in NS:
        rod = RodDrill(n_cells=n, rock_stiffness=1e16, unloading_ratio=INF)
        Z, m = float(rod.impedance), float(rod.ball_mass)
        tau, T, lam = float(rod.cell_time), float(rod.transit_time), Z / m
        r = strike(rod, v0, duration=2.5 * T)
        v1 = v0 * math.exp(-2 * lam * T)
        s_open = (1 + v1 / (2 * v0)) / lam
        kk = int(0.9 * s_open / tau)
        ref = cell_means(functools.partial(_echo_force, Z=Z, lam=lam, v0=v0, v1=v1), tau, 0, kk)
        errs.append(np.max(np.abs(r.top_force[2 * n:2 * n + kk] - ref)) / (Z * v0))
        k_open = 2 * n + int(np.argmax(r.top_force[2 * n:] == 0))
        assert abs((k_open - 2 * n) * tau - s_open) <= 2 * tau
    errs = np.array(errs)
    assert np.all(errs[1:] < errs[:-1] / 3)  # O(τ²): 4 per halving
    assert errs[-1] < 5e-4


def test_rock_force_against_spring_converges():
    """The bit force of the ball's pulse on a linear spring, while it loads:
    Z u' = 2Z v0 e^(−βs) − k u, so F = 2Zv0 ν (e^(−βs) − e^(−νs))/(ν − β), β = Z/m, ν = k/Z,
    up to its peak at s_p = ln(ν/β)/(ν − β). Step means converge as O(τ²)."""
    v0, errs, peaks = 2.0, [], []
    for n in NS:
        rod = RodDrill(n_cells=n, rock_stiffness=3e8)
        Z, tau, T = float(rod.impedance), float(rod.cell_time), float(rod.transit_time)
        beta, nu = Z / float(rod.ball_mass), float(rod.rock_stiffness) / Z
        r = strike(rod, v0, duration=2.5 * T)
        sp = math.log(nu / beta) / (nu - beta)
        kk = int(sp / tau)
        ref = cell_means(functools.partial(_spring_force, Z=Z, v0=v0, beta=beta, nu=nu), tau, 0,
                         kk)
        errs.append(np.max(np.abs(r.bit_force[n:n + kk] - ref)) / (2 * Z * v0))
        f_peak = _spring_force(sp, Z, v0, beta, nu)
        peaks.append(abs(r.bit_force.max() - f_peak) / f_peak)
    errs = np.array(errs)
    assert np.all(errs[1:] < errs[:-1] / 3)
    assert errs[-1] < 1e-4 and peaks[-1] < 1e-3


# --------------------------------------------------------------------------------- Lundberg
def _lundberg_run(n, alpha, t_over):
    """Fraction of a rectangular pulse of duration T = t_over·L/c absorbed by the rock
    (γ = inf, k = αZ/T), measured before any echo returns to the bit."""
    base = RodDrill(n_cells=n)
    T = t_over * float(base.transit_time)
    k = alpha * float(base.impedance) / T
    rod = RodDrill(n_cells=n, rock_stiffness=k, unloading_ratio=INF)
    f0 = 1000.0
    d = drive(rod, [0.0], [f0 * T], duration=2.5 * float(rod.transit_time), shape="rectangular",
              width=T)
    e_pulse = f0 * f0 * T / float(rod.impedance)
    assert d.input_energy == pytest.approx(e_pulse, rel=1e-12)  # a quiet rod takes F0²T/Z
    return d.rock_energy / e_pulse, float(rod.cell_time) / T


@pytest.mark.parametrize("alpha", [0.3, 1.2564, 3.0])
def test_lundberg_exact_for_aligned_pulses(alpha):
    """A pulse lasting a whole number of steps is represented exactly: the fraction is
    2(1 − e^(−α))²/α to rounding, at any N."""
    for n in (50, 100):
        T_over = 37.0 / 50.0  # 37 steps at N = 50, 74 at N = 100
        frac, _ = _lundberg_run(n, alpha, T_over)
        assert frac == pytest.approx(lundberg(alpha), rel=1e-11)


def test_lundberg_converges_for_misaligned_pulses():
    """A pulse ending inside a step: the error is O(τ/T) and shrinks with N; the model's
    maximum is Lundberg's 0.8145 near α ≈ 1.26."""
    t_over = 0.737  # ends at a varying fraction of a step
    worst = []
    for n in NS:
        errs = []
        for alpha in (0.3, 1.2564, 3.0):
            frac, rel_tau = _lundberg_run(n, alpha, t_over)
            errs.append(abs(frac - lundberg(alpha)))
            assert errs[-1] <= 0.6 * rel_tau
        worst.append(max(errs))
    assert worst[-1] < worst[0] / 5 and worst[-1] < 1.5e-3
    fr = {a: _lundberg_run(400, a, t_over)[0] for a in (0.9, 1.2564, 1.7)}
    assert fr[1.2564] > fr[0.9] and fr[1.2564] > fr[1.7]
    assert fr[1.2564] == pytest.approx(0.8145, abs=2e-3)


# ------------------------------------------------------------------------------- balances
@pytest.mark.parametrize("gamma,reindex", [(1.0, False), (1.0, True), (10.0, True),
                                           (10.0, False), (INF, True)])
def test_energy_and_momentum_balance(gamma, reindex):
    """Over a long strike (40 transits: echoes, contact losses, re-contacts, rock unloading
    and re-contact): the ball's energy loss = Δ(rod energy) + work on the rock +
    discretization to 1e-10, and its momentum loss = rod momentum Zτ Σ(d + e) + rock impulse
    to rounding. An elastic rock (γ = 1) dissipates nothing."""
    rod = RodDrill(n_cells=100, unloading_ratio=gamma, reindex=reindex)
    v0, m = 3.0, float(rod.ball_mass)
    r = strike(rod, v0, duration=40 * float(rod.transit_time))
    e_ball = 0.5 * m * (v0 * v0 - r.ball_velocity**2)
    assert r.top_work == pytest.approx(e_ball, rel=1e-12)
    resid = e_ball - (r.rod_energy + r.rock_energy + r.discretization)
    assert abs(resid) <= 1e-10 * r.input_energy
    s = r.state
    p_rod = float(rod.impedance * rod.cell_time) * float(jnp.sum(s.down) + jnp.sum(s.up))
    assert m * (v0 - r.ball_velocity) == pytest.approx(p_rod + r.rock_impulse, rel=1e-11)
    assert r.discretization >= 0 and r.rock_dissipated >= -1e-12 * r.input_energy
    if gamma == 1.0:
        assert abs(r.rock_dissipated) <= 1e-10 * r.input_energy
    else:
        assert r.rock_dissipated > 0.1 * r.input_energy
    assert float(s.leftover) == 0.0  # every step fully resolved in its sub-steps


def test_drive_energy_balance():
    """Overlapping exponential pulses (one-way coupling): work on the top = Δ(rod energy) +
    work on the rock + discretization to 1e-10, and the per-pulse shares add up."""
    rod = RodDrill(n_cells=100)
    th = rigid_pulse_decay(rod, 0.7)
    t = [0.0, 3e-6, 60e-6, 61.3e-6, 200e-6]
    j = [2e-3, 1e-3, 4e-3, 0.5e-3, 3e-3]
    d = drive(rod, t, j, duration=600e-6, decay=th)
    assert abs(d.input_energy - (d.rod_energy + d.rock_energy + d.discretization)) \
        <= 1e-10 * d.input_energy
    assert np.sum(d.pulse_input) == pytest.approx(d.input_energy, rel=1e-12)
    assert np.sum(d.pulse_rock) == pytest.approx(d.rock_energy, rel=1e-12)


def test_discretization_energy_is_second_order():
    """The energy the cell projection discards is O(τ²) (4 per halving of τ)."""
    disc = []
    for n in NS:
        rod = RodDrill(n_cells=n)
        disc.append(strike(rod, 3.0, duration=1.9 * float(rod.transit_time)).discretization)
    ratios = np.array(disc[:-1]) / np.array(disc[1:])
    assert np.all((ratios > 3.6) & (ratios < 4.4))


def test_strike_outputs_converge_in_n():
    """Fraction into the rock, restitution and penetration of a full strike (40 transits)
    settle as N grows."""
    out = []
    for n in NS:
        rod = RodDrill(n_cells=n)
        r = strike(rod, 3.0, duration=40 * float(rod.transit_time))
        out.append((r.fraction, r.restitution, r.penetration))
    out = np.array(out)
    steps = np.abs(np.diff(out, axis=0)) / np.abs(out[-1])
    assert np.all(steps[-1] < steps[0] / 5)
    assert np.all(steps[-1] < 5e-3)


# ------------------------------------------------------------------ the rigid deflector limit
def test_short_stiff_stem_is_the_rigid_deflector():
    """A stem much lighter than the ball and much stiffer than the rock, on rock with
    γ = 1/α2²: the ball leaves at α2·v0, the rock takes m(1 + α2)v0 and dissipates
    ½m(1 − α2²)v0² (the massless-link limit: loading on k, unloading on γk returns 1/γ of
    the energy); the errors shrink with the stem's mass."""
    a2, v0 = 0.7, 1.0
    errs = []
    for length in (1e-3, 3e-4, 1e-4):
        rod = RodDrill(length=length, n_cells=2, rock_stiffness=1e7, unloading_ratio=1 / a2**2)
        m = float(rod.ball_mass)
        r = strike(rod, v0, duration=150e-6)
        errs.append((abs(r.restitution - a2) / a2,
                     abs(r.rock_dissipated / (0.5 * m * (1 - a2**2) * v0**2) - 1),
                     abs(r.rock_impulse / (m * (1 + a2) * v0) - 1)))
    errs = np.array(errs)
    assert np.all(errs[1:] < errs[:-1])
    assert np.all(errs[-1] < [0.02, 0.03, 0.005])


# ---------------------------------------------------------------------- one-way coupling
def test_exponential_pulse_integrals_against_quadrature():
    """Step integrals ∫F and ∫F² of overlapping exponential pulses (two in one step merged
    at the first start), against quadrature of F(t) = Σ (I/θ)e^(−(t−t_j)/θ)H(t − t_j)."""
    tau, n, th = 1e-7, 60, 3e-7
    t = np.array([0.25e-6, 1.03e-6, 3.0e-6])
    j = np.array([1e-3, 2e-3, 0.5e-3])
    i1, i2 = exponential_pulses(tau, n, t, j, th)

    def force(s):
        return sum(jj / th * math.exp(-(s - tt) / th) for tt, jj in zip(t, j) if s >= tt)
    for k in range(n):
        lo, hi = k * tau, (k + 1) * tau
        pts = [x for x in t if lo < x < hi]
        a = quad(force, lo, hi, points=pts or None, epsabs=0, epsrel=1e-12)[0]
        b = quad(lambda s: force(s) ** 2, lo, hi, points=pts or None, epsabs=0,
                 epsrel=1e-12)[0]
        assert i1[k] == pytest.approx(a, rel=1e-10, abs=1e-20)
        assert i2[k] == pytest.approx(b, rel=1e-10, abs=1e-14)
    # Two pulses in one step: merged at the first start, total impulse kept.
    i1m, _ = exponential_pulses(tau, n, [0.21e-6, 0.27e-6], [1e-3, 1e-3], th)
    assert np.sum(i1m) == pytest.approx(2e-3 * (1 - math.exp(-(n * tau - 0.21e-6) / th)),
                                        rel=1e-12)
    r1, r2 = rectangular_pulses(tau, n, [0.15e-6], [1e-3], 0.52e-6)
    assert np.sum(r1) == pytest.approx(1e-3, rel=1e-12)
    assert np.sum(r2) == pytest.approx(1e-3**2 / 0.52e-6, rel=1e-12)


def test_rigid_pulse_gives_the_rigid_impact_energy():
    """Into a long quiet rod a pulse (I/θ)e^(−t/θ) does the work I²/(2Zθ)(1 − e^(−2t/θ)); with
    θ = rigid_pulse_decay and I = m(1 + α2)v that is the rigid impact's ½m(1 − α2²)v²."""
    rod = RodDrill(length=3.0, n_cells=100)
    a2, v = 0.7, 2.5
    m, Z = float(rod.ball_mass), float(rod.impedance)
    th = rigid_pulse_decay(rod, a2)
    dur = 1.5 * float(rod.transit_time)  # before any echo reaches the top
    d = drive(rod, [0.0], [m * (1 + a2) * v], duration=dur, decay=th)
    n = len(d.times)
    tail = math.exp(-2 * n * float(rod.cell_time) / th)
    assert d.input_energy == pytest.approx(0.5 * m * (1 - a2**2) * v**2 * (1 - tail), rel=1e-12)
    assert (m * (1 + a2) * v) ** 2 / (2 * Z * th) == pytest.approx(0.5 * m * (1 - a2**2) * v**2)


def _orbit(model, z0, n):
    """n map steps of the array-valued model (the compilation the coupling uses)."""
    ma = jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float64), model)
    z = jnp.asarray(z0, jnp.float64)
    zs, infos, ts = [np.asarray(z)], [], [0.0]
    for _ in range(n):
        zn, info = vj.impact_map(ma, z[None])
        info = jax.tree_util.tree_map(lambda x: np.asarray(x)[0], info)
        z = zn[0]
        zs.append(np.asarray(z))
        infos.append(info)
        ts.append(ts[-1] + float(info.flight_time))
    info = jax.tree_util.tree_map(lambda *x: np.stack(x), *infos)
    return Orbit(np.array(ts), np.array(zs), info, model), ma


@pytest.mark.slow
def test_deflector_impacts_of_an_orbit():
    """The impacts `deflector_impacts` places lie where `vibrojax.reconstruct` has the ball on
    the deflector, and carry the map's deflector impulse of each leg."""
    model = vj.FreeMassDrill()
    orbit, _ = _orbit(model, SEED_Z0, 30)
    imp = deflector_impacts(orbit)
    assert len(imp.times) >= 10 and imp.covered == pytest.approx(1.0, rel=1e-12)
    y = vj.reconstruct(orbit, imp.times)["y"]
    assert np.max(np.abs(y)) < 1e-12
    y_before = vj.reconstruct(orbit, imp.times - 1e-6)["y"]
    assert np.all(y_before > 0)
    per_leg = np.zeros(len(orbit))
    np.add.at(per_leg, imp.legs, (1 + model.alpha2) * imp.speeds)
    np.testing.assert_allclose(per_leg[imp.legs], orbit.info.deflector_impulse[imp.legs],
                               rtol=1e-12)


# ---------------------------------------------------------------------- two-way coupling
def test_two_way_coupling_reaches_the_rigid_map():
    """Two-way coupling with a short stiff light stem on rock with γ = 1/α2² (reseated between
    blows) reproduces the rigid-deflector orbit: the rod's restitution → α2, the rock's
    energy → the map's deflector energy, the state after the blow → the rigid map's, all with
    errors shrinking with the stem's mass. (Later states separate: the map amplifies a
    rebound error about a hundredfold per step, physics.md "Long trajectories are chaotic".)"""
    model = vj.FreeMassDrill()
    a2 = model.alpha2
    orbit, _ = _orbit(model, SEED_Z0, 4)
    assert list(orbit.info.deflector_hits) == [0, 0, 1, 1]
    errs = []
    for rho in (78.5, 7.85):
        rod = RodDrill(length=1e-3, density=rho, young=2.1e13, n_cells=1,
                       rock_stiffness=1e7, unloading_ratio=1 / a2**2)
        c = coupled_simulate(model, rod, SEED_Z0, 4, reseat=True)
        assert list(c.two_way) == [False, False, True, True]
        # The first blow meets the rigid orbit's state: same impact speed.
        assert c.impact_speed[2] == pytest.approx(orbit.info.deflector_impulse[2] / (1 + a2),
                                                  rel=1e-12)
        e_map = float(rod.ball_mass) * orbit.info.deflector_energy[2:]
        errs.append((np.max(np.abs(c.restitution[2:] - a2)),
                     np.max(np.abs(c.rock_energy[2:] / e_map - 1)),
                     np.max(np.abs(c.states[3] - orbit.states[3]) / np.array(
                         [2 * math.pi, 1e-3, 1.0, 1.0]))))
    errs = np.array(errs)
    assert np.all(errs[1] < errs[0] / 5)
    assert np.all(errs[1] < [2e-4, 5e-3, 1e-2])


# ------------------------------------------- user-facing values against independent references
def test_lundberg_fraction_against_the_integrated_bit_rock_ode():
    """`lundberg_fraction` against the bit–rock ODE integrated by scipy, not its closed form.

    A rectangular pulse (force F0, duration T) reaches the bit as the wave d = F0/Z; the bit
    end has v_bit = 2d − F/Z and, on the virgin line, F = k u: Z u' = 2F0 − k u. The rock
    takes the work W = ∫F u' dt and, returning nothing (γ = inf), keeps all of it (after T
    the force only falls). The fraction is W/(F0²T/Z); in units Z = F0 = T = 1, k = α. The
    work is a second ODE state (DOP853, rtol 1e-12), so nothing is shared with the closed form
    2(1 − e^(−α))²/α. Lundberg's maximum, 0.8145 at α ≈ 1.2564, is found by scipy's
    minimiser on the function itself. Five α from soft to stiff rock suffice (no JAX): a
    dropped factor or exponent moves the fraction by ≥ 10 % at all of them."""
    alphas = np.array([0.05, 0.3, 1.2564, 3.0, 12.0])

    def rhs(t, y, k):
        du = 2.0 - k * y[0]
        return [du, k * y[0] * du]

    ref = np.array([solve_ivp(rhs, (0.0, 1.0), [0.0, 0.0], args=(a,), method="DOP853",
                              rtol=1e-12, atol=1e-15).y[1, -1] for a in alphas])
    np.testing.assert_allclose(lundberg_fraction(alphas), ref, rtol=1e-9)
    assert float(lundberg_fraction(3.0)) == pytest.approx(ref[3], rel=1e-9)  # a scalar too
    best = minimize_scalar(lambda a: -lundberg_fraction(a), bounds=(0.1, 10.0), method="bounded",
                           options={"xatol": 1e-9})
    assert best.x == pytest.approx(1.2564, abs=1e-3)
    assert -best.fun == pytest.approx(0.8145, abs=1e-4)


def _pulse_bit_force(s, f0, T, kappa, mu):
    """Rock force s seconds after a rectangular pulse's front reached the bit (see below)."""
    f = 2.0 * f0 * -math.expm1(-kappa * min(s, T))
    return f if s <= T else f * math.exp(-mu * (s - T))


def test_rock_energy_bookkeeping_against_the_bilinear_law_by_hand():
    """A cell-aligned rectangular pulse (F0, T = 37τ) into a quiet rod on rock with γ = 10,
    stopped 3 steps after it has passed the bit (no echo back yet), against the bilinear
    law worked by hand (s: time since the front reached the bit, κ = k/Z, α = kT/Z):

    * loading on k while the pulse lasts, Z u' = 2F0 − k u: F = 2F0(1 − e^(−κs)), so
      F_max = 2F0(1 − e^(−α)); then unloading on γk with nothing arriving (d = 0),
      Z u' = −F: F = F_max e^(−γκ(s − T)), F1 at the end;
    * work on the rock W = ∫F v_bit dt, v_bit = 2d − F/Z, by quadrature; by hand, the
      loading triangle F_max²/(2k) less what unloading gave back, (F_max² − F1²)/(2γk);
    * stored (what unloading now would return): the triangle under the unloading line,
      ½γk(u − u_s)² = F1²/(2γk); dissipated W − stored = F_max²(1 − 1/γ)/(2k), which
      further elastic unloading leaves unchanged;
    * the surface u_s = F_max/k − F_max/(γk) (the penetration), the bit at u_s + F1/(γk);
    * the rod holds the input F0²T/Z less W less the cell projection's loss, at the bit
      (1/Z)[∫F² − (∫F)²/τ] per step (emitted wave d − F/Z; the top's constant pulse loses
      nothing), by quadrature.

    One N = 50 run of 90 steps (plus 5) suffices: for an aligned pulse every quantity is
    exact at any N (exact boundary solutions), so it holds to rounding, and γ = 10 sets k
    and γk a factor 10 apart."""
    n, alpha, gam, f0, after = 50, 1.2564, 10.0, 1000.0, 3
    base = RodDrill(n_cells=n)
    tau, Z = float(base.cell_time), float(base.impedance)
    T = 37 * tau
    k = alpha * Z / T
    rod = RodDrill(n_cells=n, rock_stiffness=k, unloading_ratio=gam)
    d = drive(rod, [0.0], [f0 * T], duration=(n + 37 + after) * tau, shape="rectangular",
              width=T)
    s = d.state
    assert int(s.step) == n + 37 + after and int(s.bit_mode) == BIT_UNLOADING
    force = functools.partial(_pulse_bit_force, f0=f0, T=T, kappa=k / Z, mu=gam * k / Z)

    def v_bit(x):
        return (2.0 * f0 if x < T else 0.0) / Z - force(x) / Z

    cells = [(j * tau, (j + 1) * tau) for j in range(37 + after)]  # the bit's steps n, n+1, …
    q = functools.partial(quad, epsabs=0, epsrel=1e-13)
    w_quad = sum(q(lambda x: force(x) * v_bit(x), a, b)[0] for a, b in cells)
    disc = sum(q(lambda x: force(x) ** 2, a, b)[0] - q(force, a, b)[0] ** 2 / tau
               for a, b in cells) / Z
    e_in = f0 * f0 * T / Z
    f_max = 2 * f0 * -math.expm1(-alpha)
    f1 = f_max * math.exp(-gam * k * after * tau / Z)
    w_hand = f_max**2 / (2 * k) - (f_max**2 - f1**2) / (2 * gam * k)
    u_s = f_max / k - f_max / (gam * k)

    assert np.all(d.bit_force[:n] == 0)
    np.testing.assert_allclose(d.bit_force[n:], cell_means(force, tau, 0, 37 + after),
                               rtol=1e-11)
    assert d.input_energy == pytest.approx(e_in, rel=1e-12)
    assert w_quad == pytest.approx(w_hand, rel=1e-10)
    assert d.rock_energy == pytest.approx(w_hand, rel=1e-11)
    stored = float(rock_stored_energy(rod, s))
    assert stored == pytest.approx(f1**2 / (2 * gam * k), rel=1e-11)
    assert stored == pytest.approx(0.5 * gam * k * float(s.bit_u - s.surface) ** 2, rel=1e-9)
    assert d.rock_dissipated == pytest.approx(f_max**2 * (1 - 1 / gam) / (2 * k), rel=1e-11)
    assert float(rock_surface(rod, s)) == pytest.approx(u_s, rel=1e-12)
    assert d.penetration == pytest.approx(u_s, rel=1e-12)
    assert float(s.bit_u) == pytest.approx(u_s + f1 / (gam * k), rel=1e-12)
    assert d.discretization == pytest.approx(disc, rel=1e-7)
    assert float(rod_energy(rod, s)) == pytest.approx(e_in - w_hand - disc, rel=1e-10)
    assert d.rod_energy == float(rod_energy(rod, s))
    # Five more steps of elastic unloading (still before the echo): the rock gives back
    # energy and dissipates none.
    d2 = drive(rod, [0.0], [0.0], duration=5 * tau, shape="rectangular", width=tau, state=s)
    f2 = f1 * math.exp(-gam * k * 5 * tau / Z)
    assert d2.rock_energy == pytest.approx((f2**2 - f1**2) / (2 * gam * k), rel=1e-10)
    assert abs(d2.rock_dissipated) <= 1e-12 * e_in
    assert d2.penetration == pytest.approx(0.0, abs=1e-12 * u_s)


def test_strike_before_the_front_reaches_the_bit():
    """A ball on a quiet rod for 40 of the N = 50 steps the front needs to reach the bit:
    a mass on a semi-infinite rod, m V' = −Z V, so V = v0 e^(−λt), λ = Z/m, exactly at the
    step ends (restitution −V/v0 < 0: the ball still moves down); the ball's energy loss
    ½m(v0² − V²) is in the rod's waves, less the projection loss Z[∫V² − (∫V)²/τ] per step
    of the emitted wave V (quadrature); the rock is untouched. 40 steps of one N = 50
    compilation suffice: λτ ≈ 0.09, so the ball loses 99.9 % of its energy and the
    projection loss (~1e-3 of it) is resolved."""
    n, v0 = 50, 2.0
    rod = RodDrill(n_cells=n)
    tau, Z, m = float(rod.cell_time), float(rod.impedance), float(rod.ball_mass)
    lam = Z / m
    r = strike(rod, v0, duration=40 * tau)
    v_end = v0 * math.exp(-lam * 40 * tau)

    def v(t):
        return v0 * math.exp(-lam * t)

    q = functools.partial(quad, epsabs=0, epsrel=1e-13)
    disc = Z * sum(q(lambda t: v(t) ** 2, j * tau, (j + 1) * tau)[0]
                   - q(v, j * tau, (j + 1) * tau)[0] ** 2 / tau for j in range(40))
    assert r.ball_velocity == pytest.approx(v_end, rel=1e-12)
    assert r.restitution == pytest.approx(-v_end / v0, rel=1e-12)
    assert r.input_energy == pytest.approx(0.5 * m * v0**2, rel=1e-15)
    assert r.top_work == pytest.approx(0.5 * m * (v0**2 - v_end**2), rel=1e-12)
    assert r.discretization == pytest.approx(disc, rel=1e-7)
    assert r.rod_energy == pytest.approx(0.5 * m * (v0**2 - v_end**2) - disc, rel=1e-11)
    assert r.contact_time == pytest.approx(40 * tau, rel=1e-12)
    assert r.rock_energy == 0 and r.fraction == 0 and r.penetration == 0
    assert np.all(r.bit_force == 0) and float(rock_stored_energy(rod, r.state)) == 0


def test_rest_state_is_a_quiet_rod_on_fresh_rock():
    """`rest_state` as documented: no waves (no rod energy), no ball, the bit touching fresh
    rock (bit at the surface u = 0, mode free) at zero force (nothing stored), every running
    total zero, in the working precision (float64 here)."""
    rod = RodDrill(n_cells=7)
    s = rest_state(rod)
    assert s.down.shape == s.up.shape == (7,) and s.down.dtype == jnp.float64
    assert float(rod_energy(rod, s)) == 0 and float(rock_stored_energy(rod, s)) == 0
    assert not bool(s.ball_on) and not bool(s.contact) and int(s.bit_mode) == BIT_FREE
    assert float(s.bit_u) == float(s.surface) == float(rock_surface(rod, s)) == 0
    for name in ("step", "gap", "ball_v", "bit_force", "u_max", "f_max", "top_work",
                 "top_impulse", "rock_work", "rock_impulse", "discretization", "contact_time",
                 "leftover"):
        assert float(getattr(s, name)) == 0, name


def test_deflector_impacts_of_a_hand_built_rattling_leg():
    """`deflector_impacts` on a hand-built orbit of three legs (no map run): leg 0 free, the
    ball thrown up at ẏ = 0.3 m/s from U = 2 mm (φ = π/2) and hitting the deflector 3 times;
    leg 1 starts carried, leg 2 ends in a pinch (both left out). By hand (g = 9.81, α2 = 0.7):
    it reaches the deflector at D = √(ẏ² + 2gU) = √0.12924 after (ẏ + D)/g (Eq. 28); each
    rebound leaves at α2 times the arrival speed and returns at that speed 2α2ᵏD/g later.
    ``covered`` is leg 0's (1 + α2)(1 + α2 + α2²)D over all three legs' impulses."""
    model = vj.FreeMassDrill()
    g, a2 = 9.81, 0.7
    U, yd, t0 = 2e-3, 0.3, 0.125
    D = math.sqrt(yd**2 + 2 * g * U)
    states = np.array([[math.pi / 2, U, 0.0, yd], [0.3, 1e-3, 0.0, -0.1],
                       [0.4, 1e-3, 0.0, -0.1], [0.5, 1e-3, 0.0, -0.1]])
    imp0 = (1 + a2) * (1 + a2 + a2**2) * D
    info = vj.ImpactInfo(
        flight_time=np.array([0.2, 0.01, 0.01]), deflector_hits=np.array([3, 1, 2]),
        deflector_impulse=np.array([imp0, 0.4, 0.6]), deflector_energy=np.zeros(3),
        status=np.zeros(3, np.int32), impact_speed=np.ones(3),
        rest_time=np.full(3, np.inf), pinch_time=np.array([np.inf, np.inf, 5e-3]),
        carry_time=np.array([0.0, 1e-4, 0.0]), iterations=np.ones(3, np.int32))
    orbit = Orbit(t0 + np.array([0.0, 0.2, 0.21, 0.22]), states, info, model)
    imp = deflector_impacts(orbit)
    t1 = t0 + (yd + D) / g
    np.testing.assert_allclose(imp.times, [t1, t1 + 2 * a2 * D / g,
                                           t1 + 2 * a2 * D / g + 2 * a2**2 * D / g], rtol=1e-13)
    np.testing.assert_allclose(imp.speeds, [D, a2 * D, a2**2 * D], rtol=1e-13)
    np.testing.assert_array_equal(imp.legs, [0, 0, 0])
    assert imp.covered == pytest.approx(imp0 / (imp0 + 1.0), rel=1e-13)
