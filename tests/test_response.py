"""vibrojax.response: linear response of a smoothed transfer operator (issue 8, part 2).

Every expected value comes from outside the code under test: a closed-form linear response
of an expanding circle map (derived below), scipy quadrature of the kick's density, a dense
numpy eigen-decomposition, and central finite differences of the forward pipeline."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import integrate
from scipy.stats import norm

import vibrojax as vj
from vibrojax import response
from vibrojax.response import closed_classes, linear_response, smoothed_transition, stationary

CIRCLE = vj.BoxGrid([0.0], [1.0], [True])
#: (0, 1) periodic times (-0.55, 0.55): the skew map below leaks through the y edges.
STRIP = vj.BoxGrid([0.0, -0.55], [1.0, 0.55], [True, False])


def circle(z, th):
    """T_theta(x) = 2x + theta_a sin(4 pi x) + theta_b (mod 1: the grid is periodic)."""
    return 2.0 * z + th["a"] * jnp.sin(4.0 * jnp.pi * z) + th["b"]


def cos1(z, th):
    return jnp.cos(2.0 * jnp.pi * z[0])


def cos_step(z, th):
    """A per-step observable that evaluates the map itself: A(T_theta(z))."""
    return jnp.cos(2.0 * jnp.pi * circle(z, th)[0])


def cos_step_image(z, fz, th):
    return jnp.cos(2.0 * jnp.pi * fz[0])


def circle_aux(z, th):
    """The circle map returning (image, aux), aux a dict of per-state values."""
    y = circle(z, th)
    return y, {"c": jnp.cos(2.0 * jnp.pi * y[0])}


def aux_obs(z, out, th):
    return out[1]["c"]


def one_plus_cos(z, th):
    return 1.0 + jnp.cos(2.0 * jnp.pi * z[0])


def two_plus_cos(z, th):
    return 2.0 + jnp.cos(2.0 * jnp.pi * z[0])


def skew(z, th):
    """An expanding circle map driving a contraction: (x, y) -> (2x + a sin 2 pi x + y/10,
    y/2 + b cos 2 pi x)."""
    x, y = z[0], z[1]
    return jnp.stack([2.0 * x + th["a"] * jnp.sin(2.0 * jnp.pi * x) + 0.1 * y,
                      0.5 * y + th["b"] * jnp.cos(2.0 * jnp.pi * x)])


def skew_rows(Z, th):
    return jax.vmap(skew, in_axes=(0, None))(Z, th)


def skew_obs(z, th):
    return z[1] ** 2 + jnp.cos(2.0 * jnp.pi * z[0])


def skew_obs_rows(Z, th):
    return Z[:, 1] ** 2 + jnp.cos(2.0 * jnp.pi * Z[:, 0])


def skew_per(z, th):
    """A theta-dependent per-step quantity (it evaluates the map)."""
    return 1.5 + jnp.sin(2.0 * jnp.pi * skew(z, th)[0])


def skew_per_rows(Z, th):
    return 1.5 + jnp.sin(2.0 * jnp.pi * skew_rows(Z, th)[:, 0])


THETA0 = {"a": 0.0, "b": 0.0}
SKEW_THETA = {"a": 0.05, "b": 0.3}


def kick_density(R=3.0):
    """The kick's density in units of sigma, (phi(u) - phi(R))_+ / Z on [-R, R], with Z by
    quadrature."""
    p = lambda u: max(norm.pdf(u) - norm.pdf(R), 0.0)
    Z = integrate.quad(p, -R, R)[0]
    return lambda u: p(u) / Z


def kick_cos(sigma, R=3.0):
    """chi(sigma) = E[cos(2 pi xi)] for the kick xi (quadrature)."""
    p = kick_density(R)
    return integrate.quad(lambda u: math.cos(2 * math.pi * sigma * u) * p(u), -R, R)[0]


# --------------------------------------------------------------------------- 1. closed form


def test_circle_map_closed_form_as_boxes_and_smoothing_shrink(capsys):
    """Closed-form linear response of T_theta(x) = 2x + a sin(4 pi x) + b mod 1 at theta = 0.

    Derivation. Write T_theta = Phi_theta o T_0, T_0(x) = 2x, Phi_theta(y) = y + a X(y) + b with
    X(y) = sin(2 pi y) (X(2x) = sin 4 pi x). The transfer operator factors, L_theta =
    L_Phi L_0, and to first order L_Phi g = g - (a X + b) g' ... precisely d/da L_Phi g =
    -(X g)', d/db L_Phi g = -g'. L_0 fixes the density rho_0 = 1, so differentiating
    rho = L_theta rho gives d rho = L_0 d rho - (X rho_0)' da, i.e. d rho/da =
    -sum_n L_0^n X' = -2 pi sum_n L_0^n cos(2 pi y). L_0 e^{2 pi i k y} = e^{pi i k y}
    for even k and 0 for odd k, so L_0 cos(2 pi y) = 0 and only n = 0 is left:
    d rho/da = -2 pi cos(2 pi y). Hence for A = cos(2 pi x)

        dE[A]/da = -2 pi int cos^2(2 pi y) dy = -pi,          dE[A]/db = -int A' = 0,

    (Ruelle's sum_n int X (A o T_0^n)' with only n = 0 surviving). With the kick xi after
    each step, L = G L_theta with G multiplying mode k by E[e^{2 pi i k xi}]; G fixes
    rho_0 = 1 and damps mode 1 by chi = E[cos 2 pi xi], so the smoothed system has exactly
    dE[A]/da = -pi chi(sigma) (chi by quadrature of the kick's density; 1 - chi is about
    2 pi^2 sigma^2). The Ulam discretisation adds an error set by the test points per box
    and the smoothing in box widths (not by the depth). So at a fixed smoothing of 2 box
    widths (sigma = 2 h shrinking with the boxes) and 8 points per box:

        depth  sigma      rel. error vs -pi   (vs -pi chi)
          6    3.1e-2       1.8e-2             7.8e-4
          8    7.8e-3       1.1e-3             3.2e-5
         10    2.0e-3       5.4e-5             1.5e-5

    The ratio case: with ``per`` B = 2 + cos 2 pi x and A = 1 + cos 2 pi x, E[A] = 1,
    E[B] = 2 and dE[A] = dE[B] = -pi chi, so d(E[A]/E[B])/da = (2 dE[A] - dE[B]) / 4 =
    -pi chi / 4, and 0 in b.
    """
    rows = []
    for depth in (6, 8, 10):
        boxes = CIRCLE.full(depth)
        r = linear_response(circle, THETA0, boxes, cos1, points=vj.UniformGrid(8),
                            smoothing=2.0)
        chi = kick_cos(2.0 / 2**depth)
        err = abs(r.grad["a"] / -math.pi - 1.0)
        err_chi = abs(r.grad["a"] / (-math.pi * chi) - 1.0)
        rows.append((depth, err, err_chi))
        assert abs(r.mean) < 1e-12  # the box means of cos cancel exactly: E[A] = 0
        assert abs(r.grad["b"]) < 1e-9
        assert r.escape == 0.0 and r.measure.shape == (2**depth,)
        np.testing.assert_allclose(r.measure, 2.0**-depth, rtol=1e-9)  # doubly stochastic
        assert err_chi < 1e-3  # the smoothing bias is the closed form's, to Ulam error
    with capsys.disabled():
        print("\n depth  rel.err vs -pi  vs -pi chi(sigma)")
        for depth, err, err_chi in rows:
            print(f"  {depth:3d}     {err:.2e}        {err_chi:.2e}")
    errs = [e for _, e, _ in rows]
    assert errs[0] > errs[1] > errs[2]
    assert errs[-1] <= 1e-3
    assert errs[0] > 1e-2  # the coarsest is visibly biased by its smoothing

    boxes = CIRCLE.full(10)
    r = linear_response(circle, THETA0, boxes, one_plus_cos, per=two_plus_cos,
                        points=vj.UniformGrid(8), smoothing=2.0)
    chi = kick_cos(2.0 / 2**10)
    assert r.mean == pytest.approx(0.5, abs=1e-12)
    assert (r.numerator, r.denominator) == pytest.approx((1.0, 2.0), abs=1e-12)
    assert r.grad["a"] == pytest.approx(-math.pi * chi / 4.0, rel=1e-4)
    assert abs(r.grad["b"]) < 1e-9


def test_per_step_observable_that_evaluates_the_map():
    """A per-step observable a(z) = A(T_theta(z)), A = cos 2 pi x. At theta = 0 with
    rho = rho_theta: d/da int A(T_theta x) rho dx = int A(T_0 x) d rho + int A'(T_0 x)
    X(T_0 x) dx. The first term is int cos(4 pi x) (-2 pi chi cos 2 pi x) dx = 0; the second
    is int A'(y) X(y) dy = -2 pi int sin^2(2 pi y) dy = -pi (T_0 preserves Lebesgue
    measure), with no smoothing factor. In b: int A'(y) dy = 0. The observable's own theta
    path carries the whole answer here (a pipeline that ignored it would give 0). The
    image-reusing forms (``uses_image``, with and without ``has_aux``) give the same
    numbers."""
    boxes = CIRCLE.full(8)
    kw = {"points": vj.UniformGrid(8), "smoothing": 2.0}
    r = linear_response(circle, THETA0, boxes, cos_step, **kw)
    assert r.grad["a"] == pytest.approx(-math.pi, rel=1e-6)
    assert abs(r.grad["b"]) < 1e-9
    r2 = linear_response(circle, THETA0, boxes, cos_step_image, uses_image=True, **kw)
    assert r2.mean == pytest.approx(r.mean, abs=1e-14)
    assert r2.grad["a"] == pytest.approx(r.grad["a"], rel=1e-12)
    r3 = linear_response(circle_aux, THETA0, boxes, aux_obs, uses_image=True, has_aux=True,
                         **kw)
    assert r3.grad["a"] == pytest.approx(r.grad["a"], rel=1e-12)


# --------------------------------------------------------------------------- the kernel


def _reference_transition(grid, boxes, X, Y, s, R=3.0):
    """P (dense, rows renormalised) and per-box escape by quadrature of the kick density
    over every box of ``boxes`` and every periodic copy (no window, no truncation logic)."""
    p = kick_density(R)
    h = grid.width(boxes.depth)
    sig = s * h
    lo_all = boxes.centers() - h / 2
    N, K, n = X.shape
    mass = np.zeros((N, N))
    for i in range(N):
        for k in range(K):
            y = Y[i, k]
            for j in range(N):
                prob = 1.0
                for d in range(n):
                    L = grid.upper[d] - grid.lower[d]
                    shifts = range(-3, 4) if grid.periodic[d] else [0]
                    pd = 0.0
                    for m in shifts:
                        a = (lo_all[j, d] + m * L - y[d]) / sig[d]
                        b = a + h[d] / sig[d]
                        a, b = max(a, -R), min(b, R)
                        if b > a:
                            pd += integrate.quad(p, a, b, epsabs=1e-14, epsrel=1e-13)[0]
                    prob *= pd
                mass[i, j] += prob
    kept = mass.sum(axis=1)
    return mass / kept[:, None], 1.0 - kept / K


def test_smoothed_transition_against_quadrature_periodic_wrap():
    """8 boxes on the circle with a kick of 1.5 box widths: the 11-box window wraps onto
    itself, so several offsets land in one box and must be summed."""
    boxes = CIRCLE.full(3)
    th = {"a": 0.07, "b": 0.01}
    pts = vj.UniformGrid(2)
    X = pts(boxes)
    Y = 2.0 * X + th["a"] * np.sin(4 * np.pi * X) + th["b"]
    P, esc = smoothed_transition(circle, th, boxes, points=pts, smoothing=1.5)
    Pref, esc_ref = _reference_transition(CIRCLE, boxes, X, Y, np.array([1.5]))
    np.testing.assert_allclose(P.toarray(), Pref, atol=1e-12)
    np.testing.assert_allclose(esc, esc_ref, atol=1e-12)
    np.testing.assert_allclose(esc, 0.0, atol=1e-14)


def test_smoothed_transition_against_quadrature_with_escape():
    """A 4 x 4 strip, periodic in x only, with three boxes removed: kicked mass beyond the
    y edges or into the removed boxes is lost, and the rows are renormalised over the rest."""
    full = STRIP.full(4)
    boxes = full.select(np.setdiff1d(np.arange(16), [5, 6, 11]))
    pts = vj.UniformGrid(2)
    X = pts(boxes)
    x, y = X[..., 0], X[..., 1]
    a, b = SKEW_THETA["a"], SKEW_THETA["b"]
    Y = np.stack([2 * x + a * np.sin(2 * np.pi * x) + 0.1 * y,
                  0.5 * y + b * np.cos(2 * np.pi * x)], axis=-1)
    s = np.array([0.6, 0.8])
    P, esc = smoothed_transition(skew, SKEW_THETA, boxes, points=pts, smoothing=s)
    Pref, esc_ref = _reference_transition(STRIP, boxes, X, Y, s)
    np.testing.assert_allclose(P.toarray(), Pref, atol=1e-12)
    np.testing.assert_allclose(esc, esc_ref, atol=1e-12)
    assert esc.max() > 0.05  # the test does exercise the loss
    np.testing.assert_allclose(np.asarray(P.sum(axis=1)).ravel(), 1.0, atol=1e-13)


# --------------------------------------------------------------------------- 2. the solve


def _random_chain(rng, n=7):
    """COO data of an irreducible chain (a cycle plus random entries), with duplicates and a
    zero padding entry, as the pipeline produces."""
    rows = np.concatenate([np.arange(n), rng.integers(0, n, 3 * n), [0, 3]])
    cols = np.concatenate([(np.arange(n) + 1) % n, rng.integers(0, n, 3 * n), [0, 3]])
    vals = np.concatenate([rng.uniform(0.2, 1.0, 4 * n), [0.0, 0.4]])
    return rows, cols, vals


def _dense_pi(rows, cols, vals, n):
    """Left Perron vector of the row-normalised dense matrix, by numpy.linalg.eig."""
    A = np.zeros((n, n))
    np.add.at(A, (rows, cols), vals)
    P = A / A.sum(axis=1, keepdims=True)
    w, V = np.linalg.eig(P.T)
    v = np.real(V[:, np.argmin(np.abs(w - 1.0))])
    return v / v.sum()


@pytest.mark.parametrize("solver", ["gmres", "lu"])
def test_stationary_against_dense_eigenvector_and_finite_differences(solver, monkeypatch):
    """pi and the custom_vjp gradient of c . pi against numpy's eigenvector and central
    differences of it, through either host solver (an unreachable GMRES tolerance forces
    the sparse-LU fallback)."""
    if solver == "lu":
        monkeypatch.setattr(response, "GMRES_RTOL", 1e-300)
    rng = np.random.default_rng(3)
    n = 7
    rows, cols, vals = _random_chain(rng, n)
    c = rng.normal(size=n)
    pi = np.asarray(stationary(jnp.asarray(rows), jnp.asarray(cols), jnp.asarray(vals), n))
    np.testing.assert_allclose(pi, _dense_pi(rows, cols, vals, n), atol=1e-13)

    grad = jax.jit(jax.grad(lambda v: stationary(jnp.asarray(rows), jnp.asarray(cols), v, n)
                            @ jnp.asarray(c)))(jnp.asarray(vals))
    fd = np.zeros(vals.size)
    eps = 1e-6
    for k in range(vals.size):
        e = np.zeros(vals.size)
        e[k] = eps
        fd[k] = (_dense_pi(rows, cols, vals + e, n) @ c
                 - _dense_pi(rows, cols, vals - e, n) @ c) / (2 * eps)
    np.testing.assert_allclose(np.asarray(grad), fd, rtol=1e-6, atol=1e-9)
    assert np.abs(fd).max() > 1e-2


def test_stationary_nan_for_two_closed_classes():
    # boxes {0, 1} and {2, 3} do not communicate: I - P + 1 v is singular
    rows, cols = np.array([0, 1, 2, 3, 0]), np.array([1, 0, 3, 2, 0])
    vals = np.ones(5)
    A = np.zeros((4, 4))
    np.add.at(A, (rows, cols), vals)
    assert closed_classes(A) == 2
    pi = stationary(jnp.asarray(rows), jnp.asarray(cols), jnp.asarray(vals), 4)
    assert np.all(np.isnan(np.asarray(pi)))


# --------------------------------------------------------------------------- 3. whole gradient


@pytest.mark.slow
def test_gradient_matches_finite_differences_of_the_mean():
    """The full pipeline's gradient (a dict theta, a ratio with a theta-dependent ``per``,
    mass leaking through the y edges) against central differences of its own mean."""
    boxes = STRIP.full(10)
    kw = {"points": vj.UniformGrid(4), "smoothing": 0.5, "per": skew_per}
    r = linear_response(skew, SKEW_THETA, boxes, skew_obs, **kw)
    assert 1e-3 < r.escape < 0.05
    eps = 1e-5
    for key in SKEW_THETA:
        tp, tm = dict(SKEW_THETA), dict(SKEW_THETA)
        tp[key] += eps
        tm[key] -= eps
        fp = linear_response(skew, tp, boxes, skew_obs, gradient=False, **kw).mean
        fm = linear_response(skew, tm, boxes, skew_obs, gradient=False, **kw).mean
        fd = (fp - fm) / (2 * eps)
        assert r.grad[key] == pytest.approx(fd, rel=1e-5), key
        assert abs(fd) > 0.05
    # forward-mode map derivatives and the batched map give the same numbers
    rf = linear_response(skew, SKEW_THETA, boxes, skew_obs, mode="forward", **kw)
    kwb = dict(kw, per=skew_per_rows)
    rb = linear_response(skew_rows, SKEW_THETA, boxes, skew_obs_rows, batched=True, chunk=5000,
                         **kwb)
    for key in SKEW_THETA:
        assert rf.grad[key] == pytest.approx(r.grad[key], rel=1e-10)
        assert rb.grad[key] == pytest.approx(r.grad[key], rel=1e-10)
    assert rb.mean == pytest.approx(r.mean, rel=1e-12)


# --------------------------------------------------------------------------- 4. errors


def two_traps(z, th):
    """Each half of [0, 1) contracts onto its own fixed point: two invariant sets."""
    c = jnp.where(z < 0.5, 0.25, 0.75)
    return c + th["k"] * (z - c)


# --------------------------------------------------------------------------- maps that jump


def jump(z, th):
    """The doubling map with a jump that moves with c: T_c(x) = 2x + 1/4 [x >= c] mod 1."""
    return 2.0 * z + 0.25 * (z[0] >= th["c"])


def test_randomized_gradient_agrees_with_the_closed_form_on_a_smooth_map():
    """The randomized-parameter gradient needs no derivative of f and is unbiased for the
    chain with noisy parameters; on the circle map (smooth in theta, so the noise only adds
    O(sigma^2)) it must reproduce -pi chi(sigma) of the closed form above within its own
    standard errors, and those must be small enough to tell -pi from 0."""
    boxes = CIRCLE.full(10)
    r = linear_response(circle, THETA0, boxes, cos1, points=vj.UniformGrid(16), smoothing=2.0,
                        parameter_smoothing={"a": 0.05, "b": 0.05})
    exact = -math.pi * kick_cos(2.0 / 2**10)
    assert r.grad_stderr["a"] < 0.1 * math.pi
    assert abs(r.grad["a"] - exact) < 4.0 * r.grad_stderr["a"]
    assert abs(r.grad["b"]) < 4.0 * r.grad_stderr["b"]
    assert r.parameter_smoothing == {"a": 0.05, "b": 0.05}
    # the mean is the noise-free chain's, as without the option
    r0 = linear_response(circle, THETA0, boxes, cos1, points=vj.UniformGrid(16), smoothing=2.0,
                         gradient=False)
    assert r.mean == pytest.approx(r0.mean, abs=1e-12)
    np.testing.assert_allclose(r.measure, r0.measure, rtol=1e-10)


@pytest.mark.slow
def test_randomized_gradient_sees_the_jump_the_pathwise_one_misses():
    """T_c is flat in c except at the jump x = c, so the pathwise gradient is exactly 0 while
    the stationary average moves: mass crosses the jump. Reference: central differences of
    the whole smoothed pipeline with 4096 test points per box (a crossing every 4e-6 in c,
    so a step of 1e-3 moves hundreds; converged: steps 3e-3, 1e-3, 3e-4 gave 1.818, 1.824,
    1.819). The randomized gradient (2048 points per box, noise 2e-3) must agree within 4
    standard errors, and those must be small enough that 0 is excluded."""
    boxes = CIRCLE.full(6)
    kw = {"smoothing": 1.0}

    def mean(c):
        return linear_response(jump, {"c": c}, boxes, cos1, points=vj.UniformGrid(4096),
                               gradient=False, **kw).mean

    h = 1e-3
    ref = (mean(0.4 + h) - mean(0.4 - h)) / (2 * h)
    assert abs(ref) > 1.0
    path = linear_response(jump, {"c": 0.4}, boxes, cos1, points=vj.UniformGrid(64), **kw)
    assert path.grad["c"] == 0.0 and path.grad_stderr is None
    r = linear_response(jump, {"c": 0.4}, boxes, cos1, points=vj.UniformGrid(2048),
                        parameter_smoothing={"c": 2e-3}, **kw)
    assert r.grad_stderr["c"] < 0.2 * abs(ref)
    assert abs(r.grad["c"] - ref) < 4.0 * r.grad_stderr["c"]


def circle_rows(Z, th):
    """The circle map on a batch; th's leaves may be scalars or one value per row."""
    a, b = th["a"], th["b"]
    return 2.0 * Z + (a * jnp.sin(4.0 * jnp.pi * Z[:, 0]) + b)[:, None]


