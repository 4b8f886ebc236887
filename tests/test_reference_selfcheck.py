"""Self-checks of the independent mpmath reference (tests/reference.py).

These tests check the reference against physics (momentum balance, impact laws,
non-penetration, brute-force event placement, pinch counts of physics.md), not
against the fast package.
"""

import math
import os
import sys

import numpy as np
import pytest
from mpmath import mp, mpf

sys.path.insert(0, os.path.dirname(__file__))
import reference as R
from helpers import SEED_Z0

P = {"u0": 10e-6, "frequency": 20e3, "mass_ratio": 200.0, "alpha1": 0.9, "alpha2": 0.7,
     "preload": 10.0, "gravity": 9.81}
N_ORBIT = 2000          # covers the chaotic transient (~1430 steps) and ~570 hops


def _scales(**kw):
    q = dict(P)
    q.update(kw)
    Om = 2 * math.pi * q["frequency"]
    ell = q["u0"] + (q["gravity"] + abs(q["preload"])) / Om ** 2
    return q, Om, ell, ell * Om


def mk(phi, U, p, r, **kw):
    """SI state from the dimensionless plunger height U, plunger velocity p and
    relative velocity r = p - Vy."""
    q, _Om, ell, vs = _scales(**kw)
    A = q["u0"] / ell
    X = U + A * math.cos(phi)
    Vx = p - A * math.sin(phi)
    Vy = p - r
    return (phi, X * ell, Vx * vs, Vy * vs)


def identity_error(z0, res, **kw):
    """Relative defect of the momentum identity of physics.md over one step."""
    q, _, _, _ = _scales(**kw)
    mu, g, a = q["mass_ratio"], q["gravity"], q["preload"]
    T = res["flight_time"]
    z1 = res["z"]
    rhs = (1 + mu) * g * T + mu * a * T + (z1[3] + mu * z1[2]) - (z0[3] + mu * z0[2])
    scale = (abs(res["deflector_impulse"]) + (1 + mu) * g * T + mu * abs(a) * T
             + abs(z1[3]) + mu * abs(z1[2]) + abs(z0[3]) + mu * abs(z0[2]) + 1e-300)
    return abs(res["deflector_impulse"] - rhs) / scale


@pytest.fixture(scope="module")
def seed_orbit():
    orb = R.reference_orbit(SEED_Z0, N_ORBIT, **P)
    zs = [SEED_Z0] + [o["z"] for o in orb]
    return zs, orb


def _check_result_sane(res):
    assert res["status"] in R.STATUS_NAMES
    vals = list(res["z"]) + [res["flight_time"], res["deflector_impulse"],
                             res["deflector_energy"], res["impact_speed"]]
    assert all(math.isfinite(v) for v in vals), res
    assert 0.0 <= res["z"][0] <= 2 * math.pi
    assert res["flight_time"] >= 0
    assert res["deflector_energy"] >= 0
    assert res["deflector_hits"] >= 0


# --------------------------------------------------------------------------------------
# pinch
# --------------------------------------------------------------------------------------
def _explicit_pinch(mu, a1, a2, cap=200000):
    """The sequential pinch from (v, q) = (0, -1) (ball at rest, plunger arriving at unit
    speed) by the two impact laws applied in turn, written out here (physics.md, "The
    pinch"); mpmath at the caller's precision. Per unit ball mass, with v, q the ball's and
    the plunger's velocities: a plunger-ball sub-impact conserves v + mu q and reverses the
    relative velocity r = q - v by -a1, losing mu/(1 + mu) (1 - a1^2) r^2/2; a deflector one
    sends v to -a2 v and delivers (1 - a2^2) v^2/2 to the deflector. Returns (v, q, energy
    delivered Ed, plunger-ball loss Ep, sub-impacts n)."""
    mu, a1, a2 = mpf(mu), mpf(a1), mpf(a2)  # the float values, as the reference takes them
    v, q = mpf(0), mpf(-1)
    Ed = Ep = mpf(0)
    n = 0
    for _ in range(cap):
        if q - v < 0:
            r = q - v
            Ep += mu / (1 + mu) * (1 - a1 ** 2) * r * r / 2
            Pm = v + mu * q
            v = (Pm + mu * a1 * r) / (1 + mu)
            q = v - a1 * r
        elif v < 0:
            Ed += (1 - a2 ** 2) * v * v / 2
            v = -a2 * v
        else:
            break
        n += 1
        if abs(v) < 1e-36 and abs(q) < 1e-36:
            break
    return v, q, Ed, Ep, n


