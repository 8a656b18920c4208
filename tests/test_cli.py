"""The command keeps compiled programs between runs (in a subprocess: the suite's own
compilation cache is configured in this process by conftest)."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest
from jax._src.lru_cache import LRUCache   # JAX's own LRU cache, the one the suite uses

from conftest import drop_orphan_cache_entries


def _ite(env, out):
    proc = subprocess.run([sys.executable, "-m", "jaxmdrl", "ite", "--damage", "leg-0", "--seeds", "2",
                           "--json", str(out)], env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return json.load(open(out))["replicates"]


def test_command_reuses_its_compiled_programs(tmp_path):
    """First run fills $JAXMDRL_CACHE_DIR; the second is served from it (no new entries)
    and gives the same trials."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("JAX_COMPILATION_CACHE")}
    cache = tmp_path / "cache"
    env["JAXMDRL_CACHE_DIR"] = str(cache)
    first = _ite(env, tmp_path / "a.json")
    entries = set(os.listdir(cache))
    assert entries, "no compiled program was cached"
    second = _ite(env, tmp_path / "b.json")
    assert set(os.listdir(cache)) == entries
    assert first == second


def test_a_bad_argument_is_one_line_from_the_command_that_has_it(capsys):
    """argparse's errors (unknown option, bad value, unknown command) are one line on stderr,
    exit status 2, said by the subcommand whose options are wrong (argparse alone prints
    the top-level usage for an unknown subcommand option, and a usage block always)."""
    from jaxmdrl.cli import main

    cases = [(["ite", "--bogus", "1"], "jaxmdrl ite: error: unrecognized arguments: --bogus 1"),
             (["ite", "--seeds", "x"], "jaxmdrl ite: error: argument --seeds: invalid int value"),
             (["map-elites", "--task", "nope"], "jaxmdrl map-elites: error: argument --task"),
             (["frob"], "jaxmdrl: error: argument COMMAND: invalid choice: 'frob'")]
    for argv, says in cases:
        capsys.readouterr()
        with pytest.raises(SystemExit) as exc:
            main(argv)
        err = capsys.readouterr().err.strip().splitlines()
        assert exc.value.code == 2 and len(err) == 1 and err[0].startswith(says), (argv, err)
        prog = "jaxmdrl" if argv == ["frob"] else f"jaxmdrl {argv[0]}"
        assert err[0].endswith(f"(see `{prog} --help`)"), err


def test_bad_paths_and_values_are_refused_before_any_work(tmp_path, capsys, monkeypatch):
    """Outputs that could not be written at the end, a map given as the oracle cache, values
    no model can take, a mistyped checkpoint and a repertoire of the wrong kind: one line,
    exit 2, before anything runs, and no file is touched."""
    from jaxmdrl.cli import main
    from jaxmdrl.commands.ite import shipped_map_path
    from jaxmdrl.utils import write_json_atomic

    monkeypatch.chdir(tmp_path)
    (tmp_path / "adir").mkdir()
    (tmp_path / "afile").write_text("not a folder")
    shipped = open(shipped_map_path(), "rb").read()
    (tmp_path / "m.npz").write_bytes(shipped)
    cart = os.path.join(os.path.dirname(shipped_map_path()), "..", "envs", "assets", "cartpole.xml")
    disc = ["discrepancy", "--model", cart, "--out", "o", "--synthesize"]
    cases = [
        (["ite", "--json", "adir"], "--json 'adir' is a folder"),
        (["rte", "--backend", "kinematic", "--json", "/proc/r.json"], "cannot write in '/proc'"),
        (["demo", "--plot", "gait.plot"], "matplotlib cannot write .plot images"),
        (disc[:-3] + ["--out", "afile", "--synthesize", "armature:joint:slider=0.1"],
         "--out 'afile' is a file"),
        (["pgella", "--npz", "adir"], "--npz 'adir' is a folder"),
        (["ite", "--oracle-cache", "m.npz", "--damage", "leg-0"], "'m.npz' is not an oracle cache"),
        (["ite", "--oracle-cache", "afile", "--damage", "leg-0"], "'afile' is not an .npz"),
        (disc + ["body_mass:body:cart=-5"], "the value must be >= 0.0005 kg"),
        (disc + ["armature:joint:nosuch=0.1"], "unknown target 'joint:nosuch'"),
        (["pgella", "--resume", "--checkpoint", "nosuch.npz"], "--resume: no checkpoint at"),
        (["blackdrops", "--resume", "--checkpoint", "nosuch.npz"], "--resume: no checkpoint at"),
        (["rte", "--robot", "hexapod", "--repertoire", "m.npz"], "is not a hexapod-xy repertoire"),
        (["ite", "--damage", "leg-7"], "leg-K takes K in 0..5"),
        (["ite", "--seeds", "0"], "--seeds must be >= 1, got 0"),
    ]
    for argv, says in cases:
        capsys.readouterr()
        assert main(argv) == 2, argv
        out = capsys.readouterr()
        err = out.err.strip().splitlines()
        assert len(err) == 1 and says in err[0] and err[0].startswith(f"jaxmdrl {argv[0]}: error: "), \
            (argv, err)
        assert "synthesising" not in out.out   # refused before the work began
    assert (tmp_path / "m.npz").read_bytes() == shipped     # the map was not overwritten
    assert (tmp_path / "afile").read_text() == "not a folder"
    # what the commands write is readable by others, as open() would make it (not mkstemp's 0600)
    write_json_atomic(str(tmp_path / "x.json"), {"a": 1})
    umask = os.umask(0)
    os.umask(umask)
    assert os.stat(tmp_path / "x.json").st_mode & 0o777 == 0o666 & ~umask


