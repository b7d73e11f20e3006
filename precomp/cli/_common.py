"""Helpers shared by the command modules: printing JSON, resolving parts, parsing mm pairs, checking options.

Every command checks all its options and output paths with the validators below before it computes anything,
so a mistake costs one line and exit status 2 at once rather than after minutes of solving. A validator raises
:class:`~precomp.errors.PrecompError` with the flag at the head of its message (``--time: ...``).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import sys
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from precomp.errors import PrecompError
from precomp.geometry import bundled_geometry

if TYPE_CHECKING:
    from precomp.excite import ExciteSettings

# The most samples one reference may have (10 million: 7 h at 400 Hz, about 1 GB of working memory for a baseline;
# at 4e8 samples a baseline was killed at 22 GB).
MAX_SAMPLES = 10_000_000
# The most samples of a reference ``run`` executes at once: the simulated stage steps its controller at 10 kHz, 25
# times per 400 Hz sample, and keeps every step (2 million samples: 83 min at 400 Hz, about 1 GB).
MAX_RUN_SAMPLES = 2_000_000
# The largest data set ``collect`` makes in one call (a week of motion; 10 GB of MCAP at about 1 MB a minute).
MAX_MINUTES = 10_000.0
# The largest seed: 2^32 - 1 (seeds feed NumPy's SeedSequence and the machines' 32-bit streams).
MAX_SEED = 2**32 - 1
MAX_WORKERS = 256
PLOT_SUFFIXES = (".png", ".pdf", ".svg")
# Where no file of a command belongs: the kernel's and the devices' pseudo-filesystems.
_PSEUDO = (Path("/proc"), Path("/sys"), Path("/dev"))


def add_machine_option(parser: argparse.ArgumentParser, default: str) -> None:
    """The ``--machine NAME|FILE.toml`` option every command that needs a machine takes; ``default`` says what
    it falls back to."""
    from precomp.machine.presets import bundled_presets

    parser.add_argument(
        "--machine",
        default=None,
        metavar="NAME|FILE.toml",
        help=f"the machine: a bundled one ({', '.join(bundled_presets())}) or a machine file (default: {default})",
    )


def add_origin_option(parser: argparse.ArgumentParser) -> None:
    """``--origin X,Y``: where the centre of the part's bounding box goes, mm (a negative X may follow it directly:
    precomp.cli.attach_negative_pairs)."""
    parser.add_argument(
        "--origin",
        type=mm_pair,
        metavar="X,Y",
        help="centre of the part's bounding box, mm (default: the centre of the machine's workspace)",
    )


def add_problem_options(parser: argparse.ArgumentParser) -> None:
    """What ``optimize`` and ``refine`` take alike: the part, the output's a_max / v_max, the tolerance, the models
    and their machine (:func:`check_problem_options` checks them)."""
    parser.add_argument(
        "part", metavar="PART.svg", help="SVG part file, or the name of a bundled geometry (letter_r.svg)"
    )
    parser.add_argument("--amax", type=float, required=True, metavar="A", help="acceleration limit of the output, m/s²")
    parser.add_argument(
        "--vmax", type=float, metavar="V", help="velocity limit of the output, m/s (default: machine's)"
    )
    parser.add_argument(
        "--tol-um", type=float, metavar="MU", help="contour tolerance μ in µm (default: optimize.toml [problem] tol_um)"
    )
    parser.add_argument("--models", metavar="DIR", help="model folder (default: the shipped models/)")
    add_machine_option(parser, "the machine the models were made for")


def check_problem_options(args: argparse.Namespace) -> None:
    """The options of :func:`add_problem_options`, before anything is loaded."""
    positive(args.amax, "--amax", "m/s²")
    positive(args.vmax, "--vmax", "m/s")
    positive(args.tol_um, "--tol-um", "µm")
    if args.models is not None and not Path(args.models).is_dir():
        raise PrecompError(f"--models: {args.models}: no such model folder")


def print_json(obj: Any) -> None:
    """Print exactly one JSON object on stdout."""
    json.dump(obj, sys.stdout, indent=None, separators=(", ", ": "))
    sys.stdout.write("\n")


def mm_pair(text: str) -> tuple[float, float]:
    """Parse ``X,Y`` in mm into metres (argparse type); both finite."""
    try:
        x, y = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected X,Y in mm, got {text!r}") from None
    if not (math.isfinite(x) and math.isfinite(y)):
        raise argparse.ArgumentTypeError(f"expected finite X,Y in mm, got {text!r}")
    return x * 1e-3, y * 1e-3


def resolve_part(name: str) -> Path:
    """A path to an SVG part; a bare name that is not a file is looked up among the bundled geometries."""
    p = Path(name)
    if p.is_file():
        return p

    found = bundled_geometry(name)
    if found is None:
        raise PrecompError(f"{name}: no such file, and no bundled geometry of that name")
    return found


# --------------------------------------------------------------------------- numbers


def positive(value: float | None, flag: str, unit: str = "") -> None:
    """``value`` (if given) is a finite number > 0."""
    if value is not None and not (math.isfinite(value) and value > 0):
        raise PrecompError(f"{flag}: must be a positive number{' of ' + unit if unit else ''}, got {value:g}")


def non_negative(value: float | None, flag: str, unit: str = "") -> None:
    """``value`` (if given) is a finite number >= 0."""
    if value is not None and not (math.isfinite(value) and value >= 0):
        raise PrecompError(f"{flag}: must be a number >= 0{' ' + unit if unit else ''}, got {value:g}")


def at_least(value: int | None, minimum: int, flag: str, maximum: int | None = None) -> None:
    """``value`` (if given) is an integer in [minimum, maximum]."""
    if value is None:
        return
    if value < minimum or (maximum is not None and value > maximum):
        upper = "" if maximum is None else f" and at most {maximum}"
        raise PrecompError(f"{flag}: must be at least {minimum}{upper}, got {value}")


def seed(value: int | None, flag: str = "--seed") -> None:
    """A seed is an integer from 0 to 2^32 - 1."""
    if value is not None and not 0 <= value <= MAX_SEED:
        raise PrecompError(f"{flag}: a seed is an integer from 0 to {MAX_SEED}, got {value}")


def workers(value: int | None, flag: str = "--workers") -> None:
    """A number of worker processes: 1 to ``MAX_WORKERS``."""
    at_least(value, 1, flag, MAX_WORKERS)


def samples(time_s: float, rate_hz: float, time_flag: str = "--time", rate_flag: str = "--rate-hz") -> int:
    """The samples of a reference of ``time_s`` at ``rate_hz`` (both checked positive); refused above MAX_SAMPLES."""
    positive(time_s, time_flag, "s")
    positive(rate_hz, rate_flag, "Hz")
    n = time_s * rate_hz
    if n > MAX_SAMPLES:
        count = f"{n:.3g}" if math.isfinite(n) else "too many"
        raise PrecompError(
            f"{time_flag}: {time_s:g} s at {rate_hz:g} Hz is {count} samples, more than the {MAX_SAMPLES:.0e} a "
            f"reference may have (about {MAX_SAMPLES / rate_hz:.6g} s at this rate); lower {time_flag} or {rate_flag}"
        )
    return int(n)


def minutes(value: float, flag: str = "--minutes", out_dir: str | os.PathLike | None = None) -> None:
    """Minutes of motion to collect: positive, at most MAX_MINUTES, and room for them on the output's disk."""
    positive(value, flag, "minutes")
    if value > MAX_MINUTES:
        raise PrecompError(
            f"{flag}: {value:g} minutes is more than the {MAX_MINUTES:g} one data set may hold; collect "
            f"{MAX_MINUTES:g} or fewer (a longer data set with the same seed extends a shorter one)"
        )
    if out_dir is not None:
        need = value * 1.2e6  # bytes: about 1 MB of MCAP per minute of 400 Hz motion, with room to spare
        free = shutil.disk_usage(_existing_ancestor(Path(out_dir).absolute())).free
        if need > free:
            raise PrecompError(
                f"{flag}: {value:g} minutes need about {need / 1e9:.3g} GB, only {free / 1e9:.3g} GB are free "
                f"under {out_dir}; collect fewer minutes or write elsewhere"
            )


