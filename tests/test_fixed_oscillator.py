"""The one-degree-of-freedom impact oscillator (vibrojax.models.fixed_oscillator).

References used here, all independent of the code under test:

* a slow scalar reference step (:func:`ref_step`): numpy on a fine scan of the gap with
  scipy's brentq for the roots, deflector bounces one by one, the rest closed only where
  the ball cannot reach the tip's lowest point any more (d − u0 ≥ h_w);
* the period-k motions with one impact on each side, from their defining equations
  (:func:`periodic_motions`) and their Jacobian by the chain rule (:func:`period_jacobian`);
* the free-mass drill (vibrojax.FreeMassDrill) in the limit μ → ∞, preload → −g;
* the symplectic structure of the flow: det DF = α1² α2^(2n) r⁺(z)/r⁺(F(z)).
"""

import math

import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import brentq

import vibrojax as vj
from vibrojax import Status
from vibrojax.models import fixed_oscillator as fo
from vibrojax.models.fixed_oscillator import FixedOscillator
from vibrojax.models.fixed_oscillator import impact_map as _impact_map

OMEGA = 2 * math.pi * 20e3
PAD = 4096  # every call is padded to a multiple of this: one compilation per dtype


def impact_map(m, z):
    """`fixed_oscillator.impact_map` on z (n, 2), padded to a multiple of PAD lanes (with a
    copy of the first state) so that the tests share one compiled kernel."""
    z = np.asarray(z)
    n = len(z)
    zp = np.concatenate([z, np.repeat(z[:1], -n % PAD, axis=0)])
    zn, info = _impact_map(m, zp)
    return zn[:n], type(info)(*(x[:n] for x in info))


def _units(m):
    """(W, a, D, α1, α2): velocity unit u0Ω, gravity g/(u0Ω²), stand-off d/u0 (reference
    units: lengths u0, time 1/Ω, unlike the map's ℓ = u0 + g/Ω²)."""
    om = 2 * math.pi * m.frequency
    w = m.u0 * om
    return w, m.gravity / (m.u0 * om * om), m.standoff / m.u0, m.alpha1, m.alpha2


def _first_root(G, dG, lo, hi, dtau=0.01, window=64.0):
    """First t in (lo, hi] with G(t) = 0 (G(lo) > 0): scan on a grid of step dtau, window by
    window; a cell holds a root if G ≤ 0 at its right end, or if it holds a local minimum
    (sign change of G') with G ≤ 0 there. None if there is none."""
    while lo < hi:
        top = min(hi, lo + window)
        n = max(2, math.ceil((top - lo) / dtau) + 1)
        t = np.linspace(lo, top, n)
        g, dg = G(t), dG(t)
        for i in np.flatnonzero((g[1:] <= 0) | ((dg[:-1] < 0) & (dg[1:] > 0))):
            a, b = t[i], t[i + 1]
            if g[i + 1] <= 0:
                return brentq(G, a, b, xtol=1e-15, rtol=1e-15, maxiter=200)
            tm = brentq(dG, a, b, xtol=1e-15, rtol=1e-15, maxiter=200)
            if G(tm) <= 0:
                return brentq(G, a, tm, xtol=1e-15, rtol=1e-15, maxiter=200)
        lo = top
    return None


