"""Figures, one function per figure. matplotlib is imported inside each function (Agg backend, no display).

Every function writes its figure atomically (temporary name, then rename) to a
path whose suffix picks the format (``.png``, ``.pdf``, ``.svg``).
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from precomp._files import atomic_write
from precomp.metrics import deviation

if TYPE_CHECKING:
    from precomp.evaluate import Evaluation


def _pyplot() -> Any:
    """matplotlib.pyplot on the Agg backend."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig: Any, path: str | Path, dpi: int = 150) -> None:
    """Write a matplotlib figure atomically; the format follows the suffix (default PNG)."""
    path = Path(path)
    fmt = path.suffix.lower().lstrip(".") or "png"
    with atomic_write(path, "wb") as fh:
        fig.savefig(fh, format=fmt, dpi=dpi, bbox_inches="tight")


def _broken_at_jumps(x: np.ndarray, y: np.ndarray, jump: float) -> tuple[np.ndarray, np.ndarray]:
    """Insert NaN where x jumps by more than ``jump``, so a line plot does not draw across wrap-arounds."""
    cut = np.flatnonzero(np.abs(np.diff(x)) > jump) + 1
    return np.insert(x.astype(float), cut, np.nan), np.insert(y.astype(float), cut, np.nan)


def plot_evaluation(evaluation: Evaluation, path: str | Path, tol_um: float | None = None, title: str = "") -> None:
    """The part with the output (and reference) in the plane, and deviation (µm) versus progress (mm), as Fig. 10.

    Progress is the arc length of each sample's closest point along the measured
    contours laid end to end; ``tol_um`` draws the tolerance as a horizontal line.
    """
    plt = _pyplot()
    fig, (ax_xy, ax_dev) = plt.subplots(1, 2, figsize=(12, 5), gridspec_kw={"width_ratios": [1, 1.4]})
    try:
        for i, c in enumerate(evaluation.contours):
            pts = np.vstack([c.points, c.points[:1]]) * 1e3
            ax_xy.plot(pts[:, 0], pts[:, 1], color="0.6", lw=2.5, label="part" if i == 0 else None)
        total_mm = sum(c.length for c in evaluation.contours) * 1e3
        series = [("output", evaluation.output, evaluation.closest, "tab:blue", "-")]
        if evaluation.reference is not None and evaluation.reference_closest is not None:
            series.append(("reference", evaluation.reference, evaluation.reference_closest, "tab:orange", "--"))
        for label, traj, closest, color, style in series:
            ax_xy.plot(traj.r[:, 0] * 1e3, traj.r[:, 1] * 1e3, style, color=color, lw=0.8, label=label)
            x, y = _broken_at_jumps(
                evaluation.part_progress_m(closest) * 1e3, closest.distance_m * 1e6, jump=0.25 * total_mm
            )
            ax_dev.plot(x, y, style, color=color, lw=0.8, label=label)
        if tol_um is not None:
            ax_dev.axhline(tol_um, color="tab:red", lw=0.8, ls=":", label=f"tolerance {tol_um:g} µm")
        m = evaluation.metrics.to_um_dict()
        ax_xy.set(xlabel="x (mm)", ylabel="y (mm)", title=title or "part and trajectories")
        ax_xy.set_aspect("equal", adjustable="datalim")
        ax_xy.legend(loc="best", fontsize="small")
        ax_dev.set(
            xlabel="progress s (mm)",
            ylabel="deviation (µm)",
            xlim=(0, total_mm),
            title=f"output: L1 {m['l1_um']:.2f} µm, L2 {m['l2_um']:.2f} µm, L∞ {m['linf_um']:.2f} µm",
        )
        ax_dev.set_ylim(bottom=0)
        ax_dev.grid(True, lw=0.3)
        ax_dev.legend(loc="best", fontsize="small")
        save_figure(fig, path)
    finally:
        plt.close(fig)


