"""Cheap standard QD test functions (no simulator): the planar arm.

Glossary: B batch, D genotype dims (joints).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def arm(genotypes: jax.Array):
    """The planar redundant arm of the QD literature (Cully & Mouret; pyribs' tutorial).

    genotypes [B, D] in [0, 1] -> joint angles ``theta = 2 pi (g - 1/2)`` (rad) of D links
    of length 1/D each. Fitness ``-var(theta)`` (smooth postures are better, <= 0);
    descriptors [B, 2]: the end effector ``(x, y) / 2 + 1/2`` in [0, 1]^2. All valid.
    """
    theta = 2.0 * jnp.pi * (genotypes - 0.5)
    angle = jnp.cumsum(theta, axis=-1)
    d = genotypes.shape[-1]
    x = jnp.sum(jnp.cos(angle), axis=-1) / d
    y = jnp.sum(jnp.sin(angle), axis=-1) / d
    fitness = -jnp.var(theta, axis=-1)
    descriptors = jnp.stack([0.5 * x + 0.5, 0.5 * y + 0.5], axis=-1)
    return fitness, descriptors, jnp.ones(genotypes.shape[:-1], bool)