def ref_step(m, phi0, v0):
    """One map step by the slow reference. Returns a dict with phase, ydot (m/s), flight
    time (s; inf at rest), hits, impulse (m/s), energy (J/kg), rest time (s), stuck."""
    W, a, D, a1, a2 = _units(m)
    om = 2 * math.pi * m.frequency
    V0 = v0 / W
    y, v, t0 = D - math.cos(phi0), V0, 0.0
    imp, eng, first = 0.0, 0.0, True
    for hits in range(10_000):  # hits: deflector impacts before this flight segment
        vin = math.sqrt(v * v + 2 * a * y)
        T = (v + vin) / a

        def G(t, y=y, v=v, t0=t0):
            s = np.asarray(t) - t0
            return D - np.cos(phi0 + np.asarray(t)) - (y + v * s - 0.5 * a * s * s)

        def dG(t, v=v, t0=t0):
            return np.sin(phi0 + np.asarray(t)) - (v - a * (np.asarray(t) - t0))

        root = _first_root(G, dG, t0 + (1e-3 if first else 0.0), t0 + T)
        if root is not None:
            vb = v - a * (root - t0)
            p = math.sin(phi0 + root)
            return {"phase": (phi0 + root) % (2 * math.pi), "ydot": (p + a1 * (p - vb)) * W,
                    "flight": root / om, "hits": hits, "impulse": imp * W,
                    "energy": eng * W * W, "speed": (vb - p) * W, "rest": math.inf,
                    "stuck": False}
        imp += (1 + a2) * vin
        eng += 0.5 * (1 - a2 * a2) * vin * vin
        w = a2 * vin
        y, v, t0, first = 0.0, w, t0 + T, False
        if D - 1.0 >= w * w / (2 * a):  # the ball can no longer reach the tip's lowest point
            t_rest = 2 * w / (a * (1 - a2))
            return {"phase": math.nan, "ydot": math.nan, "flight": math.inf, "hits": hits + 1,
                    "impulse": (imp + (1 + a2) * w / (1 - a2)) * W,
                    "energy": (eng + 0.5 * w * w) * W * W, "speed": 0.0,
                    "rest": (t0 + t_rest) / om, "stuck": True}
    raise RuntimeError("reference: too many bounces")


def _dphase(a, b):
    return np.abs((np.asarray(a) - np.asarray(b) + np.pi) % (2 * np.pi) - np.pi)


def random_states(m, n, seed, rmin=0.05, rmax=6.0):
    """Post-contact states (n, 2): phase uniform, the ball rmin..rmax u0Ω slower than the tip."""
    rng = np.random.default_rng(seed)
    w = m.u0 * 2 * math.pi * m.frequency
    ph = rng.uniform(0, 2 * np.pi, n)
    return np.stack([ph, w * np.sin(ph) - w * rng.uniform(rmin, rmax, n)], -1)


def resting_states(m, n, seed):
    """States (n, 2) near the tip's lowest point leaving slowly downwards: many of them
    come to rest on the deflector (STUCK), the others are caught by the tip."""
    rng = np.random.default_rng(seed)
    w = m.u0 * 2 * math.pi * m.frequency
    ph = rng.uniform(-0.3, 0.3, n) % (2 * np.pi)
    return np.stack([ph, np.minimum(w * np.sin(ph), 0.0) - w * rng.uniform(0, 0.03, n)], -1)


MODELS = [FixedOscillator(), FixedOscillator(standoff=25e-6, alpha1=0.6, alpha2=0.85)]


