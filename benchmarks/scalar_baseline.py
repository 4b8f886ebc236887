"""The benchmark's compiled scalar baseline: the free-mass drill's impact map as a
hand-written numba loop, one lane at a time.

It runs the *same certified safe-step march* as the package (``vibrojax.events``:
`first_positive_root`, `safe_step`, `contact_step`, the exact Taylor shift; and
``vibrojax.models.free_mass``: the start legs, `_iterate`'s flight/rest/carry legs with the
Zeno tails, the sequential pinch with its chatter closure, `_finish`), translated formula
by formula with the same tolerances, so that its results agree with
``vibrojax.models.free_mass.impact_map`` in float64 to rounding. Where the JAX code
evaluates every branch for every lane and selects with ``jnp.where``, this code takes the
branch each lane needs, and each lane leaves its loop as soon as it is done
(``while not done and iters < MAX_ITERS``, MAX_ITERS = the default budget 8 plus the
retry tiers of ``DEFAULT_RETRY``). The lanes are spread over all cores with
``numba.prange``.

Supported: the default pinch rule "sequential", one model per call (scalar parameters),
float64. The two unit pinch sequences (from (0, −1) and (−1, −1)) are computed once per
model by the package's own `pinch_outcome` (JAX, float64) and passed in as constants;
squeezed lanes run their own sequence here (`_pinch_outcome`, SQUEEZE_ITERS sub-impacts,
with the power-of-two rescaling and the closed-form geometric tail), every one of them as
in the package. ``f(z, full=True)`` also gives every `ImpactInfo` field.

Not bit-identical: XLA contracts multiply–adds into fused ones and turns divisions by
literal constants into multiplications, numba here (fastmath off) rounds every operation
as written. Roots then agree to rounding (|ΔT|·Ω ≲ 1e-11 in a 2¹⁶ batch), statuses and
deflector-hit counts agree; the one visible consequence is at exact cancellations, e.g.
a release state's start gap X − A cos φ: 0 here, a ~1e-17 ℓ residual under XLA, so the
JAX lane marches a few iterations to a carried landing at σ ≈ 1e-8 that this one finds
at σ = 0 (the same LANDED state and flight time to rounding).

numba is an optional benchmark dependency (the package never imports it):
``available()`` says whether it is installed, ``make_scalar_map(model)`` compiles the
map for one model. Run this file to check it against ``impact_map``.
"""

from __future__ import annotations

import collections
import importlib.util
import math

import numpy as np

__all__ = ["MAX_ITERS", "available", "make_scalar_map"]

TWO_PI = 2.0 * math.pi
# the same values as vibrojax.models.free_mass (asserted in make_scalar_map)
STICK_TIME = 1e-6
CHATTER_MARGIN = 2.0
GRAZE_FACTOR = 8.0
SQUEEZE_ITERS = 256
SQUEEZE_HEIGHT = 1e-8
BUDGET = 8
RETRY = ((4, 1 / 8), (12, 1 / 32), (64, 1 / 128), (2048, 1 / 1024))
MAX_ITERS = BUDGET + sum(extra for extra, _ in RETRY)

# Leg, LegEnd and Status codes (vibrojax.models.free_mass)
FLIGHT, REST, CARRY = 0, 1, 2
E_NONE, E_PLUNGER, E_PINCH, E_CARRY_PINCH, E_RELEASE, E_SQUEEZE = 0, 1, 2, 3, 4, 5
S_OK, S_GRAZING, S_STICKING, S_CARRIED, S_PINCH, S_LANDED, S_STUCK, S_BUDGET, S_INVALID = range(9)

# The model in the map's units (free_mass._Consts), plus the few derived constants of the
# JAX code that involve a transcendental function (computed once by JAX, bit for bit).
Consts = collections.namedtuple("Consts", [
    "A", "eps_g", "a", "mu", "a1", "a2",
    "c2_flight", "c2_rest", "c2_carry", "amp_flight", "amp_rest", "amp_carry",
    "kappa_tol", "eps",
    "ell", "vel", "tscale",          # SI scales: ℓ, ℓΩ, 1/Ω
    "rel_ok", "two_pi_minus_acos",   # carry release: A > 0 and a/A < 1; 2π − arccos(a/A)
    "cth", "stuck", "ph_r",          # stack contact: (ε + a)/A, never releases, release phase
    "tail_s", "tail_t", "tail_u", "geometric",  # pinch tail: Lyapunov sum, real eigenvalues
])

