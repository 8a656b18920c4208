"""A compact L-BFGS for the small, smooth problems of GP hyper-parameter fitting.

Nocedal & Wright, *Numerical Optimization* (2nd ed.): Algorithm 7.4 (two-loop recursion,
memory ``m``, initial scaling ``H0 = s^T y / y^T y``, eq. 7.20) with a backtracking
Armijo line search (Algorithm 3.1, c1 = 1e-4, halving; ``max_backtracks`` halvings along
the quasi-Newton direction, twice that along steepest descent) that also asks for a strict
decrease, so a run ends where rounding stops f from decreasing (as L-BFGS-B's relative
reduction test does). ``optax.lbfgs`` gives the same
iterates with a zoom line search, but under the nested vmaps of ``gp.fit`` it traced and
compiled several times slower; this one is a single ``while_loop`` over flat arrays.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax.flatten_util import ravel_pytree


def lbfgs_minimise(fun, x0, max_steps: int, tol: float, memory: int = 10,
                   max_backtracks: int = 10):
    """Minimise ``fun(pytree) -> scalar`` from ``x0``.

    Stops after ``max_steps`` iterations, when the gradient norm is below ``tol``, or when
    a line search finds no decrease along steepest descent (one that fails along the
    quasi-Newton direction restarts the memory and tries steepest descent first). Returns ``(x, f(x), steps)``.
    """
    flat0, unravel = ravel_pytree(x0)
    dtype = flat0.dtype
    n = flat0.shape[0]
    m = memory

    def f_flat(z):
        return fun(unravel(z))

    vg = jax.value_and_grad(f_flat)

    def direction(g, S, Y, rho, k, head):
        def first(j, carry):
            q, alphas = carry
            idx = (head - 1 - j) % m
            use = j < k
            a = jnp.where(use, rho[idx] * jnp.dot(S[idx], q), 0.0)
            return q - a * Y[idx], alphas.at[idx].set(a)

        q, alphas = jax.lax.fori_loop(0, m, first, (g, jnp.zeros(m, dtype)))
        last = (head - 1) % m
        sy, yy = jnp.dot(S[last], Y[last]), jnp.dot(Y[last], Y[last])
        gamma = jnp.where(k > 0, sy / jnp.maximum(yy, 1e-30), 1.0)
        r = gamma * q

        def second(j, r):
            idx = (head - k + j) % m
            use = j < k
            b = rho[idx] * jnp.dot(Y[idx], r)
            return jnp.where(use, r + S[idx] * (alphas[idx] - b), r)

        return -jax.lax.fori_loop(0, m, second, r)

    def cond(c):
        return (c["i"] <= max_steps) & ~c["stop"]

    # One function evaluation per pass of the loop: a pass either starts an iteration
    # (new direction, first trial step) or takes the next backtracking step of the
    # current one. Under ``vmap`` (restarts, outputs, replicates) every member of the
    # batch then pays for its own evaluations only, not for the longest line search in
    # the batch at every iteration. Each member's iterates are those of a nested line-search
    # loop over its own evaluations (the batch only decides how many passes run).
    def body(c):
        x, f, g = c["x"], c["f"], c["g"]
        fresh = c["j"] == 0
        d_new = direction(g, c["S"], c["Y"], c["rho"], c["k"], c["head"])
        gd_new = jnp.dot(g, d_new)
        bad_new = ~(gd_new < 0) | ~jnp.all(jnp.isfinite(d_new))
        d_new = jnp.where(bad_new, -g, d_new)
        gd_new = jnp.where(bad_new, -jnp.dot(g, g), gd_new)
        # first step (no curvature yet): a unit-length move
        t_new = jnp.where((c["k"] == 0) | bad_new,
                          1.0 / jnp.maximum(jnp.linalg.norm(g), 1e-30), 1.0)
        d = jnp.where(fresh, d_new, c["d"])
        gd = jnp.where(fresh, gd_new, c["gd"])
        bad = jnp.where(fresh, bad_new, c["bad"])
        t = jnp.where(fresh, t_new, 0.5 * c["t"])
        fn, gn = vg(x + t * d)
        j = c["j"] + 1
        # strict decrease as well as Armijo: in float32 a step short enough leaves f (or x)
        # unchanged, satisfies ``fn <= f + tiny`` by rounding, and would be "accepted" as a
        # no-op on every iteration until max_steps (a converged member then cost its whole
        # batch ~20 evaluations per iteration)
        armijo = (fn <= f + 1e-4 * t * gd) & (fn < f)
        # steepest descent (first step, or after a failed quasi-Newton step) gets twice the
        # halvings: its unit-length first trial can sit ~1e4 too far out against the
        # bound hinges, and its failure ends the run
        limit = jnp.where(bad | (c["k"] == 0), 2 * max_backtracks, max_backtracks)
        searching = (j < limit) & ~armijo

        ok = armijo & jnp.isfinite(fn) & jnp.all(jnp.isfinite(gn))
        first = ~jnp.isfinite(f)
        x_new = jnp.where(ok, x + t * d, x)
        f_new = jnp.where(ok, fn, f)
        g_new = jnp.where(ok, gn, g)
        s, y = x_new - x, g_new - g
        sy = jnp.dot(s, y)
        store = ok & ~first & (sy > 1e-10 * jnp.dot(y, y))
        head = c["head"]
        S = jnp.where(store, c["S"].at[head].set(s), c["S"])
        Y = jnp.where(store, c["Y"].at[head].set(y), c["Y"])
        rho = jnp.where(store, c["rho"].at[head].set(1.0 / jnp.where(store, sy, 1.0)), c["rho"])
        # a failed line search along the quasi-Newton direction drops the memory and tries
        # steepest descent next; only a failed steepest-descent step ends the run
        retry = ~ok & ~first & (c["k"] > 0) & ~bad
        stop = (~ok & ~retry) | (jnp.linalg.norm(g_new) < tol)
        k_new = jnp.where(store, jnp.minimum(c["k"] + 1, m), c["k"])
        done = {"x": x_new, "f": f_new, "g": g_new, "S": S, "Y": Y, "rho": rho,
                "k": jnp.where(retry, 0, k_new),
                "head": jnp.where(store, (head + 1) % m, head), "i": c["i"] + 1,
                "stop": stop, "j": jnp.asarray(0), "t": t, "d": d, "gd": gd, "bad": bad}
        more = dict(c, j=j, t=t, d=d, gd=gd, bad=bad)
        return jax.tree_util.tree_map(lambda a, b: jnp.where(searching, a, b), more, done)

    # Iteration 0 evaluates f and its gradient at x0 (f = inf, g = 0 make its "step" a
    # zero move that is always accepted), so ``vg`` is traced once, inside the loop.
    init = {"x": flat0, "f": jnp.asarray(jnp.inf, dtype), "g": jnp.zeros_like(flat0),
            "S": jnp.zeros((m, n), dtype), "Y": jnp.zeros((m, n), dtype),
            "rho": jnp.zeros(m, dtype), "k": jnp.asarray(0), "head": jnp.asarray(0),
            "i": jnp.asarray(0), "stop": jnp.asarray(False), "j": jnp.asarray(0),
            "t": jnp.asarray(1.0, dtype), "d": jnp.zeros_like(flat0),
            "gd": jnp.asarray(0.0, dtype), "bad": jnp.asarray(False)}
    out = jax.lax.while_loop(cond, body, init)
    return unravel(out["x"]), out["f"], jnp.maximum(out["i"] - 1, 0)
