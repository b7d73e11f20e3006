"""Identification commands: ``precomp identify`` (closed-loop LTI model); more are added by ``register``."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from precomp.cli import _common as check
from precomp.cli._common import PLOT_SUFFIXES, print_json
from precomp.errors import PrecompError
from precomp.ident.bundle import ModelBundle
from precomp.ident.io import (
    default_models_dir,
    expand_data_paths,
    machine_info,
    machine_of_runs,
    model_metadata,
    read_metadata,
)
from precomp.ident.lti import SubspaceIdentifier
from precomp.ident.validate import save_report, validate_models
from precomp.logs import read_run
from precomp.machine import load_machine
from precomp.workflows.generations import GenerationSettings, train
from precomp.workflows.learn import learn


def register(sub: argparse._SubParsersAction) -> None:
    """Add this group's commands to the ``precomp`` parser."""
    _register_identify(sub)
    _register_train(sub)
    _register_learn(sub)


# --------------------------------------------------------------------------- identify


def _register_identify(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "identify",
        help="identify the closed-loop LTI model (reference -> position) from run logs",
        description=(
            "Identify a continuous-time state-space model of the closed loop, reference -> measured position, "
            "by subspace identification (PO-MOESP, streamed block-wise QR) from MCAP run logs (files or "
            "directories of them), and write it as JSON. Prints a fit report: singular values, poles, DC gain, "
            "free-run simulation error per axis. Defaults: precomp/ident/lti.toml."
        ),
    )
    p.add_argument("data", nargs="+", type=Path, metavar="DATA", help="MCAP run logs or directories of them")
    p.add_argument("-o", "--output", type=Path, required=True, help="model file to write (e.g. models/lti.json)")
    p.add_argument(
        "--order",
        type=int,
        default=None,
        help="state dimension, each axis's with --per-axis (default: chosen from the data by the held-out error of "
        "each of lti.toml [order]'s candidates)",
    )
    p.add_argument(
        "--per-axis",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="one model per axis (its reference to its position), joined without coupling between the axes "
        "(default: lti.toml [subspace] per_axis)",
    )
    p.add_argument("--horizon", type=int, default=None, help="past/future block rows in samples (default 20)")
    check.add_machine_option(p, "the one recorded in the runs")
    p.add_argument("--feedthrough", action="store_true", help="estimate a direct feedthrough D (default D = 0)")
    p.add_argument(
        "--refine",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="output-error refinement after the subspace estimate (default: on, see lti.toml)",
    )
    p.add_argument("--json", action="store_true", help="print the fit report as one JSON object instead")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_identify)


def cmd_identify(args: argparse.Namespace) -> int:
    """``precomp identify DATA... -o models/lti.json``."""
    from tqdm import tqdm

    check.at_least(args.order, 1, "--order")
    check.at_least(args.horizon, 1, "--horizon")
    paths = expand_data_paths(args.data, ".mcap")
    check.output_file(args.output, "-o", (".json",), inputs=paths)
    runs = [read_run(p) for p in tqdm(paths, desc="reading", unit="file", disable=args.no_progress, file=sys.stderr)]
    machine = machine_of_runs(runs)
    if args.machine is not None:
        given = machine_info(args.machine)
        if machine["preset_hash"] is not None and machine["preset_hash"] != given["preset_hash"]:
            raise PrecompError(
                f"the runs were made on machine {machine['machine']} (hash {machine['preset_hash']}), "
                f"not {given['machine']} (hash {given['preset_hash']})",
                option="machine",
            )
        machine = given
    options: dict[str, Any] = {"progress": not args.no_progress}
    for key in ("order", "horizon", "refine", "per_axis"):
        if getattr(args, key) is not None:
            options[key] = getattr(args, key)
    if args.feedthrough:
        options["feedthrough"] = True
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the report lists them
        ident = SubspaceIdentifier(**options)
        model = ident.fit(runs)
    model = model.with_meta(**model_metadata(machine, paths))
    model.save(args.output)
    report = {"output": str(args.output), **model.fit_report(), "meta": model.meta, "timing_s": ident.timing_}
    if args.json:
        print_json(report)
    else:
        print(format_report(report))
    return 0