@pytest.mark.parametrize("mu,n_expected", [(10.0, 10), (50.0, 38)])
def test_pinch_counts_separating(mu, n_expected):
    v, q, J, E, n, sep = R.pinch_outcome(mu, 0.9, 0.7)
    assert sep
    # both kinds of sub-impact are counted: 5 resp. 19 (plunger-ball, ball-deflector) pairs
    assert n == n_expected
    assert v >= 0 and q - v >= 0
    # momentum: impulse = final momentum - initial momentum (v0 + mu q0 = -mu)
    with mp.workdps(40):
        assert abs(J - ((v + mu * q) - (0 - mu))) < mpf("1e-30") * mu
        # the same sequence written out: same count, end state and delivered energy, and
        # energy balance: delivered + lost at the plunger + kinetic energy left = mu/2
        ve, qe, Ed, Ep, ne = _explicit_pinch(mu, 0.9, 0.7)
        assert ne == n_expected
        assert abs(ve - v) < mpf("1e-30") and abs(qe - q) < mpf("1e-30")
        assert abs(E - Ed) < mpf("1e-28") * mu
        assert abs(Ed + Ep + (v * v + mu * q * q) / 2 - mu / 2) < mpf("1e-28") * mu
        assert 0 < E < mu / 2


def test_pinch_mu200_never_separates_and_tail_checks():
    v, q, J, E, _n, sep = R.pinch_outcome(200.0, 0.9, 0.7)
    assert not sep
    assert v == 0 and q == 0
    assert J == 200                       # momentum argument: -(v0 + mu q0)
    rec = R.pinch_details(200.0, 0.9, 0.7)
    # independent: the explicitly summed impulse reaches the same total
    with mp.workdps(40):
        assert abs(rec["J_explicit"] - 200) < mpf("1e-30")
    # energy: what the deflector receives is the kinetic energy minus the plunger losses
    assert 0 < E < 100


def test_pinch_energy_balance_explicit():
    """Energy delivered to the deflector + energy lost in plunger-ball sub-impacts equals
    the initial kinetic energy 1/2 mu q0^2 (non-separating case)."""
    with mp.workdps(40):
        mu = mpf(200)
        _v, _q, Ed, Ep, _n = _explicit_pinch(200.0, 0.9, 0.7)
        E_ref = R.pinch_outcome(200.0, 0.9, 0.7)[3]
        assert abs(Ed - E_ref) < mpf("1e-28")
        assert abs(Ed + Ep - mu / 2) < mpf("1e-28")


@pytest.mark.parametrize("mu", [200.0, 1000.0])
def test_pinch_eigen_tail_matches_explicit(mu):
    with mp.workdps(40):
        for start in [(0, -1), (-1, -1), (0.3, -1)]:
            full = R._pinch(mpf(mu), mpf(0.9), mpf(0.7), mpf(start[0]), mpf(start[1]))
            eig = R._pinch(mpf(mu), mpf(0.9), mpf(0.7), mpf(start[0]), mpf(start[1]),
                           explicit_cap=400)
            assert full["tail"] == "none" and eig["tail"] == "eigen"
            assert full["sep"] == eig["sep"] is False
            assert abs(full["E"] - eig["E"]) < mpf("1e-30") * mu
            assert abs(eig["J_explicit"] - eig["J"]) < mpf("1e-30") * mu


@pytest.mark.parametrize("mu", [1e4, 1e6])
def test_pinch_large_mu_eigen(mu):
    _v, _q, J, E, _n, sep = R.pinch_outcome(mu, 0.9, 0.7)
    assert not sep and J == mu
    rec = R.pinch_details(mu, 0.9, 0.7)
    assert rec["tail"] == "eigen"
    with mp.workdps(40):
        assert abs(rec["J_explicit"] - mu) < mpf("1e-28") * mu
    assert 0 < E < mu / 2


