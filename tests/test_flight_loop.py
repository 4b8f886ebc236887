"""The impact map's lean flight loop (`free_mass.legs`: flights and deflector bounces on
few arrays, the other legs handed to the general machine) against the general leg machine
alone (`run_legs`, every leg kind in one loop, as the map ran before the flight loop),
on populations that reach every leg: flights over the attractor's region, release states
(rest and carry legs, landings) and the hopping regime of μ = 2."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import vibrojax as vj
from vibrojax.drill_analysis import attractor_region_states, release_states
from vibrojax.models import free_mass as fm


def _loops(model, z, budget, lean):
    _, zd, k, _ = fm._flatten_input(model, jnp.asarray(z))
    c = fm.start_legs(k, zd)[0]
    return fm.legs(k, c, budget, ()) if lean else fm.run_legs(k, c, budget)


def _population(model, n=2048):
    z = [attractor_region_states(n, 0, model),
         np.asarray(release_states(model, np.linspace(0, 2 * np.pi, n // 4, endpoint=False)))]
    zz = jnp.asarray(z[1])
    for _ in range(3):  # a few steps on from the releases: hops, rests, pinches
        zz = vj.impact_map(model, zz)[0]
        z.append(np.asarray(zz))
    return np.concatenate(z)


@pytest.mark.slow
@pytest.mark.parametrize("mu", [200.0, 2.0])
def test_flight_loop_is_the_general_machine(mu):
    model = vj.FreeMassDrill(mass_ratio=mu)
    z = _population(model)
    run = jax.jit(_loops, static_argnums=(2, 3))
    a, b = run(model, z, 4096, True), run(model, z, 4096, False)
    for name in ("outcome", "hits", "done", "kind", "iters"):
        np.testing.assert_array_equal(np.asarray(getattr(a, name)), np.asarray(getattr(b, name)),
                                      err_msg=name)
    kinds = np.asarray(b.kind)
    assert np.sum(kinds == fm.Leg.REST) > 50 and np.sum(np.asarray(b.hits) > 0) > 500
    # the phase accumulates each step's rounding (the two loops' stages contract their
    # arithmetic differently): within 1e-13 of the time flown
    s_b = np.asarray(b.s)
    dph = np.abs((np.asarray(a.ph) - np.asarray(b.ph) + np.pi) % (2 * np.pi) - np.pi)
    assert np.all(dph <= 1e-13 * (1.0 + s_b)), np.max(dph / (1.0 + s_b))
    np.testing.assert_array_less(np.abs(np.asarray(a.g1) - np.asarray(b.g1)), 1e-13 * (1.0 + s_b)
                                 + 1e-11 * np.abs(np.asarray(b.g1)))  # g1 follows the phase
    for name in ("s", "imp", "eng", "vin"):
        x, y = np.asarray(getattr(a, name)), np.asarray(getattr(b, name))
        fin = np.isfinite(y)
        np.testing.assert_array_equal(np.isfinite(x), fin, err_msg=name)
        np.testing.assert_allclose(x[fin], y[fin], rtol=1e-11, atol=1e-13, err_msg=name)


@pytest.mark.slow
def test_flight_loop_budget_is_the_general_machines():
    """Under a small budget the same lanes are left unfinished after the same iterations
    (the flight loop and the general pass together spend the budget lane by lane)."""
    model = vj.FreeMassDrill(mass_ratio=2.0)
    z = _population(model, 1024)
    run = jax.jit(_loops, static_argnums=(2, 3))
    for budget in (1, 3, 6):
        a, b = run(model, z, budget, True), run(model, z, budget, False)
        np.testing.assert_array_equal(np.asarray(a.done), np.asarray(b.done))
        np.testing.assert_array_equal(np.asarray(a.iters), np.asarray(b.iters))
        assert 0 < np.mean(np.asarray(a.done)) < 1
