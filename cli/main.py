"""``brachyprep`` command line: one module per subcommand, registered in ``SUBCOMMANDS``.

Every subcommand module exposes ``add_arguments(parser)`` and ``run(args) -> int``.
Errors from the :class:`BrachyprepError` hierarchy become one line on stderr and
their exit code (2: bad input or configuration, 1: internal); other exceptions
are internal errors (exit 1).  ``--debug`` shows tracebacks.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

from brachyprep.runtime.errors import BrachyprepError
from brachyprep.runtime.version import package_version

__all__ = ["main", "entry", "SUBCOMMANDS"]

#: name -> (module, one-line help)
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "build": ("brachyprep.cli.build", "build the simulation bundle for a patient directory"),
    "stages": ("brachyprep.cli.stages", "print the build DAG"),
    "inspect": ("brachyprep.cli.inspect", "summarise the contours of a patient directory"),
    "report": ("brachyprep.cli.report", "regenerate the mesh quality report of a bundle or a build output folder"),
    "validate": ("brachyprep.cli.validate", "check a bundle: layout, checksums, versions and mesh invariants"),
    "simulate": ("brachyprep.cli.simulate", "simulate a needle insertion into a bundle: forces, plot, TRUS frames"),
    "bench": ("brachyprep.cli.bench", "cost against error over variants of a scene, and the stability cases"),
}


def make_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="brachyprep", description="Patient-specific prostate brachytherapy simulation models from DICOM-RT."
    )
    parser.add_argument("--version", action="version", version=f"brachyprep {package_version()}")
    common = argparse.ArgumentParser(add_help=False)
    g = common.add_argument_group("output")
    g.add_argument("-q", "--quiet", action="store_true", help="print errors only")
    g.add_argument("-v", "--verbose", action="store_true", help="print debug logs")
    g.add_argument("--json", action="store_true", help="print a machine-readable JSON result on stdout")
    g.add_argument("--debug", action="store_true", help="show tracebacks for errors")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name, (module, help_) in SUBCOMMANDS.items():
        p = sub.add_parser(name, help=help_, description=help_, parents=[common])
        importlib.import_module(module).add_arguments(p)
        p.set_defaults(_module=module)
    return parser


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


def main(argv: list[str] | None = None) -> int:
    """Run the CLI in-process; return the exit code."""
    parser = make_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # argparse: --help (0) or usage error (2)
        return int(exc.code or 0)
    _setup_logging(args)
    try:
        return int(importlib.import_module(args._module).run(args) or 0)
    except BrachyprepError as exc:
        if args.debug:
            logging.getLogger("brachyprep").exception("error")
        print(f"brachyprep {args.command}: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print(f"brachyprep {args.command}: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # noqa: BLE001 - the CLI's last line of defence
        if args.debug:
            logging.getLogger("brachyprep").exception("internal error")
        print(
            f"brachyprep {args.command}: internal error: {type(exc).__name__}: {exc} (a bug; rerun with --debug for "
            "the traceback and report it)",
            file=sys.stderr,
        )
        return 1


def entry() -> None:  # console_scripts entry point
    sys.exit(main())