# --------------------------------------------------------------------------------------
# the seed orbit
# --------------------------------------------------------------------------------------
def test_seed_orbit_valid_and_finite(seed_orbit):
    _zs, orb = seed_orbit
    assert len(orb) == N_ORBIT
    for res in orb:
        _check_result_sane(res)
        assert res["status"] not in ("INVALID", "BUDGET")
    statuses = {o["status"] for o in orb}
    assert "OK" in statuses
    # physics.md: the transient ends in the hopping regime (plastic landings)
    assert orb[-1]["status"] == "LANDED"


def test_seed_orbit_momentum_identity(seed_orbit):
    zs, orb = seed_orbit
    errs = [identity_error(zs[i], orb[i]) for i in range(len(orb))]
    assert max(errs) < 1e-12, (max(errs), int(np.argmax(errs)))


def test_seed_orbit_restitution_law(seed_orbit):
    _zs, orb = seed_orbit
    mu, a1 = P["mass_ratio"], P["alpha1"]
    u0, Om = P["u0"], 2 * math.pi * P["frequency"]
    n = 0
    for res in orb:
        if not res["events"].endswith("P"):
            continue
        n += 1
        phi, _x, xd, yd = res["z"]
        xd_m, yd_m = res["pre_impact"]
        pdot = u0 * Om * math.sin(phi)          # plunger velocity = xdot - d(ubar)/dt
        r_minus = (xd_m + pdot) - yd_m
        r_plus = (xd + pdot) - yd
        scale = abs(yd_m) + mu * abs(xd_m) + 1.0
        assert abs((yd + mu * xd) - (yd_m + mu * xd_m)) < 1e-13 * scale
        assert abs(r_plus + a1 * min(r_minus, 0.0)) < 1e-12 * (abs(r_minus) + 1e-3)
        assert r_minus <= 1e-9 * Om * u0
        assert abs(r_minus - res["r_minus"]) < 1e-12
    assert n > 1000


def test_seed_orbit_event_placement_bruteforce(seed_orbit):
    """Dense float64 sampling of the SI trajectories (no reference internals): the ball
    stays between deflector and plunger on every leg of the form P or D...P, and the
    gap closes at the reported impact time."""
    zs, orb = seed_orbit
    q, Om, ell, _vs = _scales()
    g, a, u0, a2 = q["gravity"], q["preload"], q["u0"], q["alpha2"]
    tol = 1e-8 * ell
    checked = 0
    for i, res in enumerate(orb[:1430]):
        ev = res["events"]
        if not ev.endswith("P") or set(ev[:-1]) - {"D"}:
            continue
        phi0, x0, xd0, yd0 = zs[i]
        T = res["flight_time"]
        n = max(200, int(T * Om / 0.01))
        t = np.linspace(0.0, T, n)
        x = x0 + xd0 * t - (g + a) * t * t / 2
        uu = x - u0 * np.cos(phi0 + Om * t)
        # ball: piecewise parabolas with the bounces at y = 0
        y = np.empty_like(t)
        yb, vb, tb = x0 - u0 * math.cos(phi0), yd0, 0.0
        left = np.ones_like(t, dtype=bool)
        for _ in range(ev.count("D")):
            D = math.sqrt(vb * vb + 2 * g * yb)
            tw = tb + ((vb + D) / g if vb >= 0 else 2 * yb / (D - vb))
            sel = left & (t <= tw)
            tt = t[sel] - tb
            y[sel] = yb + vb * tt - g * tt * tt / 2
            left &= ~sel
            yb, vb, tb = 0.0, a2 * D, tw
        tt = t[left] - tb
        y[left] = yb + vb * tt - g * tt * tt / 2
        assert np.all(y >= -tol), (i, ev)
        assert np.all(uu - y >= -tol), (i, ev, float(np.min(uu - y)))
        assert abs(uu[-1] - y[-1]) < tol
        checked += 1
    assert checked > 1000


def test_seed_orbit_nonpenetration_pieces(seed_orbit):
    _zs, orb = seed_orbit
    tol = mpf("1e-20")
    for res in orb[::3]:
        for kind, s, y, u in R.sample_step(res, n=9):
            assert y >= -tol, (kind, s, y)
            assert u - y >= -tol, (kind, s, y, u)


