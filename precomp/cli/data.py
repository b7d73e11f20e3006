"""Data commands: ``precomp import`` (foreign logs to MCAP runs), ``precomp excite`` (identification experiments
as files to play on a machine precomp cannot drive) and ``precomp collect`` (identification data, simulated)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from precomp.cli import _common as check
from precomp.cli._common import print_json
from precomp.errors import PrecompError
from precomp.logs import import_log
from precomp.workflows.collect import collect


def register(sub: argparse._SubParsersAction) -> None:
    """Add this group's commands to the ``precomp`` parser."""
    p = sub.add_parser(
        "import",
        help="convert foreign logs into run logs (MCAP): one log, or the logs of a plan's references",
        description=(
            "Without --plan: convert one foreign log into a precomp run (-o RUN.mcap). CSV: header "
            "t_s,ref_x_m,ref_y_m,meas_x_m,meas_y_m (SI units; any axes with both ref_<axis>_m and meas_<axis>_m, "
            "e.g. one axis). MATLAB .mat: the EMPS benchmark layout (t [s], qg reference [m], qm measured [m]; one "
            "axis). Prints one JSON line. With --plan DIR (written by `precomp excite`): the CSV logs of the plan's "
            "references played on the machine become a data set (-o DIR: run_NNNNN.mcap and dataset.json, for "
            "identify and train). Each log is matched to its plan entry (by ref_NNNNN in its name, else by content), "
            "its time offset to the plan estimated, its reference and measured position resampled from its own "
            "timestamps onto the plan's grid; a log whose reference differs from its entry's (beyond "
            "precomp/logs.toml [plan_import] reference_match_um) is refused. Any error: nothing written."
        ),
    )
    p.add_argument("file", nargs="+", type=Path, metavar="LOG", help="the foreign log(s) (.csv; .mat without --plan)")
    p.add_argument(
        "-o", "--output", type=Path, required=True, help="run log to write (.mcap); with --plan: the data-set folder"
    )
    p.add_argument("--plan", type=Path, default=None, metavar="DIR", help="the plan the logs are of (precomp excite)")
    p.add_argument(
        "--columns",
        default=None,
        metavar="SPEC",
        help="with --plan: the log's columns, e.g. t=time_s,ref_x=Xcmd,ref_y=Ycmd,meas_x=Xpos,meas_y=Ypos "
        "(default t_s, ref_<axis>_m, meas_<axis>_m)",
    )
    p.add_argument(
        "--units",
        default="m",
        help="with --plan: the positions' unit: m, mm, um or counts:RESOLUTION (metres per count, e.g. "
        "counts:1e-8 for 10 nm counts); default m",
    )
    p.add_argument("--time-units", default="s", help="with --plan: the time column's unit: s, ms or us (default s)")
    p.add_argument("--json", action="store_true", help="with --plan: print one JSON object instead of a line per log")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_import)

    p = sub.add_parser(
        "excite",
        help="write the identification experiments (the references collect would run) as files to play",
        description=(
            "Write the excitation plan of collect (same seed, same references, within the machine's limits and "
            "workspace) for a machine precomp cannot drive: DIR/ref_00000.csv ... (t_s,x_m,y_m at the machine's "
            "reference rate) to play on the machine while logging the reference it was given and the measured "
            "position, and DIR/plan.json. Bring the logs back with `precomp import LOG... --plan DIR -o DATA`. "
            "Writing the same plan again into DIR completes it. Prints one JSON line."
        ),
    )
    p.add_argument("-o", "--output", type=Path, required=True, metavar="DIR", help="plan folder (new or empty)")
    p.add_argument("--minutes", type=float, required=True, help="minutes of motion to plan (at least)")
    p.add_argument("--seed", type=int, default=0, help="plan seed (default 0)")
    check.add_machine_option(p, "xy_linear_motor")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_excite)

    p = sub.add_parser(
        "collect",
        help="collect an identification data set (random motions, regular shapes, part-like shapes) on a machine",
        description=(
            "Run a deterministic plan of excitation trajectories (random jerk-limited motions; circles, polygons "
            "and spirals at constant speeds; sharp part-like contours at constant speed or on their fastest time "
            "law; defaults in precomp/excite.toml) on a machine and write one MCAP per "
            "run plus dataset.json. Resumable: finished runs in DIR are kept. Prints one JSON line."
        ),
    )
    p.add_argument("-o", "--output", type=Path, required=True, metavar="DIR", help="data-set directory")
    p.add_argument("--minutes", type=float, required=True, help="minutes of motion to collect (at least)")
    p.add_argument("--seed", type=int, default=0, help="data-set seed (default 0)")
    p.add_argument("--workers", type=int, default=1, help="worker processes (default 1)")
    check.add_machine_option(p, "xy_linear_motor")
    check.add_excite_option(p)
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_collect)


