"""Dense linear algebra built from Cholesky and matrix products only.

On XLA:CPU (jax 0.10) a triangular solve with a matrix right-hand side runs at about
1 GFLOP/s (8 ms for 200 x 200), a hundred times slower than a matrix product, so the
GP never calls it: it keeps the inverse of its Cholesky factor, computed by the
recursive block formula below (the scheme of LAPACK's ``trtri``; Higham, *Accuracy and
Stability of Numerical Algorithms*, 2nd ed., sec. 14.2), as batched matrix products.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from jax.custom_batching import custom_vmap

from jaxmdrl.utils import full_precision


@custom_vmap
def _cholesky(K):
    return jnp.linalg.cholesky(K)


@_cholesky.def_vmap
def _cholesky_vmap(axis_size, in_batched, K):
    (batched,) = in_batched
    if not batched:
        return _cholesky(K), False
    if jax.default_backend() == "cpu":
        return jax.lax.map(_cholesky, K), True
    return jnp.linalg.cholesky(K), True


@jax.custom_jvp
def cholesky(K):
    """Lower Cholesky factor of a symmetric positive-definite ``K [C, C]``.

    Same as ``jnp.linalg.cholesky``, except under ``vmap`` on a CPU, where the batch is
    factored one matrix after another (``lax.map``). The batched LAPACK kernel of
    jaxlib 0.10 splits its batch over the intra-op thread pool and waits for it; two such
    kernels running side by side (the thunk executor runs independent ops concurrently)
    can take every pool thread and wait for each other forever. One matrix at a time
    never enters that path. Other platforms keep the batched kernel.

    Differentiable: ``dL = L Phi(L^-1 dK L^-T)``, Phi = lower triangle with half the
    diagonal (Murray 2016, "Differentiation of the Cholesky decomposition", eq. 8).
    """
    return _cholesky(K)


@cholesky.defjvp
@full_precision
def _cholesky_jvp(primals, tangents):
    (K,), (dK,) = primals, tangents
    L = _cholesky(K)
    Linv = tril_inverse(L)
    S = Linv @ (0.5 * (dK + dK.T)) @ Linv.T
    phi = jnp.tril(S) - 0.5 * jnp.diag(jnp.diagonal(S))
    return L, L @ phi


def _unfused(*blocks):
    """``blocks`` as they are, but on GPUs behind an optimisation barrier.

    XLA:GPU (jaxlib 0.11.2, H100 and H200) fuses the block gathers below into the Triton
    matrix-product kernels and then aborts the process while tiling that fusion
    (``triton_tiling_propagation.cc: Check failed: src_fragment_it != ...``; float64,
    ``C = 17``). The barrier keeps the gathers out of the product's fusion. The CPU
    program is left as it was.
    """
    if jax.default_backend() == "cpu":
        return blocks
    return jax.lax.optimization_barrier(blocks)


def _merge_levels(Lp, inv, s):
    """Merge inverses of the diagonal ``s``-blocks ``inv [P/s, s, s]`` of a lower-triangular
    ``Lp [P, P]`` (``P = s 2^k``) in pairs, level by level, into ``Lp^-1``."""
    P = Lp.shape[-1]
    while s < P:
        nb = P // (2 * s)
        x = Lp.reshape(nb, 2, s, nb, 2, s)
        i = jnp.arange(nb)
        # B [nb, s, s]: the lower-left block of each diagonal 2s-block
        B, A_inv, D_inv = _unfused(x[i, 1, :, i, 0, :], inv[0::2], inv[1::2])
        off = -D_inv @ B @ A_inv
        top = jnp.concatenate([A_inv, jnp.zeros_like(A_inv)], axis=2)
        bottom = jnp.concatenate([off, D_inv], axis=2)
        inv = jnp.concatenate([top, bottom], axis=1)  # [nb, 2s, 2s]
        s *= 2
    return inv[0]


def _pad_identity(L, P):
    C = L.shape[-1]
    return L if P == C else jnp.eye(P, dtype=L.dtype).at[:C, :C].set(L)


@full_precision
def tril_inverse(L):
    """Inverse of a lower-triangular ``L [C, C]`` with nonzero diagonal -> ``[C, C]``.

    Blocks of size s are merged in pairs, level by level: for
    ``[[A, 0], [B, D]]`` the inverse is ``[[A^-1, 0], [-D^-1 B A^-1, D^-1]]``; every level
    is one batched matrix product over all pairs. ``L`` is padded with an identity block
    to ``P = b 2^k`` with base blocks of ``b <= 8`` rows (150 -> 160 = 5 x 32, not
    256), the base blocks inverted the same way from their diagonals.
    """
    C = L.shape[-1]
    levels = math.ceil(math.log2(C)) if C > 1 else 0
    if C > 8:
        levels -= 3  # base blocks of 5-8 rows
    b = -(-C // 2 ** levels)  # 1 when C <= 8: the base blocks are the diagonal entries
    P = b * 2 ** levels
    Lp = _pad_identity(L, P)
    if b == 1:
        base = (1.0 / jnp.diagonal(Lp)).reshape(P, 1, 1)
    else:
        nb = P // b
        x = Lp.reshape(nb, b, nb, b)
        i = jnp.arange(nb)
        (diag,) = _unfused(x[i, :, i, :])
        base = jax.vmap(tril_inverse)(diag)  # [nb, b, b] inverses of the base blocks
    return _merge_levels(Lp, base, b)[:C, :C]
