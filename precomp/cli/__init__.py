"""The ``precomp`` command line: argument parsing and printing only.

Each command group lives in its own module with a ``register(subparsers)``
function; every command calls one function of the Python API. torch, casadi,
trimesh and matplotlib are imported only by the functions that need them.
A :class:`~precomp.errors.PrecompError` becomes one line on stderr and exit status 2.
"""

from __future__ import annotations

import argparse
import gc
import os
import re
import sys

from precomp import __version__, _threads  # noqa: F401 - _threads first: BLAS threads before numpy loads
from precomp.cli import data as cli_data
from precomp.cli import feedforward as cli_feedforward
from precomp.cli import ident as cli_ident
from precomp.cli import machine as cli_machine
from precomp.cli import optimize as cli_optimize
from precomp.cli import part as cli_part
from precomp.cli import refine as cli_refine
from precomp.cli import sweep as cli_sweep
from precomp.errors import PrecompError

# Each command group's module registers its commands, in this order in --help.
GROUPS = (
    cli_part,  # baseline, evaluate
    cli_machine,  # run
    cli_data,  # import, collect
    cli_ident,  # identify, train, validate-models
    cli_optimize,  # optimize
    cli_refine,  # refine
    cli_sweep,  # sweep
    cli_feedforward,  # feedforward ...
)


# The quantity a library error names (PrecompError.option) -> the dest and flag that set it on the command line.
OPTION_FLAGS: dict[str, tuple[str, str]] = {
    "a_max": ("amax", "--amax"),
    "v_max": ("vmax", "--vmax"),
    "tol": ("tol_um", "--tol-um"),
    "origin": ("origin", "--origin"),
    "time_s": ("time_s", "--time"),
    "rate_hz": ("rate_hz", "--rate-hz"),
    "minutes": ("minutes", "--minutes"),
    "generations": ("generations", "--generations"),
    "initial_models": ("initial_models", "--initial-models"),
    "workers": ("workers", "--workers"),
    "scheduler": ("scheduler", "--scheduler"),
    "baseline_factors": ("baseline_factors", "--baseline-factors"),
    "contour": ("contour", "--contour"),
    "machine": ("machine", "--machine"),
    "run": ("run", "--run"),
    "repeats": ("repeats", "--repeats"),
}

# Options whose value is an X,Y pair, which may start with a minus sign (attach_negative_pairs).
PAIR_OPTIONS = ("--origin",)


class _Parser(argparse.ArgumentParser):
    """argparse with usage errors in the project's one-line style (exit 2)."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    """The full parser with every registered command."""
    parser = _Parser(prog="precomp", description="Reference-trajectory precompensation for precision motion stages.")
    parser.add_argument("--version", action="version", version=f"precomp {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for group in GROUPS:
        group.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run the CLI; returns the exit status."""
    parser = build_parser()
    args = parser.parse_args(attach_negative_pairs(sys.argv[1:] if argv is None else list(argv)))
    if not getattr(args, "func", None):
        parser.print_help(sys.stderr)
        return 2
    try:
        status = args.func(args)
    except PrecompError as exc:
        print(f"precomp: error: {error_line(exc, args)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("precomp: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        return 1
    return int(status or 0)


def attach_negative_pairs(argv: list[str]) -> list[str]:
    """``--origin -50,20`` → ``--origin=-50,20``: argparse takes a value that starts with '-' and is not a plain
    number for an option, so a coordinate pair with a negative first value would be refused."""
    out: list[str] = []
    tokens = iter(argv)
    for token in tokens:
        out.append(token)
        if token in PAIR_OPTIONS:
            value = next(tokens, None)
            if value is not None and re.match(r"-\.?\d", value):
                out[-1] = f"{token}={value}"
            elif value is not None:
                out.append(value)
    return out


def error_line(exc: PrecompError, args: argparse.Namespace) -> str:
    """The error's message, prefixed with the flag of the quantity it names when this command has that flag."""
    dest, flag = OPTION_FLAGS.get(exc.option or "", ("", ""))
    return f"{flag}: {exc}" if flag and hasattr(args, dest) else str(exc)


def run() -> None:
    """Console-script entry point. After Ctrl-C it leaves at once with status 130: interpreter shutdown can take
    seconds with torch loaded, and Python turns the status into a death by SIGINT when a C extension saw the
    interrupt first (measured: 1 run in 2 of ``train``); what the command wrote is complete or removed by then."""
    status = main()
    if status == 130:
        import atexit

        atexit._run_exitfuncs()  # what a normal exit runs first: multiprocessing's finalizers, logging's flush
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(130)
    # Interpreter shutdown ends with a full garbage collection over every object torch, casadi and scipy made
    # (0.5-0.7 s with torch loaded, measured on the 2-core development machine); frozen, they are skipped and
    # still freed by reference counting.
    gc.freeze()
    sys.exit(status)