def cmd_import(args: argparse.Namespace) -> int:
    """``precomp import FILE -o RUN.mcap``, or ``precomp import LOG... --plan DIR -o DIR``."""
    if args.plan is not None:
        return _import_plan(args)
    plan_only = (
        ("--columns", args.columns is not None),
        ("--units", args.units != "m"),
        ("--time-units", args.time_units != "s"),
        ("--json", args.json),
    )
    for flag, given in plan_only:
        if given:
            raise PrecompError(f"{flag}: only with --plan (a log without a plan is in t_s,ref_x_m,... SI columns)")
    if len(args.file) > 1:
        raise PrecompError(f"without --plan, import converts one log into one run; {len(args.file)} given")
    check.output_file(args.output, "-o", (".mcap",), inputs=args.file)
    run = import_log(args.file[0], args.output)
    ref = run.reference
    print_json(
        {
            "output": str(args.output),
            "axes": list(ref.axes),
            "samples": ref.n,
            "rate_hz": ref.rate_hz,
            "duration_s": ref.duration_s,
            "format": run.meta["import_format"],
        }
    )
    return 0


def _import_plan(args: argparse.Namespace) -> int:
    """``precomp import LOG... --plan DIR -o DIR [--columns SPEC] [--units U] [--time-units U] [--json]``."""
    from precomp.workflows import import_logs as imp
    from precomp.workflows.plan import read_plan

    check.input_files(args.file, "LOG")
    plan = check.parsed("--plan", read_plan, args.plan)
    columns = check.parsed("--columns", imp.parse_columns, args.columns, plan.axes)
    check.parsed("--units", imp.parse_units, args.units, "s")
    units = check.parsed("--time-units", imp.parse_units, args.units, args.time_units)
    check.output_dir(args.output, "-o", inputs=[*args.file, args.plan])
    with _Bar("import (logs)", not args.no_progress) as bar:
        done = imp.import_logs(args.file, plan.directory, args.output, columns, units, progress=bar)
    if args.json:
        print_json({"output": str(args.output), "plan": str(args.plan), "runs": [d.summary() for d in done]})
        return 0
    for d in done:
        print(
            f"{d.log}: {d.entry.name} ({d.matched_by}) -> {d.run_path}  offset {d.offset_s * 1e3:+.3f} ms, "
            f"log {d.log_rate_hz:.6g} Hz, reference within {d.max_deviation_m * 1e6:.3g} µm"
        )
    return 0


def cmd_excite(args: argparse.Namespace) -> int:
    """``precomp excite --machine M --minutes N -o DIR [--seed S]``."""
    from precomp.machine import load_machine
    from precomp.machine.presets import DEFAULT_PRESET
    from precomp.workflows.plan import write_plan

    check.output_dir(args.output, "-o")
    check.minutes(args.minutes, out_dir=args.output)
    check.seed(args.seed)
    machine = check.parsed("--machine", load_machine, args.machine or DEFAULT_PRESET)
    with _Bar("excite (references)", not args.no_progress) as bar:
        plan = write_plan(machine, args.minutes, args.seed, args.output, progress=bar)
    print_json(
        {
            "output": str(args.output),
            "files": len(plan.entries),
            "minutes": args.minutes,
            "seconds": round(plan.duration_s, 3),
            "seed": args.seed,
            "machine": plan.machine,
            "rate_hz": plan.rate_hz,
        }
    )
    return 0


class _Bar:
    """A progress bar on stderr, drawn from the first ``progress(done, total)`` call on (an error before any
    work leaves stderr with its one line)."""

    def __init__(self, desc: str, enabled: bool) -> None:
        self.desc, self.enabled, self.bar = desc, enabled, None

    def __call__(self, done: int, total: int) -> None:
        if not self.enabled:
            return
        if self.bar is None:
            from tqdm import tqdm

            self.bar = tqdm(total=total, desc=self.desc, unit="file", file=sys.stderr, dynamic_ncols=True)
        self.bar.update(done - self.bar.n)

    def __enter__(self) -> _Bar:
        return self

    def __exit__(self, kind: object, *exc: object) -> None:
        if self.bar is not None:
            self.bar.leave = kind is None  # an error clears the bar: its line is what stays
            self.bar.close()


def cmd_collect(args: argparse.Namespace) -> int:
    """``precomp collect -o DIR --minutes M [--seed N] [--workers K] [--machine NAME|FILE.toml] [--excite FILE]``."""
    import time

    check.output_dir(args.output, "-o")
    check.minutes(args.minutes, out_dir=args.output)
    check.seed(args.seed)
    check.workers(args.workers)
    config = check.excite_settings(args.excite)
    t0 = time.perf_counter()
    files = collect(
        args.output, args.minutes, args.seed, args.workers, args.machine, progress=not args.no_progress, config=config
    )
    print_json(
        {
            "output": str(args.output),
            "runs": len(files),
            "minutes": args.minutes,
            "seed": args.seed,
            "wall_s": round(time.perf_counter() - t0, 3),
        }
    )
    return 0