@pytest.mark.slow
def test_long_seed_orbit_no_invalid():
    orb = R.reference_orbit(SEED_Z0, 4000, **P)
    zs = [SEED_Z0] + [o["z"] for o in orb]
    assert len(orb) == 4000
    for i, res in enumerate(orb):
        _check_result_sane(res)
        assert res["status"] not in ("INVALID", "BUDGET")
        assert identity_error(zs[i], res) < 1e-12


# --------------------------------------------------------------------------------------
# scenarios
# --------------------------------------------------------------------------------------
def _step_and_check(z, **kw):
    q = dict(P)
    q.update(kw)
    res = R.reference_step(z, **q)
    _check_result_sane(res)
    if res["status"] not in ("INVALID", "BUDGET"):
        assert identity_error(z, res, **kw) < 1e-12
        for kind, s, y, u in R.sample_step(res, n=9):
            assert y >= -mpf("1e-20") and u - y >= -mpf("1e-20")
    return res


def test_carry_release_and_next_leg():
    z = mk(math.pi, 1.0, 0.0, 1e-8)          # kappa < 0, r <= r_stick
    res = _step_and_check(z)
    assert res["status"] == "CARRIED" and res["events"] == "CR"
    q, Om, ell, _vs = _scales()
    A, a = q["u0"] / ell, q["preload"] / (ell * Om ** 2)
    phi_rel = 2 * math.pi - math.acos(a / A)
    assert abs(res["z"][0] - phi_rel) < 1e-12
    # released with zero relative velocity; the next leg is a proper flight
    nxt = _step_and_check(res["z"])
    assert nxt["status"] in ("OK", "GRAZING", "STICKING")
    assert nxt["mp_flight"] > mpf("1e-6")


def test_carry_to_deflector_pinch():
    res = _step_and_check(mk(math.pi, 0.3, -0.5, 1e-8))
    assert res["events"].startswith("CK")
    assert res["status"] == "LANDED"


def test_sticking_status_after_plastic_impact():
    res = _step_and_check(mk(math.pi, 1.0, 0.0, 1e-3), alpha1=0.0)
    assert res["status"] == "STICKING"
    nxt = _step_and_check(res["z"], alpha1=0.0)
    assert nxt["events"].startswith("C")


def test_rattle_zeno_rest_landing_then_hop():
    res = _step_and_check(mk(0.0, 50.0, 0.5, 0.5))
    assert res["events"] == "DZKSR" and res["status"] == "LANDED"
    assert res["deflector_hits"] == 1
    nxt = _step_and_check(res["z"])
    assert nxt["status"] == "LANDED" and nxt["events"] == "KSR"
    assert nxt["flight_time"] > 1e-3                    # the oscillator hops


def test_zeno_closure_bounce_independence(monkeypatch):
    z = mk(0.0, 50.0, 0.5, 0.5)
    base = R.reference_step(z, **P)
    for skip in (1, 3, 6):
        monkeypatch.setattr(R, "ZENO_SKIP", skip)
        res = R.reference_step(z, **P)
        assert res["deflector_hits"] == base["deflector_hits"] + skip
        assert res["status"] == base["status"]
        for a_, b_ in zip(res["z"], base["z"]):
            assert abs(a_ - b_) <= 1e-12 * (1 + abs(b_))
        assert abs(res["deflector_impulse"] - base["deflector_impulse"]) < 1e-11
        assert abs(res["deflector_energy"] - base["deflector_energy"]) < 1e-11
        assert abs(res["mp_flight"] - base["mp_flight"]) < mpf("1e-25")


def test_small_mu_pinch_separates():
    res = _step_and_check(mk(0.0, 50.0, 0.5, 0.5), mass_ratio=10.0)
    assert res["status"] == "PINCH" and res["events"].endswith("K")
    nxt = _step_and_check(res["z"], mass_ratio=10.0)
    assert nxt["status"] in ("OK", "GRAZING", "STICKING", "PINCH")


def test_stuck_absorbing():
    kw = {"preload": 2e5}             # eps + a >= A: the stack never releases
    z = mk(0.0, 3.0, 0.0, 0.5, **kw)
    for _ in range(400):
        res = _step_and_check(z, **kw)
        if res["status"] == "STUCK":
            break
        z = res["z"]
    assert res["status"] == "STUCK"
    again = _step_and_check(res["z"], **kw)
    assert again["status"] == "STUCK" and again["flight_time"] == 0
    assert again["z"] == res["z"] and again["deflector_impulse"] == 0


