"""Parameterised, bounded deterministic policies with flat parameter vectors.

Every policy is a static, hashable config object (its sizes, limits, action bounds)
with ``num_params`` and ``apply(params, x)``: ``params [D]`` is one flat vector (the
genotype CMA-ES searches, typically inside [-5, 5]), ``x [..., I]`` an input batch and the
result ``u [..., A]`` always lies inside ``[-max_u, max_u]``. Inputs are divided by
``input_limits`` first (Black-DROPS ``NNPolicy``/``GPPolicy``), so unit-scale parameters
suit inputs of very different ranges.

- :class:`NNPolicy` -- one hidden layer of tanh units, tanh output times ``max_u``
  (Black-DROPS ``nn_policy.hpp``: ``u = max_u tanh(af (W2 tanh(af (W1 x/lim + b1)) + b2))``).
- :class:`RBFPolicy` -- PILCO's RBF / "GP" policy (Deisenroth & Rasmussen 2011, sec. 3):
  the posterior mean of a GP with SE-ARD kernel (unit signal variance, fixed noise) on
  ``num_basis`` pseudo-inputs/targets, squashed by PILCO's ``gSat``:
  ``u = max_u (9 sin a + sin 3a) / 8``.
- :class:`LinearPolicy` -- ``u = clip(W x/lim + b, -1, 1) max_u``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jaxmdrl.utils import dataclass, full_precision, static_field


def _as_vector(values, n: int, name: str) -> jax.Array:
    v = jnp.asarray(values, dtype=jnp.result_type(float)).reshape(-1)
    if v.shape[0] == 1 and n > 1:
        v = jnp.broadcast_to(v, (n,))
    assert v.shape[0] == n, f"{name} must have 1 or {n} entries, got {v.shape[0]}"
    return v


@dataclass
class _PolicyBase:
    """What the policies share. Each ``apply`` is traced at full float32 precision
    (``utils.full_precision``): with TensorFloat-32 on an H100 the NN policy ended 5e-4 off
    its NumPy reference (tests/test_policies.py). Callers use ``apply`` directly, so the
    decorator sits on each, not on ``__call__``."""

    input_dim: int = static_field()
    action_dim: int = static_field(default=1)
    max_u: tuple = static_field(default=(1.0,))
    input_limits: tuple | None = static_field(default=None)

    def _scaled(self, x: jax.Array) -> jax.Array:
        if self.input_limits is None:
            return x
        return x / _as_vector(self.input_limits, self.input_dim, "input_limits")

    def _umax(self) -> jax.Array:
        return _as_vector(self.max_u, self.action_dim, "max_u")

    @property
    def num_params(self) -> int:  # pragma: no cover - abstract
        raise NotImplementedError

    def random_params(self, key: jax.Array, bound: float = 5.0) -> jax.Array:
        """Parameters uniform in ``[-bound, bound]^D`` (Black-DROPS' random policy params)."""
        return jax.random.uniform(key, (self.num_params,), minval=-bound, maxval=bound)

    def __call__(self, params: jax.Array, x: jax.Array) -> jax.Array:
        return self.apply(params, x)


@dataclass
class NNPolicy(_PolicyBase):
    """One-hidden-layer tanh network; ``D = (I + 1) H + (H + 1) A``.

    Flat layout: ``W1 [H, I]``, ``b1 [H]``, ``W2 [A, H]``, ``b2 [A]`` (row-major).
    """

    hidden: int = static_field(default=10)
    af: float = static_field(default=1.0)

    @property
    def num_params(self) -> int:
        return (self.input_dim + 1) * self.hidden + (self.hidden + 1) * self.action_dim

    def unflatten(self, params: jax.Array) -> dict:
        i, h, a = self.input_dim, self.hidden, self.action_dim
        o1 = h * i
        o2 = o1 + h
        o3 = o2 + a * h
        w1 = params[:o1].reshape(h, i)
        b1 = params[o1:o2]
        w2 = params[o2:o3].reshape(a, h)
        b2 = params[o3:o3 + a]
        return {"W1": w1, "b1": b1, "W2": w2, "b2": b2}

    @full_precision
    def apply(self, params: jax.Array, x: jax.Array) -> jax.Array:
        """``u [..., A]`` in ``[-max_u, max_u]`` for ``x [..., I]`` and ``params [D]``."""
        p = self.unflatten(params)
        z = self._scaled(x)
        hid = jnp.tanh(self.af * (z @ p["W1"].T + p["b1"]))
        return self._umax() * jnp.tanh(self.af * (hid @ p["W2"].T + p["b2"]))


def gsat(a: jax.Array) -> jax.Array:
    """PILCO's smooth saturation ``(9 sin a + sin 3a) / 8`` in [-1, 1] (``gSat.m``)."""
    return (9.0 * jnp.sin(a) + jnp.sin(3.0 * a)) / 8.0


@dataclass
class RBFPolicy(_PolicyBase):
    """PILCO RBF policy (GP posterior mean on pseudo data), gSat-squashed.

    Flat layout: pseudo-inputs ``C [K, I]``, pseudo-targets ``Y [K, A]``, log
    length-scales ``log_ell [A, I]``; ``D = K I + K A + A I``. Per action dimension
    ``a_j(x) = k_j(x, C) (K_j + noise I)^-1 Y[:, j]`` with
    ``k_j(x, c) = exp(-0.5 |(x - c) / ell_j|^2)``. Log length-scales are clipped to
    ``+/- LOG_ELL_LIMIT`` (30), so that no parameter vector gives a NaN action.
    """

    num_basis: int = static_field(default=10)
    noise: float = static_field(default=1e-4)
    LOG_ELL_LIMIT = 30.0  # |log ell| beyond it acts as the limit: ell in [1e-13, 1e13]

    @property
    def num_params(self) -> int:
        k, i, a = self.num_basis, self.input_dim, self.action_dim
        return k * i + k * a + a * i

    def unflatten(self, params: jax.Array) -> dict:
        k, i, a = self.num_basis, self.input_dim, self.action_dim
        o1 = k * i
        o2 = o1 + k * a
        c = params[:o1].reshape(k, i)
        y = params[o1:o2].reshape(k, a)
        log_ell = params[o2:o2 + a * i].reshape(a, i)
        return {"C": c, "Y": y, "log_ell": log_ell}

    @full_precision
    def apply(self, params: jax.Array, x: jax.Array) -> jax.Array:
        p = self.unflatten(params)
        z = self._scaled(x)
        # log length-scales held to +/- LOG_ELL_LIMIT: beyond about -87 a float32 exp is 0
        # and C / ell is inf - inf = NaN (an optimiser without bounds can get there)
        ell = jnp.exp(jnp.clip(p["log_ell"], -self.LOG_ELL_LIMIT, self.LOG_ELL_LIMIT))  # [A, I]

        def one_action(ell_j, y_j):
            c = p["C"] / ell_j
            d2 = jnp.sum((c[:, None, :] - c[None, :, :]) ** 2, -1)
            kmat = jnp.exp(-0.5 * d2) + self.noise * jnp.eye(self.num_basis)
            alpha = jnp.linalg.solve(kmat, y_j)
            zs = z / ell_j
            kx = jnp.exp(-0.5 * jnp.sum((zs[..., None, :] - c) ** 2, -1))  # [..., K]
            return kx @ alpha

        a = jax.vmap(one_action, in_axes=(0, 1), out_axes=-1)(ell, p["Y"])
        return self._umax() * gsat(a)


@dataclass
class LinearPolicy(_PolicyBase):
    """Saturated linear policy; flat layout ``W [A, I]``, ``b [A]``; ``D = (I + 1) A``."""

    @property
    def num_params(self) -> int:
        return (self.input_dim + 1) * self.action_dim

    def unflatten(self, params: jax.Array) -> dict:
        i, a = self.input_dim, self.action_dim
        return {"W": params[:a * i].reshape(a, i), "b": params[a * i:a * i + a]}

    @full_precision
    def apply(self, params: jax.Array, x: jax.Array) -> jax.Array:
        p = self.unflatten(params)
        return self._umax() * jnp.clip(self._scaled(x) @ p["W"].T + p["b"], -1.0, 1.0)


def make_policy(kind: str, input_dim: int, action_dim: int = 1, max_u=(1.0,),
                input_limits=None, **kwargs):
    """Build a policy by name: ``"nn"``, ``"rbf"`` or ``"linear"``."""
    classes = {"nn": NNPolicy, "rbf": RBFPolicy, "linear": LinearPolicy}
    if kind not in classes:
        from jaxmdrl.utils import UsageError

        raise UsageError(f"unknown policy {kind!r}; choose one of {sorted(classes)}")
    max_u = tuple(float(v) for v in np.atleast_1d(np.asarray(max_u, np.float64)).tolist())
    if input_limits is not None:
        input_limits = tuple(float(v) for v in input_limits)
    return classes[kind](input_dim=input_dim, action_dim=action_dim, max_u=max_u,
                         input_limits=input_limits, **kwargs)