# A pinch sequence's end (free_mass.PinchOutcome): (v, q, impulse, energy, hits, separated,
# resolved), hits as an int.
Outcome = collections.namedtuple("Outcome", ["v", "q", "imp", "eng", "hits", "sep", "resolved"])


def available() -> bool:
    """Whether numba is installed (the baseline is skipped without it)."""
    return importlib.util.find_spec("numba") is not None


def _build_kernels():
    """Compile-on-first-call numba functions (built lazily so importing this module does not
    need numba)."""
    import numba

    njit = numba.njit(fastmath=False, cache=False)

    # ---- jnp semantics ---------------------------------------------------------------------
    @njit
    def _max(a, b):
        """jnp.maximum (NaN-propagating)."""
        if math.isnan(a) or math.isnan(b):
            return a + b
        return max(a, b)

    @njit
    def _min(a, b):
        """jnp.minimum (NaN-propagating)."""
        if math.isnan(a) or math.isnan(b):
            return a + b
        return min(a, b)

    @njit
    def _mod2pi(x):
        """jnp.mod(x, 2π): fmod, then shifted into [0, 2π)."""
        r = np.fmod(x, TWO_PI)
        if r != 0.0 and r < 0.0:
            r = r + TWO_PI
        return r

    # ---- vibrojax.events -------------------------------------------------------------------
    @njit
    def first_positive_root(e0, e1, e2):
        """First t > 0 with e0 + e1 t + e2 t² = 0 (e0 ≥ 0); +inf if none."""
        disc = e1 * e1 - 4.0 * e2 * e0
        sq = math.sqrt(_max(disc, 0.0))
        if e2 < 0:
            if e1 >= 0:
                r = (e1 + sq) / (-2.0 * e2)
            else:
                r = 2.0 * e0 / (sq - e1 if sq - e1 > 0 else 1.0)
            if e1 < 0 and sq - e1 <= 0:
                r = 0.0
        elif e2 > 0:
            if e1 < 0 and disc >= 0:
                r = 2.0 * e0 / (sq - e1 if sq - e1 > 0 else 1.0)
            else:
                r = math.inf
        else:
            r = e0 / -e1 if e1 < 0 else math.inf
        return _max(r, 0.0)

    @njit
    def safe_step(g0, g1, c2, amp, cphi, sphi):
        """Certified step from the global-quadratic and envelope bounds."""
        g0p = _max(g0, 0.0)
        lip = 2.0 * abs(c2) + amp
        h_quad = first_positive_root(g0p, g1, -0.5 * lip)
        e0 = g0 + amp * (cphi - 1.0)
        e1 = g1 - amp * sphi
        h_env = first_positive_root(_max(e0, 0.0), e1, c2) if e0 > 0 else 0.0
        return _max(h_quad, h_env)

    @njit
    def contact_step(g0, g1, c2, amp, cphi, sphi, kappa_tol):
        """`safe_step` plus the cubic and quartic bounds that leave a contact."""
        g2 = 2.0 * c2 + amp * cphi
        g3 = -amp * sphi
        h_cub = first_positive_root(_max(g1, 0.0), 0.5 * g2, -amp / 6.0) if g1 > 0 else 0.0
        g2c = 0.0 if (g2 < 0 and g2 > -kappa_tol) else g2
        h_qua = (first_positive_root(0.5 * _max(g2c, 0.0), g3 / 6.0, -amp / 24.0)
                 if (g1 >= 0 and g2c >= 0) else 0.0)
        return _max(safe_step(g0, g1, c2, amp, cphi, sphi), _max(h_cub, h_qua))

    @njit
    def sin_minus_x(h):
        """sin(h) − h without cancellation."""
        if abs(h) < 0.25:
            h2 = h * h
            return -h * h2 / 6.0 * (1.0 - h2 / 20.0 * (1.0 - h2 / 42.0 * (
                1.0 - h2 / 72.0 * (1.0 - h2 / 110.0))))
        return math.sin(h) - h

    @njit
    def taylor_shift(g0, g1, c2, amp, cphi, sphi, h):
        """Move the point by h: (g(σ+h), g'(σ+h), cos(φ+h), sin(φ+h)) (shift_trig inlined)."""
        sh = math.sin(h)
        s2 = math.sin(0.5 * h)
        omc = 2.0 * s2 * s2
        smx = sin_minus_x(h)
        g0n = g0 + h * (g1 + c2 * h) + amp * (cphi * omc + sphi * smx)
        dsin = cphi * sh - sphi * omc
        g1n = g1 + 2.0 * c2 * h + amp * dsin
        cn = cphi - (cphi * omc + sphi * sh)
        sn = sphi + dsin
        return g0n, g1n, cn, sn

    # ---- vibrojax.models.free_mass ---------------------------------------------------------
    @njit
    def _leg_c2(k, kind):
        return k.c2_rest if kind == REST else (k.c2_carry if kind == CARRY else k.c2_flight)

    @njit
    def _leg_amp(k, kind):
        return k.amp_rest if kind == REST else (k.amp_carry if kind == CARRY else k.amp_flight)

    @njit
    def _stick(k, r, kappa, sphi):
        """Sticking predicate: κ pulls the plunger away and the chatter lasts ≤ T_c."""
        pulls = (kappa < -k.kappa_tol) or ((kappa <= k.kappa_tol) and (sphi > 0))
        return pulls and (r <= 0.5 * (1.0 - k.a1) * abs(kappa) * STICK_TIME)

    @njit
    def _pinch_outcome(k, v0, q0, iters):
        """free_mass.pinch_outcome for one lane (early exit: a separated state is frozen)."""
        mu, a1, a2 = k.mu, k.a1, k.a2
        v, q, imp, eng, n = v0, q0, 0.0, 0.0, 0
        done, last_pb, scale = False, False, 1.0
        for _ in range(iters):
            approach_p = q - v < 0
            approach_d = (not approach_p) and (v < 0)
            if approach_p:
                vn = ((1.0 - mu * a1) * v + mu * (1.0 + a1) * q) / (1.0 + mu)
                qn = ((1.0 + a1) * v + (mu - a1) * q) / (1.0 + mu)
            elif approach_d:
                vn, qn = -a2 * v, q
                imp = imp + (1.0 + a2) * (-v) * scale
                eng = eng + 0.5 * (1.0 - a2 * a2) * v * v * scale * scale
                n += 1
            else:
                vn, qn = v, q
            done = not (approach_p or approach_d)
            big = _max(abs(vn), abs(qn))
            e = math.frexp(big)[1] if (big > 0 and math.isfinite(big)) else 0
            v, q, scale = math.ldexp(vn, -e), math.ldexp(qn, -e), math.ldexp(scale, e)
            last_pb = approach_p
            if done:
                break
        v, q = v * scale, q * scale
        if not done:  # the closed-form geometric tail
            vin = v if (last_pb and v < 0) else 0.0
            imp_t = (1.0 + a2) * (-vin)
            eng_t = 0.5 * (1.0 - a2 * a2) * vin * vin
            v_b = -a2 * v if (last_pb and v < 0) else v
            eng_tail = 0.5 * (1.0 - a2 * a2) * (
                k.tail_s * v_b * v_b + 2.0 * k.tail_t * v_b * q + k.tail_u * q * q)
            imp_tail = -(v_b + mu * q)
            imp = imp + imp_t + imp_tail
            eng = eng + eng_t + eng_tail
            v, q = 0.0, 0.0
        return v, q, imp, eng, n, done, done or k.geometric

    @njit
    def _sequential_closes(k, cph, v_f, q_f):
        """pinch_chatter_bound(...) ≤ T_c: the chatter after the pinch is closed at once."""
        kap_s = k.A * cph - k.eps_g - k.a
        p = v_f + k.mu * q_f
        rate = k.mu * (1.0 - _max(k.a1, k.a2)) * (-kap_s)
        if p <= 0:
            bound = 0.0
        elif rate > 0:
            bound = 2.0 * CHATTER_MARGIN * p / rate
        else:
            bound = math.inf
        return bound <= STICK_TIME

    @njit
    def _lane(z0, z1, z2, z3, k, rest, carr):
        """One map step of one lane, dimensionless inside, SI in and out.

        Returns (φ, x, ẋ, ẏ, status, flight_time, deflector_hits, deflector_impulse,
        deflector_energy, impact_speed, rest_time, pinch_time, carry_time, iterations,
        squeezed)."""
        inf = math.inf
        # _flatten_input: to the map's units
        ph0 = z0
        X, Vx, Vy = z1 / k.ell, z2 / k.vel, z3 / k.vel
        finite = (math.isfinite(ph0) and math.isfinite(X) and math.isfinite(Vx)
                  and math.isfinite(Vy))

        # _start_state
        ph = _mod2pi(ph0)
        cph, sph = math.cos(ph), math.sin(ph)
        U = X - k.A * cph
        p = Vx + k.A * sph
        r = p - Vy
        tol_u = 1e-9 + 8 * k.eps * (1 + abs(X))
        tol_r = 1e-9 + 8 * k.eps * (1 + abs(Vx) + abs(Vy))
        valid = finite and (U >= -tol_u) and (r >= -tol_r)
        if not valid:
            return (z0, z1, z2, z3, S_INVALID, 0.0, 0, 0.0, 0.0, 0.0, inf, inf, 0.0, 0, False)
        U = _max(U, 0.0)
        d = _max(-r, 0.0)
        Vx = Vx + d / (1.0 + k.mu)
        Vy = Vy - k.mu * d / (1.0 + k.mu)
        p = Vx + k.A * sph
        r = _max(r, 0.0)
        kappa = k.A * cph - k.a
        carry = _stick(k, r, kappa, sph)
        vtiny = 8 * k.eps * (1 + abs(Vx) + abs(Vy))
        squeeze = (not carry) and (U <= SQUEEZE_HEIGHT) and (Vy < -vtiny)
        resting = (not carry) and (not squeeze) and (U <= tol_u) and (abs(Vy) <= vtiny)
        D_arg = Vy * Vy + 2.0 * k.eps_g * U
        D = math.sqrt(D_arg) if D_arg > 0 else 0.0

        # start_legs
        if carry:
            kind = CARRY
            g0 = U
            g1 = (Vy + k.mu * p) / (1.0 + k.mu)
            if k.rel_ok:
                rem = _mod2pi(k.two_pi_minus_acos - ph)
            else:
                rem = inf
        elif resting:
            kind = REST
            g0 = 0.0
            g1 = 0.0 if abs(p) <= vtiny else p
            rem = inf
        else:
            kind = FLIGHT
            g0 = 0.0
            g1 = r
            if Vy > 0:
                rem = (Vy + D) / k.eps_g
            else:
                rem = 2.0 * U / (D - Vy if D - Vy > 0 else 1.0)
        s = 0.0
        vin = D
        zeno = 0.0
        rest_at = 0.0 if resting else inf
        hits, imp, eng = 0, 0.0, 0.0
        iters = 0
        outcome = E_SQUEEZE if squeeze else E_NONE
        done = squeeze
        if not squeeze:
            zeno = contact_step(g0, g1, _leg_c2(k, kind), _leg_amp(k, kind), cph, sph,
                                k.kappa_tol)

        # _iterate, until the lane is done or the budget with its retry tiers is spent
        tol16 = 16.0 * k.eps
        while not done and iters < MAX_ITERS:
            c2 = _leg_c2(k, kind)
            amp = _leg_amp(k, kind)
            forced = zeno > 0
            if forced:
                h = zeno
                converged = False
            else:
                h = safe_step(g0, g1, c2, amp, cph, sph)
                converged = h <= tol16 * s
            at_end = h >= rem
            near = False
            if not forced and not converged and not at_end and g1 < 0:
                lip = 2.0 * abs(c2) + amp
                near = lip * h * h <= -g1 * 16.0 * k.eps * (s + h)
            h = 0.0 if converged else _min(h, rem)
            converged = converged or near
            g0, g1, cph, sph = taylor_shift(g0, g1, c2, amp, cph, sph, h)
            ph = _mod2pi(ph + h)
            tail_step = forced and (s > 0)
            s = s + h
            rem = rem - h
            if kind == REST:
                if tail_step:
                    rest_at = s
                else:
                    imp = imp + k.eps_g * h
            zeno = 0.0
            if at_end and kind == FLIGHT and not converged:  # deflector bounce
                w = k.a2 * vin
                U0 = g0
                U1 = g1 - vin
                hw = w * w / (2.0 * k.eps_g)
                if k.a2 < 1.0:
                    t_rest = 2.0 * w / (k.eps_g * (1.0 - k.a2))
                    tail = (1.0 + k.a2) * w / (1.0 - k.a2)
                else:
                    t_rest = inf
                    tail = 0.0
                close = (U0 - hw >= 0) and (
                    (safe_step(U0 - hw, U1, k.c2_rest, k.A, cph, sph) >= t_rest) or (w <= 0))
                hits += 1
                imp = imp + (1.0 + k.a2) * vin
                eng = eng + 0.5 * (1.0 - k.a2 * k.a2) * vin * vin
                if close:  # Zeno tail: the ball comes to rest (certified in advance)
                    imp = imp + tail
                    eng = eng + 0.5 * w * w
                    kind = REST
                    g1 = U1
                    rem = inf
                    zeno = t_rest if w > 0 else 0.0
                    if w <= 0:
                        rest_at = s
                else:
                    g1 = U1 - w
                    rem = 2.0 * w / k.eps_g
                vin = w
            elif converged:
                outcome = (E_PLUNGER if kind == FLIGHT else
                           (E_PINCH if kind == REST else E_CARRY_PINCH))
                done = True
            elif at_end and kind == CARRY:
                outcome = E_RELEASE
                done = True
            iters += 1

        # _pinches: the sequential rule
        from_carry = outcome == E_CARRY_PINCH
        is_p = outcome == E_PLUNGER
        is_k = (outcome == E_PINCH) or from_carry or (outcome == E_SQUEEZE)
        is_r = outcome == E_RELEASE
        lam = -_min(g1, 0.0)
        unit = carr if from_carry else rest
        ok = unit.resolved
        v_f, q_f, p_imp, p_eng, p_hits, sep = 0.0, 0.0, 0.0, 0.0, 0, True
        if squeeze:
            v_f, q_f, p_imp, p_eng, p_hits, sep, ok = _pinch_outcome(k, Vy, p, SQUEEZE_ITERS)
            lam = 0.0
        elif is_k:
            v_f, q_f = unit.v * lam, unit.q * lam
            p_imp, p_eng = unit.imp * lam, unit.eng * lam * lam
            p_hits, sep = unit.hits, unit.sep
        if is_k and sep and _sequential_closes(k, cph, v_f, q_f):  # _close_plastic
            p_imp = p_imp - (v_f + k.mu * q_f)
            p_eng = p_eng + 0.5 * (v_f * v_f + k.mu * q_f * q_f)
            v_f, q_f, sep = 0.0, 0.0, False
        if not sep:
            p_hits = 0
        done = done and ok
        if not (done and outcome != E_NONE):  # BUDGET: the input state, bit for bit
            return (z0, z1, z2, z3, S_BUDGET, 0.0, 0, 0.0, 0.0, 0.0, inf, inf, 0.0, iters,
                    squeeze)

        # _finish
        cph, sph = math.cos(ph), math.sin(ph)
        A, mu, eg, a = k.A, k.mu, k.eps_g, k.a
        flight = s
        pinch_t = inf
        carry_t = 0.0
        if is_p:  # ordinary plunger impact
            V = Vx - (eg + a) * s
            out_X = X + s * (Vx - 0.5 * (eg + a) * s)
            vb = -vin + eg * rem
            P = vb + mu * V
            gin = _min(g1, 0.0)
            rplus = -k.a1 * gin
            out_Vx = (P - A * sph + rplus) / (1.0 + mu)
            out_Vy = out_Vx + A * sph - rplus
            if _stick(k, rplus, A * cph - a, sph):
                status = S_STICKING
            elif -gin <= GRAZE_FACTOR * math.sqrt(k.eps):
                status = S_GRAZING
            else:
                status = S_OK
            out_ph = ph
            speed = -gin
        elif is_k:  # a pinch: separated, or a plastic landing and stack contact
            pinch_t = s
            speed = lam
            hits += p_hits
            eng = eng + p_eng
            if sep:
                imp = imp + p_imp
                out_ph = ph
                out_X = A * cph
                out_Vx = q_f - A * sph
                out_Vy = v_f
                status = S_PINCH
            else:
                dstack = _max(k.ph_r - ph, 0.0) if (cph <= k.cth and not k.stuck) else 0.0
                ph_land = _mod2pi(ph + dstack)
                c_l, s_l = math.cos(ph_land), math.sin(ph_land)
                imp = imp + (p_imp + ((eg + mu * (eg + a)) * dstack - mu * A * (s_l - sph)))
                out_ph = ph_land
                out_X = A * c_l
                out_Vx = -A * s_l
                out_Vy = 0.0
                status = S_STUCK if k.stuck else S_LANDED
                flight = s + dstack
        else:  # the carried ball released
            out_ph = ph
            out_X = g0 + A * cph
            out_Vx = g1 - A * sph
            out_Vy = g1
            status = S_CARRIED
            speed = 0.0
        if carry and (is_r or from_carry):
            carry_t = s
        return (out_ph, out_X * k.ell, out_Vx * k.vel, out_Vy * k.vel, status,
                flight * k.tscale, hits, imp * k.vel, eng * k.vel * k.vel, speed * k.vel,
                rest_at * k.tscale, pinch_t * k.tscale, carry_t * k.tscale, iters, squeeze)

    @numba.njit(parallel=True, fastmath=False, cache=False)
    def kernel(z, k, rest, carr, zn, status, flight, hits, imp, eng, speed, rest_t, pinch_t,
               carry_t, iters, squeezed):
        for i in numba.prange(z.shape[0]):
            o = _lane(z[i, 0], z[i, 1], z[i, 2], z[i, 3], k, rest, carr)
            zn[i, 0], zn[i, 1], zn[i, 2], zn[i, 3] = o[0], o[1], o[2], o[3]
            status[i], flight[i], hits[i], imp[i], eng[i] = o[4], o[5], o[6], o[7], o[8]
            speed[i], rest_t[i], pinch_t[i], carry_t[i] = o[9], o[10], o[11], o[12]
            iters[i], squeezed[i] = o[13], o[14]

    return kernel