# ------------------------------------------------------------------------- 1. periodic motions
def periodic_motions(m, k):
    """The period-k motions with one plunger and one deflector impact (reference units).

    Derivation. Let the ball leave the tip at phase φ with velocity V⁺ = −u from the height
    Y = D − cos φ (lengths in u0, time in 1/Ω, a = g/(u0Ω²)), fall for t_d to the deflector
    (arrival speed v_in, so u = v_in − a t_d, Y = v_in t_d − a t_d²/2), leave it at
    w = α2 v_in and rise for t_u to the tip (arrival velocity v = w − a t_u,
    Y = w t_u − a t_u²/2) at phase φ + 2πk: t_d + t_u = T = 2πk. Equating the two
    expressions for Y gives v_in linear in t_d,

        v_in (t_d − α2 t_u) = a T (t_d − t_u) / 2,

    i.e. t_d = T (α2 v_in − aT/2) / ((1 + α2) v_in − aT); then Y, cos φ = D − Y (|D − Y| ≤ 1, two branches ±φ), and the impact law at the
    tip (velocity p = sin φ), V⁺ = (1 + α1) p − α1 v, closes the orbit:

        F(v_in) = (1 + α1) sin φ − α1 v + u = 0.

    Existence: a root of F with v > p (the ball approaches the tip), v_in > 0, and the
    ball below the tip during the whole flight (checked on a fine grid). For g → 0
    (a → 0) it is closed form: u = −(1 + α1) sin φ / (1 − α1α2), T = Y (1 + α2)/(α2 u),
    i.e. D c − c cos φ + b sin φ = 0 with c = (1 + α2)(1 − α1α2), b = 2πk α2 (1 + α1):
    motions exist iff D ≤ sqrt(1 + (b/c)²) (two of them, sin φ < 0). Stability: see
    :func:`period_jacobian`; det = α1²α2² at every such motion (symplectic flow), so
    the eigenvalues solve λ² − tr λ + α1²α2² = 0 and the motion is stable iff
    |tr| < 1 + α1²α2².

    Returns a list of (φ, V⁺, t_d) in reference units.
    """
    _, a, D, a1, a2 = _units(m)
    T = 2 * math.pi * k
    out = []
    for sign in (1.0, -1.0):
        def parts(vin, sign=sign):
            # the condition on Y solved for t_d (linear; well conditioned for v_in >> aT)
            vin = np.asarray(vin, dtype=float)
            td = T * (a2 * vin - 0.5 * a * T) / ((1 + a2) * vin - a * T)
            tu = T - td
            c = D - (vin * td - 0.5 * a * td * td)
            ok = (np.abs(c) <= 1) & (td > 0) & (td < T)
            phi = sign * np.arccos(np.clip(c, -1, 1))
            return phi, a2 * vin - a * tu, vin - a * td, td, ok

        def F(vin):
            phi, v, u, _, ok = parts(vin)
            return np.where(ok, (1 + a1) * np.sin(phi) - a1 * v + u, np.nan)

        grid = np.linspace(a * T + 1e-9, 20.0, 200001)
        vals = F(grid)
        for i in np.flatnonzero(np.isfinite(vals[:-1]) & np.isfinite(vals[1:])
                                & (vals[:-1] * vals[1:] < 0)):
            vin = brentq(lambda x: float(F(x)), grid[i], grid[i + 1], xtol=1e-15, rtol=1e-15)
            phi, v, u, td, _ = (float(x) for x in parts(vin))
            if v <= math.sin(phi):
                continue
            # the ball stays below the tip during the flight (no earlier contact)
            s = np.linspace(0, T, 40001)[1:-1]
            Y = D - math.cos(phi)
            yb = np.where(s < td, Y - u * s - 0.5 * a * s * s,
                          a2 * vin * (s - td) - 0.5 * a * (s - td) ** 2)
            if np.all(D - np.cos(phi + s) - yb > 0):
                out.append((phi % (2 * math.pi), -u, td))
    return out


def period_jacobian(m, phi0, V0):
    """Jacobian of the one-bounce map (φ0, V0) ↦ (φ1, V1) by the chain rule (reference units).

    Y0 = D − cos φ0, v_in = (V0² + 2aY0)^½, t_d = (V0 + v_in)/a (Eq. 12, + root),
    w = α2 v_in; the rise time s solves H = w s − a s²/2 − D + cos(θ + s) = 0 with
    θ = φ0 + t_d, so ds = −(H_θ dθ + H_w dw)/H_s with H_s = v − p1 (v = w − a s,
    p1 = sin φ1), H_θ = −p1, H_w = s; φ1 = θ + s, V1 = (1 + α1) sin φ1 − α1 v.
    """
    _, a, D, a1, a2 = _units(m)
    Y0 = D - math.cos(phi0)
    vin = math.sqrt(V0 * V0 + 2 * a * Y0)
    td = (V0 + vin) / a
    w = a2 * vin
    th = phi0 + td
    s = _first_root(lambda s: D - np.cos(th + s) - (w * s - 0.5 * a * s * s),
                    lambda s: np.sin(th + s) - (w - a * s), 0.0, 2 * w / a)
    p1 = math.sin(th + s)
    v = w - a * s
    J = np.zeros((2, 2))
    for j, (dphi, dV) in enumerate(((1.0, 0.0), (0.0, 1.0))):
        dY = math.sin(phi0) * dphi
        dvin = (V0 * dV + a * dY) / vin
        dtd = (dV + dvin) / a
        dw = a2 * dvin
        dth = dphi + dtd
        ds = -(-p1 * dth + s * dw) / (v - p1)
        dphi1 = dth + ds
        dv = dw - a * ds
        J[:, j] = (dphi1, (1 + a1) * math.cos(th + s) * dphi1 - a1 * dv)
    return J


