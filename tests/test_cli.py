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
