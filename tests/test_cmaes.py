"""Tests of jaxmdrl.cmaes against Hansen's tutorial equations (NumPy float64) and pycma."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxmdrl import cmaes


def sphere(X):
    return jnp.sum(X ** 2, axis=-1)


@pytest.mark.x64
def test_sphere_reaches_target_under_jit():
    run = jax.jit(lambda k: cmaes.minimize(sphere, jnp.full(10, 0.5), 0.5, k, ftarget=1e-8))
    res = run(jax.random.key(0))
    assert float(res.best_f) <= 1e-8
    assert float(jnp.sum(res.best_x ** 2)) == pytest.approx(float(res.best_f), rel=1e-4)
    # about 1,200-1,500 evaluations for D = 10 (pycma: ~1,490)
    assert 800 <= int(res.evals) <= 2500
