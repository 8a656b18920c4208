"""brax's own trainers on a jaxmdrl MJX environment (``jaxmdrl.envs.brax_env.MJXEnv``).

The task is small enough to learn on a CPU in seconds: the cart-pole's MJCF with the reward
``tanh(x)`` of the cart's position at every control step (20 steps of 5 physics steps), so
pushing right at full force is optimal and standing still earns 0. Its optimum, computed by
stepping the env directly with the action +1, is the reference the learnt policies are
measured against. brax 0.14 needs ``trainer_compat`` under JAX >= 0.10 (google/brax#671).

Measured on the 2-core CPU (2026-12-23, cold, each trainer ~50 s, mostly compilation):
deterministic evaluations of 16 episodes, optimum 14.29: PPO, 20,000 steps, seed 0: 0.0 ->
3.6 -> 12.2; SAC, 6,000 steps, seed 0: 0.0 -> 12.0 -> 13.2. With brax's default stochastic
evaluation, PPO seeds 0 / 1 / 2 end at 11.7 / 9.0 / 10.6 and SAC (6,000 steps) at 12.2 /
11.9 / 10.9. PPO on two forced CPU devices (brax pmaps its training over both, with the
state placed by ``trainer_compat``'s ``device_put_replicated``): 0.0 -> 3.8 -> 12.2, in a
subprocess of ~60 s.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxmdrl.envs._episodic import mj_model
from jaxmdrl.envs.brax_env import MJXEnv, trainer_compat

EPISODE = 20


def make_env():
    return MJXEnv(mj_model("cartpole"), reward_fn=lambda d0, d1, a: jnp.tanh(d1.qpos[0]),
                  n_frames=5, action_mode="unit")


@pytest.fixture(scope="module")
def env():
    return make_env()


def episode_return(env, policy):
    """Return of one deterministic episode, stepping the env directly (no brax wrapper)."""

    @jax.jit
    def run(key):
        s = env.reset(key)

        def step(s, _):
            s = env.step(s, policy(s.obs))
            return s, s.reward

        return jax.lax.scan(step, s, None, length=EPISODE)[1].sum()

    return float(run(jax.random.key(0)))


@pytest.fixture(scope="module")
def optimum(env):
    return optimum_of(env)


def optimum_of(env):
    best = episode_return(env, lambda obs: jnp.ones(1))
    assert episode_return(env, lambda obs: jnp.zeros(1)) == 0.0
    assert episode_return(env, lambda obs: -jnp.ones(1)) == pytest.approx(-best, rel=1e-5)
    assert episode_return(env, lambda obs: 0.5 * jnp.ones(1)) < best
    return best


def check_learnt(env, optimum, evals, policy):
    """The trainer's evaluations (deterministic policy) rose from the untrained policy's
    return to at least half of the optimum, and the last one is what the learnt policy
    earns when this env is stepped directly: brax's evaluator (its episode and auto-reset
    wrappers) stepped the env exactly as it steps itself."""
    print("evaluation returns", evals, "optimum", optimum)
    assert len(evals) == 3
    assert evals[-1] >= 0.5 * optimum, (evals, optimum)
    assert evals[-1] - evals[0] >= 0.3 * optimum, (evals, optimum)
    direct = episode_return(env, lambda obs: policy(obs, jax.random.key(1))[0])
    assert direct == pytest.approx(evals[-1], rel=1e-4, abs=1e-4)


def test_trainer_compat_replicates_and_restores():
    x = {"a": jnp.arange(3.0), "b": jnp.ones((2, 2))}
    names = ("device_put_replicated", "device_put_sharded")
    had = {name: name in vars(jax) for name in names}
    devices = jax.local_devices()
    n = len(devices)
    with trainer_compat():
        y = jax.device_put_replicated(x, devices)
        np.testing.assert_array_equal(np.asarray(y["a"]), np.tile(np.arange(3.0), (n, 1)))
        np.testing.assert_array_equal(np.asarray(y["b"]), np.ones((n, 2, 2)))
        shards = [{"a": jnp.full(3, float(i)), "b": jnp.eye(2) * i} for i in range(n)]
        z = jax.device_put_sharded(shards, devices)
        np.testing.assert_array_equal(np.asarray(z["a"]),
                                      np.repeat(np.arange(n, dtype=float)[:, None], 3, 1))
        assert {d for a in jax.tree.leaves(z) for d in a.devices()} == set(devices)
    assert {name: name in vars(jax) for name in names} == had


def train_ppo(env):
    """brax's PPO, 20,000 steps: (deterministic evaluation returns, learnt policy)."""
    from brax.training.agents.ppo import train as ppo

    evals = []
    with trainer_compat():
        make_policy, params, _ = ppo.train(
            environment=env, num_timesteps=20_000, episode_length=EPISODE, num_envs=16,
            batch_size=16, num_minibatches=4, unroll_length=10, num_updates_per_batch=2,
            num_evals=3, num_eval_envs=16, deterministic_eval=True, seed=0,
            progress_fn=lambda step, m: evals.append(float(m["eval/episode_reward"])))
    return evals, make_policy(params, deterministic=True)