def plot_tradeoff(curves: dict[str, dict[str, np.ndarray]], path: str | Path, title: str = "") -> None:
    """The precision/time trade-off as Fig. 11: L2 (µm) versus time (s), and time versus a_max (m/s²).

    ``curves``: per group (e.g. ``"letters"``), arrays as :func:`precomp.workflows.sweep.tradeoff_curves` makes them:
    ``a_max``, ``time_s``, ``l2_um`` of the optimized runs and ``base_time_s``, ``base_l2_um`` of the
    non-optimized (constant-speed baseline) runs. Top panel: both curves per group (log-log); bottom panel: the
    optimized trajectory's time over a_max.
    """
    plt = _pyplot()
    fig, (ax_l2, ax_t) = plt.subplots(2, 1, figsize=(7, 8), gridspec_kw={"height_ratios": [1.4, 1]})
    try:
        colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
        for i, (name, c) in enumerate(curves.items()):
            color = colors[i % len(colors)]
            if len(c["base_time_s"]):
                ax_l2.plot(
                    c["base_time_s"],
                    c["base_l2_um"],
                    "s--",
                    ms=4,
                    color=color,
                    mfc="none",
                    lw=1,
                    label=f"{name}: non-optimized",
                )
            if len(c["time_s"]):
                ax_l2.plot(c["time_s"], c["l2_um"], "o-", ms=4, color=color, lw=1.2, label=f"{name}: optimized")
                ax_t.plot(c["a_max"], c["time_s"], "o-", ms=4, color=color, lw=1.2, label=name)
        ax_l2.set(
            xscale="log",
            yscale="log",
            xlabel="time (s)",
            ylabel="L2 deviation (µm)",
            title=title or "precision/time trade-off",
        )
        ax_l2.grid(True, which="both", lw=0.3)
        ax_l2.legend(loc="best", fontsize="small")
        ax_t.set(yscale="log", xlabel="a_max (m/s²)", ylabel="time (s)")
        ax_t.grid(True, which="both", lw=0.3)
        ax_t.legend(loc="best", fontsize="small")
        fig.tight_layout()
        save_figure(fig, path)
    finally:
        plt.close(fig)


def plot_optimization(result: Any, part: Any, path: str | Path, tol_um: float | None = None) -> None:
    """The paper's Fig. 8 and Fig. 10 for an optimization result, one row per contour.

    Left (Fig. 8): the part, the optimized input, and, when the result was run, the measured output
    of the optimized and of the baseline reference, in mm. Right (Fig. 10): deviation from the
    contour (µm) versus progress (mm) of both measured outputs (when run), with the tolerance.
    """

    plt = _pyplot()
    rows = len(result.contours)
    fig, axes = plt.subplots(rows, 2, figsize=(12, 4.5 * rows), squeeze=False)
    by_name = {c.name: c for c in part.contours}
    for row, cr in zip(axes, result.contours, strict=True):
        contour = by_name[cr.contour]
        ax, dx = row
        ring = np.vstack([contour.points, contour.points[:1]]) * 1e3
        ax.plot(ring[:, 0], ring[:, 1], "k-", lw=1.0, label="part")
        ax.plot(cr.reference.r[:, 0] * 1e3, cr.reference.r[:, 1] * 1e3, "C2--", lw=0.8, label="optimized input")
        series = {"optimized output": cr.runs.get("optimized"), "baseline output": cr.runs.get("baseline")}
        for (label, run), colour in zip(series.items(), ("C0", "C3"), strict=True):
            if run is not None:
                ax.plot(run.measured[:, 0] * 1e3, run.measured[:, 1] * 1e3, colour, lw=0.8, label=label)
                d, s = deviation(run.measured, contour, return_progress=True)
                order = np.argsort(s)
                dx.plot(s[order] * 1e3, d[order] * 1e6, colour, lw=0.8, label=f"{label} (measured)")
        ax.set_aspect("equal")
        ax.set_xlabel("x (mm)")
        ax.set_ylabel("y (mm)")
        ax.set_title(f"{cr.contour}: T = {cr.time_s:.3f} s" + (" [best found]" if cr.best_found else ""))
        ax.legend(fontsize=8)
        if tol_um is not None:
            dx.axhline(tol_um, color="k", ls=":", lw=1.0, label=f"tolerance {tol_um:g} µm")
        dx.set_xlabel("progress s (mm)")
        dx.set_ylabel("deviation (µm)")
        dx.set_yscale("symlog", linthresh=10.0)
        dx.legend(fontsize=8)
    fig.tight_layout()
    save_figure(fig, path)
    plt.close(fig)


