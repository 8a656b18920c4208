"""IT&E (jaxmdrl.methods.ite): M-BOA against a NumPy float64 re-implementation of the
Nature paper's rules, host loop = jitted loop = vmapped replicates, and the issue's
acceptance on the shipped hexapod map (6 single-leg removals x 10 seeds)."""

import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxmdrl import qd
from jaxmdrl.cli import main as cli_main
from jaxmdrl.commands.ite import shipped_map_path, shipped_oracle_path
from jaxmdrl.envs import hexapod
from jaxmdrl.methods import ite
from jaxmdrl.utils import UsageError


def synthetic_map(seed=0, n=8, fill=0.8, dtype=jnp.float32):
    """A 2-D n x n grid map: a descriptor inside each filled cell, prior = a smooth bump,
    'damaged' truth = the bump moved and scaled (positive, like a walking distance)."""
    rng = np.random.default_rng(seed)
    tess = qd.grid_tessellation((n, n), 0.0, 1.0)
    centers = np.asarray(tess.centers(), np.float64)
    desc = centers + rng.uniform(-0.4, 0.4, centers.shape) / n
    filled = rng.uniform(size=n * n) < fill
    prior = 1.0 + np.exp(-((desc - [0.7, 0.6]) ** 2).sum(1) / 0.1)
    truth = 0.3 + 0.8 * np.exp(-((desc - [0.3, 0.35]) ** 2).sum(1) / 0.08) \
        + 0.1 * rng.normal(size=n * n)
    fit = np.where(filled, prior, -np.inf)
    archive = qd.MapElitesArchive(genotypes=jnp.asarray(rng.uniform(size=(n * n, 3)), dtype),
                                  fitness=jnp.asarray(fit, dtype),
                                  descriptors=jnp.asarray(desc, dtype), tessellation=tess)
    return archive, np.where(filled, truth, -np.inf)


def matern52(A, B, l):
    r = np.sqrt(((A[:, None] - B[None]) ** 2).sum(-1)) / l
    return (1 + np.sqrt(5) * r + 5 / 3 * r * r) * np.exp(-np.sqrt(5) * r)


def mboa_reference(desc, prior, mask, table, l=0.4, noise=1e-3, kappa=0.05, T=20, ratio=0.9,
                   exclude_tried=False):
    """M-BOA in NumPy float64 (Cully et al. 2015, Methods): GP on y - P(x), Matérn 5/2,
    UCB argmax over the filled cells (the untried ones with ``exclude_tried``), stop at T
    or best >= ratio * max mean."""
    def posterior(idx, y):
        if not idx:
            return prior.copy(), np.ones(len(prior))
        Xo = desc[idx]
        K = matern52(Xo, Xo, l) + noise * np.eye(len(idx))
        Ks = matern52(desc, Xo, l)
        mu = prior + Ks @ np.linalg.solve(K, np.asarray(y) - prior[idx])
        var = 1.0 - np.einsum("ij,ji->i", Ks, np.linalg.solve(K, Ks.T))
        return mu, var

    idx, y = [], []
    for _ in range(T):
        mu, var = posterior(idx, y)
        allowed = mask.copy()
        if exclude_tried:
            allowed[idx] = False
        ucb = np.where(allowed, mu + kappa * np.sqrt(np.maximum(var, 0)), -np.inf)
        i = int(np.argmax(ucb))
        idx.append(i)
        y.append(table[i])
        mu, _ = posterior(idx, y)
        if max(y) >= ratio * np.max(mu[mask]):
            break
    return idx, y


_adapt = jax.jit(ite.adapt_table, static_argnums=(3,))  # one compile per dtype / config


def _reference_inputs(archive):
    """``(descriptors, prior, mask)`` of a map as NumPy arrays for :func:`mboa_reference`."""
    mask = np.isfinite(np.asarray(archive.fitness))
    prior = np.where(mask, np.asarray(archive.fitness), 0.0)
    return np.asarray(archive.descriptors), prior, mask


