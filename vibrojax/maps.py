"""Standard test maps of set-oriented numerics, with the domains they are studied on.

The engine is generic over maps; these are the references it is checked and timed
against (beside CMGDB in ``scripts/bench --engine``): point maps ``(n,) -> (n,)``
written in jax.numpy with arithmetic and ``exp`` only, so that the interval enclosure
(:class:`vibrojax.boxes.Outer` with ``bound="interval"``) applies to them.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from vibrojax.boxes import BoxGrid

__all__ = [
    "HENON_DOMAIN",
    "LESLIE_DOMAIN",
    "henon",
    "henon_grid",
    "leslie",
    "leslie_grid",
    "orbit_points",
]

#: Hénon map domain (a = 1.4, b = 0.3), as in the CMGDB comparison of the issue tracker.
HENON_DOMAIN = ((-1.5, -0.45), (1.5, 0.45))
#: Leslie population map domain of CMGDB's example (theta = 19.6, 23.68).
LESLIE_DOMAIN = ((-0.001, -0.001), (90.0, 70.0))


def henon(z: jax.Array, a: float = 1.4, b: float = 0.3) -> jax.Array:
    """The Hénon map ``(x, y) -> (1 - a x^2 + y, b x)``."""
    return jnp.stack([1.0 - a * z[0] ** 2 + z[1], b * z[0]])


def leslie(z: jax.Array, theta1: float = 19.6, theta2: float = 23.68) -> jax.Array:
    """The Leslie population map ``(x, y) -> ((theta1 x + theta2 y) e^{-(x + y)/10}, 0.7 x)``
    (CMGDB's example parameters)."""
    return jnp.stack([(theta1 * z[0] + theta2 * z[1]) * jnp.exp(-0.1 * (z[0] + z[1])),
                      0.7 * z[0]])


def henon_grid() -> BoxGrid:
    """The box grid of :data:`HENON_DOMAIN`."""
    return BoxGrid(*HENON_DOMAIN)


def leslie_grid() -> BoxGrid:
    """The box grid of :data:`LESLIE_DOMAIN`."""
    return BoxGrid(*LESLIE_DOMAIN)


def orbit_points(name: str, n: int = 100_000, starts: int = 100, transient: int = 1000,
                 seed: int = 0) -> np.ndarray:
    """``n`` points ``(n, 2)`` on the attractors of ``"henon"`` or ``"leslie"``: ``starts``
    orbits from random initial conditions in the domain (those that stay bounded), each
    after ``transient`` steps, iterated with numpy (independently of the jitted maps).
    Leslie's starts reach both of its attractors."""
    rng = np.random.default_rng(seed)
    if name == "henon":
        z = rng.uniform(-0.1, 0.1, (starts, 2))

        def step(z):
            return np.stack([1.0 - 1.4 * z[:, 0] ** 2 + z[:, 1], 0.3 * z[:, 0]], 1)
    elif name == "leslie":
        (lo, hi) = LESLIE_DOMAIN
        z = rng.uniform(lo, hi, (starts, 2))

        def step(z):
            s = (19.6 * z[:, 0] + 23.68 * z[:, 1]) * np.exp(-0.1 * (z[:, 0] + z[:, 1]))
            return np.stack([s, 0.7 * z[:, 0]], 1)
    else:
        raise ValueError(f"unknown map {name!r}: 'henon' or 'leslie'")
    with np.errstate(over="ignore", invalid="ignore"):
        for _ in range(transient):
            z = step(z)
        z = z[np.all(np.isfinite(z) & (np.abs(z) < 1e3), axis=1)]
        per = -(-n // len(z))
        out = np.empty((per, len(z), 2))
        for i in range(per):
            z = step(z)
            out[i] = z
    return out.reshape(-1, 2)[:n]