_KERNEL = None


def _kernel():
    global _KERNEL
    if _KERNEL is None:
        _KERNEL = _build_kernels()
    return _KERNEL


def _model_constants(model) -> tuple[Consts, Outcome, Outcome]:
    """The constants of map_constants (and the few JAX-computed derived ones) as floats,
    and the model's two unit pinch sequences from the package's `pinch_outcome`."""
    import jax
    import jax.numpy as jnp

    from vibrojax.models import free_mass as fm

    if not jax.config.jax_enable_x64:
        raise RuntimeError("scalar_baseline: enable float64 first "
                           "(jax.config.update('jax_enable_x64', True))")
    if model.pinch_rule != "sequential":
        raise NotImplementedError("scalar_baseline: only pinch_rule='sequential'")
    assert (fm.STICK_TIME, fm.CHATTER_MARGIN, fm.GRAZE_FACTOR, fm.SQUEEZE_ITERS,
            fm.SQUEEZE_HEIGHT, fm.DEFAULT_RETRY) == (
        STICK_TIME, CHATTER_MARGIN, GRAZE_FACTOR, SQUEEZE_ITERS, SQUEEZE_HEIGHT, RETRY)
    f64 = jnp.float64
    k = fm.map_constants(model, f64)
    A, eg, a, mu, a1, a2 = (float(x) for x in (k.A, k.eps_g, k.a, k.mu, k.a1, k.a2))
    ell, _, vel = (float(jnp.asarray(v, f64)) for v in model.scales())
    # carry release (free_mass._start_state) and stack release (_finish), as JAX computes them
    ratio = a / (A if A > 0 else 1.0)
    inside = abs(ratio) < 1.0
    acos = (float(jnp.arccos(jnp.asarray(ratio, f64))) if inside
            else (math.pi if ratio <= -1.0 else 0.0))
    cth = (eg + a) / (A if A > 0 else 1.0)
    ph_r = TWO_PI - float(jnp.arccos(jnp.clip(jnp.asarray(cth, f64), -1.0, 1.0)))
    # the pinch tail: S = c cᵀ + Aᵀ S A (free_mass.pinch_outcome), solved with numpy
    p11, p12 = (1.0 - mu * a1) / (1.0 + mu), mu * (1.0 + a1) / (1.0 + mu)
    p21, p22 = (1.0 + a1) / (1.0 + mu), (mu - a1) / (1.0 + mu)
    m11, m12, m21, m22 = -a2 * p11, -a2 * p12, p21, p22
    lhs = np.array([[1.0 - m11 * m11, -2.0 * m11 * m21, -m21 * m21],
                    [-m11 * m12, 1.0 - (m11 * m22 + m12 * m21), -m21 * m22],
                    [-m12 * m12, -2.0 * m12 * m22, 1.0 - m22 * m22]])
    ts, tt, tu = np.linalg.solve(lhs, np.array([p11 * p11, p11 * p12, p12 * p12]))
    tr, det = m11 + m22, m11 * m22 - m12 * m21
    consts = Consts(
        A=A, eps_g=eg, a=a, mu=mu, a1=a1, a2=a2,
        c2_flight=float(k.c2[0]), c2_rest=float(k.c2[1]), c2_carry=float(k.c2[2]),
        amp_flight=float(k.amp[0]), amp_rest=float(k.amp[1]), amp_carry=float(k.amp[2]),
        kappa_tol=float(k.kappa_tol), eps=float(k.eps),
        ell=ell, vel=vel, tscale=1.0 / model.omega,
        rel_ok=bool(A > 0 and ratio < 1.0), two_pi_minus_acos=TWO_PI - acos,
        cth=cth, stuck=bool(A <= 0 or cth >= 1.0), ph_r=ph_r,
        tail_s=float(ts), tail_t=float(tt), tail_u=float(tu),
        geometric=bool(tr * tr - 4.0 * det >= 0))

    one = jnp.ones((), f64)
    seq = jax.jit(fm.pinch_outcome)

    def unit(v0):
        o = seq(k.mu, k.a1, k.a2, v0 * one, -one)
        return Outcome(float(o.v), float(o.q), float(o.impulse), float(o.energy), int(o.hits),
                       bool(o.separated), bool(o.resolved))

    return consts, unit(0.0), unit(-1.0)