def fd_jacobian(m, z, rel=1e-6):
    """Central finite differences of the map at z (SI), in reference units (V in u0Ω)."""
    W = m.u0 * 2 * math.pi * m.frequency
    hs = np.array([rel, rel * W])
    pts = []
    for j in range(2):
        for sgn in (1, -1):
            pts.append(np.asarray(z) + sgn * hs[j] * np.eye(2)[j])
    zn, info = impact_map(m, np.array(pts))
    zn = np.asarray(zn)
    J = np.zeros((2, 2))
    for j in range(2):
        d = zn[2 * j] - zn[2 * j + 1]
        d[0] = (d[0] + np.pi) % (2 * np.pi) - np.pi
        J[:, j] = d / (2 * hs[j])
    S = np.diag([1.0, 1.0 / W])
    return S @ J @ np.linalg.inv(S), np.asarray(info.deflector_hits)


@pytest.mark.parametrize("d, k, stable", [
    pytest.param(100e-6, 1, [False, True], marks=pytest.mark.slow), (60e-6, 1, [False, False]),
    (260e-6, 2, [False, True])])
def test_periodic_motion_fixed_point_and_stability(d, k, stable):
    """Period-k motions with one impact on each side (derivation in `periodic_motions`):
    the map has them as fixed points to 1e-10 (relative), with one deflector hit and a
    flight of k periods, and the eigenvalues of its finite-difference Jacobian agree with
    the chain-rule Jacobian's (det = α1²α2² as the symplectic argument says). At d = 100 µm
    one motion is a saddle (tr > 1 + det) and one stable; at 60 µm the second has lost its
    stability through tr = −(1 + det) (a period doubling: the period-2 motion seen there);
    at 260 µm the k = 2 pair is again a saddle and a stable motion."""
    m = FixedOscillator(standoff=d)
    W = m.u0 * OMEGA
    motions = periodic_motions(m, k)
    assert len(motions) == 2, motions
    found = []
    for phi, V, _ in motions:
        z = np.array([phi, V * W])
        zn, info = impact_map(m, z[None])
        assert int(info.status[0]) == Status.OK and int(info.deflector_hits[0]) == 1
        assert abs(float(info.flight_time[0]) * OMEGA - 2 * math.pi * k) < 1e-9 * k
        assert _dphase(zn[0, 0], phi) < 1e-10 * 2 * math.pi
        assert abs(float(zn[0, 1]) - V * W) < 1e-10 * abs(V * W)
        Ja = period_jacobian(m, phi, V)
        assert np.linalg.det(Ja) == pytest.approx((m.alpha1 * m.alpha2) ** 2, rel=1e-9)
        Jn, hits = fd_jacobian(m, z)
        assert np.all(hits == 1)
        la, ln = np.sort_complex(np.linalg.eigvals(Ja)), np.sort_complex(np.linalg.eigvals(Jn))
        np.testing.assert_allclose(ln, la, rtol=1e-5, atol=1e-6 * np.abs(la).max())
        found.append(bool(abs(np.trace(Ja)) < 1 + (m.alpha1 * m.alpha2) ** 2))
        assert found[-1] == bool(np.abs(ln).max() < 1)
    assert sorted(found) == stable


def test_stable_period_one_attracts():
    """The stable period-1 motion of the default model attracts nearby states (a
    consequence of the eigenvalues: |λ| = α1α2 = 0.63 for a focus)."""
    m = FixedOscillator()
    W = m.u0 * OMEGA
    phi, V, _ = next(p for p in periodic_motions(m, 1)
                     if abs(np.trace(period_jacobian(m, p[0], p[1]))) < 1 + 0.63**2)
    z = np.array([[phi + 0.02, V * W * 1.02], [phi - 0.02, V * W * 0.98]])
    for _ in range(60):
        z, _ = impact_map(m, z)
    assert np.all(_dphase(z[:, 0], phi) < 1e-8)
    np.testing.assert_allclose(np.asarray(z[:, 1]), V * W, rtol=1e-8)


