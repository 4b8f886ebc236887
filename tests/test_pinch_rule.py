"""The selectable pinch rule (``FreeMassDrill.pinch_rule``; docs/contact_rules.md, "The pinch").

Checked: the field (default, validation, ``to_dict``, static in the pytree, jit and
vmap); the simultaneous rule's closed forms against an mpmath enumeration of the
complementarity problem (tests/reference.py) and against the formulas derived by
hand; the map against the independent reference on states that pinch (plunger on
the resting ball, carried ball, squeezed ball) for both rules and μ = 10, 50, 200;
the Zeno closures of the simultaneous rule (LANDED, STUCK); the exact momentum
identity of physics.md over long orbits with the simultaneous rule.
"""

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import reference as R
from helpers import SEED_Z0, compare_to_reference

import vibrojax as vj
from vibrojax import Status
from vibrojax.models.free_mass import (
    PINCH_RULES,
    STICK_TIME,
    pinch_chatter_bound,
    simultaneous_pinch,
)
from vibrojax.simulate import simulate

U0, F, G, PRE = 10e-6, 20e3, 9.81, 10.0
OMEGA = 2 * math.pi * F
ELL = U0 + (G + PRE) / OMEGA**2  # the map's length unit (docs/contact_rules.md)
VS = ELL * OMEGA  # its velocity unit
N_STATES = 48  # one batch shape for every map call here: one compilation per rule


def _model(mu, rule, **kw):
    return vj.FreeMassDrill(mass_ratio=mu, pinch_rule=rule, **kw)


def _state(phi, height, tip, ydot):
    """SI state from the plunger's height above the deflector (m), the tip velocity
    (m/s) and the ball velocity (m/s)."""
    return [phi, height + U0 * math.cos(phi), tip - U0 * OMEGA * math.sin(phi), ydot]


def _tip(z):
    return z[..., 2] + U0 * OMEGA * np.sin(z[..., 0])


def _pad(states):
    states = np.asarray(states, float)
    assert len(states) <= N_STATES
    # pad with the first state (not a squeezed one: squeezed lanes are resolved N/8 per
    # round, so many would add rounds)
    return np.concatenate([states, np.repeat(states[:1], N_STATES - len(states), 0)])


# --- the field ----------------------------------------------------------------------------
def test_default_rule_and_dict_round_trip():
    m = vj.FreeMassDrill()
    assert m.pinch_rule == "sequential" and PINCH_RULES == ("sequential", "simultaneous")
    assert "pinch_rule" not in m.to_dict()  # default models keep their saved form
    s = vj.FreeMassDrill(pinch_rule="simultaneous")
    assert s.to_dict()["pinch_rule"] == "simultaneous"
    assert vj.FreeMassDrill(**s.to_dict()) == s and vj.FreeMassDrill(**m.to_dict()) == m
    assert s != m


@pytest.mark.parametrize("bad", ["Sequential", "simultanous", "", None, 1])
def test_unknown_rule_raises_naming_the_field(bad):
    with pytest.raises(ValueError, match=r"pinch_rule.*sequential.*simultaneous"):
        vj.FreeMassDrill(pinch_rule=bad)


def test_rule_is_static_in_the_pytree():
    a, b = vj.FreeMassDrill(), vj.FreeMassDrill(pinch_rule="simultaneous")
    la, ta = jax.tree_util.tree_flatten(a)
    lb, tb = jax.tree_util.tree_flatten(b)
    assert la == lb and len(la) == 7 and ta != tb
    with pytest.raises(ValueError):
        jax.tree_util.tree_map(lambda x, y: x, a, b)


# --- closed forms of the simultaneous rule -------------------------------------------------
@pytest.mark.parametrize("mu", [10.0, 50.0, 200.0, 1e4])
@pytest.mark.parametrize("a1,a2", [(0.9, 0.7), (0.0, 0.7), (1.0, 0.0), (0.5, 1.0)])
def test_closed_forms_rest_and_carried(mu, a1, a2):
    # ball at rest: it stays, the oscillator rebounds with -a1 q, impulse -mu (1+a1) q
    v, q, p1, p2, e = (float(x) for x in simultaneous_pinch(mu, a1, a2, 0.0, -1.0))
    np.testing.assert_allclose([v, q, p1, p2, e],
                               [0.0, a1, mu * (1 + a1), mu * (1 + a1), 0.5 * mu * (1 - a1**2)],
                               rtol=1e-13, atol=1e-13)
    # carried ball: both rebound together with -a2 v
    v, q, p1, p2, e = (float(x) for x in simultaneous_pinch(mu, a1, a2, -1.0, -1.0))
    np.testing.assert_allclose([v, q, p1, p2, e],
                               [a2, a2, mu * (1 + a2), (1 + mu) * (1 + a2),
                                0.5 * (1 + mu) * (1 - a2**2)], rtol=1e-13, atol=1e-13)
    for start in ((0.0, -1.0), (-1.0, -1.0)):
        ref = R.simultaneous_pinch(mu, a1, a2, start)  # mpmath active-set enumeration
        got = [float(x) for x in simultaneous_pinch(mu, a1, a2, *start)]
        np.testing.assert_allclose(got, ref, rtol=1e-12, atol=1e-12 * mu)


