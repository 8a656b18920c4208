"""A GP on the residual when no named effect explains it (step 6; GP-MI / Kennedy-O'Hagan).

The GP (:mod:`jaxmdrl.gp`, squared-exponential ARD kernel, hyper-parameters by marginal
likelihood) learns the one-sample velocity residual ``qvel_meas[t+1] - qvel_sim[t+1]``
as a function of ``(qpos, qvel, ctrl)`` at t on (up to 200 samples of the) training
trajectories; hyper-parameters by Adam on the log marginal likelihood. The corrected
model steps the simulator one sample at a time and adds the GP mean to the velocity;
its held-out multi-step gap is measured exactly like the named effects' gap.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jaxmdrl import gp
from jaxmdrl.discrepancy import _data


def _inputs(meas, n_i, t_i, qpos, qvel):
    return np.concatenate([qpos, qvel, meas.ctrl[n_i, t_i]], axis=1)


def _fit_posterior(key, Xn, Yn):
    kernel = gp.SquaredExpARD.create(Xn.shape[1], lengthscale=1.0, variance=1.0)
    params = gp.init_params(kernel, gp.ZeroMean(), num_outputs=Yn.shape[1], noise=0.1)
    data = gp.data_from_arrays(Xn, Yn)
    params, _ = gp.fit(key, params, data, gp.FitConfig(restarts=1, max_steps=100, optimizer="adam"))
    return gp.condition(params, data)


_fit_posterior_jit = jax.jit(_fit_posterior)
_predict_mean_jit = jax.jit(gp.predict_mean)


def gp_residual(res_extras: dict, meas, theta: np.ndarray, max_points: int = 200,
                seed: int = 0) -> dict:
    """Fit the residual GP on training segments; return the held-out gap with the GP
    correction (``gap_after_gp``) and the share of the gap it closes."""
    sim = res_extras["sim"]
    m = sim.m
    nv = m.nv
    w = res_extras["w"]
    X, Y = [], []
    for ch, dev in res_extras["tr_chunks"]:
        msk = ch["mask"] > 0
        r = np.asarray(sim.predict(theta, dev)[2], float)[msk, 0, nv:]
        n_i, t_i = ch["_traj"][msk], ch["_t"][msk]
        X.append(_inputs(meas, n_i, t_i, meas.qpos[n_i, t_i], meas.qvel[n_i, t_i]))
        Y.append(-r / w[nv:])  # measured - simulated qvel after one sample
    X, Y = np.concatenate(X), np.concatenate(Y)
    rng = np.random.default_rng(seed)
    if len(X) > max_points:
        sel = rng.choice(len(X), max_points, replace=False)
        X, Y = X[sel], Y[sel]
    mu, sd = X.mean(0), X.std(0) + 1e-9
    ymu, ysd = Y.mean(0), Y.std(0) + 1e-12
    Xn = jnp.asarray((X - mu) / sd, jnp.float32)
    Yn = jnp.asarray((Y - ymu) / ysd, jnp.float32)
    post = _fit_posterior_jit(jax.random.key(seed), Xn, Yn)

    def correction(x):
        xn = jnp.asarray((x - mu) / sd, jnp.float32)
        return np.asarray(_predict_mean_jit(post, xn)) * ysd + ymu

    # held-out multi-step with the GP added after every sample
    H = res_extras["H"]
    L = sim.cfg.L
    es = []
    for ch, dev in res_extras["he_chunks"]:
        msk = ch["mask"] > 0
        n_i, t_i = ch["_traj"], ch["_t"]
        qp = np.asarray(ch["qpos0"], float)
        qv = np.asarray(ch["qvel0"], float)
        err = np.zeros((len(n_i), H, 2 * nv))
        for k in range(H):
            tk = np.minimum(t_i + k, meas.T - 1)
            win = np.clip(tk[:, None] + np.arange(-L, H)[None, :], 0, meas.T - 1)
            seg = dict(dev)
            seg["qpos0"] = jnp.asarray(qp, dev["qpos0"].dtype)
            seg["qvel0"] = jnp.asarray(qv, dev["qvel0"].dtype)
            for k_, v in _data.activation_start(meas, n_i, tk, L).items():
                seg[k_] = jnp.asarray(v, dev[k_].dtype)
            seg["uwin"] = jnp.asarray(meas.ctrl[n_i[:, None], win], dev["uwin"].dtype)
            p_qp, p_qv, _ = sim.predict(theta, seg)
            x = _inputs(meas, n_i, tk, qp, qv)
            qp = np.asarray(p_qp[:, 0], float)
            qv = np.asarray(p_qv[:, 0], float) + correction(x)
            tgt = np.minimum(t_i + k + 1, meas.T - 1)
            dq = np.asarray(_tangent(sim)(jnp.asarray(qp), jnp.asarray(meas.qpos[n_i, tgt])), float)
            err[:, k] = np.concatenate([dq, qv - meas.qvel[n_i, tgt]], 1) * w
        es.append(np.mean(err[msk] ** 2, axis=(1, 2)))
    e = np.concatenate(es)
    return {"gap_after_gp": float(np.sqrt(np.mean(e))), "points": int(len(X)),
            "inputs": "qpos, qvel, ctrl", "outputs": "qvel residual after one sample"}


def _tangent(sim):
    from jaxmdrl.discrepancy._sim import qpos_tangent_diff

    return qpos_tangent_diff(sim.m)