def plot_refinement(report: dict[str, Any], path: str | Path, title: str = "") -> None:
    """Contour error against trial for a refinement (``RefineResult.to_json()``'s shape, µm): L1, L2 and L∞ of
    each trial and of the final run (plotted at trial K + 1), the same-time baseline's and the floor's as lines.
    ``report`` may hold several methods as ``{"ann": {...}, "lti": {...}}``; each is drawn in its own colour."""
    plt = _pyplot()
    reports = report if "trials" not in report else {"": report}
    fig, axes = plt.subplots(1, 3, figsize=(13, 4), sharex=True)
    for (name, rep), colour in zip(reports.items(), ("C0", "C1", "C2", "C3"), strict=False):
        k = [t["trial"] for t in rep["trials"]] + [len(rep["trials"]) + 1]
        for ax, key in zip(axes, ("l1_um", "l2_um", "linf_um"), strict=True):
            vals = [t["measured"][key] for t in rep["trials"]] + [rep["final"]["measured"][key]]
            ax.plot(k, vals, "o-", color=colour, label=f"{name} trials" if name else "trials")
            if "floor" in rep and rep["floor"][key] >= 1e-3:  # µm; none (a machine that repeats exactly): no line
                ax.axhline(rep["floor"][key], color=colour, ls=":", lw=1.0, label=f"{name} floor".strip())
    first = next(iter(reports.values()))
    for ax, key, label in zip(axes, ("l1_um", "l2_um", "linf_um"), ("L1", "L2", "L∞"), strict=True):
        if "baseline" in first:
            ax.axhline(first["baseline"][key], color="C3", ls="--", lw=1.0, label="same-time baseline")
        ax.set_yscale("log")
        ax.set_xlabel(f"trial ({len(first['trials']) + 1}: the final reference on a fresh seed)")
        ax.set_ylabel(f"{label} (µm)")
        ax.legend(fontsize=8)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    save_figure(fig, path)
    plt.close(fig)


def plot_model_errors(
    report: dict[str, Any],
    series: dict[str, dict[str, dict[str, np.ndarray]]],
    curves: dict[str, list[list[list[float]]]],
    path: str | Path,
    title: str = "",
) -> None:
    """How good a machine's models are and where they err (``precomp validate-models`` / ``learn --plot``).

    Top: each axis's learning curves, validation and training RMS (µm) against epoch, one line per network, a dot at
    the epoch whose weights were kept (``curves``: per axis, each network's ``[epoch, train, validation]`` rows,
    ``metadata.json``'s ``curve``).
    Middle: the ANN's and the LTI model's error std (µm) on each test part's baseline per a_max (``report["parts"]``).
    Bottom: the baseline where the ANN errs most, its error (µm) against time per axis, with the setpoints' path
    speed (mm/s) and where the machine's setpoint limiter acted behind (``series``:
    :func:`precomp.ident.validate.geometry_baselines`' ``"series"``).
    """
    plt = _pyplot()
    axes_names = list(report["validation"]["ann"])
    fig = plt.figure(figsize=(13, 11))
    grid = fig.add_gridspec(3, len(axes_names), height_ratios=[1, 1, 1.2])
    try:
        for i, axis in enumerate(axes_names):
            ax = fig.add_subplot(grid[0, i])
            nets = curves.get(axis, [])
            for k, curve in enumerate(nets):
                if not curve:  # a network trained before curves were recorded
                    continue
                rows = np.asarray(curve, dtype=float)
                label = "network" if k == 0 else f"member {k}"
                ax.plot(rows[:, 0] + 1, rows[:, 2], "-", color=f"C{k}", label=f"{label}: validation")
                ax.plot(rows[:, 0] + 1, rows[:, 1], "--", color=f"C{k}", lw=0.8, label=f"{label}: training")
                best = int(np.argmin(rows[:, 2]))  # the weights kept (early stopping)
                ax.plot(rows[best, 0] + 1, rows[best, 2], "o", color=f"C{k}", ms=4)
            ax.set(xlabel="epoch", ylabel="RMS error (µm)", title=f"{axis}: learning curves")
            if not any(nets):
                ax.text(0.5, 0.5, "no learning curve recorded\n(models trained before it was)", ha="center",
                        va="center", transform=ax.transAxes)  # fmt: skip
                ax.set(xticks=[], yticks=[])
                continue
            ax.set_yscale("log")
            ax.legend(fontsize=7)
            ax.grid(True, lw=0.3)
        _error_bars(fig, grid, report, axes_names)
        _worst_baseline(fig.add_subplot(grid[2, :]), report, series, axes_names)
        if title:
            fig.suptitle(title)
        fig.tight_layout()
        save_figure(fig, path)
    finally:
        plt.close(fig)