def make_scalar_map(model):
    """The impact map of ``model`` (a FreeMassDrill, pinch_rule "sequential") as a compiled
    scalar loop: ``f(z) -> (z_next, status, flight_time, deflector_hits, iterations)``
    with z an (N, 4) float64 array in SI units (as `impact_map`, default budget and
    retry). ``f(z, full=True)`` returns ``(z_next, info)`` with info a dict of all the
    `ImpactInfo` fields. Compiled by numba on the first call."""
    kernel = _kernel()
    k, rest, carr = _model_constants(model)

    def f(z, full: bool = False):
        z = np.ascontiguousarray(z, dtype=np.float64)
        if z.ndim != 2 or z.shape[1] != 4:
            raise ValueError(f"scalar map: z must have shape (N, 4), got {z.shape}")
        n = z.shape[0]
        zn = np.empty_like(z)
        status, hits, iters = (np.empty(n, np.int32) for _ in range(3))
        flight, imp, eng, speed, rest_t, pinch_t, carry_t = (np.empty(n) for _ in range(7))
        squeezed = np.empty(n, np.bool_)
        kernel(z, k, rest, carr, zn, status, flight, hits, imp, eng, speed, rest_t, pinch_t,
               carry_t, iters, squeezed)
        if not full:
            return zn, status, flight, hits, iters
        return zn, {"flight_time": flight, "deflector_hits": hits, "deflector_impulse": imp,
                    "deflector_energy": eng, "status": status, "impact_speed": speed,
                    "rest_time": rest_t, "pinch_time": pinch_t, "carry_time": carry_t,
                    "iterations": iters}

    return f


