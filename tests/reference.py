"""Independent, slow, scalar mpmath reference for one step of the free-mass drill map.

This module implements ``docs/contact_rules.md`` (seed Sec. 2, corrected as in
physics.md) without importing anything from ``vibrojax``; it is used by the
tests to check the fast JAX map.  Everything is done in mpmath at
``DPS = 40`` decimal digits, treating the float inputs as exact numbers.

Algorithms (deliberately different from the fast code's safe-step iterations)
-----------------------------------------------------------------------------
Every function whose first zero is needed (the gap ``G = U - Y`` on a flight
segment, the plunger height ``U`` while the ball rests, the carried ball height
``y_c``, and ``U - h_w`` in the Zeno test) has the form

    f(t) = b0 + b1 t + b2 t^2 - k cos(psi + t).

* Band: ``f >= P - k`` with ``P = b0 + b1 t + b2 t^2``, so zeros can only lie
  where ``P <= k``; that set is found in closed form (quadratic roots) and
  everything outside it is skipped exactly.
* Inside the band, ``f'' = 2 b2 + k cos(psi + t)`` changes sign only where
  ``cos(psi + t) = -2 b2 / k`` (closed form, listed lazily in increasing order),
  so ``f'`` is monotone between consecutive such points; its zero on a piece
  (if its end values differ in sign) is found by a safeguarded Illinois
  bracketing solver.  Between consecutive critical points ``f`` is monotone, so
  the first monotone piece on which ``f`` reaches ``<= 0`` holds the first zero
  (refined by the same bracketing solver); a local minimum with
  ``0 < f <= TOUCH = 1e-30`` counts as a (grazing) touch.
* Trivial zero at the start of a leg (``f(0) = 0``): the ``TAU`` rule.  Walking
  the monotone pieces from ``t = 0``, the contact has *separated* as soon as
  ``f >= TAU = 1e-30``; zeros before that belong to the trivial zero and are
  ignored (a gap that never opened wider than 1e-30 ell is not a new contact).
  If ``f <= -TAU`` comes first, the contact is *immediate* (the bodies are
  pushed into each other at t = 0+).  This decides ``r = 0`` starts by the
  higher-order behaviour exactly as "sign of G'' or G'''" would, and it makes the
  reference immune to rounding-level perturbations of release states (CARRIED,
  LANDED outputs re-read from float64).
* Deflector bounces are resolved one by one.  The Zeno closure is checked at
  every bounce *exactly* (the first zero search above applied to
  ``U - h_w`` on ``[s, s + T_rest]`` with touch tolerance 0), so the reference
  closes at the first bounce at which the condition really holds; the fast
  code closes at the first bounce its lower bound certifies (same or later).
  Totals and the next state agree, ``deflector_hits`` may differ.
* Pinch: the sequential sub-impact sequence is iterated explicitly in mpmath
  (both kinds of sub-impact counted: 10 at mu = 10 and 38 at mu = 50 with
  alpha1 = 0.9, alpha2 = 0.7, i.e. 5 resp. 19 plunger-ball/ball-deflector
  pairs; mu = 200 never separates) until it separates or ``|v|, |q| < 1e-35
  |q0|``.  For mu >= 1e4 the explicit loop stops after ``PINCH_EXPLICIT_BIG``
  sub-impacts and the tail is summed through an eigen-decomposition
  (``mp.eig``) of the pair map.  The impulse of a non-separating pinch is
  taken from the momentum argument ``-(v0 + mu q0)``; the explicit sum is
  returned alongside as an independent check.

Decisions on points the spec leaves open (or where the reference needs a rule)
------------------------------------------------------------------------------
1. ``T_c = 1e-6`` and the GRAZING threshold ``1e-9`` are read as dimensionless
   (rad and ell*Omega) like every other quantity in that section of the doc.
2. Clipping ``r := max(r, 0)`` at input is done as a plastic ball-plunger
   contact that conserves ``Vy + mu Vx`` (so the momentum identity holds
   exactly); ``U := max(U, 0)`` moves X.  A start with ``U <= TAU`` is taken as
   the ball lying at the deflector (U := 0).
3. Stack-like inputs (``U <= tol_u``, ``|Vy|, |p| <= tol_r``): STUCK inputs
   (``eps_g + a >= A``) are returned unchanged with zero flight time; otherwise
   negative rounding residues of Vy and p are set to zero with the momentum
   going into ``deflector_impulse`` (the support takes it), and the ball rests
   from t = 0.  A plunger that then moves into the ball lands at once (q0 = 0,
   plastic) and the stack phase runs to the next release: LANDED.
4. Simultaneous three-body contacts other than the two of the doc (the plunger
   reaching the ball while the ball is within TAU of the deflector, a bounce
   while the plunger is within TAU of the deflector, a start at U = 0 with
   Vy < 0) are resolved with the same sequential pinch rule from the actual
   velocities (v, q).  A sequence that is only one ball-deflector sub-impact is
   an ordinary bounce and the step goes on.  A pinch from q0 = v0 = 0 is a
   plastic landing for every mu.
5. An *immediate* re-contact at the start of a leg (possible only with
   ``|kappa| <= kappa_tol`` or ``alpha1 = 1``) is treated as sticking: carry.
6. A status-priority choice: a plunger impact that satisfies the sticking
   predicate is STICKING even if it is also grazing.
7. ``deflector_hits`` counts explicit free-flight bounces only (not pinch
   sub-impacts, not the Zeno tail); a zero-speed arrival (ball starting at
   rest on the deflector) is not a hit.
8. ``impact_speed``: plunger impact |r-|; pinch (PINCH/LANDED/STUCK) the
   approach speed of the first sub-impact (|q0| for a landing on a resting
   ball, the common speed for a carried ball); CARRIED 0.
9. If the plunger can never come back (only possible for g + a_SI <= 0) or a
   loop exceeds its bound, the status is BUDGET with the input state back.
10. INVALID returns the input tuple unchanged (so a non-finite input comes back
    as given; nothing else can produce a NaN).
11. The output phase is ``float((phi + sigma) mod 2 pi)``; it can equal
    ``float(2 pi)`` (which is below the true 2 pi), so compare phases mod 2 pi.
12. A ball at height U <= 1e-8 (ell) moving into the deflector (Vy < -8 eps
    (1 + |Vx| + |Vy|)) is *squeezed* (docs/contact_rules.md): the gap is taken
    as closed and the sequential pinch is applied at once from (Vy, p), with
    zero flight time.  (The first version of the doc called such states
    INVALID, but the map produces them: a plunger coming down on a ball that
    bounces near the deflector shrinks the gap geometrically.)
13. ``pinch_rule`` (docs/contact_rules.md): "sequential" (default) or
    "simultaneous".  The rule applies to the two pinches that start from a
    persistent contact: the plunger landing on the resting ball (from ``_rest``)
    and the carried ball reaching the deflector (from ``_carry``).  Every other
    three-body contact (the squeezed ball, the cases of decision 4) is the
    zero-gap limit of binary impacts and keeps the sequential sequence under both
    rules.  The simultaneous outcome is found here by enumerating the four active
    sets of the 2x2 complementarity problem in mpmath (``_lcp_simultaneous``), not
    from a closed form.  A rebound that starts a Zeno sequence of such pinches
    shorter than T_C (tip on the resting ball: relative acceleration
    A cos phi - eps - a < 0; carried pair: -eps - mu (a - A cos phi)/(1 + mu) < 0)
    is closed as a plastic landing: impulse -(v0 + mu q0), energy the whole
    kinetic energy 1/2 (v0^2 + mu q0^2), then the stack phase.  The energy of a
    separating simultaneous pinch is the kinetic energy it dissipates; its
    deflector impulse is P2.
14. A ball lying on the deflector (U <= tol_u, |Vy| <= 8 eps (1 + |Vx| + |Vy|))
    starts the step at rest whatever the plunger does (docs/contact_rules.md):
    U := 0, Vy := 0 (its residue to the support).  Without this rule a tip leaving
    the resting ball slowly (a simultaneous pinch's rebound) would see the ball at
    the float64 rounding height of X - A cos phi (~1e-17) and bounce it there.
15. Zeno closure of the sequential rule (docs/contact_rules.md): a sequential pinch
    sequence (any start: resting ball, carried ball, squeeze, the cases of decision 4)
    that separates with ball speed vf and tip speed qf starts a chatter bounded by
    T_z = 4 (vf + mu qf) / (mu (1 - max(alpha1, alpha2)) |A cos phi - eps - a|) when
    A cos phi - eps - a < 0.  If T_z <= T_C (or nothing leaves, vf + mu qf <= 0) the
    pinch is closed as a plastic landing: impulse -(v0 + mu q0) in all, energy the
    sub-impact losses plus the outgoing 1/2 (vf^2 + mu qf^2), then the stack phase
    (LANDED / STUCK).  The test comes before the single-bounce rule of decision 4.
"""

