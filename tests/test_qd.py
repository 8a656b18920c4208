"""jaxmdrl.qd against NumPy float64 references, scikit-learn k-means, pyribs, and the
driver's resume guarantee (a subprocess stopped by SIGTERM and SIGKILL)."""

import os
import signal
import subprocess
import sys
import textwrap

import flax.serialization
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxmdrl import qd
from jaxmdrl.qd._variation import fast_bits, normal16

pytestmark = pytest.mark.xla_optimized  # no faster with optimisations off (164 -> 174 s)

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


# ---------------------------------------------------------------- references (NumPy)

def grid_index_ref(d, shape, low, high):
    d = np.asarray(d, np.float64)
    q = np.floor((d - low) / (high - low) * np.asarray(shape)).astype(np.int64)
    q = np.clip(q, 0, np.asarray(shape) - 1)
    return np.ravel_multi_index(tuple(q.T), shape)


def insert_ref(arch_f, arch_g, arch_d, cells, f, g, d, valid):
    """Sequential MAP-Elites insertion: per cell the batch's best (lowest index on ties)
    replaces the elite iff strictly better; invalid / non-finite candidates never enter."""
    arch_f, arch_g, arch_d = arch_f.copy(), arch_g.copy(), arch_d.copy()
    best = {}
    for i in range(len(f)):
        if not (valid[i] and np.isfinite(f[i]) and np.all(np.isfinite(d[i]))):
            continue
        c = cells[i]
        if c not in best or f[i] > f[best[c]]:
            best[c] = i
    inserted = np.zeros(len(f), bool)
    for c, i in best.items():
        if f[i] > arch_f[c]:
            arch_f[c], arch_g[c], arch_d[c] = f[i], g[i], d[i]
            inserted[i] = True
    return arch_f, arch_g, arch_d, inserted


# ---------------------------------------------------------------- tessellations

@pytest.mark.x64
def test_grid_index_matches_numpy_including_out_of_box():
    tess = qd.grid_tessellation((7, 5, 3), (-1.0, 0.0, 2.0), (1.0, 2.0, 5.0))
    rng = np.random.default_rng(0)
    d = rng.uniform(-1.5, 5.5, (2000, 3))  # many outside the box -> edge cells
    d[:3] = [[-1.0, 0.0, 2.0], [1.0, 2.0, 5.0], [0.0, 1.0, 3.5]]  # corners and a centre
    d = d.astype(jnp.asarray(1.0).dtype).astype(np.float64)
    got = np.asarray(jax.jit(tess.index)(jnp.asarray(d)))
    low, high = np.array(tess.low), np.array(tess.high)
    np.testing.assert_array_equal(got, grid_index_ref(d, tess.shape, low, high))
    # centres map to their own cell id
    np.testing.assert_array_equal(np.asarray(tess.index(tess.centers())),
                                  np.arange(tess.num_cells))


def test_cvt_nearest_centroid_and_lloyd_against_sklearn():
    from sklearn.cluster import KMeans

    key_c, key_x = jax.random.split(jax.random.key(1))
    tess = qd.cvt_tessellation(key_c, 64, 0.0, 1.0, num_descriptors=3, num_samples=4000,
                               iterations=30, block=700)
    c = np.asarray(tess.centroids, np.float64)
    assert np.all((c >= 0) & (c <= 1))
    x = np.asarray(jax.random.uniform(key_x, (3000, 3)), np.float64)
    got = np.asarray(jax.jit(tess.index)(jnp.asarray(x, jnp.float32)))  # 3000 > block: blocks
    dist = ((x[:, None, :] - c[None]) ** 2).sum(-1)
    # the chosen centroid is a nearest one (float32 distance ties at 1e-6)
    np.testing.assert_array_less(dist[np.arange(len(x)), got] - dist.min(1), 1e-6)
    assert np.mean(got == dist.argmin(1)) > 0.999
    # held-out quantisation energy within 3% of scikit-learn's k-means on as many samples
    ours = dist.min(1).mean()
    km = KMeans(64, n_init=1, random_state=0).fit(np.random.default_rng(0).uniform(
        0, 1, (4000, 3)))
    theirs = ((x - km.cluster_centers_[km.predict(x)]) ** 2).sum(-1).mean()
    random = ((x[:, None] - x[None, :64]) ** 2).sum(-1).min(1).mean()
    assert ours < 1.03 * theirs and ours < 0.8 * random


# ---------------------------------------------------------------- archive

@pytest.mark.x64
def test_insert_matches_sequential_reference_with_ties_invalid_and_nan():
    rng = np.random.default_rng(2)
    tess = qd.grid_tessellation((4, 4), 0.0, 1.0)
    dt = jnp.asarray(1.0).dtype  # float32, or float64 under JAX_ENABLE_X64
    archive = qd.archive_init(tess, 3, dt)
    assert np.all(np.asarray(archive.fitness) == -np.inf)
    ref_f = np.full(16, -np.inf)
    ref_g, ref_d = np.zeros((16, 3)), np.zeros((16, 2))
    insert = jax.jit(qd.archive_insert)
    for it in range(6):
        b = 40
        d = rng.uniform(0, 1, (b, 2))
        f = np.round(rng.normal(size=b) + 0.3 * it, 1)  # rounded: many exact ties
        g = rng.normal(size=(b, 3))
        valid = rng.uniform(size=b) > 0.2
        f[rng.integers(0, b, 3)] = np.nan
        d[rng.integers(0, b, 2), 0] = np.inf
        f, g, d = (a.astype(dt).astype(np.float64) for a in (f, g, d))
        cells = grid_index_ref(np.where(np.isfinite(d), d, 0.0), tess.shape, 0.0, 1.0)
        ref_f, ref_g, ref_d, ref_ins = insert_ref(ref_f, ref_g, ref_d, cells, f, g, d, valid)
        archive, inserted = insert(archive, jnp.asarray(g), jnp.asarray(f), jnp.asarray(d),
                                   jnp.asarray(valid))
        np.testing.assert_array_equal(np.asarray(inserted), ref_ins)
        np.testing.assert_array_equal(np.asarray(archive.fitness), ref_f)
        np.testing.assert_array_equal(np.asarray(archive.genotypes), ref_g)
        np.testing.assert_array_equal(np.asarray(archive.descriptors), ref_d)
    m = qd.archive_metrics(archive, qd_offset=5.0)
    filled = np.isfinite(ref_f)
    assert float(m["coverage"]) == pytest.approx(filled.mean())
    assert float(m["qd_score"]) == pytest.approx((ref_f[filled] + 5.0).sum())
    assert float(m["max_fitness"]) == ref_f[filled].max()


