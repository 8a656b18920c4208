"""The ``jaxmdrl`` command.

Each subcommand lives in its own module of :mod:`jaxmdrl.commands` and defines
``NAME``, ``HELP``, ``add_arguments(parser)`` and ``run(args) -> int``. Modules are
discovered, so adding a command is adding a file. Bad input raises
:class:`jaxmdrl.utils.UsageError`; the command prints its one line and exits with 2. A
module's ``OUTPUTS`` (``{dest: "file" | "dir" | "plot"}``) names the paths it writes; they
are checked before the command runs, so a bad one costs no work.
"""

from __future__ import annotations

import argparse
import importlib
import os
import pkgutil
import sys

from jaxmdrl import __version__
from jaxmdrl.utils import UsageError, check_output, use_compilation_cache


def _command_modules():
    import jaxmdrl.commands as pkg

    mods = []
    for info in sorted(pkgutil.iter_modules(pkg.__path__), key=lambda i: i.name):
        if info.name.startswith("_"):
            continue
        mods.append(importlib.import_module(f"jaxmdrl.commands.{info.name}"))
    return mods


class _Parser(argparse.ArgumentParser):
    """argparse, but a bad argument is ONE line on stderr (what is wrong, and where the
    options are listed) and exit status 2, instead of the usage block and the error."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see `{self.prog} --help`)\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="jaxmdrl",
        description="Micro-data reinforcement learning for robots, in JAX.",
    )
    parser.add_argument("--version", action="version", version=f"jaxmdrl {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    parser.commands = {}
    for mod in _command_modules():
        p = sub.add_parser(mod.NAME, help=mod.HELP, description=mod.HELP)
        mod.add_arguments(p)
        p.set_defaults(_run=mod.run, _outputs=getattr(mod, "OUTPUTS", {}))
        parser.commands[mod.NAME] = p
    return parser


def main(argv: list[str] | None = None) -> int:
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
    from jaxmdrl.utils import quiet_import_mjx

    quiet_import_mjx()
    use_compilation_cache()
    parser = build_parser()
    args, unknown = parser.parse_known_args(argv)
    if unknown:   # said by the subcommand's parser, which lists its own options
        parser.commands.get(args.command, parser).error(
            f"unrecognized arguments: {' '.join(unknown)}")
    if not getattr(args, "_run", None):
        parser.print_help()
        return 2
    try:
        for dest, kind in getattr(args, "_outputs", {}).items():  # before any work
            check_output(getattr(args, dest), "--" + dest.replace("_", "-"), kind)
        code = args._run(args)
    except UsageError as exc:
        print(f"jaxmdrl {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:   # a file the checks could not foresee: one line, not a traceback
        print(f"jaxmdrl {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"jaxmdrl {args.command}: interrupted", file=sys.stderr)
        return 130
    return int(code or 0)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