from __future__ import annotations

import functools
import math

from mpmath import mp, mpf

STATUS_NAMES = ("OK", "GRAZING", "STICKING", "CARRIED", "PINCH", "LANDED", "STUCK",
                "BUDGET", "INVALID")

DPS = 40
TAU = mpf("1e-30")          # gap threshold of the trivial-zero rule (dimensionless)
TOUCH = mpf("1e-30")        # a local minimum of the gap below this is a contact
T_C = mpf("1e-6")           # chatter closure time (dimensionless)
GRAZE_FACTOR = 8            # grazing threshold on |r-|: 8 sqrt(eps) (dimensionless)
MAX_BOUNCES = 20000         # explicit deflector bounces per step (then BUDGET)
PINCH_MAX_SUB = 200000      # explicit pinch sub-impacts
PINCH_EXPLICIT_BIG = 4000   # explicit sub-impacts before the eigen tail (mu >= 1e4)
PINCH_CONV = mpf("1e-35")   # relative size at which the pinch counts as converged
PINCH_RULES = ("sequential", "simultaneous")
MAX_BRACKET_IT = 400
SQUEEZE_HEIGHT = mpf("1e-8")  # ball height (ell) below which a ball moving down is squeezed
ZENO_SKIP = 0               # tests: do not close the Zeno tail at the first n bounces

_F64_EPS = 2.220446049250313e-16


# --------------------------------------------------------------------------------------
# f(t) = b0 + b1 t + b2 t^2 - k cos(psi + t)
# --------------------------------------------------------------------------------------
class _QC:
    __slots__ = ("b0", "b1", "b2", "k", "psi")

    def __init__(self, b0, b1, b2, k, psi):
        self.b0, self.b1, self.b2, self.k, self.psi = b0, b1, b2, k, psi

    def f(self, t):
        return self.b0 + t * (self.b1 + self.b2 * t) - self.k * mp.cos(self.psi + t)

    def f1(self, t):
        return self.b1 + 2 * self.b2 * t + self.k * mp.sin(self.psi + t)

    def f2(self, t):
        return 2 * self.b2 + self.k * mp.cos(self.psi + t)

    def shift(self, s):
        """The same function in the local time t' = t - s."""
        return _QC(self.b0 + s * (self.b1 + self.b2 * s), self.b1 + 2 * self.b2 * s,
                   self.b2, self.k, self.psi + s)


def _bracket(fn, a, b, fa, fb):
    """Zero of fn in [a, b], fa and fb of opposite signs: safeguarded Illinois."""
    if fa == 0:
        return a
    if fb == 0:
        return b
    tol = mpf(2) ** (-(mp.prec - 8)) * (1 + abs(a) + abs(b))
    side = 0
    width = abs(b - a)
    for it in range(MAX_BRACKET_IT):
        if abs(b - a) <= tol:
            break
        if it % 4 == 3 and abs(b - a) > width / 4:
            c = (a + b) / 2                      # bisection safeguard
            side = 0
            width = abs(b - a)
        else:
            c = (a * fb - b * fa) / (fb - fa)
            lo, hi = (a, b) if a < b else (b, a)
            if not (lo < c < hi):
                c = (a + b) / 2
        if it % 4 == 3:
            width = abs(b - a)
        fc = fn(c)
        if fc == 0:
            return c
        if (fc > 0) == (fb > 0):
            b, fb = c, fc
            if side == -1:
                fa = fa / 2
            side = -1
        else:
            a, fa = c, fc
            if side == 1:
                fb = fb / 2
            side = 1
    return (a + b) / 2


def _band(f, T, touch):
    """Intervals of [0, T] where P(t) = b0 + b1 t + b2 t^2 <= k + touch (+ a rounding
    margin); outside them f > touch."""
    c0 = f.b0 - f.k - touch - mpf("1e-34") * (1 + abs(f.b0) + f.k)
    b1, b2 = f.b1, f.b2
    if b2 == 0:
        if b1 == 0:
            return [(mpf(0), T)] if c0 <= 0 else []
        r = -c0 / b1
        if b1 > 0:
            return [(mpf(0), min(r, T))] if r >= 0 else []
        return [(max(r, mpf(0)), T)] if r <= T else []
    disc = b1 * b1 - 4 * b2 * c0
    if disc < 0:
        return [(mpf(0), T)] if b2 < 0 else []
    sq = mp.sqrt(disc)
    qq = -(b1 + (sq if b1 >= 0 else -sq)) / 2
    if qq == 0:
        r1 = r2 = mpf(0)
    else:
        r1, r2 = qq / b2, c0 / qq
    if r1 > r2:
        r1, r2 = r2, r1
    out = []
    if b2 > 0:
        lo, hi = max(r1, mpf(0)), min(r2, T)
        if lo <= hi:
            out.append((lo, hi))
    else:
        if r1 >= 0:
            out.append((mpf(0), min(r1, T)))
        if r2 <= T:
            out.append((max(r2, mpf(0)), T))
    return [(lo, hi) for lo, hi in out if lo <= hi]