def test_settings_that_make_no_sense_are_refused_in_one_line(capsys):
    archive, table = synthetic_map(0)
    for bad in (dict(kappa=-1.0), dict(lengthscale=0.0), dict(stop_ratio=0.0),
                dict(noise=0.0), dict(obs_noise=-0.1), dict(max_trials=0), dict(episode_s=0.0)):
        name = next(iter(bad))
        with pytest.raises(UsageError, match=name):
            ite.adapt_table(jax.random.key(0), archive, jnp.asarray(table),
                            ite.ITEConfig(**bad))
    # the paper's settings, and the stop rule switched off (ratio above 1), pass
    assert ite.ITEConfig().validate() == ite.ITEConfig()
    ite.ITEConfig(stop_ratio=2.0, kappa=0.0).validate()
    capsys.readouterr()
    assert cli_main(["ite", "--kappa", "-1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "kappa must be >= 0" in err[0], err


@pytest.mark.x64
def test_mboa_matches_numpy_reference(x64):
    for seed in range(3):
        archive, table = synthetic_map(seed, dtype=jnp.float64)
        desc, prior, mask = _reference_inputs(archive)
        ref_idx, ref_y = mboa_reference(desc, prior, mask, table)
        _, tr = _adapt(jax.random.key(0), archive, jnp.asarray(table), ite.ITEConfig())
        n = int(tr["num_trials"])
        assert n == len(ref_idx) and n >= 2  # the first trial (best prior cell) never stops
        np.testing.assert_array_equal(np.asarray(tr["index"])[:n], ref_idx)
        np.testing.assert_allclose(np.asarray(tr["y"])[:n], ref_y)
        assert ref_idx[0] == int(np.argmax(prior + np.where(mask, 0, -np.inf)))
        assert not np.asarray(tr["valid"])[n:].any()
        assert int(tr["chosen"]) == ref_idx[int(np.argmax(ref_y))]


@pytest.mark.x64
def test_no_repeat_option_matches_numpy_reference_and_never_repeats(x64):
    """ITEConfig(exclude_tried=True) (``jaxmdrl ite --no-repeat``): the same trials as the
    NumPy reference that masks tried cells out of the UCB argmax, all distinct; with the
    paper's settings and no stop rule the argmax instead settles on one cell and repeats it
    (8 and 5 of 15 trials on legs 0 and 1 of the 12M-evaluation hexapod map)."""
    T, ratio = 12, 2.0  # a ratio of 2: the stop rule never fires, all T trials run
    repeated = 0
    for seed in range(3):
        archive, table = synthetic_map(seed, dtype=jnp.float64)
        desc, prior, mask = _reference_inputs(archive)
        ref_idx, ref_y = mboa_reference(desc, prior, mask, table, T=T, ratio=ratio,
                                        exclude_tried=True)
        config = ite.ITEConfig(max_trials=T, stop_ratio=ratio, exclude_tried=True)
        _, tr = _adapt(jax.random.key(0), archive, jnp.asarray(table), config)
        assert int(tr["num_trials"]) == T == len(ref_idx)
        np.testing.assert_array_equal(np.asarray(tr["index"]), ref_idx)
        np.testing.assert_allclose(np.asarray(tr["y"]), ref_y)
        assert len(set(ref_idx)) == T and mask[ref_idx].all()
        plain, _ = mboa_reference(desc, prior, mask, table, T=T, ratio=ratio)
        _, tr0 = _adapt(jax.random.key(0), archive, jnp.asarray(table),
                        ite.ITEConfig(max_trials=T, stop_ratio=ratio))
        np.testing.assert_array_equal(np.asarray(tr0["index"]), plain)
        repeated += len(set(plain)) < T
    assert repeated == 3  # the plain argmax repeats a cell on every one of these maps


def test_host_loop_and_vmapped_replicates_equal_the_jitted_loop():
    archive, table = synthetic_map(4)
    tab = jnp.asarray(table, jnp.float32)
    genotypes = np.asarray(archive.genotypes)
    config = ite.ITEConfig(obs_noise=0.05)
    keys = lambda: jax.random.split(jax.random.key(1), 6).reshape(2, 3)  # noqa: E731
    tables = jnp.stack([tab, tab[::-1]])
    rep = ite.adapt_replicates(keys(), archive, tables, config)
    assert len({tuple(np.asarray(rep["y"][0, s])) for s in range(3)}) == 3  # seeds differ
    for d, s in ((0, 0), (1, 2)):
        _, tr = _adapt(keys()[d, s], archive, tables[d], config)
        np.testing.assert_array_equal(np.asarray(rep["index"][d, s]), np.asarray(tr["index"]))
    # the host loop: trials evaluated outside jit (a genotype in, a distance out)
    lookup = {tuple(g): float(t) for g, t in zip(genotypes, table)}
    _, host = ite.adapt_host(keys()[0, 0], archive, lambda g: lookup[tuple(g)], config)
    n = host["num_trials"]
    assert n == int(rep["num_trials"][0, 0])
    np.testing.assert_array_equal(host["index"], np.asarray(rep["index"][0, 0])[:n])
    np.testing.assert_allclose(host["y"], np.asarray(rep["y"][0, 0])[:n], rtol=1e-5)


SHIPPED = os.path.exists(shipped_map_path()) and os.path.exists(shipped_oracle_path())


def _shipped():
    state, meta, _ = qd.load_archive(shipped_map_path())
    tables = ite.load_oracle_cache(shipped_oracle_path(), state.archive, "native", 5.0)
    return state.archive, meta, tables


def test_shipped_map_and_oracle_cache_are_real_evaluations():
    assert SHIPPED, "jaxmdrl/data/hexapod_map.npz and hexapod_oracle.npz must be shipped"
    archive, meta, tables = _shipped()
    assert sorted(tables) == [f"leg-{k}" for k in range(6)]
    rng = np.random.default_rng(0)
    filled = np.flatnonzero(np.asarray(archive.filled))
    cells = rng.choice(filled, 4, replace=False)
    genotypes = np.asarray(archive.genotypes)
    # the map's fitness is the intact robot's distance, in the cell of its duty factors
    f, d, v = hexapod.evaluate(genotypes[cells], None, backend="native")
    np.testing.assert_allclose(np.asarray(f), np.asarray(archive.fitness)[cells], atol=1e-4)
    np.testing.assert_array_equal(np.asarray(archive.tessellation.index(jnp.asarray(d))), cells)
    # the cached oracle tables are the damaged robot's distances (best cell + samples); a
    # different batch size changes float rounding of the batched control tables, which
    # these chaotic 5-s episodes amplify to millimetres: compared at 2 cm (a stale or
    # wrong table differs by decimetres, see the 1 % tibia study in the report)
    for k in (0, 4):
        table = tables[f"leg-{k}"]
        some = np.concatenate([[int(np.argmax(table))], cells[:3]])
        f, _, v = hexapod.evaluate(genotypes[some], f"leg-{k}", backend="native")
        np.testing.assert_allclose(np.where(np.asarray(v), np.asarray(f), 0.0), table[some],
                                   atol=2e-2)


def test_oracle_of_several_damages_is_each_damage_evaluated_alone():
    """``oracle_tables`` on MJX puts every (damage, gait) pair in one batch of damaged
    robots, in calls of ``batch`` rows with the last one padded: here 2 damages (a name and
    a ``Damage``) x 5 gaits in calls of 4, so the calls cross from one damage to the next.
    Each table must be that damage's own evaluation of the gaits, up to the float32 rounding
    of control tables computed in other batch shapes (measured over 1 s: 0 natively and
    1.1e-7 m with MJX on a CPU, 1.9e-9 m natively with the tables from an H100), with -inf
    in the empty cells."""
    archive, _, _ = _shipped()
    filled = np.flatnonzero(np.asarray(archive.filled))
    keep = filled[::1000][:5]
    fit = np.full(archive.num_cells, -np.inf, np.float32)
    fit[keep] = np.asarray(archive.fitness)[keep]
    small = archive.replace(fitness=jnp.asarray(fit))
    damages = ["leg-1", hexapod.shorten_leg(3, 0.5)]
    genotypes = np.asarray(archive.genotypes)[keep]
    for backend in ("native", "mjx"):
        tables = ite.oracle_tables(small, damages, backend=backend, episode_s=1.0, batch=4)
        assert len(tables) == 2
        for table, damage in zip(tables, damages):
            f, _, v = hexapod.evaluate(genotypes, damage, backend=backend, episode_s=1.0)
            np.testing.assert_allclose(table[keep], np.where(np.asarray(v), np.asarray(f), 0.0),
                                       rtol=0, atol=1e-5)
            assert np.isneginf(np.delete(table, keep)).all()
        assert np.abs(tables[0][keep] - tables[1][keep]).max() > 1e-3  # two robots differ
    single = ite.oracle_table(small, "leg-1", backend="native", episode_s=1.0)
    np.testing.assert_array_equal(single, ite.oracle_tables(small, ["leg-1"], backend="native",
                                                            episode_s=1.0)[0])


def test_oracle_cache_keeps_each_backends_tables_and_never_writes_into_the_package(
        tmp_path, monkeypatch):
    """MJX tables (a GPU's ``jaxmdrl ite``) added to a cache that holds native tables leave
    those as they were (each backend's run is compared with its own oracle; on an H100 a
    run once replaced the shipped native tables, and test_ite then found none), and the
    shipped map's new tables go to the user's cache, not into the installed package."""
    import shutil

    from jaxmdrl.commands.ite import oracle_cache_paths

    archive, _, native = _shipped()
    cache = tmp_path / "oracle.npz"
    shutil.copy(shipped_oracle_path(), cache)  # the shipped file's first format
    rng = np.random.default_rng(0)
    mjx_tables = {"leg-0": rng.normal(size=archive.num_cells), "leg-3": rng.normal(size=archive.num_cells)}
    ite.save_oracle_cache(str(cache), archive, mjx_tables, "mjx", 5.0)
    ite.save_oracle_cache(str(cache), archive, {"leg-1": mjx_tables["leg-0"] + 1}, "mjx", 5.0)
    back_native = ite.load_oracle_cache(str(cache), archive, "native", 5.0)
    assert sorted(back_native) == sorted(native)
    for k in native:
        np.testing.assert_array_equal(back_native[k], native[k])
    back_mjx = ite.load_oracle_cache(str(cache), archive, "mjx", 5.0)
    assert sorted(back_mjx) == ["leg-0", "leg-1", "leg-3"]
    np.testing.assert_array_equal(back_mjx["leg-3"], mjx_tables["leg-3"])
    np.testing.assert_array_equal(back_mjx["leg-1"], mjx_tables["leg-0"] + 1)
    assert ite.load_oracle_cache(str(cache), archive, "native", 4.0) == {}  # other episodes
    # the shipped map: read the package's tables, then the user's; write only the user's
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    reads, write = oracle_cache_paths(None, None)
    assert reads == [shipped_oracle_path(), write]
    assert write == str(tmp_path / "xdg" / "jaxmdrl" / "hexapod_oracle.npz")
    assert oracle_cache_paths("m.npz", None) == (["m.oracle.npz"], "m.oracle.npz")
    assert oracle_cache_paths("m.npz", "c.npz") == (["c.npz"], "c.npz")


def test_ite_recovers_from_each_single_leg_removal(tmp_path, capsys, monkeypatch, svg_backend):
    """Issue 4's setting, through ``jaxmdrl ite``: the 6 single-leg removals x 10 seeds,
    5 % measurement noise per trial, medians over seeds.

    What holds on this simulator and is asserted: IT&E stops within 15 trials with a gait
    in the top 2 % of the whole map on the damaged robot (the oracle table: every gait of
    the map evaluated on it), better than the median of random search given 15 trials,
    never worse than the intact robot's best gait, at least 1.5x its distance wherever that
    gait lost more than half its distance, at >= 60 % of the oracle for every leg and
    >= 90 % for at least three of the six. Issue 4's ">= 90 % of the oracle for each leg" is
    NOT met (0.62-1.00, mean 0.86; see the report): with a corner leg removed the map's
    best intact gaits often flip the robot, and the 6-D duty-factor prior ranks the damaged
    robot's best gaits low, so M-BOA's stop rule (0.9 x max predicted mean) fires on a
    good, not the best, gait; given all 15 trials without the stop rule it still reaches
    only 0.79 and 0.64 of the oracle for legs 1 and 2.
    """
    from jaxmdrl.commands.ite import acceptance_misses, user_oracle_path

    assert SHIPPED
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))  # a GPU's MJX oracle lands here
    out = tmp_path / "ite.json"
    assert cli_main(["ite", "--damage", "leg-0..leg-5", "--seeds", "10", "--obs-noise", "0.05",
                     "--json", str(out)]) == 0
    res = json.loads(out.read_text())
    archive, _, tables = _shipped()
    if res["config"]["backend"] != "native":  # auto on a GPU: compared with MJX's own oracle
        tables = ite.load_oracle_cache(user_oracle_path(), archive, res["config"]["backend"], 5.0)
    intact = np.asarray(archive.fitness)
    filled = np.isfinite(intact)
    best_intact = int(np.argmax(intact))
    rng = np.random.default_rng(0)
    assert [s["damage"] for s in res["summaries"]] == [f"leg-{k}" for k in range(6)]
    assert len(res["replicates"]) == 60
    verdicts = []
    for s in res["summaries"]:
        table = tables[s["damage"]]
        assert s["oracle_speed"] == pytest.approx(np.max(table) / 5.0)
        assert s["baseline_speed"] == pytest.approx(table[best_intact] / 5.0)
        reps = [r for r in res["replicates"] if r["damage"] == s["damage"]]
        found = np.median([r["distance_found"] for r in reps])
        assert s["speed_found_median"] == pytest.approx(found / 5.0)
        assert s["ratio_to_oracle_median"] == pytest.approx(
            np.median([r["distance_found"] for r in reps]) / np.max(table))
        # each replicate's answer is the damaged robot's real outcome of the cell chosen
        for r in reps:
            assert r["distance_found"] == pytest.approx(table[r["chosen_cell"]])
            assert len(r["trial_distances"]) == r["trials"]
        assert s["trials_median"] <= 15, s
        assert np.mean(table[filled] < found) >= 0.98, s
        random15 = np.median([rng.choice(table[filled], 15, replace=False).max()
                              for _ in range(500)])
        assert found > random15, (s, random15)
        assert found >= table[best_intact], s
        if table[best_intact] < 0.5 * intact[best_intact]:
            assert found >= 1.5 * table[best_intact], s
        assert s["ratio_to_oracle_median"] >= 0.6, s
        # the verdict the command prints, against the three conditions read directly
        assert s["beats_baseline"] == bool(found > table[best_intact])
        met = found >= 0.9 * np.max(table) and s["trials_median"] <= 15 and \
            found > table[best_intact]
        verdicts.append(met)
        assert (acceptance_misses(s) == []) == met, s
        # the prior diagnostics, against a direct NumPy reading of the two tables
        band = filled & (table >= 0.9 * np.max(table))
        assert s["oracle_band_size"] == band.sum() >= 1
        ranks = np.argsort(np.argsort(-np.where(filled, intact, -np.inf)))
        assert s["oracle_band_first_prior_rank"] == ranks[band].min()
        assert s["prior_damaged_corr"] == pytest.approx(
            np.corrcoef(intact[filled], table[filled])[0, 1], abs=1e-9)
    assert sum(s["ratio_to_oracle_median"] >= 0.9 for s in res["summaries"]) >= 3
    assert res["all_accepted"] == all(verdicts)
    # the demo: online native trials, every trial printed, a plot saved
    plot = tmp_path / "demo.png"
    assert cli_main(["demo", "--damage", "leg-2", "--plot", str(plot)]) == 0
    text = capsys.readouterr().out
    assert "IT&E stopped after" in text and plot.stat().st_size > 10_000
    # ... without touching the caller's matplotlib (a notebook's inline plots)
    import matplotlib
    import matplotlib.pyplot as plt

    assert matplotlib.get_backend() == "svg" and plt.get_fignums() == []
    assert plt.imread(str(plot)).shape[:2] == (432, 720)   # 6 x 3.6 in at 120 dpi
    assert cli_main(["ite", "--damage", "leg-9", "--seeds", "1"]) == 2  # one-line usage error


