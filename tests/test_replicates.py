"""Replicates a few per compiled call (jaxmdrl.replicates): a run stopped by SIGTERM or
SIGKILL and resumed returns the arrays of a run never stopped, bit for bit; a checkpoint
written with other settings is refused; the PG-ELLA command resumes through it."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxmdrl.replicates import run_replicates
from jaxmdrl.utils import UsageError, load_npz, save_npz_atomic

pytestmark = pytest.mark.xla_optimized  # no faster with optimisations off (43 -> 45 s)

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

SCRIPT = textwrap.dedent("""
    import sys, time, jax, jax.numpy as jnp
    sys.path.insert(0, sys.argv[2])
    from test_replicates import experiment
    from jaxmdrl.replicates import run_replicates
    def on_chunk(done):
        print("CHUNK", done, flush=True)
        time.sleep(0.5)
    keys = jax.random.split(jax.random.key(3), 9)
    r = run_replicates(jax.vmap(experiment), keys, 2, checkpoint=sys.argv[1], meta={"seed": 3},
                       progress=False, on_chunk=on_chunk)
    sys.exit(3 if r.interrupted else 0)
""")


def experiment(key):
    """A small stand-in for a method: a random walk with a running statistic (a pytree)."""
    steps = jax.random.normal(key, (50, 3))
    walk = jnp.cumsum(steps, axis=0)
    return {"walk": walk, "final": walk[-1], "count": jnp.sum(walk > 0).astype(jnp.int32)}


def _fresh(path=None, per_call=2):
    keys = jax.random.split(jax.random.key(3), 9)
    return run_replicates(jax.vmap(experiment), keys, per_call, checkpoint=path,
                          meta={"seed": 3}, progress=False)


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGKILL])
def test_resume_after_kill_returns_the_uninterrupted_arrays(tmp_path, sig):
    script = tmp_path / "run.py"
    script.write_text(SCRIPT)
    ckpt = str(tmp_path / "trials.npz")
    env = dict(os.environ, PYTHONPATH=REPO)
    proc = subprocess.Popen([sys.executable, str(script), ckpt, os.path.dirname(__file__)],
                            stdout=subprocess.PIPE, text=True, env=env)
    for line in proc.stdout:
        if line.startswith("CHUNK") and int(line.split()[1]) >= 4:
            break
    proc.send_signal(sig)
    rc = proc.wait(timeout=120)
    proc.stdout.close()
    assert rc == (3 if sig == signal.SIGTERM else -signal.SIGKILL)
    saved = load_npz(ckpt)
    assert 2 <= int(saved["done_chunks"]) < 5  # stopped mid-run, finished chunks on disk
    fresh = _fresh()
    keys = jax.random.split(jax.random.key(3), 9)
    resumed = run_replicates(jax.vmap(experiment), keys, 2, checkpoint=ckpt, resume=True,
                             meta={"seed": 3}, progress=False)
    assert resumed.done == 9 and not resumed.interrupted
    for name in ("walk", "final", "count"):
        np.testing.assert_array_equal(resumed.out[name], fresh.out[name])
    # and each replicate is the unbatched computation of its own key
    for i in (0, 5, 8):
        np.testing.assert_allclose(fresh.out["final"][i], np.asarray(experiment(keys[i])["final"]),
                                   rtol=1e-6, atol=1e-6)


def test_padding_keeps_one_program_and_drops_the_copies(tmp_path):
    """9 replicates at 4 per call: three calls of 4 (the last padded with copies of key 8);
    the result has 9 rows, equal to a run with all 9 in one call."""
    four, nine = _fresh(per_call=4), _fresh(per_call=9)
    assert four.out["walk"].shape == (9, 50, 3)
    np.testing.assert_allclose(four.out["walk"], nine.out["walk"], rtol=1e-6, atol=1e-5)
    np.testing.assert_array_equal(four.out["count"], nine.out["count"])


def test_resume_refuses_other_settings(tmp_path):
    ckpt = str(tmp_path / "t.npz")
    _fresh(ckpt)
    keys = jax.random.split(jax.random.key(3), 9)
    with pytest.raises(UsageError, match=r"written with seed=3 but this run has seed=4"):
        run_replicates(jax.vmap(experiment), keys, 2, checkpoint=ckpt, resume=True,
                       meta={"seed": 4}, progress=False)
    with pytest.raises(UsageError, match=r"per_call=2 but this run has per_call=3"):
        run_replicates(jax.vmap(experiment), keys, 3, checkpoint=ckpt, resume=True,
                       meta={"seed": 3}, progress=False)


def test_pgella_command_resumes_a_stopped_run(tmp_path):
    """The seed's experiment at toy size, one trial per call: a checkpoint holding only the
    first trial (what a kill after it leaves) is resumed to the same JSON as a run never
    stopped."""
    from jaxmdrl.cli import main

    ckpt, a, b = (str(tmp_path / n) for n in ("ck.npz", "a.json", "b.json"))
    common = ["pgella", "--robots", "4", "--trials", "2", "--pg-iters", "2", "--more-iters", "3",
              "--trials-per-call", "1", "--no-figures", "--no-progress", "--checkpoint", ckpt]
    assert main(common + ["--json", a]) == 0
    saved = load_npz(ckpt)
    assert int(saved["done_chunks"]) == 2
    save_npz_atomic(ckpt, **{k: (v[:1] if k.startswith("leaf") else v) for k, v in saved.items()
                             if k != "done_chunks"}, done_chunks=1)
    assert main(common + ["--json", b, "--resume"]) == 0
    ja, jb = json.load(open(a)), json.load(open(b))
    for j in (ja, jb):
        for k in ("compile_s", "run_s", "wall_s"):
            j["summary"].pop(k)
    assert ja["summary"] == jb["summary"] and ja["replicates"] == jb["replicates"]
    assert ja["summary"]["pairs"] == 8 and ja["config"]["trials_per_call"] == 1
    # another setting is refused with one line naming it, exit code 2
    assert main(common + ["--json", b, "--resume", "--mu", "0.01"]) == 2