def order_line(selection: dict[str, Any]) -> str:
    """One line on how the LTI model's order was chosen (``order_selection`` of a fit report), µm."""
    tried = "; ".join(f"{n}: " + " / ".join(f"{v:.2f}" for v in rms) for n, rms in selection["holdout_rms_um"].items())
    return (
        f"order {selection['chosen']} chosen: free-run error on {selection['holdout_runs']} held-out runs, um RMS per "
        f"axis, by order: {tried} (the smallest within {100 * selection['select_rtol']:g} % of the best)"
    )


def format_report(report: dict[str, Any]) -> str:
    """The fit report of ``LTIModel.fit_report()`` as readable text (µm, Hz)."""
    lines = [
        f"model: {report.get('output', '')}  order {report['order']}, {report.get('method', '')}, "
        f"horizon {report.get('horizon')}, {report.get('n_runs')} runs, {report.get('n_samples')} samples "
        f"at {report['rate_hz']:g} Hz",
    ]
    s = report.get("singular_values", [])
    if s:
        s0 = s[0] or 1.0
        shown = ", ".join(f"{v / s0:.3g}" for v in s[: 2 * report["order"] + 2])
        lines.append(f"singular values (relative): {shown}")
    lines.append("poles:")
    for p in report["poles"]:
        lines.append(
            f"  {p['re']:+10.3f} {p['im']:+10.3f}j rad/s   {p['freq_hz']:8.3f} Hz   damping {p['damping']:.3f}"
        )
    gain = "; ".join(" ".join(f"{v:.5f}" for v in row) for row in report["dc_gain"])
    lines.append(f"DC gain: [{gain}]  (max deviation from I {report['dc_gain_error']:.2e})")
    if report.get("order_selection"):
        lines.append(order_line(report["order_selection"]))
    for axis, part in report.get("per_axis", {}).items():
        lines.append(f"axis {axis} on its own: order {part['order']}")
        if part.get("order_selection"):
            lines.append("  " + order_line(part["order_selection"]))
    lines.append("free-run simulation error on the data:")
    for axis, f in report.get("fit", {}).items():
        lines.append(f"  {axis}: {f['rms_um']:.3f} um RMS, fit {f['fit_percent']:.4f} %")
    if report.get("refine", {}).get("enabled"):
        sub = ", ".join(f"{v:.3f}" for v in report.get("subspace_rms_um", []))
        lines.append(f"  (subspace model before the output-error refinement: {sub} um RMS)")
    if "timing_s" in report:
        lines.append("time: " + ", ".join(f"{k} {v:.1f}" for k, v in report["timing_s"].items()))
    for w in report.get("warnings", []):
        lines.append(f"warning: {w}")
    return "\n".join(lines)


# --------------------------------------------------------------------------- train (per-axis ANNs)