# ------------------------------------------------------------------------- 2. slow reference
@pytest.mark.parametrize("mi", [0, 1])
def test_matches_scalar_reference(mi):
    """Random post-contact states: next contact phase and ball velocity within 1e-9 of the
    brentq reference, the same deflector hits, flight time, impulse and energy; states
    that come to rest (STUCK) agree in rest time, impulse and energy."""
    m = MODELS[mi]
    z = np.concatenate([random_states(m, 120, seed=10 + mi), resting_states(m, 30, 50 + mi)])
    zn, info = impact_map(m, z)
    zn = np.asarray(zn)
    W = m.u0 * OMEGA
    n_ok = n_stuck = 0
    for i in range(len(z)):
        ref = ref_step(m, z[i, 0], z[i, 1])
        st = int(info.status[i])
        if ref["stuck"]:
            assert st == Status.STUCK
            np.testing.assert_array_equal(zn[i], z[i])
            assert float(info.flight_time[i]) == math.inf
            assert float(info.rest_time[i]) == pytest.approx(ref["rest"], rel=1e-9)
            assert float(info.deflector_impulse[i]) == pytest.approx(ref["impulse"], rel=1e-9)
            assert float(info.deflector_energy[i]) == pytest.approx(ref["energy"], rel=1e-9)
            assert int(info.deflector_hits[i]) <= ref["hits"]
            n_stuck += 1
            continue
        assert st == Status.OK, (i, st)
        assert int(info.deflector_hits[i]) == ref["hits"]
        assert _dphase(zn[i, 0], ref["phase"]) <= 1e-9 * max(1.0, ref["flight"] * OMEGA)
        assert abs(zn[i, 1] - ref["ydot"]) <= 1e-9 * W
        assert float(info.flight_time[i]) == pytest.approx(ref["flight"], rel=1e-9)
        assert float(info.deflector_impulse[i]) == pytest.approx(ref["impulse"], rel=1e-9,
                                                                 abs=1e-12)
        assert float(info.deflector_energy[i]) == pytest.approx(ref["energy"], rel=1e-9,
                                                                abs=1e-12)
        assert float(info.impact_speed[i]) == pytest.approx(ref["speed"], rel=1e-8)
        n_ok += 1
    assert n_ok >= 120 and n_stuck >= (5 if mi == 0 else 1), (n_ok, n_stuck)


@pytest.mark.slow
# ------------------------------------------------------------------------- 3. the mu -> inf limit
def test_free_mass_limit():
    """FreeMassDrill with μ = 1e12 and preload −g(1 − δ), δ = 1e-12, started with the
    oscillator centre at d at rest, gives the same next state as FixedOscillator.

    Residual motion of the free-mass oscillator: it falls at gδ ≈ 1e-11 m/s², so after a
    flight T it is ½gδT² lower (checked below; 1.6e-16 m = 1.6e-11 u0 for the longest
    flight here, 5.7 ms); the impact leaves it at (1 + α1) r/μ ≈ 1e-11 u0Ω, which acts
    only after the step; the ball's rebound differs by O(r/μ) = 1e-12 u0Ω. The drop shifts
    the contact by Δx/|r⁻| in phase (≤ 1.6e-8 rad for an approach speed r⁻ = 1e-3 u0Ω,
    below which states are left out; measured ≤ 1.3e-10 rad) and the rebound by about
    (1 + α1) u0Ω that (measured ≤ 2.4e-10 u0Ω); both scale with δ and 1/μ (×1e3 at
    μ = 1e9). Tolerances: 1e-9 rad, 1e-8 u0Ω, 1e-9 relative in flight time and impulse.
    """
    m = FixedOscillator()
    delta = 1e-12
    fm = vj.FreeMassDrill(u0=m.u0, frequency=m.frequency, mass_ratio=1e12, alpha1=m.alpha1,
                          alpha2=m.alpha2, preload=-m.gravity * (1 - delta), gravity=m.gravity)
    W = m.u0 * OMEGA
    z = np.concatenate([random_states(m, 300, seed=3),
                        # sticking and carry: r = 0 where the tip pulls away faster than g
                        np.array([[3.0, W * math.sin(3.0)], [np.pi, 0.0]])])
    zn, info = impact_map(m, z)
    z4 = np.stack([z[:, 0], np.full(len(z), m.standoff), np.zeros(len(z)), z[:, 1]], -1)
    zf, infof = vj.impact_map(fm, z4)
    zn, zf = np.asarray(zn), np.asarray(zf)
    st = np.asarray(info.status)
    carried = st == Status.CARRIED
    use = (st != Status.STUCK) & (np.asarray(info.impact_speed) > 1e-3 * W) | carried
    assert use.sum() > 250 and carried.sum() == 2
    np.testing.assert_array_equal(st[use], np.asarray(infof.status)[use])
    np.testing.assert_array_equal(np.asarray(info.deflector_hits)[use],
                                  np.asarray(infof.deflector_hits)[use])
    assert _dphase(zn[use, 0], zf[use, 0]).max() <= 1e-9
    assert np.abs(zn[use, 1] - zf[use, 3]).max() <= 1e-8 * W
    ft = np.asarray(info.flight_time)
    np.testing.assert_allclose(ft[use], np.asarray(infof.flight_time)[use], rtol=1e-9)
    np.testing.assert_allclose(np.asarray(info.deflector_impulse)[use],
                               np.asarray(infof.deflector_impulse)[use], rtol=1e-9, atol=1e-12)
    # the free-mass oscillator's residual drift: x − d = −½ g δ T²
    free = use & ~carried
    drop = 0.5 * m.gravity * delta * ft[free] ** 2
    np.testing.assert_allclose(m.standoff - zf[free, 1], drop, rtol=0.01, atol=1e-4 * drop.max())


