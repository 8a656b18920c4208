"""Hexapod evaluations per second of 5-s episodes: native MuJoCo batch vs MJX, side by side.

One evaluation = one 5-s episode of the IT&E open-loop gait (333 steps of 0.015 s) with its
descriptors and validity, through the public ``jaxmdrl.envs.hexapod.evaluate_outcome``
(controls, simulation, reductions, host transfers all included). Compile time (the first call)
is reported apart. The fast path is ``ours``: native MuJoCo on a CPU, MJX on a GPU.

    python bench/hexapod_throughput.py [--quick] [--json out.json] [--sweep]

``--sweep`` adds MJX rows for other solver settings and without the torso contact (speed
study behind the XML's choice; only meaningful on a GPU). ``bench/map_elites.py`` imports
:func:`run_throughput`.
"""

from __future__ import annotations

import os
import time

import jax
import numpy as np

try:
    from _common import Recorder, parser
except ImportError:  # imported as bench.hexapod_throughput
    from bench._common import Recorder, parser

from jaxmdrl.envs import backends
from jaxmdrl.envs import hexapod as H


def _time_backend(backend: str, B: int, config: H.HexapodConfig, repeats: int):
    """(first-call overhead s, median run s) of evaluating B random genotypes."""
    g = np.asarray(H.random_genotypes(jax.random.key(B), B))

    def call():
        o = H.evaluate_outcome(g, backend=backend, config=config)
        return jax.block_until_ready(o.valid)

    t0 = time.perf_counter()
    valid = call()
    first = time.perf_counter() - t0
    runs = []
    for _ in range(max(1, repeats)):
        t0 = time.perf_counter()
        valid = call()
        runs.append(time.perf_counter() - t0)
    run = float(np.median(runs))
    return max(first - min(runs), 0.0), run, float(np.mean(valid))


def run_throughput(rec: Recorder, quick: bool, batch_sizes=None, episode_s: float = 5.0):
    """Add rows ``hexapod-5s-B{B}`` (metric ``evals_per_s``) to ``rec``.

    CPU: ours = native (``JAXMDRL_NATIVE_THREADS`` or all cores), peer = ``jaxmdrl-mjx``;
    sizes 64..4096 (quick: 64). GPU: ours = MJX, peer = ``jaxmdrl-native`` on the host's
    cores up to B = 4096; sizes 1024..65536 (quick: 1024, 4096).
    """
    on_gpu = jax.default_backend() != "cpu"
    if batch_sizes is None:
        if on_gpu:
            batch_sizes = (1024, 4096) if quick else (1024, 4096, 16384, 65536)
        else:
            batch_sizes = (64,) if quick else (64, 256, 1024, 4096)
    config = H.HexapodConfig(episode_s=episode_s)
    nstep = config.nstep
    fast, slow = ("mjx", "native") if on_gpu else ("native", "mjx")
    rows = []
    for B in batch_sizes:
        reps = 3 if B <= 256 else 1
        c_f, r_f, v_f = _time_backend(fast, B, config, reps)
        peer_value, c_s, v_s = None, None, None
        if not (on_gpu and B > 4096):
            c_s, r_s, v_s = _time_backend(slow, B, config, reps)
            peer_value = B / r_s
        rows.append(rec.row(
            f"hexapod-{episode_s:g}s-B{B}", "evals_per_s", "higher", ours=B / r_f,
            compile_s=c_f, peer=f"jaxmdrl-{slow}" if peer_value else None,
            peer_value=peer_value, backend=fast, steps_per_s=B * nstep / r_f,
            peer_compile_s=c_s, valid_fraction=v_f, peer_valid_fraction=v_s,
            native_threads=backends.native_threads()))
    return rows


SWEEP = {"it4-ls6": {}, "it4-ls4": {"ls_iterations": 4},
         "it3-ls4": {"solver_iterations": 3, "ls_iterations": 4},
         "it4-ls6-no-torso-contact": {"torso_contact": False},
         "it4-ls6-unroll4": {"unroll": 4},
         "it4-ls6-torso-condim1": {"torso_condim": 1},
         "it3-ls4-torso-condim1": {"solver_iterations": 3, "ls_iterations": 4, "torso_condim": 1},
         "it3-ls4-torso-condim1-unroll4": H.FAST_PHYSICS,   # the shipped GPU preset
         "it2-ls4": {"solver_iterations": 2, "ls_iterations": 4},
         "it3-ls4-no-torso-contact-unroll2": {"solver_iterations": 3, "ls_iterations": 4,
                                              "torso_contact": False, "unroll": 2}}


def run_solver_sweep(rec: Recorder, B: int, episode_s: float = 5.0, names=tuple(SWEEP)):
    """MJX evaluations/s at batch B for other solver settings (no peer)."""
    for name in names:
        kw = SWEEP[name]
        config = H.HexapodConfig(episode_s=episode_s, **kw)
        c, r, v = _time_backend("mjx", B, config, 2)
        rec.row(f"hexapod-{episode_s:g}s-B{B}-{name}", "evals_per_s", "higher", ours=B / r,
                compile_s=c, backend="mjx", steps_per_s=B * config.nstep / r, valid_fraction=v)


def main():
    p = parser(__doc__.splitlines()[0])
    p.add_argument("--sweep", action="store_true", help="also time other solver settings")
    p.add_argument("--sweep-batch", type=int, default=32768)
    p.add_argument("--sweep-variants", nargs="*", default=list(SWEEP), choices=list(SWEEP))
    p.add_argument("--batch", type=int, nargs="*", default=None, help="batch sizes")
    args = p.parse_args()
    rec = Recorder("hexapod_throughput", quick=args.quick, peers=("mujoco", "mujoco-mjx"))
    if args.batch != []:
        run_throughput(rec, args.quick, batch_sizes=args.batch)
    if args.sweep:
        run_solver_sweep(rec, args.sweep_batch, names=args.sweep_variants)
    rec.finish(args.json)


if __name__ == "__main__":
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
    main()
