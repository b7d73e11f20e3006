"""``precomp run`` (a reference on a machine, logged) and ``precomp machine new|show`` (machine files)."""

from __future__ import annotations

import argparse
import re
import sys
import tomllib
from pathlib import Path

import numpy as np

from precomp._files import atomic_write
from precomp.cli import _common as check
from precomp.cli._common import print_json
from precomp.errors import PrecompError
from precomp.export import read_program
from precomp.logs import write_run
from precomp.machine import DEFAULT_PRESET, load_machine
from precomp.machine.presets import (
    TEMPLATE,
    check_preset,
    load_preset,
    motor_periods,
    preset_hash,
    preset_jerk,
    preset_limits,
    preset_motor,
    preset_path,
    preset_rate_hz,
)
from precomp.trajectory import load


def register(sub: argparse._SubParsersAction) -> None:
    """Add this group's commands to the ``precomp`` parser."""
    _register_machine(sub)
    p = sub.add_parser(
        "run",
        help="run a reference on the (simulated) machine and write the run as MCAP",
        description=(
            "Run a reference trajectory (CSV t_s,x_m,y_m or NPZ, uniform grid of at least 400 Hz) on a machine "
            "preset and write the measured run as one MCAP file. A reference that leaves the workspace is refused "
            "(exit 2, nothing written); velocity or acceleration above the machine's limits is reported and the "
            "machine's setpoint limiter acts (the run records where). The reference file is attached to the log. "
            "Same seed, same run."
        ),
    )
    p.add_argument("reference", metavar="REF", help="reference trajectory, .csv (t_s,x_m,y_m) or .npz")
    p.add_argument("-o", "--output", required=True, metavar="RUN.mcap", help="where to write the run")
    check.add_machine_option(p, DEFAULT_PRESET)
    p.add_argument("--seed", type=int, default=0, help="seed of the run-to-run variation (default: 0)")
    p.set_defaults(func=cmd_run)


def cmd_run(args: argparse.Namespace) -> int:
    """Check the reference, warn about limits the limiter will act on, run, write the MCAP log."""
    check.seed(args.seed)
    check.output_file(args.output, "-o", (".mcap",), inputs=[args.reference])
    reference = load(args.reference)
    if reference.n > check.MAX_RUN_SAMPLES:
        most_s = check.MAX_RUN_SAMPLES / reference.rate_hz
        raise PrecompError(
            f"{args.reference}: {reference.n} samples, more than the {check.MAX_RUN_SAMPLES} one run takes "
            f"({most_s:.0f} s at {reference.rate_hz:g} Hz); split it into shorter runs"
        )
    machine = load_machine(args.machine or DEFAULT_PRESET)
    for v in machine.check(reference):  # raises (exit 2) for workspace violations, before anything runs
        print(f"precomp: warning: {v.describe()}; the machine's setpoint limiter will act", file=sys.stderr)
    run = machine.run(reference, args.seed)
    run.source = (Path(args.reference).name, Path(args.reference).read_bytes())  # provenance: the reference file
    segments = program_segments(args.reference)
    if segments is not None:  # a job's program: `evaluate` then measures where the tool was on
        run.meta = {**run.meta, "segments": segments}
    write_run(run, args.output)
    active = int(run.limiter.sum())
    print(
        f"wrote {args.output}: {reference.n} samples at {reference.rate_hz:g} Hz ({reference.duration_s:.3f} s), "
        f"machine {machine.name}, seed {args.seed}, limiter active at {active} sample(s)"
    )
    return 0


def program_segments(path: str) -> list[dict] | None:
    """The segments of a program file (a CSV with a ``tool`` column, or an NPZ with ``tool``), else None."""
    p = Path(path)
    if p.suffix.lower() == ".csv":
        with open(p, encoding="utf-8", errors="replace") as fh:
            header = fh.readline().strip().split(",")
        if "tool" not in header:
            return None
    elif p.suffix.lower() == ".npz":
        with np.load(p, allow_pickle=False) as data:
            if "tool" not in data.files:
                return None
    else:
        return None
    return [s.to_json() for s in read_program(p).segments]


# --------------------------------------------------------------------------- precomp machine new | show


def _register_machine(sub: argparse._SubParsersAction) -> None:
    m = sub.add_parser(
        "machine",
        help="machine files: write a commented template (new), print what precomp knows of a machine (show)",
        description=(
            "A machine is a TOML file: a bundled one (precomp machine show NAME) or your own. Kind 'external' "
            "describes a real machine precomp cannot drive (axes, reference rate, workspace, velocity, acceleration "
            "and jerk limits, motor pitches); the simulated kinds add the physics they simulate."
        ),
    )
    msub = m.add_subparsers(dest="machine_command", metavar="STEP")
    n = msub.add_parser("new", help="write a commented machine file to fill in")
    n.add_argument("file", metavar="FILE.toml", help="the machine file to write (refused if it exists)")
    n.add_argument(
        "--from",
        dest="source",
        default=None,
        metavar="NAME|FILE.toml",
        help="start from this machine's file (e.g. a bundled simulated one) instead of the external template",
    )
    n.add_argument("--name", default=None, help="the new machine's name (default: the file's stem)")
    n.set_defaults(func=cmd_machine_new)
    s = msub.add_parser("show", help="what precomp knows and uses of a machine")
    s.add_argument("machine", nargs="?", default=None, metavar="NAME|FILE.toml", help=f"default {DEFAULT_PRESET}")
    s.add_argument("--json", action="store_true", help="print one JSON object")
    s.set_defaults(func=cmd_machine_show)
    m.set_defaults(func=lambda args: _no_step(m))