def test_lcp_in_the_pinch_cone_unique_and_dissipative():
    """Both contacts closing or at rest (v ≤ 0, q − v ≤ 0): the enumeration finds one
    solution, the closed form reproduces it, and kinetic energy is lost, by
    ½Σ(1−α_i)P_i|γ_i| (Thomson–Tait)."""
    rng = np.random.default_rng(3)
    for _ in range(40):
        mu = float(10 ** rng.uniform(0, 3))
        a1, a2 = rng.uniform(0, 1, 2)
        v = -float(rng.exponential())
        q = v - float(rng.exponential()) * rng.choice([0.0, 1.0])
        ref = R.simultaneous_pinch(mu, a1, a2, (v, q))
        got = [float(x) for x in simultaneous_pinch(mu, a1, a2, v, q)]
        np.testing.assert_allclose(got, ref, rtol=1e-11, atol=1e-11 * (1 + mu))
        ke = 0.5 * (v * v + mu * q * q) - 0.5 * (ref[0] ** 2 + mu * ref[1] ** 2)
        assert ref[2] >= 0 and ref[3] >= 0 and ref[4] >= 0
        np.testing.assert_allclose(ref[4], ke, rtol=1e-10, atol=1e-12)
        # momentum: the deflector impulse is what ball and oscillator lose
        np.testing.assert_allclose(ref[3], (ref[0] + mu * ref[1]) - (v + mu * q), rtol=1e-10)


def test_lcp_outside_the_cone_would_create_energy():
    """Why a squeezed ball keeps the sequential sequence under both rules: with the
    plunger contact opening (q > v, the map's squeezed states, here one from the
    seed's orbit in units of ℓΩ) the Newton law throws the oscillator up and gains
    kinetic energy."""
    v, q = -0.2971 / VS, -0.05173 / VS
    vf, qf, _p1, _p2, e = R.simultaneous_pinch(200.0, 0.9, 0.7, (v, q))
    assert qf == pytest.approx(vf) and vf == pytest.approx(-0.7 * v)
    assert e < -5 * 0.5 * (v * v + 200.0 * q * q)  # energy grows more than five-fold


# --- the map against the reference ---------------------------------------------------------
def _pinch_states():
    """Starts whose step ends in a pinch: the ball resting with the tip leaving it
    (several phases and speeds, the tiny ones within the chatter closure), a ball
    rattling to rest first, carried balls reaching the deflector, squeezed balls."""
    rest = [_state(ph, 0.0, tip, 0.0) for ph in (0.3, 2.0, 3.5, 5.0)
            for tip in (0.05, 0.6)]
    rest += [_state(2.0, 0.0, tip, 0.0) for tip in (1e-6, 1e-8, 1e-9)]
    rest += [_state(0.0, 50 * ELL, 0.5 * VS, 0.0)]  # rattles to rest, then the pinch
    carried = [_state(ph, h * ELL, tip * VS, tip * VS - 1e-8 * VS)
               for ph in (math.pi, 2.5) for h, tip in ((0.3, -0.5), (1e-3, -0.02), (1e-7, -1e-4))]
    squeezed = [_state(ph, 1e-10 * ELL, tip, ydot) for ph in (1.0, 3.5)
                for tip, ydot in ((-0.0517, -0.2971), (0.0, -0.5), (-0.3, -0.31))]
    return np.array(rest + carried + squeezed)


@pytest.mark.parametrize("rule", PINCH_RULES)
@pytest.mark.parametrize("mu", [10.0, 50.0, 200.0])
def test_pinch_states_match_reference(rule, mu):
    model = _model(mu, rule)
    st, bad = compare_to_reference(model, _pad(_pinch_states()))
    assert not bad, bad[:3]
    assert np.all(np.isin(st, [Status.PINCH, Status.LANDED, Status.STUCK])), st
    assert Status.PINCH in st
    if rule == "simultaneous" or mu == 200.0:
        assert Status.LANDED in st  # chatter closures / plastic landings


@pytest.mark.parametrize("rule", PINCH_RULES)
def test_squeezed_ball_is_sequential_under_both_rules(rule):
    states = _pad(_pinch_states()[-6:])
    zs, infs = vj.impact_map(_model(50.0, "sequential"), jnp.asarray(states))
    z, inf = vj.impact_map(_model(50.0, rule), jnp.asarray(states))
    np.testing.assert_array_equal(np.asarray(z), np.asarray(zs))
    for a, b in zip(inf, infs):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


