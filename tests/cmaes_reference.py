"""Reference problems and the pycma peer for tests/test_cmaes.py and bench/cmaes.py.

Objectives come in pairs: a JAX batch version ``[P, D] -> [P]`` for jaxmdrl / evosax and
a NumPy version ``[D] -> float`` for pycma. ``pycma_evals`` runs in a worker process too
(it only needs NumPy and cma).
"""

from __future__ import annotations

import numpy as np


def np_sphere(x):
    return float(np.sum(x ** 2))


def np_ellipsoid(x):
    D = len(x)
    return float(np.sum(1e6 ** (np.arange(D) / (D - 1)) * x ** 2))


def np_rosenbrock(x):
    return float(np.sum(100.0 * (x[1:] - x[:-1] ** 2) ** 2 + (1.0 - x[:-1]) ** 2))


def np_rastrigin(x):
    return float(10.0 * len(x) + np.sum(x ** 2 - 10.0 * np.cos(2.0 * np.pi * x)))


NP_FUNCS = {"sphere": np_sphere, "ellipsoid": np_ellipsoid, "rosenbrock": np_rosenbrock,
            "rastrigin": np_rastrigin}


def jax_funcs():
    """The JAX batch versions: the library's own test functions."""
    from jaxmdrl import cmaes

    return {"sphere": cmaes.sphere, "ellipsoid": cmaes.ellipsoid,
            "rosenbrock": cmaes.rosenbrock, "rastrigin": cmaes.rastrigin}


# Start points and step sizes of the side-by-side runs (same for every library).
SIGMA0 = {"sphere": 0.5, "ellipsoid": 0.5, "rosenbrock": 0.5, "rastrigin": 2.0}


def x0_for(name: str, D: int, seed: int) -> np.ndarray:
    """Start point: 0.5 for sphere / ellipsoid, 0 for Rosenbrock, U[-4, 4]^D (per seed)
    for Rastrigin."""
    if name == "rastrigin":
        return np.random.default_rng(1000 + seed).uniform(-4.0, 4.0, D)
    if name == "rosenbrock":
        return np.zeros(D)
    return np.full(D, 0.5)


def pycma_evals(name: str, D: int, seed: int, ftarget: float = 1e-8,
                max_evals: int = 10 ** 6, timed: bool = False):
    """Evaluations pycma needs to reach f < ftarget (inf if it does not), and wall time.

    Plain CMA-ES (pycma defaults, active CMA) for sphere / ellipsoid / Rosenbrock;
    IPOP-CMA-ES (``fmin2`` with up to 9 restarts, population doubled, every restart from
    a fresh U[-4, 4]^D point) for Rastrigin. Logging off.
    """
    import time

    import cma

    fun = NP_FUNCS[name]
    count = [0, np.inf]  # evaluations so far, best f

    def counted(x):
        count[0] += 1
        v = fun(np.asarray(x))
        count[1] = min(count[1], v)
        return v

    opts = {"ftarget": ftarget, "maxfevals": max_evals, "seed": seed + 1, "verbose": -9,
            "verb_log": 0, "verb_disp": 0}
    t0 = time.perf_counter()
    if name == "rastrigin":
        rng = np.random.default_rng(2000 + seed)
        first = [x0_for(name, D, seed)]

        def x0():
            return first.pop() if first else rng.uniform(-4.0, 4.0, D)

        cma.fmin2(counted, x0, SIGMA0[name], opts, restarts=9, incpopsize=2)
    else:
        es = cma.CMAEvolutionStrategy(x0_for(name, D, seed), SIGMA0[name], opts)
        while not es.stop():
            X = es.ask()
            es.tell(X, [counted(x) for x in X])
    wall = time.perf_counter() - t0
    evals = count[0] if count[1] < ftarget else np.inf
    return (evals, wall) if timed else evals