def test_map_elites_command_extends_a_finished_map_as_one_run(tmp_path, capsys):
    """--resume with a larger --evals: the map of one run with that budget, bit for bit
    (native MuJoCo is deterministic); another seed or a smaller budget is refused."""
    base = ["map-elites", "--task", "hexapod-duty", "--batch", "24", "--chunk", "1",
            "--backend", "native", "--no-progress"]
    one, ext = str(tmp_path / "one.npz"), str(tmp_path / "ext.npz")
    assert cli_main(base + ["--evals", "72", "--out", one]) == 0
    assert cli_main(base + ["--evals", "48", "--out", ext]) == 0
    assert cli_main(base + ["--evals", "72", "--out", ext, "--resume"]) == 0
    (a, _, _), (b, meta, _) = qd.load_archive(one), qd.load_archive(ext)
    for name in ("genotypes", "fitness", "descriptors"):
        np.testing.assert_array_equal(np.asarray(getattr(a.archive, name)),
                                      np.asarray(getattr(b.archive, name)))
    assert int(b.evals) == 72 and meta["driver"]["iterations_asked"] == [2, 3]
    assert len(meta["earlier_commands"]) == 1
    capsys.readouterr()
    assert cli_main(base + ["--evals", "96", "--out", ext, "--resume", "--seed", "1"]) == 2
    assert cli_main(base + ["--evals", "48", "--out", ext, "--resume"]) == 2
    err = capsys.readouterr().err
    assert "seed=0" in err and "already holds 3 iterations (72 evaluations)" in err