def cos_rows(Z, th):
    return jnp.cos(2.0 * jnp.pi * Z[:, 0])


def test_lane_parameters_give_the_same_randomized_gradient():
    """A batched f that takes one parameter set per row (lane_parameters) makes the two
    extra passes batched calls instead of a vmap over single states: the same numbers."""
    boxes = CIRCLE.full(8)
    kw = {"points": vj.UniformGrid(8), "smoothing": 2.0,
          "parameter_smoothing": {"a": 0.05, "b": 0.05}}
    th = {"a": 0.02, "b": 0.0}
    r1 = linear_response(circle, th, boxes, cos1, **kw)
    r2 = linear_response(circle_rows, th, boxes, cos_rows, batched=True, lane_parameters=True,
                         **kw)
    for k in ("a", "b"):
        assert r2.grad[k] == pytest.approx(r1.grad[k], rel=1e-9, abs=1e-12)
        assert r2.grad_stderr[k] == pytest.approx(r1.grad_stderr[k], rel=1e-9)
    with pytest.raises(ValueError, match="batched"):
        linear_response(circle, th, boxes, cos1, lane_parameters=True, **kw)


def test_randomized_gradient_errors_and_zero_noise():
    boxes = CIRCLE.full(6)
    for bad in (0.0, -0.1, np.nan, {"a": 0.1}, {"a": -0.1, "b": 0.1}):
        with pytest.raises(ValueError, match="parameter_smoothing"):
            linear_response(circle, THETA0, boxes, cos1, parameter_smoothing=bad)
    # relative noise on a zero parameter is zero noise: that entry is not estimated (NaN)
    r = linear_response(circle, {"a": 0.1, "b": 0.0}, boxes, cos1, parameter_smoothing=0.05)
    assert np.isnan(r.grad["b"]) and np.isfinite(r.grad["a"])