#: what the figure says where it has no part baselines
NO_BASELINES = "no part baselines (a machine precomp cannot run, or no test part fits its workspace)"


def _error_bars(fig: Any, grid: Any, report: dict[str, Any], axes_names: list[str]) -> None:
    """The middle row of :func:`plot_model_errors`: error std per part and a_max, ANN beside LTI, per axis."""
    cells = [(part, key) for part, by_key in report.get("parts", {}).items() for key in by_key]
    for i, axis in enumerate(axes_names):
        ax = fig.add_subplot(grid[1, i])
        if not cells:
            ax.text(0.5, 0.5, NO_BASELINES, ha="center", va="center",
                    transform=ax.transAxes)  # fmt: skip
            ax.set_axis_off()
            continue
        x = np.arange(len(cells))
        for j, (model, colour) in enumerate((("ann", "C0"), ("lti", "C7"))):
            std = [report["parts"][p][k].get(model, {}).get(axis, {}).get("std_um", np.nan) for p, k in cells]
            ax.bar(x + (j - 0.5) * 0.4, std, 0.4, color=colour, label=model.upper())
        ax.set_xticks(x, [f"{p}\na_max {k}" for p, k in cells], fontsize=7, rotation=90)
        skipped = ", ".join(report.get("parts_skipped", {}))
        title = f"{axis}: on the test parts' baselines" + (f" (not on {skipped}: too large)" if skipped else "")
        ax.set(ylabel="error std (µm)", title=title)
        ax.set_yscale("log")
        ax.grid(True, axis="y", lw=0.3)
        ax.legend(fontsize=7)


def _worst_baseline(ax: Any, report: dict[str, Any], series: dict[str, Any], axes_names: list[str]) -> None:
    """The bottom row of :func:`plot_model_errors`: the baseline with the largest ANN error std, sample by sample."""
    if not series:
        ax.text(0.5, 0.5, NO_BASELINES, ha="center", va="center",
                transform=ax.transAxes)  # fmt: skip
        ax.set_axis_off()
        return
    part, key = max(
        ((p, k) for p, by_key in series.items() for k in by_key),
        key=lambda pk: float(np.std(series[pk[0]][pk[1]]["ann"], axis=0).max()),
    )
    cell = series[part][key]
    t = cell["t_s"] - cell["t_s"][0]
    back = ax.twinx()
    back.fill_between(t, cell["speed_m_s"] * 1e3, color="0.9", step="mid")
    limited = cell.get("limited")
    if limited is not None and np.any(limited):  # where the machine changed the setpoints the models were given
        back.fill_between(t, 0, 1, where=limited, transform=back.get_xaxis_transform(), color="C3", alpha=0.2,
                          step="mid", lw=0, label="machine's setpoint limiter acting")  # fmt: skip
        back.legend(fontsize=7, loc="upper left")
    back.set_ylim(bottom=0)
    back.set_ylabel("setpoint path speed (mm/s)", color="0.5")
    ax.set_zorder(back.get_zorder() + 1)
    ax.patch.set_visible(False)
    for i, axis in enumerate(axes_names):
        ax.plot(t, cell["ann"][:, i] * 1e6, color=f"C{i}", lw=1.0, label=f"ANN, {axis}")
    ax.set(xlabel="time (s)", ylabel="prediction − measurement (µm)",
           title=f"where the ANN errs most: {part}'s baseline at a_max {key} m/s²")  # fmt: skip
    ax.grid(True, lw=0.3)
    ax.legend(fontsize=7, loc="upper right")
