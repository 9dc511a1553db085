"""The cdvsim command line: build, run, reproduce, analyze, bench, sweep, export.

Bad input exits with status 2 and one line naming the file, field or value (no traceback);
a run that fails exits with 1. Each subcommand lives in its own module, which provides
`register(subparsers)`; the handler it sets returns the exit status.
"""
from __future__ import annotations

import argparse
import importlib
import os
import sys
from pathlib import Path

from .errors import UsageError


#: modules of cdvsim.master that provide subcommands
COMMAND_MODULES = ("run_cmd", "reproduce", "analyze", "bench", "sweep", "robustness", "export")
#: the subcommand each of them registers (`main` imports only the module of the command given:
#: importing all of them, Dask's and matplotlib's users among them, cost 0.1-0.2 s per process)
COMMAND_OF = {"run_cmd": "run", "reproduce": "reproduce", "analyze": "analyze", "bench": "bench",
              "sweep": "sweep", "robustness": "robustness", "export": "export"}


def _cmd_build(args) -> int:
    from . import build
    names = args.fmu or list(build.FMU_SOURCES)
    for n in names:
        if n not in build.FMU_SOURCES:
            raise UsageError(f"unknown FMU '{n}' (known: {', '.join(build.FMU_SOURCES)})")
    try:
        paths = build.build_all(Path(args.out), names, fmi_version=args.fmi_version,
                                loader=not args.no_loader)
    except build.NoCompiler as err:
        raise UsageError(str(err)) from None
    for path in paths:
        print(path)
    return 0


def _register_build(sub) -> None:
    b = sub.add_parser("build", help="build the project's FMUs into a folder (for other tools)")
    b.add_argument("--out", required=True, help="destination folder")
    b.add_argument("--fmu", action="append", help="build only this FMU (repeatable)")
    b.add_argument("--fmi-version", type=int, choices=(2, 3), default=2,
                   help="FMI 2.0 (default, pythonfmu) or FMI 3.0 (pythonfmu3) co-simulation FMUs")
    b.add_argument("--no-loader", action="store_true",
                   help="no Linux loader (no C compiler needed; C hosts then need "
                        "LD_PRELOAD=libpython3.X.so)")
    b.set_defaults(func=_cmd_build)


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors (exit status 2, no usage dump)."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def make_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The parser of every subcommand, or, for a known `command`, of that one only (the
    others' modules are not imported)."""
    parser = _Parser(prog="cdvsim", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    known = command == "build" or command in COMMAND_OF.values()
    if not known or command == "build":
        _register_build(sub)
    for name in COMMAND_MODULES:
        if not known or COMMAND_OF[name] == command:
            importlib.import_module(f"{__package__}.{name}").register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    given = list(argv if argv is not None else sys.argv[1:])
    parser = make_parser(given[0] if given and not given[0].startswith("-") else None)
    try:
        args = parser.parse_args(argv)
    except SystemExit as stop:  # --help, or a one-line usage error (status 2)
        return stop.code if isinstance(stop.code, int) else 2
    # the command line as given, for the commands that print how to resume
    args.argv = list(argv if argv is not None else sys.argv[1:])
    try:
        return args.func(args)
    except UsageError as err:
        print(f"cdvsim {args.command}: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as stop:   # SIGINT, or SIGTERM under a resumable.StopGuard
        from .resumable import Interrupted
        if isinstance(stop, Interrupted):
            print(f"cdvsim {args.command}: interrupted by {stop.name}", file=sys.stderr)
            return stop.exit_status
        print(f"cdvsim {args.command}: interrupted", file=sys.stderr)
        return 130
    except Exception as err:  # never a traceback for the user; CDVSIM_DEBUG=1 shows it
        if os.environ.get("CDVSIM_DEBUG"):
            raise
        print(f"cdvsim {args.command}: error: {type(err).__name__}: {err} "
              "(CDVSIM_DEBUG=1 shows the traceback)", file=sys.stderr)
        return 1


def console_main() -> None:
    """The `cdvsim` command: main(), then, when it returns, the process ends without tearing
    the interpreter down (the exit handlers run and the standard streams are flushed; skipping
    the teardown of every module and of a run's recorded rows saves 30-40 ms per process).
    Every file is written and closed before main() returns; an exception propagates as usual."""
    import atexit
    rc = main()
    try:
        atexit._run_exitfuncs()
    finally:
        for stream in (sys.stdout, sys.stderr):
            try:
                stream.flush()
            except Exception:
                pass
        os._exit(rc if isinstance(rc, int) else 1)


if __name__ == "__main__":
    console_main()