def _inflections(f, lo, hi):
    """Points of (lo, hi) where f'' = 0, increasing, generated lazily."""
    if f.k == 0:
        return
    c = -2 * f.b2 / f.k
    if abs(c) > 1:
        return
    th = mp.acos(c)
    twopi = 2 * mp.pi
    bases = sorted({th % twopi, (-th) % twopi})
    x0, x1 = f.psi + lo, f.psi + hi
    n = int(mp.floor(x0 / twopi))
    while True:
        for bse in bases:
            u = twopi * n + bse
            if u <= x0:
                continue
            if u >= x1:
                return
            yield u - f.psi
        n += 1


def _first_root(f, T, start_zero=False, touch=TOUCH):
    """First zero of f on (0, T] (f(0) > 0), or the first zero after the trivial zero
    at t = 0 when ``start_zero`` (TAU rule).  Returns (t, kind) with kind in
    {'cross', 'touch', 'immediate'} or None.  With touch = 0 it returns the first
    point where f <= 0 (used for the exact Zeno test)."""
    state = "init" if start_zero else "pos"
    for lo, hi in _band(f, T, touch):
        if state == "init" and lo > 0:
            state = "pos"          # outside the band f > touch >= TAU
        x = lo
        fx = f.f(x)
        dx = f.f1(x)
        if state == "pos" and fx <= 0:
            return (x, "cross")
        if state == "pos" and dx == 0 and f.f2(x) > 0 and fx <= touch and x > 0:
            return (x, "touch")
        for b in _chain(_inflections(f, lo, hi), hi):
            db = f.f1(b)
            if (dx > 0 > db) or (dx < 0 < db):
                c = _bracket(f.f1, x, b, dx, db)
                subs = ((c, "max" if dx > 0 else "min"), (b, None))
            else:
                subs = ((b, None),)
            for y, ext in subs:
                fy = f.f(y)
                if state == "init":
                    if fy >= TAU:
                        state = "pos"
                    elif fy <= -TAU:
                        return (mpf(0), "immediate")
                else:
                    if fy <= 0:
                        if fy == 0:
                            return (y, "touch" if ext == "min" else "cross")
                        return (_bracket(f.f, x, y, fx, fy), "cross")
                    if ext == "min" and fy <= touch:
                        return (y, "touch")
                x, fx = y, fy
            dx = db
    return None


def _chain(gen, last):
    yield from gen
    yield last


def _horizon(f):
    """A finite search end for an unbounded search: beyond it f < 0 (so the zero lies
    before it), or f > 0 for ever.  None if f > 0 everywhere beyond 0 is not excluded
    and the function is periodic (b1 = b2 = 0): one period then."""
    b0, b1, b2, k = f.b0, f.b1, f.b2, f.k
    if b2 < 0 or (b2 == 0 and b1 < 0):
        # P + k < 0 beyond the larger root
        if b2 == 0:
            return (b0 + k) / (-b1) + 1
        disc = b1 * b1 - 4 * b2 * (b0 + k)
        if disc < 0:
            return mpf(1)
        sq = mp.sqrt(disc)
        r = [(-b1 + sq) / (2 * b2), (-b1 - sq) / (2 * b2)]
        return max(max(r), mpf(0)) + 1
    if b2 == 0 and b1 == 0:
        return 2 * mp.pi + 1
    # P -> +inf: the band is bounded
    big = mpf(10) ** 12
    ivs = _band(f, big, TOUCH)
    if not ivs:
        return mpf(0)
    return ivs[-1][1]


# --------------------------------------------------------------------------------------
# The pinch
# --------------------------------------------------------------------------------------
def _pinch_iterate(mu, a1, a2, v, q, explicit_cap):
    """Explicit sequential pinch from (v, q).  Returns a dict."""
    scale = max(abs(v), abs(q))
    J = mpf(0)
    E = mpf(0)
    n = 0
    nP = 0
    only_deflector = True
    if scale == 0:
        return {"sep": False, "v": mpf(0), "q": mpf(0), "J": J, "E": E, "n": 0,
                "converged": True, "only_deflector": False, "nP": 0}
    thr = PINCH_CONV * scale
    while n < explicit_cap:
        if q - v < 0:
            P = v + mu * q
            r = q - v
            v = (P + mu * a1 * r) / (1 + mu)
            q = v - a1 * r
            nP += 1
            only_deflector = False
        elif v < 0:
            J += (1 + a2) * (-v)
            E += (1 - a2 * a2) * v * v / 2
            v = -a2 * v
        else:
            return {"sep": True, "v": v, "q": q, "J": J, "E": E, "n": n, "converged": True,
                    "only_deflector": only_deflector, "nP": nP}
        n += 1
        if abs(v) < thr and abs(q) < thr:
            return {"sep": False, "v": v, "q": q, "J": J, "E": E, "n": n, "converged": True,
                    "only_deflector": False, "nP": nP}
    return {"sep": False, "v": v, "q": q, "J": J, "E": E, "n": n, "converged": False,
            "only_deflector": False, "nP": nP}


def _pinch_eigen_tail(mu, a1, a2, v, q):
    """Tail of a non-separating pinch from a state (v, q) just before a plunger-ball
    sub-impact, summed by the eigen-decomposition of the pair map M = D P.  Returns
    (J_tail, E_tail, separates_later)."""
    P = mp.matrix([[(1 - mu * a1) / (1 + mu), mu * (1 + a1) / (1 + mu)],
                   [(1 + a1) / (1 + mu), (mu - a1) / (1 + mu)]])
    Dm = mp.matrix([[-a2, 0], [0, 1]])
    M = Dm * P
    lam, V = mp.eig(M)
    Vi = mp.inverse(V)
    s0 = mp.matrix([v, q])
    c = Vi * s0
    row = mp.matrix([[P[0, 0], P[0, 1]]]) * V     # v' after P in eigen-coordinates
    alph = [row[0, i] * c[i] for i in range(2)]
    # non-separation: real eigenvalues in (0, 1), dominant direction continuing
    if any(abs(mp.im(x)) > mpf(10) ** (-(DPS - 5)) for x in lam):
        return None
    lam = [mp.re(x) for x in lam]
    if not all(abs(x) < 1 for x in lam):
        return None
    i1 = 0 if abs(lam[0]) >= abs(lam[1]) else 1
    e1 = [mp.re(V[0, i1]), mp.re(V[1, i1])]
    if e1[1] > 0:
        e1 = [-e1[0], -e1[1]]
    # continuing cone: before P, q - v < 0; after P, v' < 0
    vp = P[0, 0] * e1[0] + P[0, 1] * e1[1]
    if not (e1[1] - e1[0] < 0 and vp < 0 and lam[i1] > 0):
        return None
    Jt = mpf(0)
    Et = mpf(0)
    for i in range(2):
        Jt += -(1 + a2) * mp.re(alph[i]) / (1 - lam[i])
        for j in range(2):
            Et += (1 - a2 * a2) / 2 * mp.re(alph[i] * alph[j]) / (1 - lam[i] * lam[j])
    return Jt, Et


