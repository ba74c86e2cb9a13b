"""``brachyprep`` command line: one module per subcommand, registered in ``SUBCOMMANDS``.

Every subcommand module exposes ``add_arguments(parser)`` and ``run(args) -> int``.
Errors from the :class:`BrachyprepError` hierarchy become one line on stderr and
their exit code (2: bad input or configuration, 1: internal); other exceptions
are internal errors (exit 1).  ``--debug`` shows tracebacks.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import json
import logging
import signal
import sys
import threading

from brachyprep.runtime.errors import BrachyprepError, Interrupted
from brachyprep.runtime.version import package_version

__all__ = ["main", "entry", "SUBCOMMANDS"]

#: name -> (module, one-line help)
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "build": ("brachyprep.cli.build", "build the simulation bundle for a patient directory"),
    "build-many": (
        "brachyprep.cli.build_many",
        "build a cohort of patient directories on Dask or a process pool, with one summary",
    ),
    "stages": ("brachyprep.cli.stages", "print the build DAG"),
    "inspect": ("brachyprep.cli.inspect", "summarise the contours of a patient directory"),
    "report": ("brachyprep.cli.report", "regenerate the mesh quality report of a bundle or a build output folder"),
    "validate": ("brachyprep.cli.validate", "check a bundle: layout, checksums, versions and mesh invariants"),
    "export": ("brachyprep.cli.export", "export a bundle's mesh: VTU, Gmsh, Abaqus, MEDIT, SOFA, 3D Slicer"),
    "simulate": ("brachyprep.cli.simulate", "simulate a needle insertion into a bundle: forces, plot, TRUS frames"),
    "view": ("brachyprep.cli.view", "an interactive page for a bundle: regions, needle insertion, forces, TRUS"),
    "bench": ("brachyprep.cli.bench", "cost against error over variants of a scene, and the stability cases"),
}


class _Parser(argparse.ArgumentParser):
    """Usage errors are one line too (what, and where to look), exit 2, like every other bad input."""

    def error(self, message: str):  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message} (fix: see {self.prog} --help)\n")


def make_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="brachyprep", description="Patient-specific prostate brachytherapy simulation models from DICOM-RT."
    )
    parser.add_argument("--version", action="version", version=f"brachyprep {package_version()}")
    _add_common(parser.add_argument_group("output (before or after COMMAND)"), default=False)
    # The subcommands take the same options; SUPPRESS keeps an option given before COMMAND from being
    # reset by the subcommand's default.
    common = _Parser(add_help=False)
    _add_common(common.add_argument_group("output (before or after COMMAND)"), default=argparse.SUPPRESS)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name, (module, help_) in SUBCOMMANDS.items():
        p = sub.add_parser(name, help=help_, description=help_, parents=[common])
        importlib.import_module(module).add_arguments(p)
        p.set_defaults(_module=module)
    return parser


def _add_common(g, default) -> None:
    g.add_argument("-q", "--quiet", action="store_true", default=default, help="print errors only")
    g.add_argument("-v", "--verbose", action="store_true", default=default, help="print debug logs")
    g.add_argument(
        "--json", action="store_true", default=default, help="print a machine-readable JSON result on stdout"
    )
    g.add_argument("--debug", action="store_true", default=default, help="show tracebacks for errors")


def _json_error(command: str, exc: BaseException, exit_code: int) -> None:
    """With --json, a failure is a JSON object on stdout too (the one line on stderr stays)."""
    out = {
        "status": "failed",
        "command": command,
        "exit_code": exit_code,
        "error": str(exc),
        "error_type": type(exc).__name__,
    }
    record = getattr(exc, "build_json", None)
    if record is not None:
        out["build_json"] = str(record)
    print(json.dumps(out, indent=1))


class _StderrHandler(logging.StreamHandler):
    """Writes to whatever ``sys.stderr`` is at the time (main() may run many times in one process)."""

    def __init__(self) -> None:
        super().__init__(sys.stderr)

    @property
    def stream(self):  # type: ignore[override]
        return sys.stderr

    @stream.setter
    def stream(self, value) -> None:
        pass


def _setup_logging(args: argparse.Namespace) -> None:
    tty = sys.stderr.isatty() and not args.json
    # On a terminal the progress display shows the stages, so the default there is warnings only.
    level = (
        logging.DEBUG
        if args.verbose
        else logging.ERROR
        if args.quiet
        else logging.WARNING
        if (args.json or tty)
        else logging.INFO
    )
    root = logging.getLogger("brachyprep")
    for h in list(root.handlers):
        root.removeHandler(h)
    handler: logging.Handler
    if tty:
        from rich.logging import RichHandler

        handler = RichHandler(show_path=False, show_time=False, markup=False)
        handler.setFormatter(logging.Formatter("%(message)s"))
    else:
        handler = _StderrHandler()
        handler.setFormatter(logging.Formatter("%(levelname)s %(name)s: %(message)s"))
    root.addHandler(handler)
    root.setLevel(level)
    root.propagate = False


@contextlib.contextmanager
def _signals_interrupt():
    """While a command runs, SIGINT and SIGTERM raise :class:`Interrupted` in the main thread, so every
    temporary file is removed on the way out and the exit code is 128 + the signal (130, 143).

    Installed even where SIGINT was ignored at start (a background job of a non-interactive shell
    ignores it, so Ctrl-C or ``kill -INT`` used to do nothing); restored afterwards."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, _frame):
        raise Interrupted(signum)

    old = {sig: signal.signal(sig, handler) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for sig, h in old.items():
            signal.signal(sig, h)


def main(argv: list[str] | None = None) -> int:
    """Run the CLI in-process; return the exit code."""
    parser = make_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # argparse: --help (0) or usage error (2)
        return int(exc.code or 0)
    _setup_logging(args)
    try:
        with _signals_interrupt():
            return int(importlib.import_module(args._module).run(args) or 0)
    except BrachyprepError as exc:
        if args.debug:
            logging.getLogger("brachyprep").exception("error")
        print(f"brachyprep {args.command}: error: {exc}", file=sys.stderr)
        if args.json:
            _json_error(args.command, exc, exc.exit_code)
        return exc.exit_code
    except KeyboardInterrupt as exc:
        code = int(getattr(exc, "exit_code", 128 + signal.SIGINT))
        print(f"brachyprep {args.command}: {exc or 'interrupted'}; temporary files removed", file=sys.stderr)
        return code
    except Exception as exc:  # noqa: BLE001 - the CLI's last line of defence
        if args.debug:
            logging.getLogger("brachyprep").exception("internal error")
        print(
            f"brachyprep {args.command}: internal error: {type(exc).__name__}: {exc} (a bug; rerun with --debug for "
            "the traceback and report it)",
            file=sys.stderr,
        )
        if args.json:
            _json_error(args.command, exc, 1)
        return 1


def entry() -> None:  # console_scripts entry point
    sys.exit(main())