def test_unique_pairs_is_numpy_unique(monkeypatch):
    rng = np.random.default_rng(3)
    n = 300
    pair = rng.integers(0, n * n, 50_000) // 7 * 7  # duplicates and gaps
    ref_u, ref_i = np.unique(pair, return_inverse=True)
    for limit in (response.BITMAP_PAIRS, 0):  # the bitmap, then the sort
        monkeypatch.setattr(response, "BITMAP_PAIRS", limit)
        u, i = response._unique_pairs(pair, n)
        np.testing.assert_array_equal(u, ref_u)
        np.testing.assert_array_equal(i, ref_i)


def test_errors():
    boxes = CIRCLE.full(6)
    for bad in (0.0, -1.0, np.nan, [0.5, 0.5]):
        with pytest.raises(ValueError, match="smoothing"):
            linear_response(circle, THETA0, boxes, cos1, smoothing=bad)
    with pytest.raises(ValueError, match="must map shape"):
        linear_response(lambda z, th: jnp.concatenate([z, z]), THETA0, boxes, cos1)
    with pytest.raises(ValueError, match="scalar"):
        linear_response(circle, THETA0, boxes, lambda z, th: jnp.stack([z[0], z[0]]))
    with pytest.raises(ValueError, match="per"):
        linear_response(circle, THETA0, boxes, cos1, per=lambda z, th: z)
    with pytest.raises(ValueError, match="BoxSet"):
        linear_response(circle, THETA0, np.arange(4), cos1)
    with pytest.raises(ValueError, match="points"):
        linear_response(circle, THETA0, boxes, cos1, points=vj.Adaptive())
    with pytest.raises(ValueError, match="mode"):
        linear_response(circle, THETA0, boxes, cos1, mode="sideways")
    line = vj.BoxGrid([0.0], [1.0])
    with pytest.raises(ValueError, match="closed classes"):
        linear_response(two_traps, {"k": 0.3}, line.full(6), cos1, smoothing=0.5)
    with pytest.raises(ValueError, match="keep no mass"):
        linear_response(lambda z, th: z * jnp.nan, THETA0, boxes, cos1)
    with pytest.raises(ValueError, match="not finite"):
        linear_response(circle, THETA0, boxes, lambda z, th: jnp.log(z[0] - 0.5))