def test_u0_zero_and_restitution_extremes():
    for kw in ({"u0": 0.0}, {"alpha2": 1.0}, {"alpha2": 0.0}, {"alpha1": 1.0},
               {"alpha1": 0.0}, {"preload": -5.0}, {"preload": 0.0}):
        z = SEED_Z0 if "u0" in kw else mk(0.3, 5.0, 0.5, 0.7, **kw)
        for _ in range(5):
            res = _step_and_check(z, **kw)
            if res["status"] in ("BUDGET", "INVALID", "STUCK"):
                break
            z = res["z"]


def test_invalid_inputs():
    for z in [(0.0, float("nan"), 0.0, 0.0), (float("inf"), 1e-3, 0.0, 0.0),
              mk(0.0, -1e-3, 0.0, 0.0),            # below the deflector
              mk(0.0, 1.0, 0.0, -1e-3)]:           # moving into the plunger
        res = R.reference_step(z, **P)
        assert res["status"] == "INVALID"
        assert res["flight_time"] == 0.0
        assert res["z"] == tuple(z) or any(math.isnan(v) for v in z)
    # at the deflector moving into it: squeezed, an instantaneous pinch
    res = R.reference_step(mk(0.0, 0.0, 0.0, 1e-3), **P)
    assert res["status"] in ("PINCH", "LANDED") and res["events"].startswith("K")


def test_float_roundtrip_of_release_states():
    """LANDED and CARRIED outputs, re-read as float64, must not give spurious
    zero-length legs (the TAU rule)."""
    landed = R.reference_step(mk(0.0, 50.0, 0.5, 0.5), **P)
    assert landed["status"] == "LANDED"
    # perturb by a few ulps: the plunger still leaves the resting ball
    phi, x, xd, yd = landed["z"]
    for dphi in (-2, 0, 2):
        for dx in (-2, 0, 2):
            z = (phi + dphi * 4.4e-16, x * (1 + dx * 1.1e-16), xd, yd)
            res = _step_and_check(z)
            assert res["status"] == "LANDED" and res["flight_time"] > 1e-5
    carried = R.reference_step(mk(math.pi, 1.0, 0.0, 1e-8), **P)
    phi, x, xd, yd = carried["z"]
    for k in (-3, 0, 3):
        res = _step_and_check((phi + k * 4.4e-16, x, xd, yd))
        assert res["mp_flight"] > mpf("1e-6")


def test_grazing_threshold_bisection():
    """Chatter at kappa < 0: as the rebound speed r grows, the next contact changes from
    an early re-impact to a long flight.  At the float64 threshold the early contact is
    a near-tangency: tiny impact speed, restitution law still exact, and the other side
    is a proper long leg."""
    def run(r):
        return _step_and_check(mk(4.0, 2.0, 0.0, r))

    lo, hi = 0.1, 0.3
    assert run(lo)["events"] == "P" and run(hi)["flight_time"] > 1e-3
    for _ in range(80):
        mid = (lo + hi) / 2
        if mid in (lo, hi):
            break
        if run(mid)["flight_time"] < 1e-4:
            lo = mid
        else:
            hi = mid
    near, far = run(lo), run(hi)
    assert near["events"] == "P" and near["status"] in ("OK", "GRAZING")
    assert near["impact_speed"] < 1e-6              # m/s: a near-tangent arrival
    assert far["flight_time"] > 1e-3
    assert abs(near["r_plus"] + P["alpha1"] * near["r_minus"]) < 1e-15


def test_float32_eps_tolerances_smoke():
    eps32 = float(np.finfo(np.float32).eps)
    z = SEED_Z0
    for _ in range(50):
        res = R.reference_step(z, eps=eps32, **P)
        _check_result_sane(res)
        assert res["status"] not in ("INVALID", "BUDGET")
        z = res["z"]


# --------------------------------------------------------------------------------------
# the first-zero finder against brute force
# --------------------------------------------------------------------------------------
def _brute_first_zero(b0, b1, b2, k, psi, T, n):
    t = np.linspace(0.0, T, n)
    f = b0 + b1 * t + b2 * t * t - k * np.cos(psi + t)
    neg = np.nonzero(f <= 0)[0]
    return (t[neg[0]] if len(neg) else None), t, f


