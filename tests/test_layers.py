"""The layers' import direction (imports point downward only), read from the source without
importing it: the building blocks (gp, bo, cmaes, qd, mcts, policies) know nothing of robots,
methods or the workflow; ``envs`` imports no learning algorithm; nothing below the commands
imports them."""

from __future__ import annotations

import ast
import os

import pytest

PKG = os.path.join(os.path.dirname(__file__), "..", "jaxmdrl")
BLOCKS = {"gp", "bo", "cmaes", "qd", "mcts", "policies"}
BASE = {"utils", "parallel", "replicates"}  # helpers with no algorithm or robot inside
# the top-level units each layer may import (besides its own)
ALLOWED = {
    **{b: BLOCKS | BASE for b in BLOCKS},
    **{b: BASE for b in BASE},
    "envs": BASE | {"policies"},
    "discrepancy": BASE | {"gp", "envs"},
    "methods": BLOCKS | BASE | {"envs"},
    "commands": BLOCKS | BASE | {"envs", "methods", "discrepancy"},
    "cli": BASE | {"commands", "__version__"},
    "__main__": {"cli"},
}


def _unit(path: str) -> str:
    rel = os.path.relpath(path, PKG).split(os.sep)
    return rel[0][:-3] if len(rel) == 1 else rel[0]


def _imports(path: str) -> list[tuple[int, str]]:
    """(line, jaxmdrl.<unit>...) of every jaxmdrl import in the file, relative ones resolved."""
    rel = os.path.relpath(path, PKG)[:-3].split(os.sep)
    package = ["jaxmdrl"] + rel[:-1]  # the package the file's relative imports start from
    out = []
    for node in ast.walk(ast.parse(open(path).read(), path)):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = package[:len(package) - node.level + 1] if node.level else []
            mod = ".".join(base + ([node.module] if node.module else []))
            if mod == "jaxmdrl" or (node.level and not node.module):
                out += [(node.lineno, f"{mod}.{a.name}") for a in node.names]
            else:
                out.append((node.lineno, mod))
    return [(ln, m) for ln, m in out if m.startswith("jaxmdrl.")]


def _files():
    for dirpath, _, names in os.walk(PKG):
        for n in sorted(names):
            if n.endswith(".py"):
                yield os.path.join(dirpath, n)


def test_every_module_belongs_to_a_known_layer():
    units = {_unit(p) for p in _files()} - {"__init__"}
    assert units == set(ALLOWED), units ^ set(ALLOWED)


def _violations(unit: str) -> list[str]:
    files = [p for p in _files() if _unit(p) == unit]
    assert files, f"no module of {unit!r} under {PKG}"
    bad = []
    for path in files:
        for line, mod in _imports(path):
            target = mod.split(".")[1]
            if target != unit and target not in ALLOWED[unit]:
                bad.append(f"{os.path.relpath(path, PKG)}:{line} imports {mod}")
    return bad


@pytest.mark.parametrize("unit", sorted(ALLOWED))
def test_imports_point_downward(unit):
    bad = _violations(unit)
    assert not bad, "\n".join(bad)


def test_the_checker_reads_every_import_form_and_flags_an_upward_one(tmp_path, monkeypatch):
    src = ("from jaxmdrl import gp, utils\nimport jaxmdrl.envs.hexapod as h\n"
           "from ..methods import ite\nfrom . import _core\nfrom .._x import y\n"
           "def f():\n    from jaxmdrl.discrepancy import analyse\n")
    (tmp_path / "qd").mkdir()
    (tmp_path / "qd" / "m.py").write_text(src)
    monkeypatch.setattr(f"{__name__}.PKG", str(tmp_path))
    got = [m for _, m in _imports(str(tmp_path / "qd" / "m.py"))]
    assert got == ["jaxmdrl.gp", "jaxmdrl.utils", "jaxmdrl.envs.hexapod", "jaxmdrl.methods",
                   "jaxmdrl.qd._core", "jaxmdrl._x", "jaxmdrl.discrepancy"]
    assert _violations("qd") == ["qd/m.py:2 imports jaxmdrl.envs.hexapod",
                                 "qd/m.py:3 imports jaxmdrl.methods",
                                 "qd/m.py:5 imports jaxmdrl._x",
                                 "qd/m.py:7 imports jaxmdrl.discrepancy"]