# --------------------------------------------------------------------------- cost (measured)


def _cost_table(repeats=9):
    """Wall time of the gradient against the forward pipeline alone (medians, warm caches):
    ``.venv/bin/python tests/test_response.py``. Measured, not asserted (a shared machine)."""
    import time

    jax.config.update("jax_enable_x64", True)
    cases = {
        "circle, depth 12, 16 points, s = 2": (
            circle, THETA0, CIRCLE.full(12), cos1,
            {"points": vj.UniformGrid(16), "smoothing": 2.0}),
        "skew 2-D, depth 12, 16 points, s = 0.5, per": (
            skew, SKEW_THETA, STRIP.full(12), skew_obs,
            {"points": vj.UniformGrid(4), "smoothing": 0.5, "per": skew_per}),
    }

    def median(fn):
        fn()
        ts = []
        for _ in range(repeats):
            t = time.perf_counter()
            fn()
            ts.append(time.perf_counter() - t)
        return float(np.median(ts))

    for name, (f, th, boxes, obs, kw) in cases.items():
        t0 = median(lambda: linear_response(f, th, boxes, obs, gradient=False, **kw))  # noqa: B023
        t1 = median(lambda: linear_response(f, th, boxes, obs, **kw))  # noqa: B023
        t2 = median(lambda: linear_response(f, th, boxes, obs, mode="forward", **kw))  # noqa: B023
        print(f"{name}: forward {t0 * 1e3:.0f} ms; gradient (reverse) {t1 * 1e3:.0f} ms = "
              f"{t1 / t0:.2f} forwards; gradient (forward mode) {t2 / t0:.2f} forwards")


