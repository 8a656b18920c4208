"""The ``jaxmdrl`` command.

Each subcommand lives in its own module of :mod:`jaxmdrl.commands` and defines
``NAME``, ``HELP``, ``add_arguments(parser)`` and ``run(args) -> int``. Modules are
discovered, so adding a command is adding a file. Bad input raises
:class:`jaxmdrl.utils.UsageError`; the command prints its one line and exits with 2.
"""

from __future__ import annotations

import argparse
import importlib
import os
import pkgutil
import sys

from jaxmdrl import __version__
from jaxmdrl.utils import UsageError, use_compilation_cache


def _command_modules():
    import jaxmdrl.commands as pkg

    mods = []
    for info in sorted(pkgutil.iter_modules(pkg.__path__), key=lambda i: i.name):
        if info.name.startswith("_"):
            continue
        mods.append(importlib.import_module(f"jaxmdrl.commands.{info.name}"))
    return mods


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="jaxmdrl",
        description="Micro-data reinforcement learning for robots, in JAX.",
    )
    parser.add_argument("--version", action="version", version=f"jaxmdrl {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for mod in _command_modules():
        p = sub.add_parser(mod.NAME, help=mod.HELP, description=mod.HELP)
        mod.add_arguments(p)
        p.set_defaults(_run=mod.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
    from jaxmdrl.utils import quiet_import_mjx

    quiet_import_mjx()
    use_compilation_cache()
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "_run", None):
        parser.print_help()
        return 2
    try:
        code = args._run(args)
    except UsageError as exc:
        print(f"jaxmdrl {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"jaxmdrl {args.command}: interrupted", file=sys.stderr)
        return 130
    return int(code or 0)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