def _pinch(mu, a1, a2, v0, q0, explicit_cap=None):
    """Full pinch outcome from (v0, q0) (mp).  dict(sep, v, q, J, E, n, J_explicit,
    only_deflector, tail).  ``explicit_cap`` overrides the number of explicit
    sub-impacts before the eigen tail (tests)."""
    cap = PINCH_MAX_SUB if mu < 10000 else PINCH_EXPLICIT_BIG
    if explicit_cap is not None:
        cap = int(explicit_cap)
    res = _pinch_iterate(mu, a1, a2, v0, q0, cap)
    res["J_explicit"] = res["J"]
    res["tail"] = "none"
    if res["sep"]:
        return res
    if not res["converged"]:
        v, q = res["v"], res["q"]
        # bring the state to "just before a plunger-ball sub-impact"
        if not (q - v < 0) and v < 0:
            res["J"] += (1 + a2) * (-v)
            res["E"] += (1 - a2 * a2) * v * v / 2
            v = -a2 * v
            res["n"] += 1
        tail = _pinch_eigen_tail(mu, a1, a2, v, q) if q - v < 0 else None
        if tail is None:
            # no certified tail: iterate further (bounded)
            more = _pinch_iterate(mu, a1, a2, v, q, PINCH_MAX_SUB)
            res["J"] += more["J"]
            res["E"] += more["E"]
            res["n"] += more["n"]
            if more["sep"]:
                res.update(sep=True, v=more["v"], q=more["q"])
                res["J_explicit"] = res["J"]
                return res
            res["J_explicit"] = res["J"]
        else:
            res["J_explicit"] = res["J"] + tail[0]
            res["E"] += tail[1]
            res["tail"] = "eigen"
    # non-separating: momentum argument for the impulse
    res["J"] = -(v0 + mu * q0)
    res["v"] = mpf(0)
    res["q"] = mpf(0)
    return res


@functools.lru_cache(maxsize=64)
def _pinch_unit_cached(mu, a1, a2, start):
    with mp.workdps(DPS):
        r = _pinch(mpf(mu), mpf(a1), mpf(a2), mpf(start[0]), mpf(start[1]))
    return r


def pinch_outcome(mu, alpha1, alpha2, start=(0, -1)):
    """Sequential pinch for the given direction: (v_f, q_f, impulse, energy, n_sub,
    separated).  n_sub counts sub-impacts of both kinds that were iterated
    explicitly; for a non-separating pinch (v_f, q_f) = (0, 0), the impulse is
    -(v0 + mu q0) and the energy includes the summed tail."""
    r = _pinch_unit_cached(float(mu), float(alpha1), float(alpha2),
                           (float(start[0]), float(start[1])))
    return (r["v"], r["q"], r["J"], r["E"], r["n"], r["sep"])


def pinch_details(mu, alpha1, alpha2, start=(0, -1)):
    """The full cached pinch record (includes J_explicit for the tail check)."""
    return dict(_pinch_unit_cached(float(mu), float(alpha1), float(alpha2),
                                   (float(start[0]), float(start[1]))))


def _lcp_simultaneous(mu, a1, a2, v0, q0):
    """Simultaneous pinch by enumeration of the active sets (mp).

    Impulses P1 (plunger-ball), P2 (ball-deflector) >= 0 per unit ball mass,
    v' = v0 + P2 - P1, q' = q0 + P1/mu.  Contact rates g1 = q - v, g2 = v; with the
    approach rates c_i = min(g_i, 0), an active contact (P_i > 0) leaves with
    g_i' = -alpha_i c_i, an inactive one needs g_i' >= -alpha_i c_i.  Every active
    set is tried (a linear system in the active impulses); the consistent ones are
    returned as a list of (v', q', P1, P2).
    """
    al = (a1, a2)
    c = (min(q0 - v0, mpf(0)), min(v0, mpf(0)))
    tol = mpf(10) ** (-(DPS - 8)) * (1 + abs(v0) + abs(q0)) * (1 + mu)

    def post(P1, P2):
        v = v0 + P2 - P1
        q = q0 + P1 / mu
        return v, q, (q - v, v)

    # d g_i' / d P_j (the Delassus matrix), built from post() itself
    g0 = post(mpf(0), mpf(0))[2]
    cols = [post(mpf(1), mpf(0))[2], post(mpf(0), mpf(1))[2]]
    W = [[cols[j][i] - g0[i] for j in range(2)] for i in range(2)]
    found = []
    for active in ((0, 1), (0,), (1,), ()):
        P = [mpf(0), mpf(0)]
        if active:
            M = mp.matrix([[W[i][j] for j in active] for i in active])
            rhs = mp.matrix([-al[i] * c[i] - g0[i] for i in active])
            sol = mp.lu_solve(M, rhs)
            for k, i in enumerate(active):
                P[i] = sol[k]
        v, q, g = post(P[0], P[1])
        ok = all(P[i] >= -tol for i in active)
        ok = ok and all(g[i] >= -al[i] * c[i] - tol for i in range(2) if i not in active)
        if ok:
            found.append((v, q, P[0], P[1]))
    return found


def simultaneous_pinch(mu, alpha1, alpha2, start=(0, -1)):
    """The simultaneous rule from (v0, q0) = start: (v', q', P1, P2, energy lost) as
    floats.  Raises if the complementarity problem does not have exactly one
    solution (up to degenerate active sets with a zero impulse)."""
    with mp.workdps(DPS):
        sols = _lcp_simultaneous(mpf(mu), mpf(alpha1), mpf(alpha2), mpf(start[0]),
                                 mpf(start[1]))
        if not sols:
            raise ValueError(f"no consistent active set for {start}")
        v, q, P1, P2 = sols[0]
        for other in sols[1:]:
            if any(abs(x - y) > mpf(10) ** (-(DPS - 10)) * (1 + abs(y))
                   for x, y in zip(other, sols[0])):
                raise ValueError(f"several solutions for {start}: {sols}")
        v0, q0, mu_ = mpf(start[0]), mpf(start[1]), mpf(mu)
        E = ((v0 * v0 + mu_ * q0 * q0) - (v * v + mu_ * q * q)) / 2
        return tuple(float(x) for x in (v, q, P1, P2, E))