# ---------------------------------------------------------------------------------------------
# Verification against impact_map
# ---------------------------------------------------------------------------------------------
def contact_states(model, n: int, seed: int = 1) -> np.ndarray:
    """A test population (SI, (n, 4)) for the contact cases that states in flight rarely
    reach: a quarter release states (tip at rest on the resting ball: rest and carry legs,
    landings), a quarter balls just above the tip separating at ≤ 1e-7 ℓΩ (sticking,
    carries, grazing), 3/16 squeezed balls (height ≤ 1e-8 ℓ, moving down; more than the
    n/8 that impact_map resolves per batch) and the rest `attractor_region_states`."""
    from vibrojax.drill_analysis import attractor_region_states, release_states

    rng = np.random.default_rng(seed)
    u0, om = float(model.u0), float(model.omega)
    ell, _, vel = (float(v) for v in model.scales())
    ph = rng.uniform(0, TWO_PI, n)
    tip, tip_v = u0 * np.cos(ph), u0 * om * np.sin(ph)  # tip height, and tip speed − ẋ
    z = attractor_region_states(n, seed, model)
    k = n // 4
    z[:k] = np.asarray(release_states(model, ph[:k]))
    i = slice(k, 2 * k)
    z[i, 0], z[i, 1] = ph[i], tip[i] + rng.uniform(0, 1e-6, k) * ell
    z[i, 2] = rng.uniform(-0.3, 0.3, k)
    z[i, 3] = z[i, 2] + tip_v[i] - rng.uniform(0, 1e-7, k) * vel
    m = 3 * n // 16
    i = slice(2 * k, 2 * k + m)
    z[i, 0], z[i, 1] = ph[i], tip[i] + rng.uniform(0, 1e-8, m) * ell
    z[i, 3] = -rng.uniform(0, 1.0, m)
    z[i, 2] = z[i, 3] - tip_v[i] + rng.uniform(0, 0.5, m)
    return z