# --------------------------------------------------------------------------- paths


def output_file(
    path: str | os.PathLike | None, flag: str, suffixes: Sequence[str] = (), inputs: Iterable[Any] = ()
) -> None:
    """``path`` (if given) can be written: a known suffix, not an input of the command, a parent folder that is
    one (or can be made), writable, and not in /proc, /sys or /dev."""
    if path is None:
        return
    p = Path(path)
    _not_an_input(p, flag, inputs)
    if p.is_dir():
        raise PrecompError(f"{flag}: {p} is a folder, not a file")
    if suffixes and p.suffix.lower() not in suffixes:
        raise PrecompError(f"{flag}: {p}: unknown format {p.suffix or '(no suffix)'!r}; use {', '.join(suffixes)}")
    _writable(p, flag)


def output_dir(path: str | os.PathLike | None, flag: str, inputs: Iterable[Any] = ()) -> None:
    """``path`` (if given) is a folder that exists or can be made, and is writable (not an existing file)."""
    if path is None:
        return
    p = Path(path)
    _not_an_input(p, flag, inputs)
    if p.exists() and not p.is_dir():
        raise PrecompError(f"{flag}: {p} is a file, not a folder; name a folder (it is created)")
    _writable(p, flag)


def _existing_ancestor(p: Path) -> Path:
    while not p.exists() and p != p.parent:
        p = p.parent
    return p


