"""The models' error on the part baselines split: the machine's noise against the model's own error, the error
against the machine's friction scale, and where the machine's setpoint limiter acted against the rest.

Usage: python scripts/error_split.py MODELS [MODELS ...] [--repeats 10] [--label TEXT ...] [--results DIR] [--json]

Issue 18 measures a machine's networks by their error std on the test parts' a_max 1 baselines (as
``precomp validate-models`` reports it) against what ``precomp learn`` reaches on the default machine. That one
figure mixes several things, which this separates for each model folder (its own machine, the one it was made for):

- the machine's run-to-run scatter, which no model can predict, and the ANN's error against the mean of
  ``--repeats`` runs, which is the model's own (``validate-models --repeats``);
- the error over the machine's friction scale, (F_static + F_drag) / (m (2π f_c)²) per axis (simulated machines:
  the guides' breakaway force and the cable's drag over the loop's stiffness at its crossover), which says whether
  a machine's networks err more because they learned it worse or because friction pushes its loop further;
- the samples in the spans where the machine's setpoint limiter changed the baseline's setpoints, and the
  ``LIMITER_AFTER_S`` after each (the transient it leaves), against the rest: a baseline's velocity steps make the
  limiter act on every machine, and longest on those of low acceleration limits, while an optimized reference
  keeps within the limits and never makes it act.

``--results DIR`` writes ``DIR/error_split.json`` (docs/results/ format, rendered by ``scripts/render_results.py``).
Units: µm.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path
from typing import Any

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _provenance import results, write_results  # noqa: E402

#: the transient after a limiter span that counts as the limiter's, s (the slowest bundled loop, 30 Hz, settles in
#: about three periods)
LIMITER_AFTER_S = 0.1


def _spans(limited: np.ndarray, rate_hz: float) -> np.ndarray:
    """``limited`` (N bools) widened by ``LIMITER_AFTER_S`` after each limited sample."""
    after = int(round(LIMITER_AFTER_S * rate_hz))
    kernel = np.ones(after + 1)
    return np.convolve(limited.astype(float), kernel)[: limited.size] > 0


def friction_scale_um(preset: dict[str, Any]) -> list[float] | None:
    """Per axis, how far the guides' breakaway force and the cable's drag push the closed loop, µm: (F_static +
    F_drag) / (m (2π f_c)²), the force over the loop's stiffness at its crossover; None for a machine without those
    tables (an external one)."""
    try:
        fc, mass = preset["controller"]["crossover_hz"], preset["plant"]["mass_kg"]
        fr, cable = preset["friction"], preset["cable"]
    except (KeyError, TypeError):
        return None
    static = [c * fr["static_ratio"] if fr.get("enabled") else 0.0 for c in fr["coulomb_n"]]
    drag = list(cable["drag_n"]) if cable.get("enabled") else [0.0, 0.0]
    return [(static[a] + drag[a]) / (mass[a] * (2 * np.pi * fc[a]) ** 2) * 1e6 for a in range(2)]


def _um(values: dict[str, Any]) -> str:
    return " / ".join(f"{values[a]['std_um']:.2f}" for a in ("x", "y"))


def split(models_dir: str, repeats: int) -> list[dict[str, Any]]:
    """One record per a_max of the validation settings for the models in ``models_dir``."""
    from precomp.ident.bundle import ModelBundle
    from precomp.ident.validate import validate_models

    machine, _ = ModelBundle.load_with_machine(models_dir, None, require_lti=False)
    scale = friction_scale_um(getattr(machine, "preset", None))
    report = validate_models(models_dir, machine=machine, progress=False, series=True, repeats=repeats)
    series = report.pop("series")
    records = []
    for key, table in report["geometries_by_amax"].items():
        inside: list[np.ndarray] = []
        outside: list[np.ndarray] = []
        for cells in series.values():
            cell = cells.get(key)
            if cell is None:
                continue
            rate = 1.0 / float(np.median(np.diff(cell["t_s"])))
            near = _spans(cell["limited"], rate)
            inside.append(cell["ann"][near])
            outside.append(cell["ann"][~near])
        ins, outs = np.concatenate(inside), np.concatenate(outside)
        share = ins.shape[0] / (ins.shape[0] + outs.shape[0])
        rep = report["repeatability"]["by_amax"][key]
        records.append({
            "machine": report["machine"]["machine"],
            "a_max_m_s2": float(key),
            "ann_std_one_run_um": _um(table["ann"]),
            "machine_scatter_um": _um(rep["scatter"]),
            "ann_std_against_mean_run_um": _um(rep["ann"]),
            "ann_validation_std_um": _um(report["validation"]["ann"]),
            "limiter_share_pct": round(100.0 * share, 1),
            "ann_std_limiter_um": " / ".join(f"{ins[:, i].std() * 1e6:.2f}" for i in range(2)),
            "ann_std_elsewhere_um": " / ".join(f"{outs[:, i].std() * 1e6:.2f}" for i in range(2)),
            "friction_scale_um": " / ".join(f"{v:.1f}" for v in scale) if scale else "-",
            "ann_one_run_over_scale": " / ".join(
                f"{table['ann'][a]['std_um'] / v:.2f}" for a, v in zip(table["ann"], scale, strict=True)
            ) if scale else "-",
            "parts": ", ".join(name for name, cells in series.items() if key in cells),
        })  # fmt: skip
    return records


DESCRIPTION = (
    "Each model folder's ANN (an ensemble's mean where it has two networks) on the test parts' baselines at the "
    "paper's times, run on the machine it was made for (python scripts/error_split.py; x / y, um). One run: the "
    "figure issue 18 compares (validate-models). Against the mean run: its error against the mean of R runs of "
    "each baseline, the model's own; machine scatter: each run minus the mean run (scaled to one run's), which no "
    "model predicts. Limiter: the share of the baselines' samples in the spans where the machine's setpoint limiter "
    f"acted and the {LIMITER_AFTER_S:g} s after each, and the ANN's one-run error std there and elsewhere; an "
    "optimized reference keeps within the machine's limits and never makes the limiter act. Friction scale: how far "
    "the guides' breakaway force and the cable's drag push the closed loop, (F_static + F_drag) / (m (2 pi f_c)^2) "
    "per axis from the machine file, and the one-run error over it."
)


def main(argv: list[str] | None = None) -> int:
    """Parse, measure, print, write."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("models", nargs="+", help="model folders (each measured on the machine it was made for)")
    p.add_argument("--repeats", type=int, default=10, help="runs of each baseline (default 10)")
    p.add_argument("--label", action="append", default=[], help="what each folder is, in order (default its path)")
    p.add_argument("--results", type=Path, help="write DIR/error_split.json")
    p.add_argument("--json", action="store_true", help="print the records as JSON")
    args = p.parse_args(argv)
    if args.repeats < 2:
        p.error("--repeats: need at least 2 runs to tell the scatter from the model's error")
    if args.label and len(args.label) != len(args.models):
        p.error("--label: one per model folder, or none")
    records = []
    for i, folder in enumerate(args.models):
        label = args.label[i] if args.label else folder
        for rec in split(folder, args.repeats):
            records.append({"models": label, **rec, "repeats": args.repeats})
            if not args.json:
                print("  ".join(f"{k} {v}" for k, v in records[-1].items()), flush=True)
    if args.json:
        print(json.dumps(records))
    if args.results:
        command = "python scripts/error_split.py " + " ".join(args.models) + f" --repeats {args.repeats}"
        out = results("The models' error on the part baselines: the machine's, the model's, the limiter's",
                      DESCRIPTION, command, records)  # fmt: skip
        print(f"wrote {write_results(args.results, 'error_split.json', out)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