def _simultaneous_record(m, ph, v0, q0):
    """The simultaneous pinch at phase ph from (v0, q0) (mp), with the Zeno closure of
    decision 13.  Same keys as the sequential record."""
    mu, a1, a2 = m.mu, m.a1, m.a2
    sols = _lcp_simultaneous(mu, a1, a2, v0, q0)
    if not sols:
        raise _BudgetSignal()
    vf, qf, _P1, P2 = sols[0]
    scale = abs(v0) + abs(q0)
    tiny = mpf(10) ** (-(DPS - 8)) * scale
    c = mp.cos(ph)
    close = False
    if abs(vf) <= tiny:
        # the ball stays at rest; the tip leaves it at qf and is pressed back by ks < 0
        vf = mpf(0)
        ks = m.A * c - m.g - m.a
        close = ks <= 0 and qf <= (1 - a1) * (-ks) * T_C / 2
    elif abs(qf - vf) <= tiny:
        # ball and plunger leave the deflector together; the carried pair falls back
        qf = vf
        acc = -m.g - mu * (m.a - m.A * c) / (1 + mu)
        close = acc < 0 and vf <= (1 - a2) * (-acc) * T_C / 2
    ke0 = (v0 * v0 + mu * q0 * q0) / 2
    if close:
        return {"sep": False, "v": mpf(0), "q": mpf(0), "J": -(v0 + mu * q0), "E": ke0,
                "n": 0, "only_deflector": False}
    return {"sep": True, "v": vf, "q": qf, "J": P2, "E": ke0 - (vf * vf + mu * qf * qf) / 2,
            "n": 1, "only_deflector": False}


# --------------------------------------------------------------------------------------
# One map step
# --------------------------------------------------------------------------------------
class _Model:
    def __init__(self, u0, frequency, mass_ratio, alpha1, alpha2, preload, gravity, eps,
                 pinch_rule="sequential"):
        if pinch_rule not in PINCH_RULES:
            raise ValueError(f"pinch_rule must be one of {PINCH_RULES}, got {pinch_rule!r}")
        self.rule = pinch_rule
        for name, val in (("u0", u0), ("frequency", frequency), ("mass_ratio", mass_ratio),
                          ("alpha1", alpha1), ("alpha2", alpha2), ("preload", preload),
                          ("gravity", gravity), ("eps", eps)):
            if not math.isfinite(float(val)):
                raise ValueError(f"{name} must be finite, got {val!r}")
        if u0 < 0:
            raise ValueError(f"u0 must be >= 0, got {u0!r}")
        if frequency <= 0:
            raise ValueError(f"frequency must be > 0, got {frequency!r}")
        if mass_ratio <= 0:
            raise ValueError(f"mass_ratio must be > 0, got {mass_ratio!r}")
        if not (0 <= alpha1 <= 1):
            raise ValueError(f"alpha1 must be in [0, 1], got {alpha1!r}")
        if not (0 <= alpha2 <= 1):
            raise ValueError(f"alpha2 must be in [0, 1], got {alpha2!r}")
        if gravity <= 0:
            raise ValueError(f"gravity must be > 0, got {gravity!r}")
        if eps <= 0:
            raise ValueError(f"eps must be > 0, got {eps!r}")
        self.raw = (float(u0), float(frequency), float(mass_ratio), float(alpha1),
                    float(alpha2), float(preload), float(gravity))
        self.mu = mpf(mass_ratio)
        self.a1 = mpf(alpha1)
        self.a2 = mpf(alpha2)
        self.eps = mpf(eps)
        self.Om = 2 * mp.pi * mpf(frequency)
        self.ell = mpf(u0) + (mpf(gravity) + abs(mpf(preload))) / self.Om ** 2
        self.A = mpf(u0) / self.ell
        self.g = mpf(gravity) / (self.ell * self.Om ** 2)        # epsilon of the doc
        self.a = mpf(preload) / (self.ell * self.Om ** 2)
        self.vs = self.ell * self.Om                              # velocity scale
        self.kappa_tol = 64 * self.eps * (self.A + abs(self.a))

    # sticking predicate (r >= 0 and kappa at phase phi)
    def sticking(self, r, kappa):
        return kappa < -self.kappa_tol and r <= (1 - self.a1) * abs(kappa) * T_C / 2


class _Step:
    """Mutable bookkeeping of one step (dimensionless mp)."""

    def __init__(self, m):
        self.m = m
        self.J = mpf(0)
        self.E = mpf(0)
        self.hits = 0
        self.events = []
        self.pieces = []
        self.speed = mpf(0)
        self.extra = {}


def _free_osc(m, X0, Vx, phi):
    """Plunger height U(sigma) of the free oscillator, as a _QC in sigma."""
    return _QC(X0, Vx, -(m.g + m.a) / 2, m.A, phi)


def reference_step(z, u0=10e-6, frequency=20e3, mass_ratio=200.0, alpha1=0.9, alpha2=0.7,
                   preload=10.0, gravity=9.81, eps=_F64_EPS, pinch_rule="sequential"):
    """One step of the impact map from z = (phi, x, xdot, ydot) (SI) just after a
    ball-plunger contact.  See the module docstring and docs/contact_rules.md.

    Returns a dict:
      z                 (phi_next in [0, 2 pi], x, xdot, ydot) floats, SI
      flight_time       s
      deflector_hits    explicit free-flight bounces
      deflector_impulse m/s per unit ball mass (impacts, Zeno tail, pinch, and the
                        support impulses while the ball rests / during the stack)
      deflector_energy  J/kg (impacts only)
      status            one of STATUS_NAMES
      events            D deflector impact, P plunger impact, Z Zeno closure, K pinch,
                        S stack phase, C carry, R release (from plunger or stack)
      impact_speed      m/s, see decision 8
      mp_flight         flight time in rad (mpf)
      mp_state          (phi mod 2 pi, X, Vx, Vy) dimensionless mpf, or None
      mp_impulse        deflector impulse, dimensionless mpf
      pieces            descriptors of the trajectory pieces (see sample_step)
      pre_impact, r_minus, r_plus, root_kind   (plunger impacts only) pre-impact
                        (xdot, ydot) SI, relative velocities before/after (SI),
                        'cross' or 'touch'
      pinch_sub         (pinches only) explicit sub-impacts of the pinch record
    """
    m = _Model(u0, frequency, mass_ratio, alpha1, alpha2, preload, gravity, eps, pinch_rule)
    with mp.workdps(DPS):
        try:
            return _step(m, z)
        except _BudgetSignal:
            return _result(m, _Step(m), "BUDGET", 0, 0, 0, 0, mpf(0), z_in=tuple(z))