def mole_grid_ref(arch_f, arch_d, cell, centre, f, d, eps):
    """Cully et al. 2015's sequential replacement rule (``mole_grid``), one newcomer:
    it enters an empty cell, or if it beats the elite by more than eps, or if it is within
    eps of the elite and strictly closer to the cell centre."""
    if not np.isfinite(arch_f[cell]):
        return True
    gain = f - arch_f[cell]
    closer = np.linalg.norm(d - centre) < np.linalg.norm(arch_d[cell] - centre)
    return bool(gain > eps or (abs(gain) <= eps and closer))


def epsilon_batch_ref(arch_f, arch_d, cells, centres, f, d, ok, eps):
    """The batch form: per cell, the elite and the batch's candidates within eps of their
    best compete; the most central wins (ties: the elite, then the lowest index)."""
    inserted = np.zeros(len(f), bool)
    for c in set(cells[ok]):
        members = np.flatnonzero(ok & (cells == c))
        top = max(arch_f[c], f[members].max())
        dist = lambda x: np.linalg.norm(x - centres[c])  # noqa: E731
        winner, wd = None, np.inf
        if np.isfinite(arch_f[c]) and arch_f[c] >= top - eps:
            winner, wd = "elite", dist(arch_d[c])
        for i in members:
            if f[i] >= top - eps and dist(d[i]) < wd:
                winner, wd = i, dist(d[i])
        if winner != "elite":
            inserted[winner] = True
    return inserted


@pytest.mark.x64
def test_epsilon_insert_is_the_cully_mole_grid_rule():
    """``epsilon``: one at a time it is the original's sequential rule exactly (every branch
    taken: empty cell, gain > eps, within eps and more central, refused); in batches it is
    the per-cell competition of the reference, with invalid and NaN candidates dropped."""
    rng = np.random.default_rng(5)
    eps = 0.05
    dt = jnp.asarray(1.0).dtype
    tess = qd.grid_tessellation((5, 5), -0.125, 1.125)  # centres 0, 0.25, ..., 1 (as IT&E)
    centres = np.asarray(tess.centers(dt), np.float64)
    cells_all = np.arange(tess.num_cells)
    np.testing.assert_array_equal(np.asarray(tess.cell_centers(jnp.asarray(cells_all), dt)),
                                  centres)
    insert = jax.jit(lambda a, g, f, d, v: qd.archive_insert(a, g, f, d, v, epsilon=eps))
    archive = qd.archive_init(tess, 2, dt)
    ref_f, ref_d = np.full(25, -np.inf), np.zeros((25, 2))
    branches = {"empty": 0, "gain": 0, "central": 0, "refused": 0}
    for it in range(600):
        d = rng.uniform(0, 1, 2).astype(dt).astype(np.float64)
        f = float(np.asarray(rng.normal(0.02 * it / 100, 0.04), dt))
        c = int(grid_index_ref(d[None], tess.shape, -0.125, 1.125)[0])
        want = mole_grid_ref(ref_f, ref_d, c, centres[c], f, d, eps)
        if want:
            branch = ("empty" if not np.isfinite(ref_f[c]) else
                      "gain" if f - ref_f[c] > eps else "central")
            ref_f[c], ref_d[c] = f, d
        else:
            branch = "refused"
        branches[branch] += 1
        archive, ins = insert(archive, jnp.asarray(d[None]), jnp.asarray([f], dt),
                              jnp.asarray(d[None]), jnp.asarray([True]))
        assert bool(ins[0]) == want, (it, branch)
    np.testing.assert_array_equal(np.asarray(archive.fitness), ref_f)
    np.testing.assert_array_equal(np.asarray(archive.descriptors), ref_d)
    assert min(branches.values()) >= 20, branches
    # batches of 40 with invalid and non-finite candidates
    for it in range(8):
        b = 40
        d = rng.uniform(0, 1, (b, 2))
        f = rng.normal(0.1 * it, 0.05, b)
        valid = rng.uniform(size=b) > 0.2
        f[rng.integers(0, b, 3)] = np.nan
        d = d.astype(dt).astype(np.float64)
        f = f.astype(dt).astype(np.float64)
        ok = valid & np.isfinite(f)
        cells = grid_index_ref(d, tess.shape, -0.125, 1.125)
        want = epsilon_batch_ref(ref_f, ref_d, cells, centres, f, d, ok, eps)
        archive, ins = insert(archive, jnp.asarray(d), jnp.asarray(f), jnp.asarray(d),
                              jnp.asarray(valid))
        np.testing.assert_array_equal(np.asarray(ins), want)
        ref_f[cells[want]], ref_d[cells[want]] = f[want], d[want]
        np.testing.assert_array_equal(np.asarray(archive.fitness), ref_f)
    # the CVT's centres are its centroids
    cvt = qd.CVTTessellation(centroids=jnp.asarray(rng.uniform(0, 1, (7, 2)), dt))
    np.testing.assert_array_equal(np.asarray(cvt.cell_centers(jnp.asarray([3, 0, 6]), dt)),
                                  np.asarray(cvt.centroids)[[3, 0, 6]])