@pytest.mark.slow
def test_every_squeezed_ball_is_resolved_whatever_the_batch():
    """A batch of squeezed balls only (far more than the N/8 resolved per round): every
    lane resolved, and each exactly as when it is mapped alone, so that a lane's outcome
    does not depend on what else is in its batch (a design comes out the same in whichever
    process's part of a sweep it is)."""
    model = _model(50.0, "sequential")
    rng = np.random.default_rng(4)
    pairs = ((-0.0517, -0.2971), (0.0, -0.5), (-0.3, -0.31))
    states = np.array([_state(ph, 1e-10 * ELL, tip * f, ydot * f) for ph, (tip, ydot), f in
                       zip(rng.uniform(0, 2 * np.pi, 64), (pairs[i] for i in rng.integers(0, 3, 64)),
                           rng.uniform(0.5, 1.5, 64))])
    f = jax.jit(vj.impact_map)
    z, info = f(model, jnp.asarray(states))
    assert np.all(np.isin(np.asarray(info.status), [Status.PINCH, Status.LANDED])), info.status
    # the same lanes in other batches: a few alone, the rest behind flights
    flights = vj.drill_analysis.attractor_region_states(100, 0, model)
    za, ia = f(model, jnp.asarray(states[:5]))
    zb, ib = f(model, jnp.asarray(np.concatenate([flights, states[5:]])))
    np.testing.assert_array_equal(np.concatenate([np.asarray(za), np.asarray(zb)[100:]]),
                                  np.asarray(z))
    for x, a, b in zip(info, ia, ib):
        np.testing.assert_array_equal(np.concatenate([np.asarray(a), np.asarray(b)[100:]]),
                                      np.asarray(x))


@pytest.mark.slow
def test_vmap_over_designs_resolves_each_design_as_alone():
    """Under a vmap over designs the root finder's squeezed-ball rounds run (a while loop,
    each sequence with early exit) until no design has squeezed lanes left, the designs
    done early waiting for the rest: each design's step, with resting, carried and
    squeezed balls, pinches and plastic landings, is the one it gets alone (to rounding:
    vmap may fuse the arithmetic differently)."""
    states = jnp.asarray(_pad(_pinch_states()))
    mus = jnp.asarray([10.0, 50.0, 200.0])
    base = _model(10.0, "sequential")
    f = lambda mu, z: vj.impact_map(eqx.tree_at(lambda m: m.mass_ratio, base, mu), z)
    batched = jax.jit(jax.vmap(f, in_axes=(0, None)))(mus, states)
    for i, mu in enumerate((10.0, 50.0, 200.0)):
        z, info = vj.impact_map(_model(mu, "sequential"), states)
        assert Status.PINCH in np.asarray(info.status)
        np.testing.assert_array_equal(np.asarray(batched[1].status[i]), np.asarray(info.status))
        np.testing.assert_array_equal(np.asarray(batched[1].deflector_hits[i]),
                                      np.asarray(info.deflector_hits))
        scale = np.array([1.0, ELL, VS, VS])
        np.testing.assert_allclose(np.asarray(batched[0][i]) / scale, np.asarray(z) / scale,
                                   rtol=0, atol=1e-10)
        for name in ("deflector_impulse", "deflector_energy", "flight_time"):
            np.testing.assert_allclose(np.asarray(getattr(batched[1], name)[i]),
                                       np.asarray(getattr(info, name)), rtol=1e-9,
                                       atol=1e-12, err_msg=name)