def _result(m, st, status, phi, X, Vx, Vy, sigma, z_in=None):
    twopi = 2 * mp.pi
    if z_in is not None:
        zout = tuple(float(v) for v in z_in)
    else:
        zout = (float(phi % twopi), float(X * m.ell), float(Vx * m.vs), float(Vy * m.vs))
    return {
        "z": zout,
        "flight_time": float(sigma / m.Om),
        "deflector_hits": int(st.hits),
        "deflector_impulse": float(st.J * m.vs),
        "deflector_energy": float(st.E * m.vs ** 2),
        "status": status,
        "events": "".join(st.events),
        "impact_speed": float(abs(st.speed) * m.vs),
        "mp_flight": +sigma,
        "mp_state": (phi % twopi, X, Vx, Vy) if z_in is None else None,
        "mp_impulse": st.J,
        "pieces": st.pieces,
        **st.extra,
    }


def _step(m, z):
    st = _Step(m)
    zin = tuple(z)
    try:
        vals = [float(v) for v in zin]
    except (TypeError, ValueError):
        return _result(m, st, "INVALID", 0, 0, 0, 0, mpf(0), z_in=zin)
    if len(vals) != 4 or not all(math.isfinite(v) for v in vals):
        return _result(m, st, "INVALID", 0, 0, 0, 0, mpf(0), z_in=zin)
    twopi = 2 * mp.pi
    phi = mpf(vals[0]) % twopi
    X = mpf(vals[1]) / m.ell
    Vx = mpf(vals[2]) / m.vs
    Vy = mpf(vals[3]) / m.vs
    A, mu = m.A, m.mu
    cphi, sphi = mp.cos(phi), mp.sin(phi)
    U = X - A * cphi
    p = Vx + A * sphi
    r = p - Vy
    tol_u = mpf("1e-9") + 8 * m.eps * (1 + abs(X))
    tol_r = mpf("1e-9") + 8 * m.eps * (1 + abs(Vx) + abs(Vy))
    if U < -tol_u or r < -tol_r:
        return _result(m, st, "INVALID", 0, 0, 0, 0, mpf(0), z_in=zin)

    # ---- stack-like input ---------------------------------------------------------
    if U <= tol_u and abs(Vy) <= tol_r and abs(p) <= tol_r:
        if m.g + m.a >= A:
            st.events.append("S")
            return _result(m, st, "STUCK", 0, 0, 0, 0, mpf(0), z_in=zin)
        X = A * cphi
        U = mpf(0)
        if Vy < 0:
            st.J += -Vy
            Vy = mpf(0)
        if p < 0:
            st.J += -mu * p
            Vx = -A * sphi
            p = mpf(0)
    # squeezed ball (docs/contact_rules.md): at the deflector level and moving into
    # it -> the gap is taken as closed; _flight then resolves the pinch at once.
    vtiny = 8 * m.eps * (1 + abs(Vx) + abs(Vy))
    if U < 0 or U <= TAU or (U <= SQUEEZE_HEIGHT and Vy < -vtiny):
        X = A * cphi
        U = mpf(0)
    elif U <= tol_u and abs(Vy) <= vtiny:
        # a ball lying on the deflector (docs/contact_rules.md, input validity) starts
        # at rest; a rounding residue of Vy goes to the support (decision 14)
        X = A * cphi
        U = mpf(0)
        st.J += -Vy
        Vy = mpf(0)
    r = p - Vy
    if r < 0:
        # plastic ball-plunger contact conserving Vy + mu Vx
        d = -r
        Vx = Vx + d / (1 + mu)
        Vy = Vy - mu * d / (1 + mu)
        p = Vx + A * sphi
        r = mpf(0)
    kappa = A * cphi - m.a
    if m.sticking(r, kappa):
        return _carry(m, st, phi, X, Vx, Vy)
    return _flight(m, st, phi, X, Vx, Vy, U, r)


# ---- free flight ---------------------------------------------------------------------
def _flight(m, st, phi, X0, Vx0, Vy0, U0, r0):
    A, eps_g, a, a2 = m.A, m.g, m.a, m.a2
    Uf = _free_osc(m, X0, Vx0, phi)          # plunger height in absolute sigma

    def osc_at(s):
        return X0 + s * (Vx0 - (eps_g + a) * s / 2), Vx0 - (eps_g + a) * s

    # ball at the deflector at the start
    if U0 == 0 and Vy0 < 0:
        return _pinch_at(m, st, phi, mpf(0), Vy0, Vx0 + A * mp.sin(phi), X0, Vx0,
                         flight_start=True)
    if U0 == 0 and Vy0 == 0:
        return _rest(m, st, phi, X0, Vx0, mpf(0))

    # segment 0
    D = mp.sqrt(Vy0 * Vy0 + 2 * eps_g * U0)
    if Vy0 >= 0:
        sW = (Vy0 + D) / eps_g
    else:
        sW = 2 * U0 / (D - Vy0)
    s0 = mpf(0)
    Yb, Wb = U0, Vy0
    G = _QC(A * mp.cos(phi), Vx0 - Vy0, -a / 2, A, phi)     # gap in local time of seg 0
    v_in = D
    for seg in range(MAX_BOUNCES + 1):
        Tseg = sW - s0
        start_zero = seg == 0 or G.b0 - A * mp.cos(G.psi) <= TAU
        found = _first_root(G, Tseg, start_zero=start_zero)
        yfun = ("par", s0, Yb, Wb, eps_g)
        ufun = ("qc", Uf.b0, Uf.b1, Uf.b2, Uf.k, Uf.psi)
        if found is not None:
            t, kind = found
            sc = s0 + t
            st.pieces.append(("flight", s0, sc, yfun, ufun))
            if kind == "immediate":
                if seg == 0:
                    # pressed onto the plunger at zero relative speed: sticking
                    return _carry(m, st, phi, X0, Vx0, Vy0)
                # the plunger is at the deflector as the ball leaves it: three-body contact
                Xs, Vxs = osc_at(sc)
                return _pinch_at(m, st, phi, sc, Wb, Vxs + A * mp.sin(phi + sc), Xs, Vxs)
            # plunger impact at sc
            Xs, Vxs = osc_at(sc)
            Vyb = Wb - eps_g * t
            Yat = Yb + t * (Wb - eps_g * t / 2)
            pp = Vxs + A * mp.sin(phi + sc)
            if Yat <= TAU:
                # the ball is at the deflector: three-body contact
                return _pinch_at(m, st, phi, sc, Vyb, pp, Xs, Vxs)
            return _plunger_impact(m, st, phi, sc, Xs, Vxs, Vyb, kind)
        # deflector impact at sW
        st.pieces.append(("flight", s0, sW, yfun, ufun))
        st.hits += 1
        st.events.append("D")
        st.J += (1 + a2) * v_in
        st.E += (1 - a2 * a2) * v_in * v_in / 2
        w = a2 * v_in
        if w == 0:
            return _rest(m, st, phi, X0, Vx0, sW)
        Xs, Vxs = osc_at(sW)
        Uloc = Uf.shift(sW)
        if a2 < 1:
            Trest = 2 * w / (eps_g * (1 - a2))
            h = w * w / (2 * eps_g)
            fz = _QC(Uloc.b0 - h, Uloc.b1, Uloc.b2, Uloc.k, Uloc.psi)
            if (st.hits > ZENO_SKIP and fz.f(0) > 0
                    and _first_root(fz, Trest, start_zero=False, touch=mpf(0)) is None):
                st.events.append("Z")
                st.J += (1 + a2) * w / (1 - a2)
                st.E += w * w / 2
                st.pieces.append(("zeno", sW, sW + Trest, ("zeno", sW, w, a2, eps_g), ufun))
                return _rest(m, st, phi, X0, Vx0, sW + Trest)
        # explicit next bounce
        s0, Yb, Wb = sW, mpf(0), w
        sW = s0 + 2 * w / eps_g
        v_in = w
        G = _QC(Xs, Vxs - w, -a / 2, A, phi + s0)
    raise _BudgetSignal()