# ---------------------------------------------------------------- variation

def test_random_words_uniform_and_uncorrelated():
    bits = np.asarray(fast_bits(jax.random.key(3), (200_000,)), np.uint64)
    u = bits / 2.0**32
    counts = np.bincount((u * 64).astype(int), minlength=64)
    chi2 = ((counts - len(u) / 64) ** 2 / (len(u) / 64)).sum()
    assert chi2 < 110  # chi-square, 63 dof: P(> 110) ~ 2e-4
    for lag in (1, 2, 7):
        assert abs(np.corrcoef(u[:-lag], u[lag:])[0, 1]) < 0.01
    for k in (0, 15, 31):  # single bits are fair
        assert abs(((bits >> k) & 1).mean() - 0.5) < 0.005
    z = np.asarray(normal16(jax.random.key(4), (200_000,)), np.float64)
    assert abs(z.mean()) < 0.01 and abs(z.var() - 1) < 0.015
    assert abs(((z - z.mean()) ** 4).mean() / z.var() ** 2 - 3) < 0.06
    assert abs(np.mean(z < -1.0) - 0.158655) < 0.003


def test_isoline_and_gaussian_variation_statistics_and_bounds():
    key_a, key_b, key_c, key_g, key_x = jax.random.split(jax.random.key(5), 5)
    x1 = jax.random.uniform(key_x, (4000, 6), minval=0.3, maxval=0.7)
    x2 = jnp.roll(x1, 1, axis=0)
    # iso only, equal parents: child - x1 ~ N(0, iso^2 I)
    c = np.asarray(qd.isoline_variation(key_a, x1, x1, 0.02, 0.2) - x1)
    assert abs(c.std() - 0.02) < 0.0006 and abs(c.mean()) < 0.0005
    # line only: child - x1 = lambda (x2 - x1), lambda ~ N(0, line^2), one per child
    c = np.asarray(qd.isoline_variation(key_b, x1, x2, 0.0, 0.3)) - np.asarray(x1)
    diff = np.asarray(x2 - x1)
    lam = (c * diff).sum(1) / (diff * diff).sum(1)
    np.testing.assert_allclose(c, lam[:, None] * diff, atol=1e-6)
    assert abs(lam.std() - 0.3) < 0.012
    # clipped to the bounds
    c = np.asarray(qd.isoline_variation(key_c, x1, x2, 0.5, 3.0, 0.25, 0.75))
    assert c.min() >= 0.25 and c.max() <= 0.75 and np.mean(c == 0.75) > 0.05
    g = np.asarray(qd.gaussian_mutation(key_g, x1, 0.05)) - np.asarray(x1)
    assert abs(g.std() - 0.05) < 0.0015


def test_sampled_mutation_is_sferes_gen_sampled():
    """Cully et al. 2015's operator: genes on 21 levels of [0, 1]; each gene redrawn with
    probability 0.05 among all 21 levels (its own included), the others kept bit for bit."""
    levels = np.linspace(0.0, 1.0, 21)
    g = np.asarray(qd.sampled_genotypes(jax.random.key(30), 20_000, 36, 21), np.float64)
    idx = np.rint(g * 20).astype(int)
    np.testing.assert_allclose(g, levels[idx], atol=1e-7)  # on the grid
    counts = np.bincount(idx.ravel(), minlength=21)
    chi2 = ((counts - counts.mean()) ** 2 / counts.mean()).sum()
    assert chi2 < 50  # 20 dof: P(> 50) ~ 2e-4
    parents = jnp.asarray(levels[idx], jnp.float32)
    child = np.asarray(jax.jit(qd.sampled_mutation, static_argnums=(2, 3))(
        jax.random.key(31), parents, 0.05, 21))
    kept = child == np.asarray(parents)
    redrawn = np.rint(child * 20).astype(int)
    np.testing.assert_allclose(child, levels[redrawn], atol=1e-7)
    # P(changed) = rate * 20/21 (a redraw may pick the gene's own level)
    n = child.size
    p_changed = 0.05 * 20 / 21
    assert abs((~kept).mean() - p_changed) < 4 * np.sqrt(p_changed * (1 - p_changed) / n)
    # the genes that changed are uniform over the 20 other levels: relative to the parent
    # level, (new - old) mod 21 is uniform on 1..20
    shift = ((redrawn - idx) % 21)[~kept]
    c = np.bincount(shift, minlength=21)[1:]
    chi2 = ((c - c.mean()) ** 2 / c.mean()).sum()
    assert c.sum() > 30_000 and chi2 < 48  # 19 dof: P(> 48) ~ 2e-4
    # mutation decisions are independent across genes: changes per child ~ Binomial(36, p)
    per_child = (~kept).sum(1)
    assert abs(per_child.var() - 36 * p_changed * (1 - p_changed)) < 0.08
    # other bounds and levels
    c2 = np.asarray(qd.sampled_mutation(jax.random.key(32), jnp.full((1000, 8), -1.0), 1.0,
                                        3, -1.0, 1.0))
    assert set(np.unique(c2)) == {-1.0, 0.0, 1.0}
    with pytest.raises(ValueError, match="mutation_rate"):
        qd.MapElitesConfig(variation="sampled", mutation_rate=0.0).validate()
    # through the loop: every elite's genes stay on the 21 levels
    tess = qd.grid_tessellation((10, 10), 0.0, 1.0)
    config = qd.MapElitesConfig(batch_size=64, variation="sampled").validate()
    s, m = jax.jit(lambda k: qd.run_chunk(k, qd.map_elites_init(tess, 10), config, qd.arm,
                                          30))(jax.random.key(33))
    arch = np.asarray(s.archive.genotypes)[np.asarray(s.archive.filled)]
    np.testing.assert_allclose(arch, levels[np.rint(arch * 20).astype(int)], atol=1e-7)
    assert m["coverage"][-1] > m["coverage"][0] and np.all(np.diff(m["max_fitness"]) >= 0)


