"""Sharding the batch axis over 4 CPU devices gives exactly the single-device results.

Runs in a subprocess because XLA_FLAGS must be set before JAX starts.
"""

import json
import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np

from jaxmdrl.parallel import batch_map, batch_mesh

SCRIPT = textwrap.dedent(
    """
    import jax, jax.numpy as jnp, numpy as np
    from jaxmdrl.parallel import batch_map, batch_mesh
    assert len(jax.devices()) == 4, jax.devices()
    def f(x, k):
        # a per-element nonlinear computation with a PRNG draw per element
        noise = jax.vmap(lambda kk: jax.random.normal(kk, (3,)))(k)
        return jnp.tanh(x @ jnp.ones((5, 3))) * jnp.exp(-x[:, :3] ** 2) + noise, x.sum(1)
    x = jax.random.uniform(jax.random.key(0), (10, 5))   # 10 is not a multiple of 4
    k = jax.random.split(jax.random.key(1), 10)
    y4, s4 = batch_map(f, "all")(x, k)
    y1, s1 = jax.jit(f)(x, k)
    assert batch_mesh("all").devices.size == 4
    np.testing.assert_array_equal(np.asarray(y4), np.asarray(y1))
    np.testing.assert_array_equal(np.asarray(s4), np.asarray(s1))
    # replicates: vmap of a whole experiment over keys, sharded over devices
    def experiment(key):
        def body(c, kk):
            return c + jax.random.uniform(kk), c
        c, _ = jax.lax.scan(body, 0.0, jax.random.split(key, 20))
        return c
    keys = jax.random.split(jax.random.key(2), 8)
    r4 = batch_map(jax.vmap(experiment), 4)(keys)
    r1 = jax.jit(jax.vmap(experiment))(keys)
    np.testing.assert_array_equal(np.asarray(r4), np.asarray(r1))
    assert len(r4.sharding.device_set) == 4  # the replicate axis really was spread
    # MAP-Elites on the planar arm: the evaluation batch split over 4 devices, the
    # archive whole, gives exactly the archive of the single-device run
    from jaxmdrl import qd
    tess = qd.grid_tessellation((20, 20), low=0.0, high=1.0)
    cfg = qd.MapElitesConfig(batch_size=64, low=0.0, high=1.0)
    evaluate = qd.arm
    out = []
    for devices in ("one", "all"):
        state = qd.map_elites_init(tess, 6)
        res = qd.run_map_elites(jax.random.key(3), state, cfg, evaluate, 20, chunk=10,
                                progress=False, devices=devices)
        out.append(res.state.archive)
    # XLA vectorises the arm's reductions per batch shape, so fitness values may differ
    # in the last bit (measured: <= 2.4e-7 relative); the same cells are filled by the same
    # elites (no insertion decision flips).
    f0, f1 = np.asarray(out[0].fitness), np.asarray(out[1].fitness)
    np.testing.assert_array_equal(np.isfinite(f0), np.isfinite(f1))
    np.testing.assert_allclose(f0[np.isfinite(f0)], f1[np.isfinite(f1)], rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(np.asarray(out[0].genotypes), np.asarray(out[1].genotypes),
                               rtol=0, atol=1e-6)
    assert np.isfinite(np.asarray(out[0].fitness)).sum() > 50
    print("OK")
    """
)


def test_four_cpu_devices_match_one_device():
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4",
               JAX_PLATFORMS="cpu")
    proc = subprocess.run([sys.executable, "-c", SCRIPT], env=env, capture_output=True,
                          text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stdout.strip().endswith("OK")


def test_single_device_is_plain_jit():
    # with one visible device batch_mesh gives no mesh and batch_map is jax.jit(fn)
    if len(jax.devices()) == 1:
        assert batch_mesh("auto") is None
    f = lambda x: jnp.sin(x) * 2.0  # noqa: E731
    x = jnp.arange(6.0)
    np.testing.assert_allclose(np.asarray(batch_map(f, "one")(x)), 2 * np.sin(np.arange(6.0)),
                               rtol=1e-6)


REQUEST = textwrap.dedent(
    """
    from jaxmdrl import parallel
    took = parallel.request_cpu_devices(3)        # before JAX starts: takes effect
    import jax
    n = len(jax.devices())
    again = parallel.request_cpu_devices(5)       # backends up: refused, count unchanged
    print(took, n, again, len(jax.devices()))
    """
)


def test_request_cpu_devices_only_before_jax_starts():
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    env["JAX_PLATFORMS"] = "cpu"
    proc = subprocess.run([sys.executable, "-c", REQUEST], env=env, capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stdout.split() == ["True", "3", "False", "3"], proc.stdout
    # a count the user set in XLA_FLAGS wins
    env["XLA_FLAGS"] = "--xla_force_host_platform_device_count=2"
    proc = subprocess.run([sys.executable, "-c", REQUEST], env=env, capture_output=True,
                          text=True, timeout=120)
    assert proc.stdout.split() == ["False", "2", "False", "2"], proc.stdout + proc.stderr[-2000:]


def test_suite_workers_are_pinned_to_disjoint_cores():
    """tests/conftest.py pins pytest-xdist worker gwI of N to cores I, I + N, ... of the
    cores it may use (before JAX starts), so the workers' shares are disjoint and cover them
    all; one worker, a count above the cores, or JAXMDRL_PIN_WORKERS=0 leaves the affinity.
    (This test itself runs pinned: the probe first widens its affinity to every core it is
    allowed, and the expectation is computed from what it got.)"""
    here = os.path.dirname(__file__)
    probe = ("import json, os, sys\n"
             "try:\n    os.sched_setaffinity(0, range(os.cpu_count()))\n"
             "except OSError:\n    pass\n"
             f"before = sorted(os.sched_getaffinity(0)); sys.path.insert(0, {here!r})\n"
             "import conftest\n"
             "print(json.dumps([before, sorted(os.sched_getaffinity(0)), conftest._PINNED]))")

    def affinity(**env):
        base = {k: v for k, v in os.environ.items()
                if not k.startswith(("PYTEST_XDIST", "JAXMDRL_PIN"))}
        out = subprocess.run([sys.executable, "-c", probe], env=dict(base, **env),
                             capture_output=True, text=True, timeout=300)
        assert out.returncode == 0, out.stderr[-2000:]
        return json.loads(out.stdout.strip().splitlines()[-1])

    n = 2
    shares = [affinity(PYTEST_XDIST_WORKER=f"gw{i}", PYTEST_XDIST_WORKER_COUNT=str(n))
              for i in range(n)]
    cpus = shares[0][0]
    if len(cpus) >= n:
        assert [(a, p) for _, a, p in shares] == [(cpus[i::n], cpus[i::n]) for i in range(n)]
    else:  # one core: nothing to share, the affinity stays
        assert [(a, p) for _, a, p in shares] == [(cpus, None)] * n
    for env in ({"PYTEST_XDIST_WORKER_COUNT": str(len(cpus) + 1)},
                {"PYTEST_XDIST_WORKER_COUNT": "2", "JAXMDRL_PIN_WORKERS": "0"},
                {"PYTEST_XDIST_WORKER_COUNT": "1"}):
        before, after, pinned = affinity(PYTEST_XDIST_WORKER="gw1", **env)
        assert (after, pinned) == (before, None), env