def test_map_elites_command_writes_a_consistent_map(tmp_path, capsys):
    out, js = tmp_path / "map.npz", tmp_path / "map.json"
    assert cli_main(["map-elites", "--task", "hexapod-duty", "--evals", "48", "--batch", "24",
                     "--backend", "native", "--out", str(out), "--json", str(js),
                     "--no-progress"]) == 0
    res = json.loads(js.read_text())
    state, meta, _ = qd.load_archive(str(out))
    a = state.archive
    filled = np.asarray(a.filled)
    assert res["summary"]["evals"] == 48 and int(state.evals) == 48
    assert res["summary"]["coverage"] == pytest.approx(filled.mean())
    assert res["summary"]["max_fitness"] == pytest.approx(float(np.max(a.fitness)))
    assert meta["task"] == "hexapod-duty" and res["summary"]["backend"] == "native"
    # elites sit in the cell of their own duty factors
    np.testing.assert_array_equal(np.asarray(a.tessellation.index(a.descriptors))[filled],
                                  np.flatnonzero(filled))
    assert cli_main(["map-elites", "--evals", "8", "--epsilon", "-0.1",
                     "--out", str(tmp_path / "bad.npz")]) == 2  # one-line usage error
    # Cully et al.'s operator: every gene of every elite on the 21 levels 0, 0.05, ..., 1
    assert cli_main(["map-elites", "--evals", "48", "--batch", "24", "--backend", "native",
                     "--variation", "sampled", "--out", str(out), "--json", str(js),
                     "--no-progress"]) == 0
    state, _, _ = qd.load_archive(str(out))
    g = np.asarray(state.archive.genotypes)[np.asarray(state.archive.filled)]
    assert g.size and np.abs(g * 20 - np.rint(g * 20)).max() < 1e-5
    assert json.loads(js.read_text())["config"]["variation"] == "sampled"
    assert cli_main(["map-elites", "--evals", "8", "--variation", "sampled",
                     "--mutation-rate", "1.5", "--out", str(tmp_path / "bad.npz")]) == 2
    # CMA-ME and CMA-MAE (thresholds from -1 m, the task's QD offset): 3 emitters x 8, the
    # emitters' state in the checkpoint, every elite in its own cell
    for algorithm in ("cma-me", "cma-mae"):
        assert cli_main(["map-elites", "--evals", "48", "--batch", "24", "--backend", "native",
                         "--algorithm", algorithm, "--emitter-batch", "8", "--out", str(out),
                         "--json", str(js), "--no-progress"]) == 0
        state, meta, arrays = qd.load_archive(str(out))
        a = state.archive
        filled = np.asarray(a.filled)
        assert "state_blob" in arrays and int(state.evals) == 48 and filled.sum() > 0
        np.testing.assert_array_equal(np.asarray(a.tessellation.index(a.descriptors))[filled],
                                      np.flatnonzero(filled))
        cfg = json.loads(js.read_text())["config"]
        assert cfg["algorithm"] == algorithm
    assert (cfg["learning_rate"], cfg["threshold_min"]) == (0.01, -1.0)
    assert cli_main(["map-elites", "--evals", "8", "--algorithm", "cma-me", "--epsilon", "0.05",
                     "--out", str(tmp_path / "bad.npz")]) == 2
    for bad in (["--algorithm", "cma-mae", "--learning-rate", "0"],
                ["--algorithm", "cma-mae", "--threshold-min=-inf"],
                ["--threshold-min=-1"], ["--learning-rate", "0.1"],  # map-elites has none
                ["--batch", "0"], ["--chunk", "0"], ["--chunk", "-2"]):
        assert cli_main(["map-elites", "--evals", "8", *bad,
                         "--out", str(tmp_path / "bad.npz")]) == 2, bad
    # a map that is not an .npz archive: one line that says so
    (tmp_path / "notes.npz").write_text("not a map")
    capsys.readouterr()
    assert cli_main(["ite", "--map", str(tmp_path / "notes.npz")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "is not an .npz archive" in err[0], err


def test_command_says_which_acceptance_condition_a_damage_misses():
    from jaxmdrl.commands.ite import acceptance_misses

    base = {"ratio_to_oracle_median": 0.95, "trials_median": 4.0, "beats_baseline": True,
            "baseline_speed": 0.05, "oracle_speed": 0.13}
    assert acceptance_misses(base) == []
    assert acceptance_misses({**base, "ratio_to_oracle_median": 0.788}) == ["ratio 0.79"]
    assert acceptance_misses({**base, "ratio_to_oracle_median": 0.8991}) == ["ratio 0.899"]
    assert acceptance_misses({**base, "trials_median": 17.5}) == ["17.5 trials"]
    # the intact robot's best gait is also the damaged robot's best: "faster" is impossible
    assert acceptance_misses({**base, "beats_baseline": False, "baseline_speed": 0.13}) == \
        ["= baseline, which is the oracle"]
    assert acceptance_misses({**base, "ratio_to_oracle_median": None,
                              "beats_baseline": False}) == ["no valid trial", "not above baseline"]