def _writable(p: Path, flag: str) -> None:
    full = Path(os.path.abspath(p))
    real = Path(os.path.realpath(full))
    if any(real == d or d in real.parents for d in _PSEUDO):
        raise PrecompError(f"{flag}: {p} is under /{real.parts[1]}, a system pseudo-filesystem: write elsewhere")
    base = _existing_ancestor(full.parent)
    if not base.is_dir():
        raise PrecompError(f"{flag}: {base} is a file, so {p} cannot be made below it")
    if not os.access(base, os.W_OK | os.X_OK):
        raise PrecompError(f"{flag}: cannot write in {base} (permission denied)")
    if full.exists() and not os.access(full, os.W_OK):
        raise PrecompError(f"{flag}: {p} exists and is not writable")


def _not_an_input(p: Path, flag: str, inputs: Iterable[Any]) -> None:
    real = os.path.realpath(p)
    for given in inputs:
        if given is None:
            continue
        if os.path.realpath(given) == real:
            raise PrecompError(f"{flag}: {p} is also an input of this command; writing it would overwrite it")


# --------------------------------------------------------------------------- inputs and parsed options


def input_files(paths: Iterable[str | os.PathLike], what: str) -> None:
    """Each path is an existing regular file; the first that is not is named."""
    for given in paths:
        p = Path(given)
        if not p.exists():
            raise PrecompError(f"{what} {p}: no such file")
        if not p.is_file():
            raise PrecompError(f"{what} {p}: is not a file")


def parsed(flag: str, parse: Any, *values: Any) -> Any:
    """``parse(*values)``, its PrecompError prefixed with ``flag`` (the library's parsers do not know the flags)."""
    try:
        return parse(*values)
    except PrecompError as exc:
        raise PrecompError(f"{flag}: {exc}") from None


def refine_state(state: str | os.PathLike, trial_log: str | os.PathLike | None, others: Sequence[Any]) -> None:
    """``refine --state DIR [--trial-log LOG.mcap]``: a folder that can be written, an MCAP log that exists, and
    none of the simulated loop's options (``--trials``, ``-o``, ``--plot``: ``others``, None when not given)."""
    if any(o is not None for o in others):
        raise PrecompError("--state: the external loop takes no --trials, -o or --plot (DIR/next.csv is its output)")
    output_dir(state, "--state", inputs=[trial_log])
    if trial_log is not None:
        input_files([trial_log], "--trial-log")
        if Path(trial_log).suffix.lower() != ".mcap":
            raise PrecompError(f"--trial-log: {trial_log}: expected a run log (.mcap, from precomp import or run)")


def add_excite_option(p: argparse.ArgumentParser) -> None:
    """``--excite FILE.toml``: the excitation settings (collect, learn)."""
    p.add_argument(
        "--excite",
        type=Path,
        default=None,
        metavar="FILE.toml",
        help="excitation settings: a copy of precomp/excite.toml with values changed, every key present "
        "(default: the package's)",
    )


def excite_settings(path: Path | None) -> ExciteSettings | None:
    """The ``--excite`` file's settings, validated (None: the package's)."""
    if path is None:
        return None
    from precomp.excite import load_config

    return parsed("--excite", load_config, path)
