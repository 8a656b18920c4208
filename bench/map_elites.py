"""MAP-Elites: the core loop (archive insertion + variation on the cheap planar arm)
against pyribs and QDax, and the hexapod evaluation throughput rows.

Arm task (same for all three libraries): D = 10 joints, genotypes in [0, 1], fitness
-var(angles), descriptor = end effector in [0, 1]^2, a 100 x 100 grid, iso+line-DD with
iso_sigma 0.01 / line_sigma 0.2, batch 1024, a first batch of uniform random genotypes.
Rows: evaluations/s (ours / peer, higher is better) and the coverage reached on the
same budget (best reachable coverage on this task is ~0.80). CMA-ME rows (Fontaine et al.
2020's 100-D arm, 40 x 40 grid, 5 improvement emitters x 37, sigma0 0.1): evaluations/s,
coverage and QD score against pyribs' CMA-ME on the same budget.

    python bench/map_elites.py [--quick] [--json PATH] [--devices all]
"""

from __future__ import annotations

import os
import sys
import time
from functools import partial

from _common import Recorder, parser, time_compiled

import jax
import numpy as np

from jaxmdrl import qd

D, GRID, ISO, LINE = 10, (100, 100), 0.01, 0.2


def arm_numpy(x: np.ndarray):
    """The same arm as :func:`jaxmdrl.qd.arm`, in NumPy (for pyribs)."""
    theta = 2.0 * np.pi * (x - 0.5)
    angle = np.cumsum(theta, axis=-1)
    pos = np.stack([np.cos(angle).sum(-1), np.sin(angle).sum(-1)], -1) / x.shape[-1]
    return -np.var(theta, axis=-1), 0.5 * pos + 0.5