# ------------------------------------------------------------------------- 4. invariants
@pytest.mark.parametrize("mi", [0, 1])
def test_jacobian_determinant(mi):
    """det DF(z) = α1² α2^(2n) r⁺(z)/r⁺(F(z)) for a step with n deflector impacts (r⁺ the
    relative velocity after a contact): the ball's flight preserves the Poincaré–Cartan
    form dẏ∧dy − dH∧dt, which on a contact surface y = u(t) reads (p − ẏ) dẏ∧dt; each
    impact law multiplies it by α² (α1 at the plunger, α2 at the deflector). Checked by
    finite differences at random states."""
    m = MODELS[mi]
    W = m.u0 * OMEGA
    z = random_states(m, 40, seed=20 + mi, rmin=0.2)
    zn, info = impact_map(m, z)
    st = np.asarray(info.status)
    checked = 0
    for i in np.flatnonzero((st == Status.OK) & (np.asarray(info.impact_speed) > 0.05 * W)):
        J, hits = fd_jacobian(m, z[i], rel=1e-7)
        n = int(info.deflector_hits[i])
        if np.any(hits != n):
            continue  # a finite-difference point crossed a change of the hit count
        r0 = W * math.sin(z[i, 0]) - z[i, 1]
        r1 = W * math.sin(float(zn[i, 0])) - float(zn[i, 1])
        expect = m.alpha1**2 * m.alpha2 ** (2 * n) * r0 / r1
        assert np.linalg.det(J) == pytest.approx(expect, rel=2e-5), (i, n)
        checked += 1
    assert checked >= 20


@pytest.mark.parametrize("mi", [0, 1])
def test_momentum_balance_per_step(mi):
    """The ball's momentum over each step: deflector impulse + plunger impulse − g T = Δẏ
    (exactly, to rounding), and the plunger only pushes down (impulse ≤ 0) at impacts;
    for a ball coming to rest, deflector impulse = g·rest_time − ẏ (it ends at rest)."""
    m = MODELS[mi]
    W = m.u0 * OMEGA
    z = random_states(m, 4000, seed=30 + mi, rmin=0.0)
    zn, info = impact_map(m, z)
    st = np.asarray(info.status)
    moving = np.isin(st, [Status.OK, Status.GRAZING, Status.STICKING, Status.CARRIED])
    res = (info.deflector_impulse + info.plunger_impulse - m.gravity * info.flight_time
           - (zn[:, 1] - z[:, 1]))
    assert moving.sum() > 3000
    assert np.abs(np.asarray(res)[moving]).max() < 1e-12 * W
    assert np.all(np.asarray(info.plunger_impulse)[st == Status.OK] <= 0)
    stuck = st == Status.STUCK
    if stuck.any():
        r = info.deflector_impulse - (m.gravity * info.rest_time - z[:, 1])
        assert np.abs(np.asarray(r)[stuck]).max() < 1e-12 * W