def test_first_root_random_against_sampling():
    rng = np.random.default_rng(1)
    n_found = 0
    with mp.workdps(40):
        for _ in range(300):
            k = float(rng.choice([0.0, 1.0, rng.uniform(0.01, 2.0)]))
            b2 = float(rng.uniform(-0.05, 0.05))
            b1 = float(rng.uniform(-1, 1))
            psi = float(rng.uniform(0, 2 * math.pi))
            b0 = float(k * math.cos(psi) + rng.uniform(0.0, 3.0))
            T = float(rng.uniform(0.5, 60.0))
            f = R._QC(mpf(b0), mpf(b1), mpf(b2), mpf(k), mpf(psi))
            if f.f(0) <= 0:
                continue
            got = R._first_root(f, mpf(T))
            t_b, t, fs = _brute_first_zero(b0, b1, b2, k, psi, T, 200001)
            if got is None:
                # no zero: the sampled function stays positive (up to sampling)
                assert t_b is None or np.min(fs) > -1e-6
                continue
            n_found += 1
            tr, kind = got
            assert abs(f.f(tr)) < mpf("1e-25") or kind == "touch"
            # no sampled negative value before the root
            before = t < float(tr) - 1e-3
            assert np.all(fs[before] > -1e-9)
            if t_b is not None:
                assert float(tr) <= t_b + 1e-3
    assert n_found > 50


def test_first_root_touch_and_trivial_zero():
    with mp.workdps(40):
        # an exact tangency at t = 3: f = 1 - cos(t - 3)  (b2 = 0, k = 1, psi = -3)
        f = R._QC(mpf(1), mpf(0), mpf(0), mpf(1), mpf(-3))
        t, kind = R._first_root(f, mpf(10))
        assert kind == "touch" and abs(t - 3) < mpf("1e-15")
        # trivial zero at 0 with r > 0 is skipped; the next zero is found
        g = R._QC(mpf(1), mpf("0.1"), mpf("-0.01"), mpf(1), mpf(0))    # g(0) = 0
        t, kind = R._first_root(g, mpf(100), start_zero=True)
        assert kind == "cross" and t > 1 and abs(g.f(t)) < mpf("1e-30")
        # r = 0, f'' = 0, f''' > 0: separating; with f''' < 0: immediate
        h = R._QC(mpf(0), mpf(0), mpf(0), mpf(1), 3 * mp.pi / 2)      # f = -cos(3pi/2 + t) = -sin t
        assert R._first_root(h, mpf(1), start_zero=True) == (0, "immediate")
        h2 = R._QC(mpf(0), mpf(0), mpf(0), mpf(1), mp.pi / 2)         # f = sin t
        t, kind = R._first_root(h2, mpf(10), start_zero=True)
        assert kind == "cross" and abs(t - mp.pi) < mpf("1e-30")
        # a rounding-level dip below zero right after the start is part of the trivial zero
        d = R._QC(mpf(1), mpf(0), mpf("-0.5") - mpf("1e-17") / 2, mpf(1), mp.pi * 0 + mpf(0))
        # d = 1 - cos t - (1/2 + 5e-18) t^2: d'' (0) = -1e-17, d'''(0) = 0, d''''(0) = -1 < 0
        assert R._first_root(d, mpf(1), start_zero=True) == (0, "immediate")


# --------------------------------------------------------------------------------------
# random states
# --------------------------------------------------------------------------------------
def test_random_states_identity_and_nonpenetration():
    rng = np.random.default_rng(7)
    statuses = set()
    for i in range(120):
        phi = float(rng.uniform(0, 2 * math.pi))
        U = float(rng.choice([rng.uniform(0, 3), rng.uniform(0, 300), 0.0]))
        p = float(rng.uniform(-3, 3))
        r = float(rng.choice([rng.uniform(0, 3), rng.uniform(0, 1e-7), 0.0]))
        if U == 0.0 and p - r < 0:
            r = p if p > 0 else 0.0
            if p < 0:
                continue
        z = mk(phi, U, p, r)
        res = _step_and_check(z)
        statuses.add(res["status"])
        assert res["status"] != "INVALID", z
    assert {"OK", "LANDED"} <= statuses