def test_select_uniform_only_filled_cells_and_uniformly():
    filled = np.zeros(300, bool)
    filled[np.random.default_rng(6).choice(300, 37, replace=False)] = True
    idx = np.asarray(qd.select_uniform(jax.random.key(7), jnp.asarray(filled), (2, 18_500)))
    assert filled[idx].all()
    counts = np.bincount(idx.ravel(), minlength=300)[filled]
    chi2 = ((counts - counts.mean()) ** 2 / counts.mean()).sum()
    assert chi2 < 75  # 36 dof: P(> 75) ~ 2e-4


# ---------------------------------------------------------------- the algorithm

def test_map_elites_arm_reaches_ribs_coverage_and_compiles_once():
    from ribs.archives import GridArchive
    from ribs.emitters import IsoLineEmitter
    from ribs.schedulers import Scheduler

    tess = qd.grid_tessellation((40, 40), 0.0, 1.0)
    config = qd.MapElitesConfig(batch_size=256, iso_sigma=0.01, line_sigma=0.2)
    fn = qd.make_run_chunk(config, qd.arm, 120, donate=False)
    state = qd.map_elites_init(tess, 10)
    keys = jax.random.split(jax.random.key(8))
    s1, m1 = fn(keys[0], state)
    s2, m2 = fn(keys[1], s1)  # a second chunk, a full archive: no recompilation
    assert fn._cache_size() == 1
    assert int(s2.evals) == 240 * 256 and int(s2.iteration) == 240
    cov = np.concatenate([m1["coverage"], m2["coverage"]])
    assert np.all(np.diff(cov) >= 0) and np.all(np.diff(m2["max_fitness"]) >= 0)
    # metrics agree with the final archive
    np.testing.assert_allclose(float(m2["qd_score"][-1]),
                               float(jnp.sum(jnp.where(s2.archive.filled,
                                                       s2.archive.fitness, 0.0))), rtol=1e-5)
    # every elite's stored fitness / descriptor are the arm's, and in its own cell
    f, d, _ = qd.arm(s2.archive.genotypes)
    filled = np.asarray(s2.archive.filled)
    np.testing.assert_allclose(np.asarray(f)[filled], np.asarray(s2.archive.fitness)[filled],
                               rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(np.asarray(tess.index(d))[filled], np.flatnonzero(filled))
    # pyribs, same task, operator and budget
    rng = np.random.default_rng(0)
    archive = GridArchive(solution_dim=10, dims=(40, 40), ranges=[(0.0, 1.0)] * 2, seed=0)
    emitter = IsoLineEmitter(archive, iso_sigma=0.01, line_sigma=0.2,
                             initial_solutions=rng.uniform(0, 1, (256, 10)),
                             bounds=[(0.0, 1.0)] * 10, batch_size=256, seed=0)
    scheduler = Scheduler(archive, [emitter])
    for _ in range(240):
        sols = scheduler.ask()
        fr, dr, _ = qd.arm(jnp.asarray(sols))
        scheduler.tell(np.asarray(fr), np.asarray(dr))
    ribs_cov = archive.stats.coverage
    assert cov[-1] >= ribs_cov - 0.02 and cov[-1] > 0.70  # a disc in a square: <= ~0.81
    assert float(m2["max_fitness"][-1]) > -1e-3  # the straight arm, fitness 0, is found


def test_vmap_over_seeds_equals_separate_runs_and_gaussian_variant():
    tess = qd.grid_tessellation((10, 10), 0.0, 1.0)
    config = qd.MapElitesConfig(batch_size=32, variation="gaussian", sigma=0.1, init_batches=2)
    state = qd.map_elites_init(tess, 5)
    run = lambda key: qd.run_chunk(key, state, config, qd.arm, 15)[0].archive.fitness  # noqa
    keys = lambda: jax.random.split(jax.random.key(9), 3)  # noqa: E731 - fresh each use
    batched = np.asarray(jax.jit(jax.vmap(run))(keys()))
    for r in range(3):
        np.testing.assert_allclose(batched[r], np.asarray(jax.jit(run)(keys()[r])), rtol=1e-6)
    assert len({tuple(np.isfinite(b)) for b in batched}) > 1  # seeds differ
    assert np.isfinite(batched).mean() > 0.3


def test_invalid_candidates_never_enter_through_the_loop():
    tess = qd.grid_tessellation((8, 8), 0.0, 1.0)
    config = qd.MapElitesConfig(batch_size=64)

    def evaluate(g):  # left half of descriptor space is "unstable"
        f, d, _ = qd.arm(g)
        return f, d, d[:, 0] > 0.5

    s, _ = jax.jit(lambda k: qd.run_chunk(k, qd.map_elites_init(tess, 4), config, evaluate,
                                          30))(jax.random.key(10))
    filled = np.asarray(s.archive.filled).reshape(8, 8)
    assert not filled[:4].any() and filled[4:].sum() > 10


# ---------------------------------------------------------------- driver

SCRIPT = textwrap.dedent("""
    import sys, time, jax
    from jaxmdrl import qd
    tess = qd.grid_tessellation((20, 20), 0.0, 1.0)
    config = qd.MapElitesConfig(batch_size=64)
    def on_chunk(done, m):
        print("CHUNK", done, flush=True)
        time.sleep(0.05)
    r = qd.run_map_elites(jax.random.key(11), qd.map_elites_init(tess, 6), config, qd.arm,
                          400, chunk=10, checkpoint=sys.argv[1], resume=True,
                          progress=False, on_chunk=on_chunk)
    sys.exit(3 if r.interrupted else 0)
""")


def _driver_run(path, **kw):
    tess = qd.grid_tessellation((20, 20), 0.0, 1.0)
    return qd.run_map_elites(jax.random.key(11), qd.map_elites_init(tess, 6),
                             qd.MapElitesConfig(batch_size=64), qd.arm, 400, chunk=10,
                             checkpoint=path, progress=False, **kw)


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGKILL])
def test_resume_after_kill_is_bit_for_bit(tmp_path, sig):
    script = tmp_path / "run.py"
    script.write_text(SCRIPT)
    ckpt = str(tmp_path / "map.npz")
    env = dict(os.environ, PYTHONPATH=REPO)
    proc = subprocess.Popen([sys.executable, str(script), ckpt], stdout=subprocess.PIPE,
                            text=True, env=env)
    for line in proc.stdout:
        if line.startswith("CHUNK") and int(line.split()[1]) >= 30:
            break
    proc.send_signal(sig)
    rc = proc.wait(timeout=60)
    proc.stdout.close()
    assert rc == (3 if sig == signal.SIGTERM else -signal.SIGKILL)
    _, meta, _ = qd.load_archive(ckpt)
    assert 30 <= meta["driver"]["done"] < 400  # stopped mid-run, a finished chunk on disk
    resumed = _driver_run(ckpt, resume=True)
    fresh = _driver_run(str(tmp_path / "fresh.npz"))
    for name in ("genotypes", "fitness", "descriptors"):
        np.testing.assert_array_equal(np.asarray(getattr(resumed.state.archive, name)),
                                      np.asarray(getattr(fresh.state.archive, name)))
    np.testing.assert_array_equal(resumed.metrics["coverage"], fresh.metrics["coverage"])
    assert int(resumed.state.evals) == 400 * 64
    loaded, _, _ = qd.load_archive(ckpt)
    np.testing.assert_array_equal(np.asarray(loaded.archive.fitness),
                                  np.asarray(fresh.state.archive.fitness))