@pytest.mark.parametrize("mu", [10.0, 50.0, 200.0])
def test_simultaneous_values_from_rest_and_carried(mu):
    """Map outputs against the closed forms with λ = the arrival speed it reports."""
    a1, a2 = 0.9, 0.7
    st = _pinch_states()
    model = _model(mu, "simultaneous")
    z, inf = vj.impact_map(model, jnp.asarray(_pad(st)))
    z, T = np.asarray(z), np.asarray(inf.flight_time)
    lam, status = np.asarray(inf.impact_speed), np.asarray(inf.status)
    # resting ball, tip leaving at 0.05 or 0.6 m/s (no chatter closure): PINCH
    rest = np.arange(8)
    assert np.all(status[rest] == Status.PINCH)
    np.testing.assert_allclose(z[rest, 3], 0.0, atol=0)  # the ball stays at rest
    np.testing.assert_allclose(_tip(z[rest]), a1 * lam[rest], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(inf.deflector_impulse[rest],
                               mu * (1 + a1) * lam[rest] + G * T[rest], rtol=1e-9)
    np.testing.assert_allclose(inf.deflector_energy[rest],
                               0.5 * mu * (1 - a1**2) * lam[rest] ** 2, rtol=1e-9)
    # carried ball, 0.5 and 0.02 (·ℓΩ) downward: both leave together at α2 λ
    car = np.array([12, 13, 15, 16])
    assert np.all(status[car] == Status.PINCH)
    np.testing.assert_allclose(z[car, 3], a2 * lam[car], rtol=1e-9)
    np.testing.assert_allclose(_tip(z[car]), a2 * lam[car], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(inf.deflector_energy[car],
                               0.5 * (1 + mu) * (1 - a2**2) * lam[car] ** 2, rtol=1e-9)


# --- Zeno closures of the simultaneous rule ------------------------------------------------
def _chain(model, z0, n):
    orb = simulate(model, z0, n=n)
    assert not np.any(np.isin(orb.status, [Status.BUDGET, Status.INVALID]))
    return orb


@pytest.mark.slow
def test_tip_chatter_on_the_resting_ball_closes_to_landed():
    """Tip leaving the resting ball at 1 µm/s where A cos φ < ε + a: hops with rebound
    α1 per pinch until the chatter 2w/((1−α1)|κ_s|) would last less than T_c, then a
    plastic landing and the stack phase (LANDED)."""
    model = _model(200.0, "simultaneous")
    orb = _chain(model, _state(2.0, 0.0, 1e-6, 0.0), 60)
    st = orb.status
    k = int(np.argmax(st == Status.LANDED))
    assert st[k] == Status.LANDED and k > 10 and np.all(st[:k] == Status.PINCH)
    lam = np.asarray(orb.info.impact_speed)[: k + 1] / VS
    ph = orb.states[: k + 1, 0] + OMEGA * np.asarray(orb.info.pinch_time)[: k + 1]
    ks = (U0 / ELL) * np.cos(ph) - (G + PRE) / (ELL * OMEGA**2)
    thr = 0.5 * (1 - 0.9) * -ks * STICK_TIME
    assert np.all(0.9 * lam[:k] > thr[:k]) and 0.9 * lam[k] <= thr[k]
    np.testing.assert_allclose(lam[1:k + 1] / lam[:k], 0.9, rtol=1e-3)  # geometric
    # the deflector takes the whole momentum and energy at the closing pinch
    np.testing.assert_allclose(orb.info.deflector_energy[k], 0.5 * 200 * (lam[k] * VS) ** 2,
                               rtol=1e-9)
    a, b = orb.momentum_balance()
    np.testing.assert_allclose(a, b, rtol=1e-10)
    _, bad = compare_to_reference(model, _pad(orb.states[np.linspace(0, k, N_STATES - 1)
                                                          .astype(int)]))
    assert not bad, bad[:3]


@pytest.mark.slow
def test_carried_pair_chatter_closes_to_landed():
    """A carried ball reaching the deflector slowly: the pair rebounds at α2 λ, is
    carried back down, ..., until the pair's chatter lasts less than T_c: LANDED."""
    model = _model(200.0, "simultaneous")
    orb = _chain(model, _state(math.pi, 1e-7 * ELL, -1e-4 * VS, -1e-4 * VS - 1e-8 * VS), 80)
    st = orb.status
    k = int(np.argmax(st == Status.LANDED))
    assert st[k] == Status.LANDED and k > 5
    assert np.all(np.isin(st[:k], [Status.PINCH, Status.CARRIED, Status.STICKING]))
    lam = np.asarray(orb.info.impact_speed)[: k + 1]
    np.testing.assert_allclose(lam[1:k + 1] / lam[:k], 0.7, rtol=1e-3)
    a, b = orb.momentum_balance()
    np.testing.assert_allclose(a, b, rtol=1e-10)
    # A float64 state fixes the pair's height only to ~eps·ℓ, which moves a return speed
    # w by ~eps·ℓ|ÿ_c|/w: full comparison while that is below the tolerances ...
    fast = lam[:k] > 3e-5 * VS
    assert fast.sum() >= 5
    _, bad = compare_to_reference(model, _pad(orb.states[:k][fast]))
    assert not bad, bad[:3]
    # ... and down to the closure: the same statuses, speeds and impulses to 1 %
    params = model.to_dict()
    for i in range(int(fast.sum()), k + 1):
        ref = R.reference_step(tuple(orb.states[i]), **params)
        assert ref["status"] == Status(int(st[i])).name, (i, ref["events"])
        np.testing.assert_allclose(ref["impact_speed"], lam[i], rtol=1e-2)
        np.testing.assert_allclose(ref["deflector_impulse"], orb.info.deflector_impulse[i],
                                   rtol=1e-2)


def test_stack_that_never_releases_is_stuck_under_simultaneous():
    """(g + F_A/M) ≥ u0Ω²: the tip is always pressed back, the hops close, STUCK."""
    model = vj.FreeMassDrill(preload=2e5, pinch_rule="simultaneous")
    orb = simulate(model, _state(1.0, 0.0, 0.3, 0.0), n=400)
    assert orb.status[-1] == Status.STUCK and len(orb) < 400
    assert np.all(orb.status[:-1] == Status.PINCH)
    a, b = orb.momentum_balance()
    np.testing.assert_allclose(a, b, rtol=1e-10)


# --- momentum identity over long orbits ----------------------------------------------------
@pytest.mark.parametrize("mu", [10.0, 200.0])
def test_momentum_identity_long_orbit_simultaneous(mu):
    """physics.md: Σ deflector impulses = (1+μ)gT + μ(F_A/M)T + [ẏ + μẋ], exactly,
    over the whole orbit and on every leg (bouncing, the squeeze, the hops)."""
    model = _model(mu, "simultaneous")
    orb = simulate(model, SEED_Z0, t_end=30.0)
    assert orb.times[-1] >= 30.0
    st = orb.status
    assert not np.any(np.isin(st, [Status.BUDGET, Status.INVALID, Status.STUCK]))
    # the hopping regime is reached and covered (how often depends on the orbit's rounding:
    # 14 to 40 pinches measured)
    assert (st == Status.PINCH).sum() > 10
    a, b = orb.momentum_balance()
    np.testing.assert_allclose(a, b, rtol=1e-10)
    Z, T = orb.states, np.asarray(orb.info.flight_time)
    rhs = ((1 + mu) * G + mu * PRE) * T + (Z[1:, 3] + mu * Z[1:, 2]) - (Z[:-1, 3] + mu * Z[:-1, 2])
    imp = np.asarray(orb.info.deflector_impulse)
    np.testing.assert_allclose(imp, rhs, rtol=1e-9, atol=1e-10 * np.abs(imp).max())
    # the time average is the identity's rate up to the boundary term
    rate = orb.deflector_impulse_rate()
    bound = (abs(Z[-1, 3] + mu * Z[-1, 2]) + abs(Z[0, 3] + mu * Z[0, 2])) / orb.times[-1]
    assert abs(rate - ((1 + mu) * G + mu * PRE)) <= bound * (1 + 1e-9)


# --- jit and vmap ----------------------------------------------------------------------------
@pytest.mark.slow
def test_vmap_over_models_with_the_static_rule():
    z = jnp.asarray(_pad(_pinch_states()))
    models = [_model(mu, "simultaneous") for mu in (10.0, 200.0)]
    batch = jax.tree_util.tree_map(lambda *x: jnp.stack([jnp.asarray(v) for v in x]), *models)
    assert batch.pinch_rule == "simultaneous"
    zb, ib = jax.vmap(lambda m: vj.impact_map(m, z))(batch)
    for i, m in enumerate(models):
        zi, ii = vj.impact_map(m, z)
        # same map up to its accuracy (the vmapped retry tiers iterate differently)
        np.testing.assert_allclose(np.asarray(zb[i]), np.asarray(zi), rtol=1e-8, atol=1e-12)
        np.testing.assert_array_equal(np.asarray(ib.status[i]), np.asarray(ii.status))
    # the two rules are two compilations of the same jitted map and differ on pinches
    _zs, is_ = vj.impact_map(_model(200.0, "sequential"), z)
    assert np.any(np.asarray(is_.status) != np.asarray(ii.status))


# --- Zeno closure of the sequential rule ----------------------------------------------------
A_D = U0 / ELL  # the map's dimensionless amplitude, gravity and preload
EPS_D, PRE_D = G / (ELL * OMEGA**2), PRE / (ELL * OMEGA**2)


def _tz(mu, a1, a2, phi, v, q, margin=2.0):
    """The chatter bound of docs/contact_rules.md written out here (dimensionless);
    ``margin=1``: the cycle estimate without the safety factor."""
    ks = A_D * np.cos(phi) - EPS_D - PRE_D
    return 2 * margin * (v + mu * q) / (mu * (1 - max(a1, a2)) * -ks)


def test_chatter_bound_closed_form_and_edges():
    ks = np.array([-0.9, -1e-3, -0.5, -0.5])
    v, q = np.array([0.0, 1e-3, 2e-3, 0.3]), np.array([1e-3, 2e-3, 2e-3, 0.31])
    for mu, a1, a2 in ((50.0, 0.9, 0.7), (5.0, 0.5, 0.8), (0.2, 0.0, 0.3)):
        got = np.asarray(pinch_chatter_bound(mu, a1, a2, ks, v, q))
        want = 4 * (v + mu * q) / (mu * (1 - max(a1, a2)) * -ks)
        np.testing.assert_allclose(got, want, rtol=1e-14)
    # with the ball staying at rest: twice the simultaneous rule's chatter time 2w/((1−α1)|κ_s|)
    w, k = 3e-8, -0.7
    assert float(pinch_chatter_bound(200.0, 0.9, 0.7, k, 0.0, w)) == pytest.approx(
        2 * 2 * w / ((1 - 0.9) * -k), rel=1e-14)
    assert float(pinch_chatter_bound(10.0, 0.9, 0.7, -0.5, 0.0, 0.0)) == 0.0  # nothing leaves
    assert float(pinch_chatter_bound(10.0, 0.9, 0.7, 0.0, 1e-9, 1e-9)) == math.inf  # no stack
    assert float(pinch_chatter_bound(10.0, 0.9, 0.7, 0.2, 1e-9, 1e-9)) == math.inf
    assert float(pinch_chatter_bound(10.0, 1.0, 0.7, -0.5, 1e-9, 1e-9)) == math.inf  # elastic


@pytest.mark.slow
def test_seed_orbit_mu50_no_longer_stalls():
    """The defect: at μ = 50 the seed's orbit fell into a zero-time PINCH loop (tip at
    rest on the ball, ~1e-13 s per step) and ran to max_steps. Now the chatter closes
    into a plastic landing and the orbit reaches t_end in a few hundred steps. Checked on
    the seed's orbit (whose own legs depend on rounding: it need not reach a pinch) and on
    orbits from the tip at rest on the ball (the defect's state), which pinch and land."""
    model = vj.FreeMassDrill(mass_ratio=50.0)
    releases = np.asarray(vj.drill_analysis.release_states(model, np.array([0.5, 4.0])))
    seen = set()
    for z0, t_end in ((SEED_Z0, 3.0), (releases[0], 1.0), (releases[1], 1.0)):
        orb = simulate(model, z0, t_end=t_end, max_steps=100_000)
        st = orb.status
        assert orb.times[-1] >= t_end and len(orb) < 2000
        assert not np.any(np.isin(st, [Status.BUDGET, Status.INVALID, Status.STUCK]))
        a, b = orb.momentum_balance()
        np.testing.assert_allclose(a, b, rtol=1e-10)
        seen |= set(np.unique(st).tolist())
    assert Status.LANDED in seen and Status.PINCH in seen


def _seed_kind(n, seed):
    """States like the seed's: phase in [0, π], oscillator 0.5–4 mm up, velocities of
    ±1 cm/s, the ball not moving into the plunger."""
    rng = np.random.default_rng(seed)
    phi = rng.uniform(0.0, math.pi, n)
    x = rng.uniform(0.5e-3, 4e-3, n)
    xd, yd = rng.uniform(-0.01, 0.01, (2, n))
    return np.stack([phi, x, xd, np.minimum(yd, xd + U0 * OMEGA * np.sin(phi))], 1)


@jax.jit
def _batch_orbits(model, z, steps):
    def body(z, _):
        zn, inf = vj.impact_map(model, z)
        return zn, (zn, inf)
    return jax.lax.scan(body, z, None, length=steps.shape[0])


def _ensemble(mu, n, steps, seed=1):
    z0 = _seed_kind(n, seed)
    _, (zs, inf) = _batch_orbits(vj.FreeMassDrill(mass_ratio=mu), jnp.asarray(z0),
                                 jnp.zeros(steps))
    return z0, np.asarray(zs), jax.tree_util.tree_map(np.asarray, inf)


@pytest.mark.slow
@pytest.mark.parametrize("mu", [5.0, 10.0, 20.0, 50.0, 100.0])
def test_no_zero_time_loops_and_exact_momentum_in_ensembles(mu):
    """20 orbits of the seed's kind, 2000 impacts each: no run of 100 consecutive steps
    lasting less than 1 ns in all (before the closure 8–60 % of such orbits at μ in
    5–100 ended in one), and the momentum identity of physics.md per orbit."""
    z0, zs, inf = _ensemble(mu, 20, 2000)
    st, T = inf.status, inf.flight_time
    assert not np.any(st == Status.INVALID)
    assert np.mean(st == Status.BUDGET) < 1e-3  # a budget step returns its input: retried
    cs = np.concatenate([np.zeros((1, st.shape[1])), np.cumsum(T, axis=0)])
    assert np.all(cs[100:] - cs[:-100] >= 1e-9)
    tot = cs[-1]
    rhs = ((1 + mu) * G + mu * PRE) * tot + (zs[-1, :, 3] + mu * zs[-1, :, 2]) \
        - (z0[:, 3] + mu * z0[:, 2])
    np.testing.assert_allclose(inf.deflector_impulse.sum(axis=0), rhs, rtol=1e-10)
    if mu == 50.0:
        assert np.any(st == Status.LANDED)  # the closure's regime is reached and covered


def _closure_states(mu):
    """Pinches a factor 2–3 below and 3 above the closure threshold T_z = T_c: the tip
    leaving the resting ball (it comes back at the same speed), a squeezed ball, a
    carried ball reaching the deflector; the threshold from the reference's unit
    outcome and the bound written out in `_tz`. Returns the states, the factors, the
    kinds (0 rest, 1 squeezed, 2 carried) and whether the unit sequence separates."""
    a1, a2 = 0.9, 0.7
    rows = []  # (state, factor, kind, separates)

    def thr(phi, start):
        vf, qf, _j, _e, _n, sep = R.pinch_outcome(mu, a1, a2, start)
        tz = _tz(mu, a1, a2, phi, float(vf), float(qf))  # per unit arrival speed
        return (STICK_TIME / tz if sep else 1.0), sep

    for phi in (2.0, 3.5, 4.2):  # tip leaving the resting ball at w
        w, sep = thr(phi, (0.0, -1.0))
        rows += [(_state(phi, 0.0, f * w * VS, 0.0), f, 0, sep) for f in (1 / 3, 3.0)]
    # squeezed: (v, q) = s(−1, frac), a factor 2 below and 3 above, separating fast
    # enough not to stick (r ≥ 1.5 r_stick; below the threshold at μ = 10 most do)
    for phi, frac in ((2.2, -0.1), (3.3, 0.0), (4.0, -0.2)):
        s, sep = thr(phi, (-1.0, frac))
        rows += [(_state(phi, 1e-12 * ELL, frac * f * s * VS, -f * s * VS), f, 1, sep)
                 for f in (1 / 2, 3.0)]
    for phi in (2.6, 3.6):  # a ball carried down at s from 1e-3 s² above the deflector
        s, sep = thr(phi, (-1.0, -1.0))
        if s / 3 < 1e-6:  # float64 fixes that height only to ~eps ℓ: keep 1e-3 s² above it
            continue
        rows += [(_state(phi, 1e-3 * (f * s) ** 2 * ELL, -f * s * VS, -(f * s + 1e-8) * VS),
                  f, 2, sep) for f in (1 / 3, 3.0)]
    return tuple(np.array(x) for x in zip(*rows))


@pytest.mark.parametrize("rule", PINCH_RULES)
@pytest.mark.parametrize("mu", [10.0, 50.0, 100.0])
def test_closure_matches_reference_on_both_sides_of_the_threshold(mu, rule):
    """The map against the reference on pinches that the closure decides; below the
    threshold LANDED (the reference took the closure, event "L"), above it PINCH
    wherever the sequence separates (LANDED without the closure where it does not).
    Squeezes are sequential under both rules.

    Carried balls: at these speeds the start lies within the squeeze height, which
    the reference closes before carrying (zero time) while the map carries the last
    1e-3 s²: same status and closure decision, arrival speed and impulses to 5e-3
    (the map's arrival is faster by that fall, its energy by 2|ÿ_c|·1e-3 ≈ 0.2 %)."""
    states, f, kind, sep = _closure_states(mu)
    model = _model(mu, rule)
    flat = kind < 2
    st = np.zeros(len(states), int)
    got, bad = compare_to_reference(model, _pad(states[flat]))
    assert not bad, bad[:3]
    st[flat] = got[: flat.sum()]
    refs = [R.reference_step(tuple(z), **model.to_dict()) for z in states]
    if np.any(~flat):
        _z, inf = vj.impact_map(model, jnp.asarray(_pad(states[~flat])))
        st[~flat] = np.asarray(inf.status)[: (~flat).sum()]
        for i, ref in enumerate(np.array(refs, dtype=object)[~flat]):
            assert ref["status"] == Status(int(inf.status[i])).name, (i, ref["events"])
            for key in ("impact_speed", "deflector_impulse", "deflector_energy"):
                np.testing.assert_allclose(float(getattr(inf, key)[i]), ref[key], rtol=5e-3)
    closed = np.array(["L" in r["events"] for r in refs])
    seq = (kind == 1) | (rule == "sequential")
    below = f < 1
    assert np.all(st[below & seq] == Status.LANDED)
    assert np.all(closed[below & seq & sep]) and np.any(below & seq & sep)
    assert not np.any(closed[~below | ~sep | ~seq])
    assert np.all(st[~below & seq & sep] == Status.PINCH)
    assert np.all(st[seq & ~sep] == Status.LANDED)


def _chatter_starts(n, seed):
    """Separating pinches at 1e-4–1e-2 ℓΩ: the tip leaving the resting ball, a pair
    moving down together just above the deflector, a squeezed ball."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        phi = rng.uniform(0.5 * math.pi, 1.5 * math.pi)
        s = 10 ** rng.uniform(-4, -2)
        kind = i % 3
        if kind == 0:
            out.append(_state(phi, 0.0, s * VS, 0.0))
        elif kind == 1:
            out.append(_state(phi, s * s * ELL, -s * VS, -s * VS - 1e-9))
        else:
            out.append(_state(phi, 1e-10 * ELL, rng.uniform(-1, 1) * s * VS, -s * VS))
    return np.array(out)


@pytest.mark.parametrize("mu,a1,a2", [(0.5, 0.9, 0.7), (5.0, 0.9, 0.7), (20.0, 0.9, 0.7),
                                      (50.0, 0.9, 0.7), (1.0, 0.5, 0.5), (0.2, 0.95, 0.3),
                                      (0.3, 0.3, 0.3)])
def test_bound_holds_for_chatter_resolved_step_by_step(mu, a1, a2):
    """The cycle estimate T_z/2 (the bound without its safety factor) against the
    chatter as the map resolves it, pinch after pinch, from a separating pinch far
    above the closure threshold down to the plastic landing that ends it (its
    duration: the steps in between and the time to the landing's pinch). Only starts
    where the phase is frozen on that time scale (≤ 0.05|κ_s|), the regime in which the
    closure is used. Measured maxima: 0.34 (μ = 0.5), 0.10 (μ = 50), 0.66 for α = 0.5,
    0.92 for α = 0.3 at μ = 0.3."""
    model = vj.FreeMassDrill(mass_ratio=mu, alpha1=a1, alpha2=a2)
    z0 = _chatter_starts(36, seed=int(10 * mu))
    _, (zs, inf) = _batch_orbits(model, jnp.asarray(z0), jnp.zeros(300))
    zs, st = np.asarray(zs), np.asarray(inf.status)
    T = np.asarray(inf.flight_time) * OMEGA
    tp = np.asarray(inf.pinch_time) * OMEGA
    ratios = []
    for lane in range(z0.shape[0]):
        pin = np.nonzero(st[:, lane] == Status.PINCH)[0]
        if len(pin) == 0:
            continue
        k = pin[0]
        z = zs[k, lane]
        v, q = z[3] / VS, _tip(z) / VS
        ks = A_D * math.cos(z[0]) - EPS_D - PRE_D
        if ks >= 0:
            continue
        tz = _tz(mu, a1, a2, z[0], v, q, margin=1.0)  # the estimate itself must hold
        if tz > 0.05 * -ks:
            continue
        land = np.nonzero(st[k + 1:, lane] == Status.LANDED)[0]
        assert len(land), (lane, st[k:, lane])
        j = k + 1 + land[0]
        ratios.append((T[k + 1:j, lane].sum() + tp[j, lane]) / tz)
    assert len(ratios) >= 8
    assert max(ratios) <= 1.0, max(ratios)


@pytest.mark.slow
def test_ensemble_picture_after_the_closure():
    """200 starts of the seed's kind × 2000 impacts for μ = 5 … 200 (prints the table;
    run with -s --runslow): the fraction of orbits whose last 100 impacts include a
    plastic landing (LANDED: the hopping regime) against those still bouncing (and among
    those, relaunched by a separating pinch in that window), and the
    drilling energy rate (deflector energy per unit time and ball mass, impacts
    200–2000) with a 95 % confidence interval over the orbits. No zero-time loops,
    the momentum identity per orbit."""
    print("\n   mu  landed  bouncing (of which relaunched by a PINCH)  energy rate (W/kg, 95% CI)")
    for mu in (5.0, 10.0, 20.0, 50.0, 100.0, 200.0):
        z0, zs, inf = _ensemble(mu, 200, 2000)
        st, T, E = inf.status, inf.flight_time, inf.deflector_energy
        cs = np.concatenate([np.zeros((1, st.shape[1])), np.cumsum(T, axis=0)])
        assert np.all(cs[100:] - cs[:-100] >= 1e-9)
        assert not np.any(st == Status.INVALID)
        rhs = ((1 + mu) * G + mu * PRE) * cs[-1] + (zs[-1, :, 3] + mu * zs[-1, :, 2]) \
            - (z0[:, 3] + mu * z0[:, 2])
        np.testing.assert_allclose(inf.deflector_impulse.sum(axis=0), rhs, rtol=1e-10)
        landed = np.any(st[-100:] == Status.LANDED, axis=0)
        relaunch = ~landed & np.any(st[-100:] == Status.PINCH, axis=0)
        rate = E[200:].sum(axis=0) / T[200:].sum(axis=0)
        half = 1.96 * rate.std(ddof=1) / math.sqrt(len(rate))
        print(f"{mu:5g}  {landed.mean():6.3f}  {1 - landed.mean():8.3f} ({relaunch.mean():.3f})"
              f"  {rate.mean():9.4g} ± {half:.2g}")


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_pinch_decision_does_not_depend_on_underflow(dtype):
    # A plastic (non-separating) sequence decays geometrically; in float32 the velocities
    # used to underflow after ~1800 sub-impacts and the pinch then looked separated
    # (mu = 200, ball at rest, plunger arriving: float32 said "separated"). The decision
    # is scale invariant, so it must equal the mpmath reference's in both precisions,
    # whatever the magnitude of the arrival speed.
    import jax

    from vibrojax.models.free_mass import pinch_outcome

    po = jax.jit(pinch_outcome)
    for mu in (2.0, 20.0, 200.0, 1000.0):
        for start in ((0.0, -1.0), (-1.0, -0.5), (-1.0, -1.0), (-0.3, -1.0)):
            ref = R.pinch_outcome(mu, 0.9, 0.7, start)
            for speed in (1.0, 1e-20, 1e20):
                v0, q0 = (dtype(speed * s) for s in start)
                r = po(mu, 0.9, 0.7, v0, q0)
                assert bool(r[5]) == bool(ref[5]), (mu, start, speed, dtype)
                if not ref[5]:  # plastic: everything ends at rest, momentum goes in
                    assert float(r[0]) == 0.0 and float(r[1]) == 0.0
                    tol = 1e-5 if dtype == np.float32 else 1e-11
                    assert float(r[2]) == pytest.approx(speed * float(ref[2]), rel=tol)
