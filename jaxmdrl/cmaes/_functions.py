"""Standard test functions for optimisers, in CMA-ES's batch form ``[P, D] -> [P]``
(minimisation; the optimum is 0): Hansen's usual first checks of an implementation and the
functions of the pycma side-by-side runs in tests/ and bench/."""

import jax.numpy as jnp


def sphere(X):
    """``sum x_i^2``."""
    return jnp.sum(X ** 2, axis=-1)


def ellipsoid(X):
    """``sum 1e6^((i-1)/(D-1)) x_i^2`` (condition number 1e6)."""
    D = X.shape[-1]
    return jnp.sum(1e6 ** (jnp.arange(D) / (D - 1)) * X ** 2, axis=-1)


def rosenbrock(X):
    """``sum 100 (x_{i+1} - x_i^2)^2 + (1 - x_i)^2``, optimum at ``x = 1``."""
    return jnp.sum(100.0 * (X[..., 1:] - X[..., :-1] ** 2) ** 2 + (1.0 - X[..., :-1]) ** 2,
                   axis=-1)


def rastrigin(X):
    """``10 D + sum x_i^2 - 10 cos(2 pi x_i)``: 10^D local minima around the optimum at 0."""
    D = X.shape[-1]
    return 10.0 * D + jnp.sum(X ** 2 - 10.0 * jnp.cos(2.0 * jnp.pi * X), axis=-1)