def test_host_evaluation_path_matches_jitted_path(tmp_path):
    calls = []

    arm_jit = jax.jit(qd.arm)

    def host_arm(g):  # gets and returns NumPy arrays, like the native MuJoCo backend
        assert isinstance(g, np.ndarray)
        calls.append(len(g))
        return tuple(np.asarray(x) for x in arm_jit(g))

    tess = qd.grid_tessellation((20, 20), 0.0, 1.0)
    args = (qd.map_elites_init(tess, 6), qd.MapElitesConfig(batch_size=64))
    host = qd.run_map_elites(jax.random.key(12), *args, host_arm, 24, chunk=12,
                             host_evaluate=True, progress=False)
    jit = qd.run_map_elites(jax.random.key(12), *args, qd.arm, 24, chunk=12, progress=False)
    assert calls == [64] * 24
    np.testing.assert_array_equal(np.isfinite(host.state.archive.fitness),
                                  np.isfinite(jit.state.archive.fitness))
    np.testing.assert_allclose(np.asarray(host.state.archive.genotypes),
                               np.asarray(jit.state.archive.genotypes), atol=1e-6)


def test_resume_refuses_other_settings(tmp_path):
    from jaxmdrl.utils import UsageError

    path = str(tmp_path / "m.npz")
    tess = qd.grid_tessellation((5, 5), 0.0, 1.0)
    qd.run_map_elites(jax.random.key(0), qd.map_elites_init(tess, 3),
                      qd.MapElitesConfig(batch_size=8), qd.arm, 4, chunk=2, checkpoint=path,
                      progress=False)
    with pytest.raises(UsageError, match="batch_size=8"):
        qd.run_map_elites(jax.random.key(0), qd.map_elites_init(tess, 3),
                          qd.MapElitesConfig(batch_size=16), qd.arm, 4, chunk=2,
                          checkpoint=path, resume=True, progress=False)


def test_resume_with_a_larger_budget_extends_the_map_as_one_run(tmp_path):
    """A finished map resumed with more iterations ends with exactly the archive and metric
    history of one run asked for the larger total (the saved run was a whole number of
    chunks); fewer iterations than it holds are refused; a short last chunk is recorded."""
    from jaxmdrl.utils import UsageError

    tess = qd.grid_tessellation((10, 10), 0.0, 1.0)
    cfg = qd.MapElitesConfig(batch_size=16)

    def run(iterations, path, resume=False, chunk=2):
        return qd.run_map_elites(jax.random.key(3), qd.map_elites_init(tess, 4), cfg, qd.arm,
                                 iterations, chunk=chunk, checkpoint=str(path), resume=resume,
                                 progress=False)

    one = run(10, tmp_path / "one.npz")
    run(4, tmp_path / "ext.npz")
    ext = run(10, tmp_path / "ext.npz", resume=True)
    for name in ("genotypes", "fitness", "descriptors"):
        np.testing.assert_array_equal(np.asarray(getattr(ext.state.archive, name)),
                                      np.asarray(getattr(one.state.archive, name)))
    for m in ("coverage", "qd_score", "max_fitness", "inserted"):
        np.testing.assert_array_equal(ext.metrics[m], one.metrics[m])
    assert int(ext.state.evals) == 10 * 16
    _, meta, _ = qd.load_archive(str(tmp_path / "ext.npz"))
    assert meta["driver"]["iterations_asked"] == [4, 10] and meta["driver"]["same_as_one_run"]
    with pytest.raises(UsageError, match="already holds 10 iterations \\(160 evaluations\\)"):
        run(8, tmp_path / "ext.npz", resume=True)
    # 5 iterations end on a short chunk; a run of 9 would have split there differently
    run(5, tmp_path / "odd.npz")
    odd = run(9, tmp_path / "odd.npz", resume=True)
    _, meta, _ = qd.load_archive(str(tmp_path / "odd.npz"))
    assert meta["driver"]["same_as_one_run"] is False and int(odd.state.evals) == 9 * 16