def _register_train(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "train",
        help="train the per-axis ANN models (reference history -> next position) from run logs",
        description=(
            "Train one MLP per axis (the paper's Fig. 4: 200 samples of reference at 400 Hz -> the next position) "
            "on MCAP run logs (files or directories of them), holding out 20 %% of the runs for validation, and "
            "write ann_<axis>.pt and metadata.json into the output folder. Defaults: precomp/ident/ann.toml."
        ),
    )
    p.add_argument("data", nargs="+", type=Path, metavar="DATA", help="MCAP run logs or directories of them")
    p.add_argument("-o", "--output", type=Path, required=True, metavar="DIR", help="model folder, e.g. models/")
    p.add_argument("--axes", default=None, help="comma-separated axes to train, e.g. x,y (default: all)")
    p.add_argument("--epochs", type=int, default=None, help="maximum epochs (default from ann.toml)")
    p.add_argument("--seed", type=int, default=None, help="seed of the split, initialisation and batches")
    p.add_argument("--batch-size", type=int, default=None, help="windows per step")
    p.add_argument("--lr", type=float, default=None, help="initial Adam learning rate")
    p.add_argument("--max-time-s", type=float, default=None, help="training budget per axis, s (0 = none)")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads while training (0 = torch's)")
    p.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto", help="default: CUDA if present")
    p.add_argument("--workers", type=int, default=1, help="train the axes in this many parallel processes (default 1)")
    p.add_argument(
        "--generations",
        type=int,
        default=1,
        help=(
            "training -> optimization -> further training cycles (the paper's 3.3.2): each generation's models "
            "optimize random contours that are run on the machine, then every network trains further on the data "
            "plus those runs (settings: generations.toml; > 1 needs precomp.optimize)"
        ),
    )
    p.add_argument(
        "--generation-settings",
        type=Path,
        default=None,
        metavar="FILE.toml",
        help="settings of the generations: a copy of precomp/workflows/generations.toml with values changed, every "
        "key present (default: the package's)",
    )
    check.add_machine_option(p, "the one recorded in the runs")
    p.add_argument(
        "--initial-models",
        type=Path,
        default=None,
        metavar="DIR",
        help="models already trained on DATA that stand for generation 1, members included (with --generations >= 2)",
    )
    p.add_argument(
        "--members",
        type=int,
        default=1,
        help="generation 1's models per axis, from seeds SEED, SEED+1, ...: the optimizer uses their mean (default 1)",
    )
    p.add_argument("--json", action="store_true", help="print the metadata as one JSON object")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.set_defaults(func=cmd_train)

    v = sub.add_parser(
        "validate-models",
        help="prediction errors of the LTI and ANN models (the paper's Table 2a), um",
        description=(
            "Prediction error mean and std per axis (um) of the linear and the ANN models on (a) the ANN's "
            "validation runs (with --data) and (b) the baselines of the five test geometries at the paper's "
            "times run on the simulated stage. Defaults: precomp/ident/validate.toml."
        ),
    )
    v.add_argument("--models", type=Path, default=None, help="model folder (default: the shipped models/)")
    v.add_argument("--data", type=Path, nargs="+", default=None, help="the runs the models were trained on")
    check.add_machine_option(v, "the one the models were made for")
    v.add_argument("--json", action="store_true", help="print one JSON object")
    v.add_argument(
        "--save",
        action="store_true",
        help="also write the report beside the models (DIR/validation.json; learn does so itself): optimize then "
        "prints the models' error on the part baselines next to its prediction",
    )
    v.add_argument(
        "--plot",
        metavar="FILE.png",
        help="draw the networks' learning curves, the errors per test part and where the ANN errs most",
    )
    v.add_argument(
        "--repeats",
        type=int,
        default=1,
        metavar="R",
        help="run each part baseline R times (R >= 2) and report the machine's run-to-run scatter, which no model "
        "can predict, beside each model's error against the mean of the R runs, which is the model's own "
        "(default 1: one run)",
    )
    v.add_argument("--no-progress", action="store_true", help="no progress bars")
    v.set_defaults(func=cmd_validate_models)


def cmd_train(args: argparse.Namespace) -> int:
    """``precomp train DATA... -o models/``."""
    _check_train(args)
    generation_settings = _generation_settings(args.generation_settings)  # before any data is read
    options: dict[str, Any] = {"device": args.device}
    for key in ("epochs", "seed", "batch_size", "lr", "max_time_s", "threads"):
        if getattr(args, key) is not None:
            options[key] = getattr(args, key)
    axes = [a.strip() for a in args.axes.split(",") if a.strip()] if args.axes else None
    meta = train(
        args.data,
        args.output,
        axes=axes,
        generations=args.generations,
        preset=args.machine,
        progress=not args.no_progress,
        workers=args.workers,
        initial_models=args.initial_models,
        members=args.members,
        config=generation_settings,
        **options,
    )
    if args.json:
        print_json(meta)
        return 0
    print(f"models: {args.output}  machine {meta['machine']} ({meta['preset_hash']}), {meta['n_files']} runs")
    for axis, a in meta["axes"].items():
        v = a["validation"]
        print(
            f"  {axis}: {a['file']}  validation error mean {v['mean_um']:+.2f} um, std {v['std_um']:.2f} um "
            f"({len(v['runs'])} runs, {v['n_samples']} samples), {a['epochs_run']} epochs in {a['train_time_s']:.0f} s"
        )
        per = a["periodic"]
        shown = ", ".join(f"{p * 1e3:g}" for p in per["position_m"]) or "none"
        ripple = ", ".join(f"{p * 1e3:g}" for p in per["force_m"]) or "none"
        print(f"     periodic features: position {shown} mm, force ripple {ripple} mm ({per['from']})")
        for m in a.get("members", []):
            std = m["validation"]["std_um"]
            print(f"     member {m['file']} (seed {m['seed']}): validation error std {std:.2f} um")
    return 0


def _generation_settings(path: Path | None) -> GenerationSettings | None:
    """The ``--generation-settings`` file's settings, validated (None: the package's)."""
    if path is None:
        return None
    return check.parsed("--generation-settings", GenerationSettings.load, path)


def _check_train(args: argparse.Namespace) -> None:
    """Every option of ``train``, before any data is read."""
    check.at_least(args.epochs, 1, "--epochs")
    check.at_least(args.batch_size, 1, "--batch-size")
    check.positive(args.lr, "--lr")
    check.non_negative(args.max_time_s, "--max-time-s", "s")
    check.at_least(args.threads, 0, "--threads", check.MAX_WORKERS)
    check.seed(args.seed)
    check.workers(args.workers)
    check.at_least(args.generations, 1, "--generations")
    check.at_least(args.members, 1, "--members")
    if args.axes is not None and not [a for a in args.axes.split(",") if a.strip()]:
        raise PrecompError(f"--axes: expected comma-separated axis names (e.g. x,y), got {args.axes!r}")
    if args.initial_models is not None and not args.initial_models.is_dir():
        raise PrecompError(f"--initial-models: {args.initial_models}: no such model folder")
    if args.generation_settings is not None and args.generations < 2:
        raise PrecompError("--generation-settings: the settings of training generations need --generations >= 2")
    check.output_dir(args.output, "-o")


def cmd_validate_models(args: argparse.Namespace) -> int:
    """``precomp validate-models [--json]``."""
    if args.models is not None and not args.models.is_dir():
        raise PrecompError(f"--models: {args.models}: no such model folder")
    check.output_file(args.plot, "--plot", PLOT_SUFFIXES)
    folder = args.models or default_models_dir()
    machine, _ = ModelBundle.load_with_machine(folder, args.machine, require_lti=False)
    report = validate_models(
        folder,
        machine=machine,
        data=args.data,
        progress=not args.no_progress,
        series=bool(args.plot),
        repeats=args.repeats,
    )
    series = report.pop("series", {})
    if args.save:
        save_report(folder, report)
    if args.json:
        print_json(report)
    else:
        print(f"models: {folder}  machine {report['machine']['machine']}")
        print_error_tables(report)
    if args.plot:  # last: the report is out whatever happens to the figure
        plot_models(series, report, folder, args.plot)
    return 0


def plot_models(series: dict[str, Any], report: dict[str, Any], folder: Path, path: str) -> None:
    """``--plot``: the models of ``folder`` as :func:`precomp.plots.plot_model_errors` draws them."""
    from precomp.ident.ann import learning_curves
    from precomp.plots import plot_model_errors  # matplotlib: only when asked

    curves = learning_curves(read_metadata(Path(folder) / "metadata.json"))
    plot_model_errors(report, series, curves, path, title=f"models {folder}: machine {report['machine']['machine']}")


def print_error_tables(report: dict[str, Any]) -> None:
    """The prediction-error tables of a ``validate-models`` report (validation split, part baselines per a_max)."""
    sections = [("validation split", report["validation"])]
    sections += [(f"geometry baselines, a_max {k}", t) for k, t in report.get("geometries_by_amax", {}).items()]
    for title, table in sections:
        print(f"{title}:")
        for model in ("lti", "ann"):
            if not table or table.get(model) is None:
                print(f"  {model}: (not available)")
                continue
            cells = "  ".join(
                f"{a}: mean {s['mean_um']:+8.2f} std {s['std_um']:8.2f} um" for a, s in table[model].items()
            )
            print(f"  {model}: {cells}")
    repeated = report.get("repeatability")
    for key, table in (repeated or {}).get("by_amax", {}).items():
        print(f"geometry baselines, a_max {key}, each run {repeated['runs']} times:")
        for label, name in (
            ("machine's run-to-run scatter", "scatter"),
            ("lti against the mean run", "lti"),
            ("ann against the mean run", "ann"),
        ):
            if name in table:
                cells = "  ".join(f"{a}: std {s['std_um']:8.2f} um" for a, s in table[name].items())
                print(f"  {label}: {cells}")
    for name, why in report.get("parts_skipped", {}).items():
        print(f"not measured on {name}: {why}")


# --------------------------------------------------------------------------- learn (all of the above at once)


def _register_learn(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "learn",
        help="a machine's models in one command: data, LTI model, both ANNs within a budget, the error report",
        description=(
            "Collect the identification data on a simulated machine (or use the data set in --data, e.g. imported "
            "from an external machine's logs with `precomp import --plan`), identify the LTI model, train one ANN "
            "per axis within --budget-min minutes of wall-clock time, and print the models' prediction errors on "
            "the validation split and on the test parts' baselines (as validate-models). Writes lti.json, "
            "ann_<axis>.pt, metadata.json and the report (validation.json) into -o."
        ),
    )
    p.add_argument("-o", "--output", type=Path, required=True, metavar="DIR", help="model folder to write")
    check.add_machine_option(p, "xy_linear_motor")
    p.add_argument("--minutes", type=float, default=60.0, help="minutes of motion to collect (default 60)")
    p.add_argument("--budget-min", type=float, default=20.0, help="wall-clock minutes for training (default 20)")
    p.add_argument(
        "--data", type=Path, default=None, metavar="DIR", help="data set to use or collect (default OUT/data)"
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the data set and the training (default 0)")
    p.add_argument(
        "--workers",
        type=int,
        default=None,
        help="worker processes for collecting and training (default: one per axis, up to the CPUs: the budget is "
        "wall-clock time)",
    )
    p.add_argument(
        "--members",
        type=int,
        default=2,
        metavar="K",
        help="networks per axis, from the seeds SEED, SEED + 1, ..., each within 1/K of the budget; the optimizer "
        "uses their mean (default 2; 1 = one network)",
    )
    p.add_argument(
        "--order",
        type=int,
        default=None,
        help="the LTI model's state dimension (default: chosen from the data, as identify chooses it; a smaller one "
        "keeps stage 1 faster)",
    )
    check.add_excite_option(p)
    p.add_argument(
        "--plot",
        metavar="FILE.png",
        help="draw the networks' learning curves, the errors per test part and where the ANN errs most",
    )
    p.add_argument("--json", action="store_true", help="print the report as one JSON object")
    p.add_argument("--no-progress", action="store_true", help="no progress lines or bars")
    p.set_defaults(func=cmd_learn)


def cmd_learn(args: argparse.Namespace) -> int:
    """``precomp learn --machine M -o models/ --minutes 60 --budget-min 20``."""
    check.output_dir(args.output, "-o")
    check.output_dir(args.data, "--data")
    check.minutes(args.minutes, out_dir=args.data or args.output)
    check.positive(args.budget_min, "--budget-min", "minutes")
    check.seed(args.seed)
    check.workers(args.workers)
    check.at_least(args.members, 1, "--members")
    check.at_least(args.order, 1, "--order")
    check.output_file(args.plot, "--plot", PLOT_SUFFIXES)
    machine = load_machine(args.machine or "xy_linear_motor")
    excite = check.excite_settings(args.excite)

    def say(message: str) -> None:
        if not args.no_progress:
            print(f"learn: {message}", file=sys.stderr)

    report = learn(
        args.output,
        machine,
        args.minutes,
        args.budget_min * 60.0,
        data_dir=args.data,
        seed=args.seed,
        workers=args.workers,
        progress=say,
        bars=not args.no_progress,
        excite=excite,
        members=args.members,
        order=args.order,
        series=bool(args.plot),
    )
    series = report.pop("series", {})
    if args.json:
        print_json(report)
    else:
        print_learn_report(report, machine.name)
    if args.plot:  # last: the report is out (and saved) whatever happens to the figure
        plot_models(series, report, args.output, args.plot)
    return 0


def print_learn_report(report: dict[str, Any], machine: str) -> None:
    """``learn``'s report as text: the data, the LTI model, the error tables, where the time went."""
    print(
        f"models: {report['models']}  machine {machine}, {report['runs']} runs, {report['minutes']:g} min, "
        f"{report['members']} network(s) per axis, {report['workers']} process(es)"
    )
    lti = ", ".join(f"{a} {v:.2f}" for a, v in report["lti"]["rms_um"].items())
    print(f"LTI model of order {report['lti']['order']}, free-run error on the data: {lti} um RMS")
    if report["lti"].get("order_selection"):
        print("  " + order_line(report["lti"]["order_selection"]))
    print_error_tables(report)
    print("time: " + ", ".join(f"{k} {v:.0f}" for k, v in report["timing_s"].items()))