STATUS_NAMES = ("OK", "GRAZING", "STICKING", "CARRIED", "PINCH", "LANDED", "STUCK", "BUDGET",
                "INVALID")


def _compare(name, model, z, f, timing: bool = False, show: int = 5):
    """Print how ``f`` (make_scalar_map) agrees with impact_map on ``z``; return the next
    states of impact_map."""
    import time

    import jax
    import jax.numpy as jnp

    from vibrojax.models.free_mass import impact_map

    zj, ij = jax.block_until_ready(impact_map(model, jnp.asarray(z)))
    zj = np.asarray(zj)
    ij = {key: np.asarray(v) for key, v in ij._asdict().items()}
    zs, info = f(z, full=True)
    st, sj = info["status"], ij["status"]
    d_st = st != sj
    d_hits = info["deflector_hits"] != ij["deflector_hits"]
    same = ~d_st
    T, Tj = info["flight_time"], ij["flight_time"]
    pos = same & (Tj > 0)
    rel_t = np.abs(T - Tj)[pos] / Tj[pos]
    abs_t = np.abs(T - Tj)[same] * model.omega
    dphi = np.abs((zs[:, 0] - zj[:, 0] + np.pi) % TWO_PI - np.pi)
    dz = np.abs(zs[:, 1:] - zj[:, 1:]) / (np.abs(zj[:, 1:]) + [1e-3, 1.0, 1.0])
    d_state = np.maximum(dphi, dz.max(axis=1))[same]
    returned = same & np.isin(sj, [S_BUDGET, S_INVALID])
    counts = np.bincount(sj, minlength=9)
    print(f"\n{name}: N = {len(z)}; impact_map statuses: "
          + ", ".join(f"{s} {c}" for s, c in zip(STATUS_NAMES, counts) if c))
    print(f"  lanes with a different status:          {d_st.mean():.3e} ({d_st.sum()})")
    print(f"  lanes with different deflector_hits:    {d_hits.mean():.3e} ({d_hits.sum()})")
    print(f"  lanes with different iterations:        {(info['iterations'] != ij['iterations']).sum()}")
    print(f"  flight time |dT|/T (same status, T > 0): max {rel_t.max(initial=0.0):.2e}, "
          f"p99.9 {np.quantile(rel_t, 0.999) if len(rel_t) else 0.0:.2e}, "
          f"median {np.median(rel_t) if len(rel_t) else 0.0:.2e}; max |dT|·Ω {abs_t.max():.2e}")
    print(f"  state difference (same status): max {d_state.max():.2e} (relative to |x| + 1 mm, "
          "|v| + 1 m/s; phase absolute)")
    for key in ("deflector_impulse", "deflector_energy", "impact_speed", "carry_time"):
        a, b = info[key][same], ij[key][same]
        scale = np.max(np.abs(b), initial=0.0) + 1e-300
        print(f"  {key:18s} max |diff| / max |value|: {np.max(np.abs(a - b)) / scale:.2e}")
    for key in ("rest_time", "pinch_time"):
        a, b = info[key][same], ij[key][same]
        fin = np.isfinite(b)
        rel = np.abs(a[fin] - b[fin]) / np.maximum(np.abs(b[fin]), 1e-300)
        print(f"  {key:18s} same inf pattern {bool(np.all(np.isfinite(a) == fin))}, "
              f"max rel diff {rel.max(initial=0.0):.2e}")
    print(f"  BUDGET/INVALID lanes ({returned.sum()}) return the input bit-exactly: "
          f"{bool(np.all(zs[returned] == z[returned]))}")
    for i in np.flatnonzero(d_st | d_hits)[:show]:
        print(f"    lane {i}: z = {z[i].tolist()}\n      status {st[i]} vs {sj[i]}, hits "
              f"{info['deflector_hits'][i]} vs {ij['deflector_hits'][i]}, T {T[i]:.17g} vs "
              f"{Tj[i]:.17g}, iterations {info['iterations'][i]} vs {ij['iterations'][i]}")
    if timing:
        best = np.inf
        for _ in range(3):
            t0 = time.perf_counter()
            f(z)
            best = min(best, time.perf_counter() - t0)
        print(f"  numba scalar map (second call on, best of 3): {best * 1e3:.1f} ms = "
              f"{len(z) / best:.3e} maps/s")
    return zj


if __name__ == "__main__":
    import time

    import jax

    jax.config.update("jax_enable_x64", True)

    from vibrojax.drill_analysis import attractor_region_states
    from vibrojax.models.free_mass import FreeMassDrill

    if not available():
        raise SystemExit("numba is not installed")
    z0 = attractor_region_states(2**16)
    for label, model in (("FreeMassDrill()", FreeMassDrill()),
                         ("FreeMassDrill(mass_ratio=2.0)", FreeMassDrill(mass_ratio=2.0))):
        t0 = time.perf_counter()
        f = make_scalar_map(model)
        f(z0[:16])
        print(f"\n== {label}: constants and compile {time.perf_counter() - t0:.1f} s")
        z1 = _compare(f"{label}, attractor_region_states", model, z0, f, timing=True)
        _compare(f"{label}, their second step", model, z1, f)
        z = contact_states(model, 2**14)
        for step in range(3):
            z = _compare(f"{label}, contact_states, step {step + 1}", model, z, f)