def _eval_piece_fun(d, s):
    """Evaluate a piece descriptor (ball or plunger height) at absolute sigma s."""
    kind = d[0]
    if kind == "zero":
        return mpf(0)
    if kind == "qc":
        return _QC(*d[1:]).f(s)
    if kind == "par":
        _, s0, Yb, Wb, eps_g = d
        t = s - s0
        return Yb + t * (Wb - eps_g * t / 2)
    if kind == "zeno":
        # the bounce sequence alpha2^k w closed by the Zeno rule
        _, sb, w, a2, eps_g = d
        t = s - sb
        if t <= 0:
            return mpf(0)
        arg = 1 - t * eps_g * (1 - a2) / (2 * w)
        if arg <= 0:
            return mpf(0)
        k = max(int(mp.floor(mp.log(arg) / mp.log(a2))), 0)
        tk = 2 * w * (1 - a2 ** k) / (eps_g * (1 - a2))
        loc = t - tk
        return max(mpf(0), loc * (w * a2 ** k - eps_g * loc / 2))
    raise ValueError(kind)


class _BudgetSignal(Exception):
    """A bounded loop ran out, or the plunger never comes back: status BUDGET."""


def _plunger_impact(m, st, phi, sc, Xs, Vxs, Vyb, kind):
    A, mu, a1 = m.A, m.mu, m.a1
    ph = phi + sc
    pp = Vxs + A * mp.sin(ph)
    r_raw = pp - Vyb
    rm = min(r_raw, mpf(0))
    Vx_new = Vxs - (1 + a1) * rm / (1 + mu)
    Vy_new = Vyb + mu * (1 + a1) * rm / (1 + mu)
    rp = -a1 * rm
    st.events.append("P")
    st.speed = r_raw
    st.extra["pre_impact"] = (float(Vxs * m.vs), float(Vyb * m.vs))
    st.extra["r_minus"] = float(r_raw * m.vs)
    st.extra["r_plus"] = float(rp * m.vs)
    st.extra["root_kind"] = kind
    kappa = A * mp.cos(ph) - m.a
    if m.sticking(rp, kappa):
        status = "STICKING"
    elif abs(r_raw) <= GRAZE_FACTOR * mp.sqrt(m.eps):
        status = "GRAZING"
    else:
        status = "OK"
    return _result(m, st, status, ph, Xs, Vx_new, Vy_new, sc)


# ---- ball resting on the deflector ----------------------------------------------------
def _rest(m, st, phi, X0, Vx0, sr):
    """Ball at rest on the deflector from sigma = sr; the free oscillator comes down."""
    A = m.A
    Uf = _free_osc(m, X0, Vx0, phi)
    Uloc = Uf.shift(sr)
    T = _horizon(Uloc)
    found = _first_root(Uloc, T, start_zero=Uloc.f(0) <= TAU) if T > 0 else None
    if found is None:
        raise _BudgetSignal()
    t, _kind = found
    sp = sr + t
    st.pieces.append(("rest", sr, sp, ("zero",), ("qc", Uf.b0, Uf.b1, Uf.b2, Uf.k, Uf.psi)))
    st.J += m.g * t
    Xs = X0 + sp * (Vx0 - (m.g + m.a) * sp / 2)
    Vxs = Vx0 - (m.g + m.a) * sp
    q0 = Vxs + A * mp.sin(phi + sp)
    return _pinch_at(m, st, phi, sp, mpf(0), q0, Xs, Vxs, persistent=True)


# ---- carry -----------------------------------------------------------------------------
def _carry(m, st, phi, X0, Vx0, Vy0):
    A, mu, a = m.A, m.mu, m.a
    s, c = mp.sin(phi), mp.cos(phi)
    p0 = Vx0 + A * s
    pc = (Vy0 + mu * p0) / (1 + mu)
    Vx = pc - A * s
    st.events.append("C")
    kk = A * mu / (1 + mu)
    acc = m.g + a * mu / (1 + mu)
    yc = _QC(X0 - A * c / (1 + mu), Vx + A * s / (1 + mu), -acc / 2, kk, phi)

    def Xc(sg):
        return X0 + Vx * sg - acc * sg * sg / 2 - A / (1 + mu) * (c - mp.cos(phi + sg) - sg * s)

    def Vxc(sg):
        return Vx - acc * sg - A / (1 + mu) * (mp.sin(phi + sg) - s)

    if a >= A:
        srel = None
        T = _horizon(yc)
    else:
        phrel = 2 * mp.pi - mp.acos(a / A)
        srel = (phrel - phi) % (2 * mp.pi)
        T = srel
    U0 = X0 - A * c
    found = _first_root(yc, T, start_zero=U0 <= TAU) if T > 0 else None
    if found is not None:
        t, _kind = found
        ycd = ("qc", yc.b0, yc.b1, yc.b2, yc.k, yc.psi)
        st.pieces.append(("carry", mpf(0), t, ycd, ycd))
        q0 = yc.f1(t)
        Xs = Xc(t)
        Vxs = Vxc(t)
        return _pinch_at(m, st, phi, t, q0, q0, Xs, Vxs, persistent=True)
    if srel is None:
        raise _BudgetSignal()
    ycd = ("qc", yc.b0, yc.b1, yc.b2, yc.k, yc.psi)
    st.pieces.append(("carry", mpf(0), srel, ycd, ycd))
    st.events.append("R")
    ph = phi + srel
    Xr, Vxr = Xc(srel), Vxc(srel)
    return _result(m, st, "CARRIED", ph, Xr, Vxr, Vxr + A * mp.sin(ph), srel)