def test_carry_and_sticking_closed_form():
    """Carry: a ball at rest relative to the tip where u0Ω² cos φ < −g leaves at
    φ_rel = 2π − arccos(−g/(u0Ω²)) with the tip's velocity, after (φ_rel − φ)/Ω, the tip
    having pushed it down by Δp + g t. Sticking: a contact opening at r with
    r_stick < r ≤ r_stick/α1 (r_stick = ½(1 − α1)|κ|T_c) recloses after ≈ 2r/|κ| at speed
    ≈ r and sticks."""
    m = FixedOscillator()
    W = m.u0 * OMEGA
    acc = m.u0 * OMEGA**2
    ph_rel = 2 * math.pi - math.acos(-m.gravity / acc)
    ph = np.array([2.0, 3.0, 4.0])
    z = np.stack([ph, W * np.sin(ph)], -1)
    zn, info = impact_map(m, z)
    assert np.all(np.asarray(info.status) == Status.CARRIED)
    np.testing.assert_allclose(np.asarray(zn[:, 0]), ph_rel, rtol=1e-14)
    np.testing.assert_allclose(np.asarray(zn[:, 1]), W * math.sin(ph_rel), rtol=1e-13)
    np.testing.assert_allclose(np.asarray(info.flight_time), (ph_rel - ph) / OMEGA, rtol=1e-13)
    np.testing.assert_allclose(np.asarray(info.plunger_impulse),
                               W * (math.sin(ph_rel) - np.sin(ph)) + m.gravity * (ph_rel - ph)
                               / OMEGA, rtol=1e-12)
    # the released state flies on (no immediate re-contact, no second carry)
    _zz, i2 = impact_map(m, zn)
    assert np.all(np.asarray(i2.status) != Status.CARRIED)
    assert np.all(np.asarray(i2.flight_time) > 0.1 / OMEGA)
    # sticking from a short chatter
    ell = m.u0 + m.gravity / OMEGA**2
    A, eps = m.u0 / ell, m.gravity / (ell * OMEGA**2)
    phi = 3.0
    kappa = A * math.cos(phi) + eps
    r_stick = 0.5 * (1 - m.alpha1) * abs(kappa) * 1e-6
    r = 1.05 * r_stick  # dimensionless (ℓΩ)
    z = np.array([[phi, W * math.sin(phi) - r * ell * OMEGA]])
    zn, info = impact_map(m, z)
    assert int(info.status[0]) == Status.STICKING
    assert float(info.flight_time[0]) * OMEGA == pytest.approx(2 * r / abs(kappa), rel=1e-3)
    assert float(info.impact_speed[0]) / (ell * OMEGA) == pytest.approx(r, rel=1e-3)
    _zn2, info2 = impact_map(m, zn)
    assert int(info2.status[0]) == Status.CARRIED


def test_speed_bound_is_absorbing():
    """`speed_bound`: states with ẏ ≥ −s* map to ẏ ≥ −s*; faster balls slow down."""
    m = FixedOscillator()
    s = fo.speed_bound(m)
    W = m.u0 * OMEGA
    rng = np.random.default_rng(5)
    n = PAD // 2
    ph = rng.uniform(0, 2 * np.pi, n)
    inside = np.stack([ph, W * np.sin(ph) - rng.uniform(0, 1, n) * (W * np.sin(ph) + s)], -1)
    fast = np.stack([ph, -s * rng.uniform(1.5, 3, n)], -1)
    zn, info = impact_map(m, np.concatenate([inside, fast]))
    zn, ok = np.asarray(zn), np.asarray(info.status) != Status.STUCK
    assert np.all(zn[:n][ok[:n], 1] >= -s)
    assert np.all(zn[n:][ok[n:], 1] > fast[ok[n:], 1])
    g = fo.default_grid(m)
    assert g.lower[1] < -s and g.upper[1] > W and bool(g.periodic[0])


