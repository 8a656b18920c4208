"""The command keeps compiled programs between runs (in a subprocess: the suite's own
compilation cache is configured in this process by conftest)."""

from __future__ import annotations

import json
import os
import subprocess
import sys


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