if __name__ == "__main__":
    _cost_table()


# ------------------------------------------- escape and gradient of a map with a closed form


def to_point(z, th):
    """States below 1/2 map to the point c, the others to 1/2: each row of P is the kick's
    distribution about c or about 1/2 (which keeps all its mass)."""
    return jnp.zeros_like(z) + jnp.where(z < 0.5, th["c"], 0.5)


def identity_obs(z, th):
    return z[0]


def constant_map_closed_form(c=0.02, depth=5, R=3.0):
    """to_point on [0, 1) (not periodic), 2^depth boxes, kick sigma = one box width h: the
    rows of the boxes below 1/2 are q_j / kept, q_j = int over box j of the kick density
    about c; the boxes that hold that mass lie below 1/2, so they are the one closed class,
    pi = q / kept (the boxes about 1/2 are transient: the ones below 1/2 send their mass
    to c), and the escape per step in stationarity is that of a box below 1/2 (the mass
    kicked below 0), 1 - kept = 1 - int_{-c/h}^R p, while half the boxes lose nothing (so
    the average over boxes is not the escape). The mean
    of a(z) = z is sum_j pi_j x_j (box centres), and its derivative in c follows from
    d q_j / dc = (p(u_lo) - p(u_hi)) / h (Leibniz); p and the integrals by scipy
    quadrature of the kick density (independent of the package's kernel). Returns
    (boxes, escape, pi, mean, grad)."""
    boxes = vj.BoxGrid([0.0], [1.0]).full(depth)
    h = 1.0 / 2**depth
    p = kick_density(R)
    lo = np.arange(2**depth) * h
    u_lo, u_hi = np.clip((lo - c) / h, -R, R), np.clip((lo + h - c) / h, -R, R)
    q = np.array([integrate.quad(p, a, b, epsabs=1e-14)[0] if b > a else 0.0
                  for a, b in zip(u_lo, u_hi, strict=True)])
    kept = integrate.quad(p, -c / h, R, epsabs=1e-14)[0]
    assert q.sum() == pytest.approx(kept, abs=1e-12) and 0.2 < 1 - kept < 0.4
    pi = q / kept
    x = lo + h / 2

    def edge(u):  # the density, 0 outside [-R, R]
        return p(u) if abs(u) < R else 0.0

    dq = np.array([(edge(a) - edge(b)) / h for a, b in zip((lo - c) / h, (lo + h - c) / h,
                                                           strict=True)])
    grad = x @ (dq * kept - q * edge(-c / h) / h) / kept**2
    assert abs(grad) > 0.3  # the mean moves about half as fast as c: mass lost at 0
    return boxes, 1 - kept, pi, x @ pi, grad