def test_box_map_and_engine():
    """The batched Map: shapes, admissible predicate, NaN images for STUCK; the engine
    covers the stable period-1 motion."""
    m = FixedOscillator()
    f = fo.box_map(m)
    assert f.batched and f.observables == fo.OBSERVABLES
    # PAD lanes (the compiled kernel is reused), some of them coming to rest
    z = jnp.asarray(np.concatenate([random_states(m, PAD - 64, seed=7), resting_states(m, 64, 8)]))
    img, vals = f(z)
    assert img.shape == (PAD, 2) and vals.shape == (PAD, len(fo.OBSERVABLES))
    _, info = impact_map(m, z)
    stuck = np.asarray(info.status) == Status.STUCK
    assert stuck.sum() >= 5 and np.all(np.isnan(np.asarray(img)[stuck])) and np.all(np.isfinite(np.asarray(img)[~stuck]))
    ok = np.asarray(f.admissible(jnp.asarray([[1.0, 0.0], [1.0, 1e3], [4.0, -10.0]])))
    assert ok.tolist() == [True, False, True]
    grid = fo.default_grid(m)
    cover = vj.relative_attractor(f, grid, 10, 16, progress=False, chunk=PAD)
    W = m.u0 * OMEGA
    phi, V, _ = next(p for p in periodic_motions(m, 1)
                     if abs(np.trace(period_jacobian(m, p[0], p[1]))) < 1 + 0.63**2)
    assert cover.contains(np.array([[phi, V * W]]))[0]


def test_bad_input():
    """ValueError for bad parameters and shapes; INVALID for states moving into the tip or
    not finite (returned unchanged)."""
    for kw in ({"standoff": 10e-6}, {"standoff": 5e-6}, {"u0": -1e-6}, {"frequency": 0.0},
               {"alpha1": 1.5}, {"alpha2": -0.1}, {"gravity": 0.0},
               {"standoff": float("nan")}):
        with pytest.raises(ValueError, match="FixedOscillator"):
            FixedOscillator(**kw)
    m = FixedOscillator()
    with pytest.raises(ValueError, match=r"\(\.\.\., 2\)"):
        impact_map(m, np.zeros((3, 4)))
    W = m.u0 * OMEGA
    z = np.array([[1.0, W * math.sin(1.0) + 1e-3], [np.nan, 0.0], [1.0, np.inf]])
    zn, info = impact_map(m, z)
    assert np.all(np.asarray(info.status) == Status.INVALID)
    np.testing.assert_array_equal(np.asarray(zn), z)
    with pytest.raises(ValueError):
        fo.default_grid(FixedOscillator(alpha1=1.0, alpha2=1.0))


def test_float32():
    """float32 runs (no INVALID or BUDGET) and agrees with float64: the phase and velocity
    errors are those of float32 rounding amplified by the flight (measured: the median
    |Δφ| is ~1e-5 rad, 95 % of the states within 1e-3 rad and 1e-3 u0Ω)."""
    m = FixedOscillator()
    W = m.u0 * OMEGA
    z = random_states(m, 2000, seed=40)
    z64, i64 = impact_map(m, z)
    z32, i32 = impact_map(m, z.astype(np.float32))
    assert z32.dtype == jnp.float32
    s32, s64 = np.asarray(i32.status), np.asarray(i64.status)
    assert not np.isin(s32, [Status.INVALID, Status.BUDGET]).any()
    same = (s32 == s64) & (s64 == Status.OK)
    assert same.mean() > 0.95
    dph = _dphase(np.asarray(z32[:, 0], np.float64), np.asarray(z64[:, 0]))[same]
    dv = np.abs(np.asarray(z32[:, 1], np.float64) - np.asarray(z64[:, 1]))[same] / W
    assert np.median(dph) < 1e-4 and np.quantile(dph, 0.95) < 1e-3
    assert np.quantile(dv, 0.95) < 1e-3
