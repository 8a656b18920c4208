"""GP hyper-parameter fit + prediction: jaxmdrl vs scikit-learn, side by side.

    python bench/gp.py [--quick] [--json PATH] [--x64]

Same model on both sides: zero mean (targets standardised), signal variance x SE-ARD
kernel + white noise, maximum marginal likelihood from 3 starts (scikit-learn:
L-BFGS-B with ``n_restarts_optimizer=2``; jaxmdrl: ``gp.fit`` with ``restarts=3``, all
starts vmapped, analytic LML gradient). E outputs = E independent GPs (scikit-learn:
E separate regressors, times summed). Timed: fit, then predict mean and variance at
1000 test points. Accuracy: log marginal likelihood (summed over outputs) and test RMSE. Wall time and
process CPU time (all threads) are both reported: on a shared, oversubscribed machine
the CPU-time ratio is the steadier one.
jaxmdrl runs in float32 unless ``--x64``.
"""

from __future__ import annotations

import statistics
import time
import warnings

import numpy as np
from _common import Recorder, block, parser

GRID_FULL = [(n, d, e) for n in (50, 200, 1000) for d in (2, 6, 12) for e in (1, 4)]
GRID_QUICK = [(50, 2, 1), (200, 6, 1), (200, 2, 4)]
M_TEST = 1000


def make_data(n, d, e, seed=0):
    rng = np.random.default_rng(seed)
    w = rng.uniform(0.3, 1.5, (e, d))
    X = rng.uniform(-3, 3, (n + M_TEST, d))
    F = np.stack([np.sin(X * w[k]).sum(1) / np.sqrt(d) for k in range(e)], 1)
    Y = F + 0.1 * rng.normal(size=F.shape)
    mu, sd = Y[:n].mean(0), Y[:n].std(0)
    Y = (Y - mu) / sd
    F = (F - mu) / sd
    return X[:n], Y[:n], X[n:], F[n:]


def run_sklearn(X, Y, Xs, Fs):
    from sklearn.gaussian_process import GaussianProcessRegressor
    from sklearn.gaussian_process.kernels import RBF, WhiteKernel
    from sklearn.gaussian_process.kernels import ConstantKernel as C

    lml, se = 0.0, 0.0
    c0 = time.process_time()
    t0 = time.perf_counter()
    for k in range(Y.shape[1]):
        kern = C(1.0) * RBF(np.ones(X.shape[1])) + WhiteKernel(0.1)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            m = GaussianProcessRegressor(kern, n_restarts_optimizer=2, random_state=0).fit(X, Y[:, k])
        mean, std = m.predict(Xs, return_std=True)
        lml += m.log_marginal_likelihood_value_
        se += float(np.sum((mean - Fs[:, k]) ** 2))
    wall = time.perf_counter() - t0
    return wall, lml, np.sqrt(se / Fs.size), time.process_time() - c0


def make_ours(d, e, dtype):
    import jax
    import jax.numpy as jnp

    from jaxmdrl import gp

    params = gp.init_params(gp.SquaredExpARD.create(d, dtype=dtype), gp.ZeroMean(), e,
                            noise=0.1)
    config = gp.FitConfig(restarts=3, max_steps=100, tol=1e-4)

    @jax.jit
    def fit_predict(key, X, Y, Xs):
        data = gp.data_from_arrays(X, Y)
        fitted, info = gp.fit(key, params, data, config)
        mean, var = gp.predict(gp.condition(fitted, data), Xs)
        return mean, var, info.lml

    return fit_predict, jnp


def main():
    p = parser(__doc__.splitlines()[0])
    p.add_argument("--x64", action="store_true", help="run jaxmdrl in float64")
    p.add_argument("--max-n", type=int, default=None,
                   help="full grid only up to this N (scikit-learn takes minutes at N=1000)")
    args = p.parse_args()
    import jax

    if args.x64:
        jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp

    rec = Recorder("gp", args.quick, peers=("scikit-learn",))
    dtype = jnp.float64 if args.x64 else jnp.float32
    grid = GRID_QUICK if args.quick else GRID_FULL
    if args.max_n is not None:
        grid = [g for g in grid if g[0] <= args.max_n]
    repeats = 1 if args.quick else 3
    for n, d, e in grid:
        X, Y, Xs, Fs = make_data(n, d, e)
        fit_predict, _ = make_ours(d, e, dtype)
        args_j = (jax.random.key(0), jnp.asarray(X, dtype), jnp.asarray(Y, dtype),
                  jnp.asarray(Xs, dtype))
        t0 = time.perf_counter()
        block(fit_predict(*args_j))
        first = time.perf_counter() - t0
        runs, cpus = [], []
        for _ in range(repeats):
            c0 = time.process_time()
            t0 = time.perf_counter()
            mean, var, lml = block(fit_predict(*args_j))
            runs.append(time.perf_counter() - t0)
            cpus.append(time.process_time() - c0)
        ours = statistics.median(runs)
        rmse = float(np.sqrt(np.mean((np.asarray(mean, np.float64) - Fs) ** 2)))
        lml_ours = float(np.sum(np.asarray(lml, np.float64)))
        sk = [run_sklearn(X, Y, Xs, Fs) for _ in range(1 if n >= 1000 else repeats)]
        sk_wall = statistics.median(s[0] for s in sk)
        _, sk_lml, sk_rmse, _ = sk[0]
        sk_cpu = statistics.median(s[3] for s in sk)
        case = f"n{n}-d{d}-e{e}"
        rec.row(case, "fit+predict_s", "lower", ours, compile_s=max(first - ours, 0.0),
                peer="scikit-learn", peer_value=sk_wall, lml_ours=lml_ours, lml_peer=sk_lml,
                rmse_ours=rmse, rmse_peer=sk_rmse,
                dtype="float64" if args.x64 else "float32")
        rec.row(case, "fit+predict_cpu_s", "lower", statistics.median(cpus),
                peer="scikit-learn", peer_value=sk_cpu)
        rec.row(case, "test_rmse", "lower", rmse, peer="scikit-learn", peer_value=sk_rmse)
    rec.finish(args.json)


if __name__ == "__main__":
    main()