def test_an_orphan_compiled_program_no_longer_stops_the_suite_cache_from_writing(tmp_path):
    """One ``-cache`` file without its ``-atime`` (a run killed between JAX's two writes)
    makes every later write of JAX's LRU cache fail; conftest drops such orphans first."""
    cache = LRUCache(str(tmp_path), max_size=1 << 20)
    cache.put("kept", b"program")
    (tmp_path / "orphan-cache").write_bytes(b"half-written")
    try:          # jax 0.10: the write fails (not asserted: a later JAX may mend it)
        cache.put("other", b"another program")
    except FileNotFoundError:
        pass
    assert drop_orphan_cache_entries(str(tmp_path)) == ["orphan-cache"]
    assert not (tmp_path / "orphan-cache").exists()
    cache.put("new", b"a third program")
    assert cache.get("new") == b"a third program" and cache.get("kept") == b"program"


def test_plot_files_are_drawn_without_changing_the_callers_matplotlib(tmp_path, svg_backend):
    """The library's plot writers (Black-DROPS rewards, PG-ELLA figures, RTE paths) draw on
    figures of their own: the caller's backend stays (it had been switched to Agg, which
    silenced a notebook's inline plots from then on), pyplot holds no figure, and each
    file is the PNG of the stated size."""
    from types import SimpleNamespace

    import matplotlib
    import matplotlib.pyplot as plt
    import numpy as np

    from jaxmdrl.commands import pgella, rte
    from jaxmdrl.methods import blackdrops

    s = {"interaction_s": [3.0, 6.0, 9.0], "reward_per_episode_median": [1.0, 4.0, 9.0],
         "reward_per_episode_q25": [0.5, 3.0, 8.0], "reward_per_episode_q75": [1.5, 5.0, 9.5]}
    blackdrops.plot_rewards({"ours": s}, str(tmp_path / "bd.png"), title="t")
    curves = np.cumsum(np.ones((2, 3, 5)), -1)           # (trials, robots, iterations)
    figs = pgella.save_figures({"model": "unicycle"},
                               SimpleNamespace(pg_curve=curves, pgella_curve=curves + 1.0),
                               str(tmp_path / "figs"))
    world = SimpleNamespace(boxes=np.array([[0.0, 0.0, 0.1, 0.2]]), goal_radius=0.1,
                            low=np.array([-1.0, -1.0]), high=np.array([1.0, 1.0]))
    st = SimpleNamespace(goals=np.array([[[0.5, 0.5], [-0.5, 0.5]]]),
                         reached=np.array([[True, False]]), t=np.array([2]),
                         path=np.array([[[0.0, -0.5], [0.3, 0.0], [0.5, 0.5], [0.0, 0.0]]]))
    rte.plot_paths(str(tmp_path / "rte.png"), world, [st, st], ["a", "b"])
    assert matplotlib.get_backend() == "svg" and plt.get_fignums() == []
    images = [plt.imread(p) for p in [str(tmp_path / "bd.png"), *figs, str(tmp_path / "rte.png")]]
    assert [im.shape[:2] for im in images] == [(480, 720), (480, 720), (480, 720), (462, 924)]
    for im in images:   # the data are drawn: coloured pixels (axes and text are grey)
        rgb = im[..., :3]
        assert np.mean(rgb.max(-1) - rgb.min(-1) > 0.3) > 1e-3


def test_mjx_imports_quietly_where_stdout_is_a_python_object():
    """A notebook kernel's stdout is a Python object, not file descriptor 1: importing MJX
    through jaxmdrl (here the discrepancy workflow's simulator; it imports no env) prints
    nothing into it. Re-running MJX's own import of its optional warp backend, unguarded,
    shows the line that is kept out."""
    code = ("import io, sys, importlib\n"
            "guarded, bare = io.StringIO(), io.StringIO()\n"
            "sys.stdout = guarded\n"
            "import mujoco\n"
            "from jaxmdrl.discrepancy import _effects, _sim\n"
            "m = mujoco.MjModel.from_xml_path('jaxmdrl/envs/assets/cartpole.xml')\n"
            "_sim.Simulator(m, _effects.build_library(m), _sim.SimConfig(2, 10, 2, 8), 0.02)\n"
            "import mujoco.mjx.warp\n"
            "sys.stdout = bare\n"
            "importlib.reload(mujoco.mjx.warp)\n"
            "sys.stdout = sys.__stdout__\n"
            "print(repr((guarded.getvalue(), bare.getvalue())))\n")
    root = os.path.join(os.path.dirname(__file__), "..")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=300, check=True, cwd=root)
    guarded, bare = eval(proc.stdout.strip().splitlines()[-1])
    assert guarded == "" and "Failed to import warp" in bare, (guarded, bare)