def ours(batch: int, evals: int, seed: int = 0):
    tess = qd.grid_tessellation(GRID, 0.0, 1.0)
    config = qd.MapElitesConfig(batch_size=batch, iso_sigma=ISO, line_sigma=LINE)
    state = qd.map_elites_init(tess, D)
    iters = max(1, evals // batch)
    fn = qd.make_run_chunk(config, qd.arm, iters, donate=False)
    keys = jax.random.key(seed)
    compile_s, run_s, (final, metrics) = time_compiled(fn, keys, state, repeats=3)
    t0 = time.process_time()
    jax.block_until_ready(fn(keys, state))
    cpu_s = time.process_time() - t0
    return {"evals_per_s": iters * batch / run_s, "compile_s": compile_s,
            "evals_per_cpu_s": iters * batch / cpu_s,
            "coverage": float(metrics["coverage"][-1]), "evals": iters * batch}


def ribs_run(batch: int, evals: int, seed: int = 0, repeats: int = 3):
    from ribs.archives import GridArchive
    from ribs.emitters import IsoLineEmitter
    from ribs.schedulers import Scheduler

    rates, cpu_rates, cov = [], [], None
    iters = max(1, evals // batch)
    for r in range(repeats):
        rng = np.random.default_rng(seed + r)
        archive = GridArchive(solution_dim=D, dims=GRID, ranges=[(0.0, 1.0)] * 2, seed=seed + r)
        emitter = IsoLineEmitter(archive, iso_sigma=ISO, line_sigma=LINE,
                                 initial_solutions=rng.uniform(0, 1, (batch, D)),
                                 bounds=[(0.0, 1.0)] * D, batch_size=batch, seed=seed + r)
        scheduler = Scheduler(archive, [emitter])
        t0, c0 = time.perf_counter(), time.process_time()
        for _ in range(iters):
            sols = scheduler.ask()
            obj, meas = arm_numpy(sols)
            scheduler.tell(obj, meas)
        rates.append(iters * batch / (time.perf_counter() - t0))
        cpu_rates.append(iters * batch / max(time.process_time() - c0, 1e-9))
        cov = float(archive.stats.coverage)
    return {"evals_per_s": float(np.median(rates)), "coverage": cov, "evals": iters * batch,
            "evals_per_cpu_s": float(np.median(cpu_rates))}


def _ribs_cma(dim: int, grid: tuple, emitters: int, lam: int, iters: int, mae: dict):
    """pyribs' CMA-ME (``mae`` empty) or CMA-MAE (``mae``: learning_rate, threshold_min;
    a result archive beside the thresholded one) on the arm; ``(seconds, result archive)``."""
    from ribs.archives import GridArchive
    from ribs.emitters import EvolutionStrategyEmitter
    from ribs.schedulers import Scheduler

    def grid_archive(**kw):
        return GridArchive(solution_dim=dim, dims=grid, ranges=[(0.0, 1.0)] * 2, seed=0, **kw)

    archive = grid_archive(**mae)
    result = grid_archive() if mae else None
    ems = [EvolutionStrategyEmitter(archive, x0=np.full(dim, 0.5), sigma0=0.1,
                                    ranker="imp" if mae else "2imp", selection_rule="mu",
                                    restart_rule="basic" if mae else "no_improvement",
                                    bounds=[(0.0, 1.0)] * dim, batch_size=lam, seed=i)
           for i in range(emitters)]
    scheduler = Scheduler(archive, ems, result_archive=result)
    t0 = time.perf_counter()
    for _ in range(iters):
        sols = scheduler.ask()
        obj, meas = arm_numpy(sols)
        scheduler.tell(obj, meas)
    return time.perf_counter() - t0, (result if mae else archive)


def cma_me_rows(rec: Recorder, quick: bool, algorithm: str = "cma-me") -> None:
    """CMA-ME (or CMA-MAE: learning rate 0.01, threshold_min -pi^2, the arm's lowest
    fitness) on the 100-D arm against pyribs' (and, for CMA-ME, QDax's; QDax has no CMA-MAE)."""
    dim, grid, emitters, lam = 100, (40, 40), 5, 37
    iters = 100 if quick else 1000
    tess = qd.grid_tessellation(grid, 0.0, 1.0)
    shape = dict(num_emitters=emitters, emitter_batch=lam, sigma0=0.1)
    config = (qd.CMAMEConfig(**shape) if algorithm == "cma-me"
              else qd.CMAMEConfig.cma_mae(-float(np.pi ** 2), **shape))
    mae = ({"learning_rate": config.learning_rate, "threshold_min": config.threshold_min}
           if config.annealing else {})
    state = qd.cma_me_init(tess, np.full(dim, 0.5, np.float32), config)
    fn = jax.jit(lambda k, s: qd.cma_me_run_chunk(k, s, config, qd.arm, iters))
    compile_s, run_s, (final, m) = time_compiled(fn, jax.random.key(0), state, repeats=3)
    ribs_s, archive = _ribs_cma(dim, grid, emitters, lam, iters, mae)
    evals = iters * emitters * lam
    case = f"{algorithm}-arm-d{dim}-grid{grid[0]}x{grid[1]}-{emitters}x{lam}"
    rec.row(case, "evals_per_s", "higher", evals / run_s, compile_s=compile_s, peer="ribs",
            peer_value=evals / ribs_s, evals=evals)
    rec.row(case, "coverage", "higher", float(m["coverage"][-1]), peer="ribs",
            peer_value=float(archive.stats.coverage), evals=evals)
    rec.row(case, "qd_score", "higher", float(m["qd_score"][-1]), peer="ribs",
            peer_value=float(archive.stats.qd_score), evals=evals,
            note="sum of fitness (<= 0) over filled cells; ratio meaningless for negatives")
    if mae:
        return
    q = qdax_cma_me_run(dim, grid, emitters, lam, evals)
    if "error" in q:
        rec.row(case, "evals_per_s", "higher", evals / run_s, peer="qdax", peer_value=None,
                note=q["error"])
        return
    note = ("qdax's CMAPoolEmitter of CMAImprovementEmitters: one emitter of the pool per "
            "iteration (lam per iteration), unbounded genotypes clipped to [0, 1] for "
            f"evaluation; medians over 5 seeds, coverage per seed {q['coverage_per_seed']}, "
            f"QD score per seed {[round(v, 2) for v in q['qd_score_per_seed']]}")
    rec.row(case, "evals_per_s", "higher", evals / run_s, compile_s=compile_s, peer="qdax",
            peer_value=q["evals_per_s"], peer_compile_s=q["compile_s"], evals=evals,
            peer_evals=q["evals"], note=note)
    rec.row(case, "coverage", "higher", float(m["coverage"][-1]), peer="qdax",
            peer_value=q["coverage"], evals=evals, peer_evals=q["evals"])
    rec.row(case, "qd_score", "higher", float(m["qd_score"][-1]), peer="qdax",
            peer_value=q["qd_score"], evals=evals, peer_evals=q["evals"])


def _qdax(make_emitter, grid: tuple, init_genotypes, evals: int, batch: int, clip: bool,
          seed: int = 0):
    """The harness both QDax peers share: QDax's MAPElites on the arm over a grid of
    ``grid`` cells, with the emitter ``make_emitter(centroids)`` (QDax imports inside it),
    initialised with ``init_genotypes(key)`` and run as one jitted scan of ``evals //
    batch - 1`` updates (``clip``: genotypes clipped to [0, 1] for evaluation, for
    emitters without bounds). Returns evals_per_s, compile_s, coverage, qd_score, evals,
    version; or ``{"error": why}`` when QDax is missing or fails."""
    try:
        import qdax
        from qdax.core.containers.mapelites_repertoire import compute_euclidean_centroids
        from qdax.core.map_elites import MAPElites
        from qdax.utils.metrics import default_qd_metrics
    except Exception as exc:  # noqa: BLE001 - report why the peer is missing
        return {"error": f"qdax unavailable: {type(exc).__name__}: {exc}"}
    prev = jax.config.jax_debug_key_reuse
    jax.config.update("jax_debug_key_reuse", False)
    try:
        centroids = compute_euclidean_centroids(grid_shape=grid, minval=0.0, maxval=1.0)

        def scoring(genotypes, key):
            f, d, _ = qd.arm(jax.numpy.clip(genotypes, 0.0, 1.0) if clip else genotypes)
            return f, d, {}

        me = MAPElites(scoring_function=scoring, emitter=make_emitter(centroids),
                       metrics_function=partial(default_qd_metrics, qd_offset=0.0))
        key_init, key_g, key_run = jax.random.split(jax.random.key(seed), 3)
        repertoire, emitter_state, _ = me.init(init_genotypes(key_g), centroids, key_init)
        iters = max(1, evals // batch - 1)

        @jax.jit
        def run(repertoire, emitter_state, key):
            _, m = jax.lax.scan(me.scan_update, (repertoire, emitter_state, key), None,
                                length=iters)
            return m

        compile_s, run_s, m = time_compiled(run, repertoire, emitter_state, key_run, repeats=1)
    except Exception as exc:  # noqa: BLE001
        return {"error": f"qdax {getattr(qdax, '__version__', '?')} failed with jax "
                         f"{jax.__version__}: {type(exc).__name__}: {exc}"[:300]}
    finally:
        jax.config.update("jax_debug_key_reuse", prev)
    return {"evals_per_s": iters * batch / run_s, "compile_s": compile_s,
            "coverage": float(m["coverage"][-1]) / 100.0, "qd_score": float(m["qd_score"][-1]),
            "evals": iters * batch, "version": getattr(qdax, "__version__", None)}


def qdax_cma_me_run(dim: int, grid: tuple, emitters: int, lam: int, evals: int,
                    seeds: int = 5):
    """QDax's CMA-ME (a pool of improvement emitters, one per iteration, no bounds), over
    ``seeds`` seeds: its coverage swings from seed to seed (0.38-0.76 on the 100-D arm),
    so the medians are reported, with every seed's values."""
    def make_emitter(centroids):
        from qdax.core.emitters.cma_improvement_emitter import CMAImprovementEmitter
        from qdax.core.emitters.cma_pool_emitter import CMAPoolEmitter

        return CMAPoolEmitter(num_states=emitters, emitter=CMAImprovementEmitter(
            batch_size=lam, genotype_dim=dim, centroids=centroids, sigma_g=0.1))

    runs = [_qdax(make_emitter, grid, lambda key: jax.numpy.full((lam, dim), 0.5), evals, lam,
                  clip=True, seed=s) for s in range(seeds)]
    if "error" in runs[0]:
        return runs[0]
    out = dict(runs[0])
    for k in ("evals_per_s", "coverage", "qd_score"):
        out[k] = float(np.median([r[k] for r in runs]))
        out[k + "_per_seed"] = [r[k] for r in runs]
    return out


def qdax_run(batch: int, evals: int):
    """QDax's MAPElites (brute-force nearest-centroid insertion) with iso+line-DD."""
    def make_emitter(centroids):
        from qdax.core.emitters.mutation_operators import isoline_variation
        from qdax.core.emitters.standard_emitters import MixingEmitter

        return MixingEmitter(mutation_fn=lambda x, k: x,
                             variation_fn=partial(isoline_variation, iso_sigma=ISO,
                                                  line_sigma=LINE, minval=0.0, maxval=1.0),
                             variation_percentage=1.0, batch_size=batch)

    return _qdax(make_emitter, GRID, lambda key: jax.random.uniform(key, (batch, D)), evals,
                 batch, clip=False)


def ite_rows(rec: Recorder, seeds: int) -> None:
    """IT&E on the shipped map, 6 leg removals x seeds, every trial simulated by MJX inside
    one jitted, vmapped call (the GPU path), against the same replicates run by a host
    loop of native MuJoCo trials around jitted BO steps."""
    from jaxmdrl.commands.ite import shipped_map_path
    from jaxmdrl.envs import hexapod
    from jaxmdrl.methods import ite

    state, _, _ = qd.load_archive(shipped_map_path())
    archive = state.archive
    damages = hexapod.stack_damages([hexapod.remove_leg(k) for k in range(6)])
    config = ite.ITEConfig(obs_noise=0.05)
    keys = lambda: jax.random.split(jax.random.key(0), 6 * seeds).reshape(6, seeds)  # noqa
    t0 = time.perf_counter()
    tr = jax.block_until_ready(ite.adapt_replicates_mjx(keys(), archive, damages, config))
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    tr = jax.device_get(ite.adapt_replicates_mjx(keys(), archive, damages, config))
    run_s = time.perf_counter() - t0
    trials = int(np.sum(tr["num_trials"]))

    def native_loop():
        for k in range(6):
            def trial(g, k=k):
                f, _, v = hexapod.evaluate(g[None], f"leg-{k}", backend="native")
                return float(np.where(np.asarray(v), np.asarray(f), 0.0)[0])
            for s in range(seeds):
                ite.adapt_host(keys()[k, s], archive, trial, config)

    t0 = time.perf_counter()
    native_loop()
    native_s = time.perf_counter() - t0
    rec.row(f"ite-6legs-x{seeds}-mjx-in-jit", "wall_s", "lower", run_s,
            compile_s=max(first - run_s, 0.0), peer="jaxmdrl-native-host-loop",
            peer_value=native_s, trials=trials,
            trials_median=float(np.median(tr["num_trials"])))


def hexapod_rows(rec: Recorder, quick: bool) -> None:
    path = os.path.join(os.path.dirname(__file__), "hexapod_throughput.py")
    if not os.path.exists(path):
        print("  (bench/hexapod_throughput.py not there: no hexapod rows)")
        return
    sys.path.insert(0, os.path.dirname(__file__))
    from hexapod_throughput import run_throughput  # owned by the hexapod env

    run_throughput(rec, quick)


def main() -> None:
    p = parser(__doc__.splitlines()[0])
    p.add_argument("--devices", default="one", choices=("one", "all"),
                   help="'all': also time hexapod MJX evaluation batches sharded over every "
                        "local device (jaxmdrl.parallel) against one device of the machine")
    p.add_argument("--no-hexapod", action="store_true", help="skip the hexapod rows")
    p.add_argument("--ite", action="store_true",
                   help="also time IT&E with MJX inside jit (default on a GPU, not --quick)")
    p.add_argument("--ite-only", action="store_true", help="only the IT&E rows")
    args = p.parse_args()
    rec = Recorder("map_elites", quick=args.quick, peers=("ribs", "qdax"))
    if args.ite_only:
        ite_rows(rec, seeds=10)
        rec.finish(args.json)
        return
    if args.devices == "all":
        multi_device_rows(rec, args.quick)
    gpu = jax.devices()[0].platform != "cpu"
    evals = 1_024_000 if not args.quick else 512_000
    qdax_evals = 1_024_000 if (gpu or not args.quick) else 51_200
    batch = 1024
    case = f"arm-d{D}-grid{GRID[0]}x{GRID[1]}-b{batch}"

    o = ours(batch, evals)
    r = ribs_run(batch, evals, repeats=1 if args.quick else 3)
    q = qdax_run(batch, qdax_evals)
    rec.row(case, "evals_per_s", "higher", o["evals_per_s"], compile_s=o["compile_s"],
            peer="ribs", peer_value=r["evals_per_s"], evals=o["evals"], peer_evals=r["evals"],
            ours_evals_per_cpu_s=o["evals_per_cpu_s"],
            peer_evals_per_cpu_s=r["evals_per_cpu_s"],
            ratio_cpu=o["evals_per_cpu_s"] / r["evals_per_cpu_s"],
            note="evals_per_cpu_s: evaluations per second of process CPU time (a shared "
                 "machine's load inflates wall time)")
    if "error" in q:
        rec.row(case, "evals_per_s", "higher", o["evals_per_s"], compile_s=o["compile_s"],
                peer="qdax", peer_value=None, note=q["error"])
    else:
        rec.row(case, "evals_per_s", "higher", o["evals_per_s"], compile_s=o["compile_s"],
                peer="qdax", peer_value=q["evals_per_s"], evals=o["evals"],
                peer_evals=q["evals"], peer_compile_s=q["compile_s"],
                note="qdax inserts by brute-force nearest centroid over all cells")
    rec.row(case, "coverage", "higher", o["coverage"], peer="ribs", peer_value=r["coverage"],
            evals=o["evals"], note="best reachable ~0.80")
    if "error" not in q:
        rec.row(case, "coverage", "higher", q_cov_ours(o, q), peer="qdax",
                peer_value=q["coverage"], evals=q["evals"])
    for b in ((4096, 16384, 65536) if gpu else ((4096,) if args.quick else (256, 4096))):
        ob = ours(b, max(evals, 64 * b))
        rec.row(f"arm-d{D}-grid{GRID[0]}x{GRID[1]}-b{b}", "evals_per_s", "higher",
                ob["evals_per_s"], compile_s=ob["compile_s"], evals=ob["evals"],
                ours_evals_per_cpu_s=ob["evals_per_cpu_s"])
    cma_me_rows(rec, args.quick)
    cma_me_rows(rec, args.quick, "cma-mae")
    if not args.no_hexapod:
        hexapod_rows(rec, args.quick)
    if args.ite or (gpu and not args.quick):
        ite_rows(rec, seeds=10)
    rec.finish(args.json)


def multi_device_rows(rec, quick: bool) -> None:
    """Hexapod 5-s MJX evaluations/s with the batch split over all local devices
    (``jaxmdrl.parallel.batch_map``) against one device of the same machine."""
    from jaxmdrl.envs import hexapod as H
    from jaxmdrl.parallel import batch_map

    n = jax.device_count()
    run = H.evaluate_fn(H.HexapodConfig(), backend="mjx")
    fitness = lambda g: run(g, H.intact()).forward  # noqa: E731
    sizes = (1024 * n,) if quick else (4096 * n, 16384 * n)
    for b in sizes:
        g = H.random_genotypes(jax.random.key(b), b)
        res = {}
        for devices in ("one", "all"):
            fn = batch_map(fitness, devices)
            compile_s, run_s, f = time_compiled(fn, g, repeats=2)
            res[devices] = (b / run_s, compile_s, np.asarray(f))
        same = bool(np.allclose(res["one"][2], res["all"][2], rtol=1e-4, atol=1e-4))
        rec.row(f"hexapod-5s-B{b}-devices{n}", "evals_per_s", "higher", res["all"][0],
                compile_s=res["all"][1], peer="jaxmdrl-1-device", peer_value=res["one"][0],
                devices=n, goal_ratio=0.85 * n, same_fitness=same)


def q_cov_ours(o, q):
    """Our coverage at qdax's (smaller, on CPU) budget, for a like-for-like row."""
    if q["evals"] == o["evals"]:
        return o["coverage"]
    return ours(1024, q["evals"])["coverage"]


if __name__ == "__main__":
    main()