# ---------------------------------------------------------------- CMA-ME

def test_cma_me_ranks_are_the_two_stage_improvement_rule():
    """New cells first (by fitness), then improvements (by gain), then the rest (by
    gain), invalid last -- pyribs' TwoStageImprovementRanker on the same statuses."""
    from ribs.emitters.rankers import ImprovementRanker, TwoStageImprovementRanker

    from jaxmdrl.qd._cma_me import _ranks, _statuses

    rng = np.random.default_rng(40)
    L = 37
    elite = np.where(rng.random(L) < 0.3, -np.inf, rng.normal(size=L))
    f = rng.normal(size=L)
    ok = rng.random(L) > 0.1
    config = qd.CMAMEConfig()
    st, val = _statuses(jnp.asarray(f), jnp.asarray(elite), jnp.asarray(elite > -np.inf),
                        jnp.asarray(ok), config)

    def rank(cfg):
        return np.asarray(_ranks(st[None], val[None], jnp.asarray(f[None]), cfg))[0].astype(int)

    ranks = rank(config)
    status = np.where(~ok, -1, np.where(elite == -np.inf, 2, np.where(f > elite, 1, 0)))
    value = np.where(~ok, -np.inf, np.where(status == 2, f, f - elite))
    np.testing.assert_array_equal(np.asarray(st), status)
    np.testing.assert_allclose(np.asarray(val), value, rtol=1e-6)

    order, _ = TwoStageImprovementRanker().rank(None, None, None,
                                                {"status": status, "value": value})
    ours = np.argsort(ranks)
    assert sorted(ranks) == list(range(L))
    # the same sequence of (status, value) keys; only ties (the invalid ones) may differ
    np.testing.assert_array_equal(status[ours], status[order])
    np.testing.assert_array_equal(value[ours], value[order])
    assert (status[ours] == -1).sum() == (~ok).sum() and np.all(status[ours][-(~ok).sum():] == -1)
    # the optimizing emitter: by fitness alone, invalid last
    by_f = np.argsort(rank(qd.CMAMEConfig(ranker="optimizing")))
    np.testing.assert_array_equal(f[by_f][:ok.sum()], np.sort(f[ok])[::-1])
    assert not ok[by_f][ok.sum():].any()
    # CMA-MAE's single stage (pyribs' ImprovementRanker): by value alone, invalid last
    by_value = np.argsort(rank(qd.CMAMEConfig(ranker="improvement_value")))
    order, _ = ImprovementRanker().rank(None, None, None, {"status": status, "value": value})
    np.testing.assert_array_equal(value[by_value], value[order])