def test_ppo_learns_on_an_mjx_env(env, optimum, allow_key_reuse):
    check_learnt(env, optimum, *train_ppo(env))


# brax's PPO on two (forced) CPU devices: its training state goes through
# jax.device_put_replicated onto both and its pmapped steps run on both, as on a machine with
# two GPUs. XLA_FLAGS must be set before JAX starts, hence a subprocess.
TWO_DEVICES = textwrap.dedent(
    """
    import json, sys
    import jax
    sys.path.insert(0, sys.argv[1])
    import test_brax_training as t
    from jaxmdrl.envs.brax_env import trainer_compat
    assert jax.local_device_count() == 2, jax.devices()
    with trainer_compat():
        state = jax.device_put_replicated({"w": jax.numpy.arange(3.0)}, jax.local_devices())
        placed = sorted(s.device.id for s in state["w"].addressable_shards)
    env = t.make_env()
    optimum = t.optimum_of(env)
    evals, policy = t.train_ppo(env)
    t.check_learnt(env, optimum, evals, policy)
    print(json.dumps({"evals": evals, "optimum": optimum, "placed": placed}))
    """
)


def run_script(script: str, timeout: float, **env) -> dict:
    """Run ``script`` in a fresh CPU-only Python (this folder as its argument, ``env`` added
    to the environment) and return the JSON object it prints last."""
    proc = subprocess.run([sys.executable, "-c", script, os.path.dirname(__file__)],
                          env=dict(os.environ, JAX_PLATFORMS="cpu", **env),
                          capture_output=True, text=True, timeout=timeout)
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    print(out)
    return out


def test_ppo_learns_on_two_devices():
    out = run_script(TWO_DEVICES, 600, XLA_FLAGS="--xla_force_host_platform_device_count=2")
    assert out["placed"] == [0, 1]
    assert out["evals"][-1] >= 0.5 * out["optimum"]


def test_sac_learns_on_an_mjx_env(env, optimum, allow_key_reuse):
    from brax.training.agents.sac import train as sac

    evals = []
    with trainer_compat():
        make_policy, params, _ = sac.train(
            environment=env, num_timesteps=6_000, episode_length=EPISODE, num_envs=8,
            batch_size=64, min_replay_size=160, max_replay_size=10_000,
            grad_updates_per_step=4, num_evals=3, num_eval_envs=16, deterministic_eval=True,
            seed=0, progress_fn=lambda step, m: evals.append(float(m["eval/episode_reward"])))
    check_learnt(env, optimum, evals, make_policy(params, deterministic=True))


# The hexapod's jit(vmap(env.step)) at 48 environments on two CPU threads: MJX's batched
# Cholesky factorisations, spread over XLA's intra-op pool by jaxlib 0.10's LAPACK kernels,
# wedged it for good (3 of 3 runs hung without trainer_compat's unbatched lowering,
# 2026-12-24). The suite pins each worker to one core, where the pool has one thread and
# cannot wedge, so the subprocess takes every core it may use first.
WIDE_BATCH = textwrap.dedent(
    """
    import json, os
    try:
        os.sched_setaffinity(0, set(range(os.cpu_count())))
    except (AttributeError, OSError):
        pass
    import jax, jax.numpy as jnp, numpy as np
    from jaxmdrl.envs import hexapod
    from jaxmdrl.envs.brax_env import trainer_compat
    env = hexapod.brax_env()
    B = 48
    s = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.key(0), B))
    actions = jax.random.uniform(jax.random.key(1), (3, B, 18), minval=-1.0, maxval=1.0)
    with trainer_compat():
        step = jax.jit(jax.vmap(env.step))
        for a in actions:
            s = step(s, a)
        qpos = np.asarray(jax.block_until_ready(s.pipeline_state.qpos))
    one = jax.jit(env.step)
    alone = []
    for i in (0, 17, 47):   # the same envs stepped one at a time (no batch to spread)
        si = env.reset(jax.random.split(jax.random.key(0), B)[i])
        for a in actions:
            si = one(si, a[i])
        alone.append(np.asarray(si.pipeline_state.qpos))
    print(json.dumps({"cpus": len(os.sched_getaffinity(0)),
                      "diff": float(np.abs(qpos[[0, 17, 47]] - np.array(alone)).max()),
                      "moved": float(np.abs(qpos[:, 7:] - qpos[0, 7:]).max())}))
    """
)


def test_hexapod_steps_a_wide_batch_on_every_core():
    out = run_script(WIDE_BATCH, 300)
    assert out["diff"] <= 1e-5          # the batched step is the per-env step
    assert out["moved"] > 1e-3          # different actions moved the joints differently