def test_escape_without_gradient_of_a_constant_map_in_closed_form():
    """linear_response without a gradient on to_point (constant_map_closed_form): escape,
    measure and mean (32 boxes x 16 points: few, yet both kinds of row, the leaking and the
    closed; ~2 s, mostly the kernel's compile, no vjp)."""
    boxes, escape, pi, mean, _ = constant_map_closed_form()
    r = linear_response(to_point, {"c": 0.02}, boxes, identity_obs, points=vj.UniformGrid(16),
                        smoothing=1.0, gradient=False)
    assert r.escape == pytest.approx(escape, abs=1e-12)
    assert r.mean == pytest.approx(mean, abs=1e-12)
    np.testing.assert_allclose(r.measure, pi, atol=1e-12)


def test_randomized_escape_and_gradient_of_a_constant_map_in_closed_form():
    """The randomized-parameter estimator on the constant map (constant_map_closed_form)
    reports the noise-free chain's escape (the mass its K own test points lose, not the
    ghost images'), measure and mean; its gradient agrees with the closed form within 4 of
    its standard errors, which are small enough to tell it from 0 (32 x 16 points; only
    the 4 boxes that hold mass contribute, so ~17 %; over 20 seeds the estimates averaged
    to the closed form within their spread)."""
    boxes, escape, pi, mean, grad = constant_map_closed_form()
    r = linear_response(to_point, {"c": 0.02}, boxes, identity_obs, points=vj.UniformGrid(16),
                        smoothing=1.0, parameter_smoothing={"c": 1e-3})
    assert r.escape == pytest.approx(escape, abs=1e-12)
    assert r.mean == pytest.approx(mean, abs=1e-12)
    np.testing.assert_allclose(r.measure, pi, atol=1e-12)
    assert r.grad_stderr["c"] < 0.25 * abs(grad)
    assert abs(r.grad["c"] - grad) < 4 * r.grad_stderr["c"]
