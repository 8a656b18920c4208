"""RTE on the hexapod with a leg removed (native MuJoCo, 3-s gaits): a small x-y MAP-Elites
repertoire, then RTE against MCTS on the uncorrected repertoire, with the same goals.
The full-size experiment is ``jaxmdrl rte --robot hexapod`` (numbers in
``rte.hexapod_setup``'s docstring).
"""

from __future__ import annotations

import argparse
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxmdrl.envs import hexapod
from jaxmdrl.methods import rte

pytestmark = pytest.mark.xla_optimized  # see tests/conftest.py (xla_effort)

B = 8           # replicates per method
DAMAGE = "leg-1"


@pytest.fixture(scope="module")
def hexapod_run(tmp_path_factory):
    from jaxmdrl.commands import map_elites

    path = str(tmp_path_factory.mktemp("rte_hexapod") / "xy.npz")
    p = argparse.ArgumentParser()
    map_elites.add_arguments(p)
    assert map_elites.run(p.parse_args(["--task", "hexapod-xy", "--evals", "1024", "--batch",
                                        "256", "--backend", "native", "--out", path,
                                        "--no-progress"])) == 0
    base = rte.RTEConfig()
    rep, world, execute, cfg = rte.hexapod_setup(
        DAMAGE, path, backend="native", num_goals=3, max_actions_per_goal=15,
        mcts=dataclasses.replace(base.mcts, num_simulations=64))

    @jax.jit
    def go(key):
        key_goals, key_run = jax.random.split(key)
        goals = jax.vmap(lambda k: rte.sample_goals(k, world, jnp.zeros(2), cfg.num_goals,
                                                    cfg.goal_distance))(
            jax.random.split(key_goals, B))
        keys = jax.random.split(key_run, (2, B))
        return jax.vmap(lambda m, ks: jax.vmap(
            lambda k, g: rte.run(k, world, rep, execute, cfg, m, goals=g))(ks, goals))(
                jnp.array([rte.RTE, rte.NO_LEARNING]), keys)

    return rep, world, cfg, go(jax.random.key(0))


def test_rte_beats_no_learning_with_a_leg_removed(hexapod_run):
    rep, world, cfg, states = hexapod_run
    rte_s, none_s = (jax.tree.map(lambda x: x[m], states) for m in range(2))
    np.testing.assert_array_equal(np.asarray(rte_s.goals), np.asarray(none_s.goals))
    s_rte, s_none = rte.summarize(rte_s, cfg), rte.summarize(none_s, cfg)
    g_rte = np.asarray(rte_s.reached).sum(1)
    g_none = np.asarray(none_s.reached).sum(1)
    # Measured (this seed): success 0.67 vs 0.46, goals per replicate median 2 vs 1
    # (full map, 10 replicates x 5 goals: 0.82 vs 0.22, see rte.hexapod_setup).
    assert s_rte["success_rate"] > s_none["success_rate"] + 0.1
    assert np.median(g_rte) > np.median(g_none)
    assert s_rte["collision_rate"] <= s_none["collision_rate"]
    # The GP-corrected repertoire predicts the damaged robot better than the repertoire:
    # every replicate on the gaits it executed (it learns what it saw), and the median
    # replicate over every gait. Not every replicate over every gait: the correction
    # extrapolates to the gaits the replicate did not try, and 3 of 72 replicates made the
    # prediction worse there (keys 0-5 on a CPU and 0-2 on an H100: tried-gait error
    # 0.26-0.63 of the repertoire's, median all-gait error 0.65-0.69 of it; the worst
    # replicates' all-gait errors 0.92 and 0.99 of it).
    o = hexapod.evaluate_outcome(np.asarray(rep.genotypes), DAMAGE, backend="native",
                                 episode_s=3.0)
    truth = np.asarray(o.xy)
    prior = np.linalg.norm(np.asarray(rep.outcomes)[:, :2] - truth, axis=1)
    means = jax.jit(jax.vmap(lambda model: rte.predict_repertoire(model, rep)[0]))(rte_s.gp)
    xy = np.asarray(means)[..., :2] * cfg.outcome_scale
    err = np.linalg.norm(xy - truth[None], axis=-1)  # [B, R]
    chosen = np.asarray(rte_s.chosen)
    for r in range(B):
        tried = np.unique(chosen[r][chosen[r] >= 0])
        assert len(tried) >= 5, (r, tried)
        assert err[r, tried].mean() < 0.75 * prior[tried].mean(), (
            r, err[r, tried].mean(), prior[tried].mean())
    assert np.median(err.mean(1)) < 0.8 * prior.mean(), (err.mean(1), prior.mean())