def _no_step(parser: argparse.ArgumentParser) -> int:
    parser.print_help(sys.stderr)
    return 2


def cmd_machine_new(args: argparse.Namespace) -> int:
    """Write the template (or a copy of ``--from``) under a new name; the written file must load."""
    out = Path(args.file)
    check.output_file(out, "FILE", (".toml",))
    if out.exists():
        raise PrecompError(f"{out}: exists; precomp machine new does not overwrite a machine file")
    name = args.name or out.stem
    if not re.fullmatch(r"[A-Za-z0-9_.-]+", name):
        raise PrecompError(f"--name: {name!r}: use letters, digits, '_', '-' and '.' only")
    source = TEMPLATE if args.source is None else preset_path(args.source)
    text = _renamed(source.read_text(encoding="utf-8"), name)
    check_preset(tomllib.loads(text), str(out))
    with atomic_write(out, "w") as fh:
        fh.write(text)
    kind = tomllib.loads(text)["machine"]["kind"]
    print(f"wrote {out}: machine {name} (kind {kind}); edit it, then `precomp machine show {out}`")
    return 0


def _renamed(text: str, name: str) -> str:
    """The machine file ``text`` with ``[machine] name`` set to ``name`` (the first ``name =`` line of the table)."""
    head = re.search(r"^\[machine\]\s*$", text, flags=re.M)
    line = re.compile(r'^name\s*=\s*"[^"]*"', flags=re.M)
    found = line.search(text, head.end()) if head else None
    if found is None:
        raise PrecompError("--from: the machine file has no [machine] name line to rename")
    return text[: found.start()] + f'name = "{name}"' + text[found.end() :]


def cmd_machine_show(args: argparse.Namespace) -> int:
    """Print the machine's identity, limits, rate, motors and, for simulated kinds, their effects."""
    spec = args.machine or DEFAULT_PRESET
    where = preset_path(spec)
    preset = load_preset(spec)
    info = machine_summary(preset, where)
    if args.json:
        print_json(info)
        return 0
    print(f"machine   {info['name']} (kind {info['kind']}, hash {info['hash']})")
    print(f"file      {info['file']}")
    if info["description"]:
        print(f"          {info['description']}")
    print(f"axes      {', '.join(info['axes'])}; references at {info['rate_hz']:g} Hz")
    for axis, lim in info["limits"].items():
        jerk = "" if lim["jerk_m_s3"] is None else f", jerk {lim['jerk_m_s3']:g} m/s³"
        print(
            f"  {axis}: workspace [{lim['workspace_mm'][0]:g}, {lim['workspace_mm'][1]:g}] mm, velocity "
            f"{lim['velocity_m_s']:g} m/s, acceleration {lim['acceleration_m_s2']:g} m/s²{jerk}"
        )
    for key, values in info["motor"].items():
        print(f"motor     {key}: " + ", ".join(f"{v * 1e3:g} mm" for v in values))
    periods = info["periodic_features_m"]
    for i, axis in enumerate(info["axes"]):
        position = ", ".join(f"{p * 1e3:g} mm" for p in periods["position_m"][i]) or "none"
        ripple = ", ".join(f"{p * 1e3:g} mm" for p in periods["force_m"][i]) or "none"
        if position == ripple == "none":
            print(f"  {axis}: the models' periodic features: estimated from the data (the file gives no motor periods)")
        else:
            print(f"  {axis}: the models' periodic features: position {position}, force ripple {ripple}")
    if info["simulated"]:
        on = [k for k, v in info["simulated"].items() if v]
        off = [k for k, v in info["simulated"].items() if not v]
        print(f"simulated {', '.join(on) or 'nothing'}" + (f" (off: {', '.join(off)})" if off else ""))
    if not info["can_run"]:
        print("runs      precomp cannot drive it: write references (-o FILE.pvt.csv), play them, import the logs")
    return 0


def machine_summary(preset: dict, where: Path) -> dict:
    """What ``machine show`` prints, as a JSON-able dict (limits per axis; workspace in mm, the rest SI)."""
    head, limits = preset["machine"], preset_limits(preset)
    jerk = preset_jerk(preset)
    per_axis = {
        a: {
            "workspace_mm": [float(v * 1e3) for v in limits.position_m[i]],
            "velocity_m_s": float(limits.velocity_m_s[i]),
            "acceleration_m_s2": float(limits.acceleration_m_s2[i]),
            "jerk_m_s3": None if jerk is None else float(jerk[i]),
        }
        for i, a in enumerate(limits.axes)
    }
    effects = {k: bool(v.get("enabled")) for k, v in preset.items() if isinstance(v, dict) and "enabled" in v}
    return {
        "name": head["name"],
        "kind": head["kind"],
        "hash": preset_hash(preset),
        "file": str(where),
        "description": head.get("description", ""),
        "axes": list(limits.axes),
        "rate_hz": preset_rate_hz(preset),
        "limits": per_axis,
        "motor": preset_motor(preset),
        "simulated": effects,
        # the periods train gives the ANN's periodic features (none: estimated from the data)
        "periodic_features_m": motor_periods(preset),
        "can_run": head["kind"] != "external",
    }