# ---- pinch and stack -------------------------------------------------------------------
def _pinch_at(m, st, phi, sp, v0, q0, Xs, Vxs, flight_start=False, persistent=False):
    """Simultaneous contact of deflector, ball and plunger at sigma = sp with ball
    velocity v0 and plunger velocity q0 (U = 0).  ``persistent``: the pinch starts
    from a persistent contact (ball resting, or carried), where the pinch rule applies
    (decision 13)."""
    A, mu = m.A, m.mu
    ph = phi + sp
    if q0 - v0 < 0:
        st.speed = q0 - v0
    else:
        st.speed = v0 if v0 < 0 else mpf(0)
    # unit directions of the doc are cached per model
    sequential = not (m.rule == "simultaneous" and persistent and q0 < 0)
    if not sequential:
        rec = _simultaneous_record(m, ph, v0, q0)
        scale = mpf(1)
    elif v0 == 0 and q0 < 0:
        rec = pinch_details(m.raw[2], m.raw[3], m.raw[4], (0.0, -1.0))
        scale = -q0
    elif v0 == q0 and q0 < 0:
        rec = pinch_details(m.raw[2], m.raw[3], m.raw[4], (-1.0, -1.0))
        scale = -q0
    elif (v0 == 0 or v0 == q0) and q0 >= v0:
        # plunger touching the resting ball / carried ball touching the deflector with
        # zero normal speed: plastic landing (momentum to the support)
        rec = {"sep": False, "v": mpf(0), "q": mpf(0), "J": -(v0 + mu * q0), "E": mpf(0),
               "n": 0, "only_deflector": False}
        scale = mpf(1)
    else:
        rec = _pinch(mu, m.a1, m.a2, v0, q0)
        scale = mpf(1)
    if sequential and rec["sep"] and _chatter_closes(m, ph, rec["v"] * scale,
                                                     rec["q"] * scale):
        # decision 15: the chatter the separation starts ends within T_C -> a plastic
        # landing at once; the bodies end at rest, so the deflector takes the rest of
        # the momentum (total -(v0 + mu q0)) and the outgoing kinetic energy
        vf, qf = rec["v"] * scale, rec["q"] * scale
        st.events.append("K")
        st.events.append("L")
        st.extra["pinch_sub"] = rec["n"]
        st.J += rec["J"] * scale - (vf + mu * qf)
        st.E += rec["E"] * scale * scale + (vf * vf + mu * qf * qf) / 2
        return _stack(m, st, phi, sp)
    if rec["sep"] and rec.get("only_deflector", False) and flight_start:
        # a single bounce: an ordinary deflector impact at sigma = 0, the step goes on
        st.hits += 1
        st.events.append("D")
        vin = -v0
        st.J += (1 + m.a2) * vin
        st.E += (1 - m.a2 ** 2) * vin * vin / 2
        return _flight_after_start_bounce(m, st, phi, Xs, Vxs, m.a2 * vin)
    st.events.append("K")
    st.extra["pinch_sub"] = rec["n"]
    st.J += rec["J"] * scale
    st.E += rec["E"] * scale * scale
    if rec["sep"]:
        vf, qf = rec["v"] * scale, rec["q"] * scale
        return _result(m, st, "PINCH", ph, A * mp.cos(ph), qf - A * mp.sin(ph), vf, sp)
    return _stack(m, st, phi, sp)


def _chatter_closes(m, ph, vf, qf):
    """Decision 15: does the chatter after a separating sequential pinch at phase ph
    (ball leaving at vf >= 0, tip at qf >= vf) end within T_C?  Bound (derived in
    docs/contact_rules.md, margin 2 included): T_z = 4 (vf + mu qf) / (mu (1 - max(a1,
    a2)) |ks|) with the tip's deceleration ks = A cos ph - eps - a < 0; nothing
    outgoing always closes."""
    P = vf + m.mu * qf
    if P <= 0:
        return True
    ks = m.A * mp.cos(ph) - m.g - m.a
    rate = m.mu * (1 - max(m.a1, m.a2)) * (-ks)
    return rate > 0 and 4 * P <= rate * T_C


def _flight_after_start_bounce(m, st, phi, X0, Vx0, w):
    """Step started with the ball at the deflector moving down; it bounced at once."""
    A = m.A
    U0 = mpf(0)
    r = Vx0 + A * mp.sin(phi) - w
    return _flight(m, st, phi, X0, Vx0, w, U0, r)


def _stack(m, st, phi, sl):
    A, mu, eps_g, a = m.A, m.mu, m.g, m.a
    phl = phi + sl
    cl, sl_ = mp.cos(phl), mp.sin(phl)
    st.events.append("S")
    if eps_g + a >= A:
        return _result(m, st, "STUCK", phl, A * cl, -A * sl_, mpf(0), sl)
    if A * cl > eps_g + a:
        ss = mpf(0)
    else:
        cs = (eps_g + a) / A
        phr = 2 * mp.pi - mp.acos(max(min(cs, mpf(1)), mpf(-1)))
        ss = (phr - phl) % (2 * mp.pi)
    st.J += (eps_g + mu * (eps_g + a)) * ss - mu * A * (mp.sin(phl + ss) - sl_)
    st.pieces.append(("stack", sl, sl + ss, ("zero",), ("zero",)))
    st.events.append("R")
    ph = phl + ss
    return _result(m, st, "LANDED", ph, A * mp.cos(ph), -A * mp.sin(ph), mpf(0), sl + ss)


# --------------------------------------------------------------------------------------
def sample_step(res, n=16):
    """Samples (sigma, y, u) (dimensionless mp: ball height, plunger height) along
    every piece of a step result, n points per piece including both ends."""
    out = []
    with mp.workdps(DPS):
        for kind, s0, s1, yfun, ufun in res["pieces"]:
            for i in range(n):
                s = s0 + (s1 - s0) * i / (n - 1)
                out.append((kind, s, _eval_piece_fun(yfun, s), _eval_piece_fun(ufun, s)))
    return out


def reference_orbit(z0, n, **params):
    """n reference steps from z0; stops early at BUDGET or INVALID."""
    out = []
    z = tuple(z0)
    for _ in range(int(n)):
        res = reference_step(z, **params)
        out.append(res)
        if res["status"] in ("BUDGET", "INVALID"):
            break
        z = res["z"]
    return out
