"""Black-DROPS and GP-MI: rollout sampling statistics, model rollouts against a NumPy loop,
model identification / joint GP-MI fit recovering the pendubot's parameters, and a short
jitted, vmapped learning run that clearly beats the random episode."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxmdrl import gp
from jaxmdrl.envs.cartpole import CartPole
from jaxmdrl.envs.pendubot import Pendubot
from jaxmdrl.methods import blackdrops as bd
from jaxmdrl.methods import gpmi


@pytest.mark.x64
def test_sample_delta_is_clipped_gaussian():
    # eps ~ N(0, 1) clipped to [-1, 1]: E = 0, E[eps^2] = P(|x|<1) Var_trunc + P(|x|>1)
    # = 0.682689 * (1 - 2 * 0.241971 / 0.682689) + 0.317311 = 0.516058 -> sd 0.718372
    key = jax.random.key(0)
    mean = jnp.array([[1.0, -2.0, 0.0]])
    var = jnp.array([[0.04, 1.0, 0.0]])
    d = jax.jit(jax.vmap(lambda k: bd.sample_delta(k, mean, var)[0]))(jax.random.split(key, 20000))
    sd = np.sqrt(np.asarray(var[0]))
    assert np.all(np.abs(np.asarray(d) - np.asarray(mean[0])) <= sd + 1e-6)  # mu +/- sigma
    np.testing.assert_allclose(d.mean(0), mean[0], atol=0.02)
    np.testing.assert_allclose(d.std(0), 0.718372 * sd, rtol=0.02, atol=1e-7)


def _random_data(task, key, episodes, capacity):
    data = gp.data_init(capacity, task.model_input_dim + 1, task.state_dim)
    for k in jax.random.split(key, episodes):
        ep = task.run_episode(k, task.random_action)
        Z, dY = bd.episode_data(task, ep)
        data = gp.data_add_batch(data, Z, dY)
    return data


def test_mean_model_rollout_matches_numpy_loop():
    task = CartPole(backend="analytic", init_std=0.0, horizon_s=1.5)  # 15 steps
    cfg = bd.BlackDropsConfig(task=task, episodes=1, stochastic=False).validate()
    data = _random_data(task, jax.random.key(1), 1, cfg.capacity)
    params = gp.init_params(gp.SquaredExpARD.create(6, 1.0, 0.1), gp.ZeroMean(), 4, 1e-4)
    post = gp.condition(params, data)
    theta = cfg.policy.random_params(jax.random.key(2), 1.0)
    got = bd.model_returns(jax.random.key(3), cfg, post, theta[None])[0, 0]
    @jax.jit
    def features_action(s):
        feats = task.model_input(s)
        return jnp.concatenate([feats, cfg.policy.apply(theta, feats)])

    predict_mean = jax.jit(gp.predict_mean)
    s, total = np.zeros(4, np.float32), 0.0  # deterministic start (init_std = 0)
    for _ in range(task.horizon):  # one step at a time, on the host
        z = features_action(jnp.asarray(s))
        s = s + np.asarray(predict_mean(post, z[None])[0])
        x, th = float(s[0]), float(s[1])  # reward by its formula: tip (x - l sin, -l cos)
        d2 = (x - 0.5 * np.sin(th)) ** 2 + (-0.5 * np.cos(th) - 0.5) ** 2
        total += np.exp(-0.5 * d2 / 0.25**2)
    np.testing.assert_allclose(float(got), total, rtol=1e-3, atol=1e-4)


def test_model_fitted_and_rolled_out_on_the_valid_rows_only_is_the_same_model():
    # the driver fits the GP on the rows the data can hold by an episode and rolls out a
    # model cut to them: the likelihood it maximises is that of the full-capacity data,
    # the fit reaches as good an optimum (float32 L-BFGS paths differ in the flat
    # directions), and the cut model predicts / rolls out as a GP conditioned on exactly
    # those rows
    task = CartPole(backend="analytic", horizon_s=1.5)  # 15 steps
    cfg = bd.BlackDropsConfig(task=task, episodes=4).validate()  # capacity 75
    state, _ = bd.init(jax.random.key(31), cfg)
    state, _ = bd.run_on_system(jax.random.key(32), cfg, state, random=True)  # 30 rows
    data = state.data
    rows = gp.data_head(data, 30)
    ref_data = gp.data_from_arrays(data.X[:30], data.Y[:30])
    p0 = state.gp_params
    lml = [gp.log_marginal_likelihood(p0, d) for d in (data, rows, ref_data)]
    np.testing.assert_allclose(lml[1], lml[0], rtol=1e-5)
    np.testing.assert_allclose(lml[2], lml[0], rtol=1e-5)
    fit = jax.jit(bd.fit_model, static_argnums=(1, 3))
    s_full, full, lml_full = fit(jax.random.key(33), cfg, state, None)
    _, _, lml_cut = fit(jax.random.key(33), cfg, state, 30)
    assert float(lml_full) > float(jnp.sum(lml[0])) + 10.0  # the fit did climb
    np.testing.assert_allclose(lml_cut, lml_full, rtol=2e-3)
    cut = bd.truncate_model(cfg, full, 30)
    assert cut.data.X.shape[0] == 30 and full.data.X.shape[0] == 75
    Zq = jax.random.normal(jax.random.key(34), (50, 6))
    for got, want in zip(gp.predict(cut, Zq), gp.predict(full, Zq)):  # float32 sums of
        np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-4)  # large, cancelling alpha
    # at the (well-conditioned) initial hyper-parameters: as conditioned on the 30 rows
    cut0 = bd.truncate_model(cfg, gp.condition(p0, data), 30)
    for got, want in zip(gp.predict(cut0, Zq), gp.predict(gp.condition(p0, ref_data), Zq)):
        np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-6)
    theta = cfg.policy.random_params(jax.random.key(35), 0.5)[None]
    ret = [bd.model_returns(jax.random.key(36), cfg, m, theta) for m in (cut, full)]
    np.testing.assert_allclose(ret[0], ret[1], rtol=1e-4, atol=1e-5)


def test_policy_observation_noise_in_rollouts_matches_the_system():
    # On the system the policy sees s + N(0, 0.01^2). The GP learns the noise of a state
    # change (two observations), so the rollouts give the policy sigma_n / sqrt(2): fitted
    # on two random episodes, that is the system's 0.01 for the positions (x, theta),
    # whose changes the GP fits to the noise level.
    task = CartPole(backend="analytic")
    cfg = bd.BlackDropsConfig(task=task, episodes=1).validate()
    state, _ = jax.jit(lambda k: bd.init(k, cfg))(jax.random.key(11))
    state, _ = jax.jit(lambda k, s: bd.run_on_system(k, cfg, s, random=True))(
        jax.random.key(12), state)
    _, post, _ = jax.jit(lambda k, s: bd.fit_model(k, cfg, s))(jax.random.key(13), state)
    sd = np.asarray(bd.observation_noise_sd(cfg, post))
    sd_change = np.sqrt(np.exp(np.asarray(post.params.log_noise, np.float64)))
    np.testing.assert_allclose(sd, sd_change / np.sqrt(2.0), rtol=1e-6)  # PILCO's halving
    # one 4-s episode estimates the noise to 11-24 % (seeds 11-13); without the halving the
    # positions' sd would be 57-76 % above the system's
    np.testing.assert_allclose(sd[:2], task.obs_noise, rtol=0.3)
    assert np.all(np.abs(sd_change[:2] / task.obs_noise - 1.0) > 0.4)
    for off in (cfg.replace(policy_obs_noise=False), cfg.replace(stochastic=False)):
        assert np.all(np.asarray(bd.observation_noise_sd(off, post)) == 0.0)


def test_first_policy_is_unsaturated_unlike_the_reference_box_draw():
    # init() starts the first optimisation from weights in +/- 0.5: along the random
    # episode's observations the hidden tanh units stay in their linear range (the
    # policy is smooth in the state); weights drawn in the whole box [-5, 5] (the
    # reference's start) saturate most units (a bang-bang, discontinuous policy)
    task = CartPole(backend="analytic")
    cfg = bd.BlackDropsConfig(task=task, episodes=1).validate()
    states, _ = jax.vmap(lambda k: bd.init(k, cfg))(jax.random.split(jax.random.key(21), 8))
    feats = task.model_input(task.run_episode(jax.random.key(22), task.random_action).obs)

    def saturated_fraction(params):  # |tanh(a)| > 0.95 over units x states x replicates
        pol = cfg.policy
        h = jax.vmap(lambda p: jnp.tanh(pol._scaled(feats) @ pol.unflatten(p)["W1"].T
                                        + pol.unflatten(p)["b1"]))(params)
        return float(jnp.mean(jnp.abs(h) > 0.95))

    box = jax.vmap(lambda k: cfg.policy.random_params(k, cfg.bound))(
        jax.random.split(jax.random.key(23), 8))
    assert saturated_fraction(states.policy_params) < 0.05
    assert saturated_fraction(box) > 0.4


def test_model_identification_and_gpmi_recover_pendubot_parameters():
    task = Pendubot(backend="analytic", horizon_s=1.0)  # 20 steps per episode
    data = _random_data(task, jax.random.key(4), 3, 60)
    phi0 = gpmi.wrong_phi(task)  # +40 %, -40 %, +30 %, -35 %
    phi_mi, _ = jax.jit(lambda d: gpmi.identify(task, d, phi0, steps=400))(data)
    assert float(jnp.max(gpmi.phi_relative_error(task, phi_mi))) < 0.05
    _, phi, _ = jax.jit(lambda k, d: gpmi.fit_joint(k, task, d, phi0))(jax.random.key(5), data)
    err = np.asarray(gpmi.phi_relative_error(task, phi))
    assert err.max() < 0.10, (np.asarray(phi), err)


def test_short_learning_run_beats_random_episode():
    task = CartPole(backend="analytic")
    # notebooks/blackdrops.ipynb runs this very program at CI size: change both together
    cfg = bd.BlackDropsConfig(task=task, episodes=2, max_evals=1000).validate()
    run = jax.jit(jax.vmap(lambda k: bd.run(k, cfg)))
    state, rec = run(jax.random.split(jax.random.key(6), 2))
    reward = np.asarray(rec.reward)  # [2 replicates, 3 episodes]
    assert reward.shape == (2, 3)
    assert int(state.data.count[0]) == 3 * task.horizon  # fixed capacity, filled row by row
    np.testing.assert_allclose(rec.interaction_s[0], [4.0, 8.0, 12.0])
    # random actions from hanging: ~0 (tip ~1 m below the target: e^-8 per step); after
    # two learned episodes (1000 model evaluations each) the pole swings up: per-step
    # rewards near the top (~0.3-1) add up to > 1 within the 40 steps
    assert np.all(reward[:, 0] < 0.1)
    assert np.all(reward[:, 1:].max(axis=1) > np.maximum(1.0, 20 * reward[:, 0]))


def test_summary_interaction_to_solve_and_json_fields():
    # 3 replicates x 4 episodes (random first): first solved at episodes 2, 4 and never;
    # interaction to solve = episodes x 4 s, the median over replicates counts "never" as inf
    task = CartPole(backend="analytic")
    cfg = bd.BlackDropsConfig(task=task, episodes=3).validate()
    solved = np.array([[0, 1, 0, 1], [0, 0, 0, 1], [0, 0, 0, 0]], bool)
    np.testing.assert_array_equal(bd.episodes_to_solve(jnp.asarray(solved)), [2, 4, 5])
    R, E1 = solved.shape
    reward = np.arange(R * E1, dtype=np.float32).reshape(R, E1)
    rec = bd.EpisodeRecord(reward=reward, rewards=np.zeros((R, E1, 40)), solved=solved,
                           interaction_s=np.tile(4.0 * np.arange(1, E1 + 1), (R, 1)),
                           model_reward=np.zeros((R, E1)), evals=np.zeros((R, E1), int),
                           phi=np.tile(np.asarray(task.PHI_TRUE), (R, E1, 1)),
                           lml=np.zeros((R, E1)))
    out = bd.summarise(cfg, rec, [{"fit_s": 1.0, "opt_s": 2.0, "run_s": 0.5}] * 3)
    s = out["summary"]
    assert s["interaction_s_to_solve_median"] == 16.0  # median of (8, 16, inf)
    assert s["episodes_to_solve_median"] == 4.0
    np.testing.assert_allclose(s["solved_fraction"], 2 / 3)
    np.testing.assert_allclose(s["reward_per_episode_median"], np.median(reward, 0))
    assert s["wall_s_per_episode_median"] == 3.5
    assert [r["interaction_s_to_solve"] for r in out["replicates"]] == [8.0, 16.0, None]


def test_command_episode_defaults_per_system_and_refuses_bad_counts():
    """``jaxmdrl blackdrops`` without ``--episodes``: 4 learned episodes on the cart-pole
    (the 20-s acceptance budget), 8 on the pendubot; the cart-pole's policy search is 4
    CMA-ES runs of 12 000 evaluations, the pendubot's one of 36 000 (flags override); a
    non-positive count is a usage error that names the flag."""
    import argparse

    from jaxmdrl.commands import blackdrops as cmd
    from jaxmdrl.utils import UsageError

    parser = argparse.ArgumentParser()
    cmd.add_arguments(parser)
    # (learned episodes, seconds of interaction with the random first episode)
    for system, (expected, seconds) in (("cartpole", (4, 20.0)), ("pendubot", (8, 22.5))):
        cfg = cmd.build_config(parser.parse_args(["--system", system, "--backend", "analytic"]))
        assert cfg.episodes == expected
        assert cfg.task.horizon_s * (cfg.episodes + 1) == pytest.approx(seconds)
        assert (cfg.starts, cfg.max_evals) == {"cartpole": (4, 12000),
                                               "pendubot": (1, 36000)}[system]
    cfg = cmd.build_config(parser.parse_args(["--system", "pendubot", "--episodes", "3"]))
    assert cfg.episodes == 3
    cfg = cmd.build_config(parser.parse_args(["--starts", "2", "--max-evals", "500"]))
    assert (cfg.starts, cfg.max_evals) == (2, 500)
    with pytest.raises(UsageError, match="--episodes"):
        cmd.build_config(parser.parse_args(["--episodes", "0"]))
    with pytest.raises(UsageError, match="--starts"):
        cmd.build_config(parser.parse_args(["--starts", "0"]))


def test_parallel_starts_find_better_policies_on_the_exact_model():
    # optimise_policy(starts=K): K independent CMA-ES runs side by side (vmapped), the
    # answer picked by fresh model rollouts among their means and best-seen candidates.
    # On the exact cart-pole model (prior "mi"), at the same budget per run, 4 starts give
    # better policies than 1: median model return (of ~32) over these 32 keys 10.6 vs 7.7
    # (key 7 instead of 31: 11.2 vs 8.8). The evaluation count reports the budget of all
    # the starts. 32 keys, not 8: on 8 the per-key spread (returns 3-20) leaves the median
    # at the mercy of rounding; session 9's L-BFGS stopping change moved it from 9.7 vs 7.8
    # to 9.8 vs 8.9
    task = CartPole(backend="analytic")
    medians = {}
    for K in (1, 4):
        cfg = bd.BlackDropsConfig(task=task, episodes=1, prior="mi", max_evals=600,
                                  popsize=16, rollouts=1, starts=K).validate()

        def one(k, cfg=cfg):
            k1, k2, k3 = jax.random.split(k, 3)
            st, _ = bd.init(k1, cfg)
            st2, res = bd.optimise_policy(k2, cfg, st, st.log_phi)
            ret = bd.model_returns(k3, cfg.replace(rollouts=32), st.log_phi,
                                   st2.policy_params[None])[0]
            return jnp.mean(ret), res.evals

        ret, evals = jax.jit(jax.vmap(one))(jax.random.split(jax.random.key(31), 32))
        medians[K] = float(np.median(ret))
        # 38 generations of 16 (the run stops at the first generation past the budget)
        np.testing.assert_array_equal(np.asarray(evals), K * 608)
    assert medians[4] > medians[1] + 1.0, medians


def test_command_json_keeps_finished_episodes_when_a_run_stops(tmp_path, monkeypatch):
    """The command rewrites its JSON after every episode ("complete": false until the
    last), so a run stopped mid-way keeps what it measured (here a driver with made-up
    records that is interrupted in its second learned episode)."""
    import argparse
    import json

    from jaxmdrl.commands import blackdrops as cmd

    R, interrupt_after = 3, [None]

    def record(episode):
        return bd.EpisodeRecord(
            reward=np.full(R, float(episode)), rewards=np.zeros((R, 40)),
            solved=np.array([episode >= 2, False, False]),
            interaction_s=np.full(R, 4.0 * (episode + 1)), model_reward=np.zeros(R),
            evals=np.zeros(R, int), phi=np.tile(np.asarray(CartPole.PHI_TRUE), (R, 1)),
            lml=np.zeros(R))

    class FakeRun:
        def __init__(self, config, key, replicates):
            self.config, self.first, self.compile_s = config, record(0), 1.5
            self.episodes_done = 0

        def episodes(self):
            for e in range(1, self.config.episodes + 1):
                if interrupt_after[0] is not None and e > interrupt_after[0]:
                    raise KeyboardInterrupt
                yield {"record": record(e), "fit_s": 0.1, "opt_s": 0.2, "run_s": 0.3}

    monkeypatch.setattr(bd, "ReplicatedRun", FakeRun)
    parser = argparse.ArgumentParser()
    cmd.add_arguments(parser)
    path = tmp_path / "bd.json"
    args = parser.parse_args(["--backend", "analytic", "--episodes", "3", "--replicates",
                              str(R), "--json", str(path)])
    interrupt_after[0] = 1
    with pytest.raises(KeyboardInterrupt):
        cmd.run(args)
    doc = json.loads(path.read_text())
    assert doc["complete"] is False
    assert doc["summary"]["reward_per_episode_median"] == [0.0, 1.0]  # random + 1 learned
    interrupt_after[0] = None
    assert cmd.run(args) == 0
    doc = json.loads(path.read_text())
    assert doc["complete"] is True
    assert doc["summary"]["reward_per_episode_median"] == [0.0, 1.0, 2.0, 3.0]
    assert doc["replicates"][0]["episodes_to_solve"] == 3  # solved from learned episode 2
    assert doc["config"]["starts"] == 4


def test_driver_restored_from_a_snapshot_runs_the_episodes_of_one_never_stopped():
    """ReplicatedRun.snapshot before learned episode 1, restored after that episode has
    run: the driver runs episode 1 again, bit for bit (records and state), and still has
    episode 2 to go. The snapshot holds everything an episode depends on besides the
    compiled programs (the carried key, every leaf of the state, the episodes done), which
    a new driver with the same config compiles identically; reusing this driver's keeps
    the test to one compilation of each phase (a phase compiles in ~35 s on a 2-core CPU;
    the command's resume after episode k is tested below, with a fake driver)."""
    import argparse

    from jaxmdrl.commands import blackdrops as cmd

    parser = argparse.ArgumentParser()
    cmd.add_arguments(parser)
    config = cmd.build_config(parser.parse_args(
        ["--backend", "analytic", "--episodes", "2", "--replicates", "2", "--max-evals", "100",
         "--rollouts", "1", "--starts", "1"]))
    driver = bd.ReplicatedRun(config, jax.random.key(3), 2)
    snap = driver.snapshot()
    first_ep = next(driver.episodes())
    state_after = [np.asarray(a) for a in jax.tree.leaves(driver.state)]
    assert driver.episodes_done == 1
    driver.restore(snap)
    assert driver.episodes_done == 0
    again = next(driver.episodes())
    assert driver.episodes_done == 1
    for a, b in zip(jax.tree.leaves(again["record"]), jax.tree.leaves(first_ep["record"])):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    for a, b in zip(jax.tree.leaves(driver.state), state_after):
        np.testing.assert_array_equal(np.asarray(a), b)
    assert float(np.max(np.asarray(first_ep["record"].evals))) > 0  # it did optimise
    # the state moved on (a restore that changed nothing would pass the checks above)
    assert any(not np.array_equal(snap[f"state{i}"], b) for i, b in enumerate(state_after))


def test_command_checkpoint_resumes_after_the_last_saved_episode(tmp_path, monkeypatch):
    """--checkpoint / --resume in the command (a driver with made-up records): a run
    stopped in its second learned episode resumes from the first, ends with every episode
    in the JSON, and a checkpoint of other settings is refused before anything runs."""
    import argparse
    import json

    from jaxmdrl.commands import blackdrops as cmd
    from jaxmdrl.utils import UsageError

    R, built = 2, []

    def record(episode):
        return bd.EpisodeRecord(
            reward=np.full(R, float(episode)), rewards=np.zeros((R, 40)),
            solved=np.zeros(R, bool), interaction_s=np.full(R, 4.0 * (episode + 1)),
            model_reward=np.zeros(R), evals=np.full(R, 10 * episode),
            phi=np.tile(np.asarray(CartPole.PHI_TRUE), (R, 1)), lml=np.zeros(R))

    class FakeRun:
        stop_after = None

        def __init__(self, config, key, replicates):
            self.config, self.first, self.compile_s = config, record(0), 1.5
            self.episodes_done, self.state = 0, np.zeros(3)
            built.append(self)

        def snapshot(self):
            return {"state0": self.state.copy(), "key": np.zeros(2, np.uint32),
                    "episodes_done": np.asarray(self.episodes_done)}

        def restore(self, arrays):
            self.state, self.episodes_done = arrays["state0"], int(arrays["episodes_done"])

        def episodes(self):
            for e in range(self.episodes_done + 1, self.config.episodes + 1):
                if self.stop_after is not None and e > self.stop_after:
                    raise KeyboardInterrupt
                self.state = self.state + e
                self.episodes_done = e
                yield {"record": record(e), "fit_s": 0.1, "opt_s": 0.2, "run_s": 0.3}

    monkeypatch.setattr(bd, "ReplicatedRun", FakeRun)
    parser = argparse.ArgumentParser()
    cmd.add_arguments(parser)
    ckpt, path = str(tmp_path / "ck.npz"), tmp_path / "bd.json"
    base = ["--backend", "analytic", "--episodes", "3", "--replicates", str(R), "--json",
            str(path), "--checkpoint", ckpt]
    FakeRun.stop_after = 1
    with pytest.raises(KeyboardInterrupt):
        cmd.run(parser.parse_args(base))
    FakeRun.stop_after = None
    assert cmd.run(parser.parse_args(base + ["--resume"])) == 0
    resumed = built[-1]
    np.testing.assert_array_equal(resumed.state, [6.0, 6.0, 6.0])  # 1 (saved) + 2 + 3
    doc = json.loads(path.read_text())
    assert doc["complete"] is True
    assert doc["summary"]["reward_per_episode_median"] == [0.0, 1.0, 2.0, 3.0]
    assert doc["replicates"][0]["evals_per_episode"] == [0, 10, 20, 30]
    assert len(doc["summary"]["model_fit_s_per_episode"]) == 3
    n = len(built)
    with pytest.raises(UsageError, match=r"written with max_evals=.* but this run has max_evals=123"):
        cmd.run(parser.parse_args(base + ["--resume", "--max-evals", "123"]))
    assert len(built) == n  # refused before a driver was built