def test_cma_mae_thresholds_statuses_and_elites_match_pyribs():
    """CMA-MAE's threshold archive, batch after batch (several candidates per cell, some
    below threshold_min): statuses, values, the batch threshold rule and the stored
    candidate equal pyribs' GridArchive(learning_rate, threshold_min).add."""
    from ribs.archives import GridArchive

    from jaxmdrl.qd._cma_me import _anneal, _statuses

    rng = np.random.default_rng(44)
    lr, tmin, B, D = 0.2, -1.0, 40, 3
    tess = qd.grid_tessellation((4, 4), 0.0, 1.0)
    config = qd.CMAMEConfig(num_emitters=1, emitter_batch=B, learning_rate=lr,
                            threshold_min=tmin, ranker="improvement_value")
    th = qd.cma_me_init(tess, jnp.full(D, 0.5), config).thresholds
    ref = GridArchive(solution_dim=D, dims=(4, 4), ranges=[(0.0, 1.0)] * 2,
                      learning_rate=lr, threshold_min=tmin)
    for _ in range(6):
        g = rng.random((B, D))
        desc = rng.random((B, 2)) ** 2  # crowd the low cells: many candidates per cell
        f = rng.normal(0.0, 1.0, B)
        info = ref.add(g, f, desc)
        g32, f32, d32 = (jnp.asarray(a, jnp.float32) for a in (g, f, desc))
        cell = tess.index(d32)
        ok = jnp.ones(B, bool)
        status, value = _statuses(f32, th.cells.fitness[cell], th.occupied[cell], ok, config)
        np.testing.assert_array_equal(np.asarray(status), info["status"])
        np.testing.assert_allclose(np.asarray(value), info["value"], rtol=1e-5, atol=1e-6)
        th = _anneal(th, g32, f32, d32, cell, status > 0, config)
        data = ref.data(["measures", "threshold", "solution"])
        cells = np.asarray(tess.index(jnp.asarray(data["measures"], jnp.float32)))
        np.testing.assert_array_equal(np.flatnonzero(np.asarray(th.occupied)), np.sort(cells))
        np.testing.assert_allclose(np.asarray(th.cells.fitness)[cells], data["threshold"],
                                   rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(np.asarray(th.cells.genotypes)[cells], data["solution"],
                                   rtol=1e-6)
        empty = ~np.asarray(th.occupied)
        assert np.all(np.asarray(th.cells.fitness)[empty] == tmin)


def test_cma_mae_arm_matches_pyribs():
    """CMA-MAE (learning rate 0.01, threshold_min = -pi^2, the arm's lowest fitness,
    single-stage improvement ranking, basic restarts) on the 100-D arm, 5 x 37 x 100
    iterations: the best-per-cell archive's coverage and QD score at least pyribs' CMA-MAE
    on the same settings (two seeds each; measured 0.584 / 0.611 and -258 / -249 against
    0.586 / 0.559 and -274 / -248), and its elites are what the arm gives them."""
    from ribs.archives import GridArchive
    from ribs.emitters import EvolutionStrategyEmitter
    from ribs.schedulers import Scheduler

    D, iters, tmin = 100, 100, -float(np.pi ** 2)
    tess = qd.grid_tessellation((40, 40), 0.0, 1.0)
    config = qd.CMAMEConfig.cma_mae(tmin, num_emitters=5, emitter_batch=37, sigma0=0.1)
    assert (config.learning_rate, config.ranker, config.restart) == (
        0.01, "improvement_value", "basic")
    ours, theirs = [], []
    for seed in (0, 1):
        s, m = qd.cma_me_run_chunk(jax.random.key(seed), qd.cma_me_init(tess, jnp.full(D, 0.5),
                                                                         config),
                                   config, qd.arm, iters)
        filled = np.asarray(s.archive.filled)
        f, _, _ = qd.arm(s.archive.genotypes)
        np.testing.assert_allclose(np.asarray(f)[filled], np.asarray(s.archive.fitness)[filled],
                                   rtol=1e-5, atol=1e-6)
        # every threshold lies between threshold_min and its cell's best fitness
        t = np.asarray(s.thresholds.cells.fitness)
        occ = np.asarray(s.thresholds.occupied)
        assert np.all(t[occ] > tmin) and np.all(t[occ] <= np.asarray(s.archive.fitness)[occ] + 1e-6)
        assert np.all(filled[occ])
        ours.append((float(m["coverage"][-1]), float(m["qd_score"][-1])))
        # the driver checkpoints the state as one flax blob: the thresholds travel too
        init = qd.cma_me_init(tess, jnp.full(D, 0.5), config)
        back = flax.serialization.from_bytes(init, flax.serialization.to_bytes(s))
        for a, b in zip(jax.tree.leaves(s), jax.tree.leaves(back)):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
        archive = GridArchive(solution_dim=D, dims=(40, 40), ranges=[(0.0, 1.0)] * 2, seed=seed,
                              learning_rate=0.01, threshold_min=tmin)
        result = GridArchive(solution_dim=D, dims=(40, 40), ranges=[(0.0, 1.0)] * 2, seed=seed)
        emitters = [EvolutionStrategyEmitter(archive, x0=np.full(D, 0.5), sigma0=0.1,
                                             ranker="imp", selection_rule="mu",
                                             restart_rule="basic", bounds=[(0.0, 1.0)] * D,
                                             batch_size=37, seed=10 * seed + i)
                    for i in range(5)]
        scheduler = Scheduler(archive, emitters, result_archive=result)
        for _ in range(iters):
            sols = scheduler.ask()
            fr, dr, _ = qd.arm(jnp.asarray(sols))
            scheduler.tell(np.asarray(fr), np.asarray(dr))
        theirs.append((result.stats.coverage, result.stats.qd_score))
    cov, score = np.mean(ours, axis=0)
    cov_ref, score_ref = np.mean(theirs, axis=0)
    assert cov >= cov_ref - 0.02, (ours, theirs)
    assert score >= score_ref - 0.1 * abs(score_ref), (ours, theirs)


def test_cma_me_arm_100d_matches_ribs_and_beats_map_elites():
    """The 100-D arm of Fontaine et al. 2020 (here a 40 x 40 grid, 5 emitters x 37, 37,000
    evaluations): mean coverage and QD score over 4 seeds at least pyribs' CMA-ME's over 4
    seeds on the same budget, and far ahead of MAP-Elites with iso+line-DD (0.65 / -71).

    Measured 2026-12-20 (ribs 0.12.2, 2-core CPU): ours 0.739-0.755 / -12.9 to -16.6 per
    seed, pyribs 0.739-0.758 / -15.9 to -19.3. One seed against one seed, as this test
    first did, sat on a knife edge: pyribs' seed 0 (0.758) against our key 41 (0.735 to
    0.739, depending on how XLA compiled it) failed a 0.02 margin, while the means
    differ by less than 0.01."""
    from ribs.archives import GridArchive
    from ribs.emitters import EvolutionStrategyEmitter
    from ribs.schedulers import Scheduler

    D, iters, seeds = 100, 200, 4
    tess = qd.grid_tessellation((40, 40), 0.0, 1.0)
    config = qd.CMAMEConfig(num_emitters=5, emitter_batch=37, sigma0=0.1)
    cov, score = [], []
    for seed in range(seeds):
        state = qd.cma_me_init(tess, jnp.full(D, 0.5), config)
        s, m = qd.cma_me_run_chunk(jax.random.key(41 + seed), state, config, qd.arm, iters)
        assert int(s.evals) == iters * 185 and int(s.iteration) == iters
        cov.append(float(m["coverage"][-1]))
        score.append(float(m["qd_score"][-1]))
        assert np.all(np.diff(m["coverage"]) >= 0) and np.all(np.diff(m["max_fitness"]) >= 0)
        filled = np.asarray(s.archive.filled)
        f, d, _ = qd.arm(s.archive.genotypes)
        np.testing.assert_allclose(np.asarray(f)[filled], np.asarray(s.archive.fitness)[filled],
                                   rtol=1e-5, atol=1e-6)
        np.testing.assert_array_equal(np.asarray(tess.index(d))[filled], np.flatnonzero(filled))
        g = np.asarray(s.archive.genotypes)[filled]
        assert g.min() >= 0.0 and g.max() <= 1.0
    # MAP-Elites, same batch and budget (first key), against every CMA-ME seed
    me = qd.MapElitesConfig(batch_size=185)
    _, m_me = jax.jit(lambda k: qd.run_chunk(k, qd.map_elites_init(tess, D), me, qd.arm,
                                             iters))(jax.random.key(41))
    assert min(cov) >= float(m_me["coverage"][-1]) + 0.05, (cov, m_me["coverage"][-1])
    assert min(score) >= float(m_me["qd_score"][-1]) + 30.0, (score, m_me["qd_score"][-1])
    # pyribs' CMA-ME (improvement ranker, top-half recombination, no-improvement restarts)
    ribs_cov, ribs_score = [], []
    for seed in range(seeds):
        archive = GridArchive(solution_dim=D, dims=(40, 40), ranges=[(0.0, 1.0)] * 2,
                              seed=seed)
        emitters = [EvolutionStrategyEmitter(archive, x0=np.full(D, 0.5), sigma0=0.1,
                                             ranker="2imp", selection_rule="mu",
                                             restart_rule="no_improvement",
                                             bounds=[(0.0, 1.0)] * D, batch_size=37,
                                             seed=seed * 5 + i)
                    for i in range(5)]
        scheduler = Scheduler(archive, emitters)
        for _ in range(iters):
            sols = scheduler.ask()
            fr, dr, _ = qd.arm(jnp.asarray(sols))
            scheduler.tell(np.asarray(fr), np.asarray(dr))
        ribs_cov.append(float(archive.stats.coverage))
        ribs_score.append(float(archive.stats.qd_score))
    assert np.mean(cov) >= np.mean(ribs_cov) - 0.01, (cov, ribs_cov)
    assert np.mean(score) >= np.mean(ribs_score), (score, ribs_score)


def test_cma_me_restarts_and_bad_config():
    """An emitter that stops improving restarts from an elite with sigma0; the 'basic'
    rule restarts only on CMA-ES' own criteria; a bad setting is one clear error."""
    tess = qd.grid_tessellation((4, 4), 0.0, 1.0)  # 16 cells: filled at once, then stuck
    x0 = jnp.full(3, 0.5)
    run = lambda c: qd.cma_me_run_chunk(jax.random.key(42), qd.cma_me_init(tess, x0, c), c,  # noqa
                                        qd.arm, 60)
    s, m = run(qd.CMAMEConfig(num_emitters=3, emitter_batch=8))
    assert int(s.restarts.sum()) > 20 and int(m["restarts"].sum()) == int(s.restarts.sum())
    s_basic, m_basic = run(qd.CMAMEConfig(num_emitters=3, emitter_batch=8, restart="basic"))
    assert int(s_basic.restarts.sum()) < int(s.restarts.sum())
    with pytest.raises(ValueError, match="ranker"):
        qd.CMAMEConfig(ranker="imp").validate()
    with pytest.raises(ValueError, match="finite threshold_min"):
        qd.CMAMEConfig(learning_rate=0.5).validate()
    mae = qd.CMAMEConfig(num_emitters=3, emitter_batch=8, learning_rate=0.1, threshold_min=-1.0)
    with pytest.raises(ValueError, match="disagree"):  # a CMA-ME state told as CMA-MAE
        qd.cma_me_run_chunk(jax.random.key(0), qd.cma_me_init(tess, x0, qd.CMAMEConfig(
            num_emitters=3, emitter_batch=8)), mae, qd.arm, 1)


def test_cma_me_driver_resumes_bit_for_bit_and_host_path_matches(tmp_path):
    """CMA-ME through run_map_elites: stopped by SIGTERM after two chunks and resumed
    (emitters restored from the checkpoint), it ends with exactly the archive and emitters
    of an uninterrupted run; the host-evaluation path (native simulators) gives the same.
    The task computes each output in one correctly rounded operation (no sum, nothing XLA
    could contract into an FMA), so on a CPU evaluating it eagerly outside the compiled step
    changes no bit and the two paths agree bit for bit. On a GPU the host path's separate
    ask and tell programs and the chunk's scan sum in other orders: they agree to float32
    rounding grown over 40 CMA iterations (on an H100 at most 1.6e-5, and 7.7e-5 in the
    eigenvectors B), with the same cells filled."""

    def task(g):
        return (-jnp.abs(g[..., 2] - g[..., 3]), jnp.clip(g[..., :2], 0.0, 1.0),
                jnp.ones(g.shape[:-1], bool))

    tess = qd.grid_tessellation((10, 10), 0.0, 1.0)
    config = qd.CMAMEConfig(num_emitters=3, emitter_batch=8, sigma0=0.2)
    init = qd.cma_me_init(tess, jnp.full(6, 0.5), config)
    run = lambda path, **kw: qd.run_map_elites(jax.random.key(43), init, config, task, 40,  # noqa
                                               chunk=10, checkpoint=str(path), progress=False,
                                               **kw)
    fresh = run(tmp_path / "a.npz")

    def stop_after_two(done, m):
        if done == 20:
            os.kill(os.getpid(), signal.SIGTERM)

    part = run(tmp_path / "b.npz", on_chunk=stop_after_two)
    assert part.interrupted and int(part.state.iteration) == 20
    resumed = run(tmp_path / "b.npz", resume=True)
    host = qd.run_map_elites(jax.random.key(43), init, config,
                             lambda g: tuple(np.asarray(a) for a in task(g)), 40, chunk=10,
                             checkpoint=str(tmp_path / "c.npz"), progress=False,
                             host_evaluate=True)
    for a, b in zip(jax.tree.leaves(fresh.state), jax.tree.leaves(resumed.state)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    np.testing.assert_array_equal(fresh.metrics["qd_score"], resumed.metrics["qd_score"])
    np.testing.assert_array_equal(fresh.state.archive.filled, host.state.archive.filled)
    exact = jax.default_backend() == "cpu"
    for a, b in zip(jax.tree.leaves(fresh.state), jax.tree.leaves(host.state)):
        if exact:
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
        else:
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=0, atol=2e-4)
    assert int(fresh.state.restarts.sum()) > 0  # the emitters' restarts were exercised too
    with pytest.raises(ValueError, match="cma_me_init"):
        qd.run_map_elites(jax.random.key(0), qd.map_elites_init(tess, 6), config, qd.arm, 2,
                          progress=False)
