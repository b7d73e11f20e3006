"""Runs judged against their part, and the baseline for a part: the API behind ``precomp evaluate``, ``baseline``.

All values SI (m, s). ``evaluate_run`` measures an output (measured) trajectory
against the part's contours with the exact contour deviation of
:mod:`precomp.metrics`; ``baseline_for_part`` builds the paper's constant-speed
reference for one contour of a part and checks it against a machine's limits.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from precomp.errors import LimitViolation, PrecompError
from precomp.geometry import load_part
from precomp.logs import read_run
from precomp.machine.presets import DEFAULT_PRESET, check_preset, load_preset, preset_limits
from precomp.metrics import Closest, ContourMetrics, build_index, closest, norms
from precomp.trajectory import DEFAULT_RATE_HZ, Trajectory, baseline, check_limits, load

if TYPE_CHECKING:
    from precomp.geometry import Contour, Part
    from precomp.logs import Run
    from precomp.trajectory import Limits


@dataclass(frozen=True)
class Evaluation:
    """An output measured against a part: eq. (11) norms and the per-sample deviation.

    ``deviation_m`` (M,) is each output sample's distance to the nearest of
    ``contours``; ``progress_m`` (M,) the arc length of the closest point along
    that contour and ``contour_index`` (M,) which of ``contours`` it is. The
    reference's deviation is there when the run carried a reference.
    """

    metrics: ContourMetrics
    output: Trajectory
    closest: Closest
    contours: list[Contour]
    part: Part | None = None
    reference: Trajectory | None = None
    reference_closest: Closest | None = None

    @property
    def deviation_m(self) -> np.ndarray:
        """Distance of each output sample to the target, m."""
        return self.closest.distance_m

    @property
    def progress_m(self) -> np.ndarray:
        """Arc length of each output sample's closest point on its contour, m."""
        return self.closest.progress_m

    def part_progress_m(self, which: Closest | None = None) -> np.ndarray:
        """Progress along the measured contours laid end to end (contour j starts after contours 0..j-1), m."""
        c = self.closest if which is None else which
        offsets = np.concatenate([[0.0], np.cumsum([ct.length for ct in self.contours])[:-1]])
        return c.progress_m + offsets[c.contour_index]


def select_contours(part: Part, contour: int | None) -> list[Contour]:
    """All contours of the part, or only contour ``contour`` (0-based, in the part's order)."""
    n = len(part.contours)
    if contour is None:
        return list(part.contours)
    if not 0 <= contour < n:
        raise PrecompError(
            f"contour {contour}: part {part.name!r} has {n} contour(s), numbered 0 to {n - 1}", option="contour"
        )
    return [part.contours[contour]]


def default_limits(preset: str | Path | None = None) -> Limits:
    """The limits of a machine preset (the default machine when ``preset`` is None)."""
    return preset_limits(load_preset(preset or DEFAULT_PRESET))


def load_part_checked(part: Part | str | Path, origin_m: tuple[float, float] | None, limits: Limits) -> Part:
    """A part object as given, or loaded from an SVG file (placed at ``origin_m``, m, checked against ``limits``)."""
    if not isinstance(part, (str, Path)):
        return part

    return load_part(Path(part), origin_m=origin_m, limits=limits)


def load_output(path: str | Path) -> tuple[Trajectory, Trajectory | None, dict[str, Any] | None]:
    """The output trajectory of a run file, its reference if it has one and the machine file it records if any.

    An MCAP run log (``.mcap``) gives the measured output, the commanded
    reference and the machine's description (``meta["preset"]``); a trajectory
    file (CSV ``t_s,x_m,y_m`` or NPZ) is taken to be the output itself.
    """
    path = Path(path)
    if not path.is_file():
        raise PrecompError(f"{path}: no such file")
    if path.suffix.lower() == ".mcap":
        run = read_run(path)
        preset = run.meta.get("preset")
        return (
            _traced(run.output, run.meta),
            _traced(run.reference, run.meta),
            preset if isinstance(preset, dict) else None,
        )

    return load(path), None, None


def _traced(traj: Trajectory, meta: dict) -> Trajectory:
    """The samples of a job's run log where the tool was on (its contour segments, joined in time order); a run
    without segments (one contour) as it is. The travel moves between contours are not part of the part."""
    segments = meta.get("segments")
    if not isinstance(segments, list):
        return traj
    keep = [
        np.arange(s["start"], s["stop"])
        for s in segments
        if isinstance(s, dict) and s.get("kind") == "contour" and 0 <= s.get("start", -1) < s.get("stop", -1) <= traj.n
    ]
    if not keep:
        raise PrecompError("evaluate: the run log's segments name no contour samples")
    rows = np.concatenate(keep)
    return Trajectory(traj.r[rows], rate_hz=traj.rate_hz, t0_s=traj.t0_s, axes=traj.axes, meta=traj.meta)


def evaluate_run(
    run_or_output: Run | Trajectory | str | Path,
    part: Part | str | Path,
    contour: int | None = None,
    origin_m: tuple[float, float] | None = None,
    limits: Limits | None = None,
) -> Evaluation:
    """Eq. (11) for a run (its output), an output trajectory, or a run/trajectory file, against a part.

    ``part`` is a loaded part or an SVG path (then placed at ``origin_m``, m,
    default the workspace's centre, and checked against ``limits``, default the
    machine the run log records, else the default machine's). By default every
    contour of the part counts (distance to the nearest one); ``contour``
    restricts to one. Time is the output's duration.
    """
    reference: Trajectory | None = None
    recorded: Any = None
    if isinstance(run_or_output, (str, Path)):
        output, reference, recorded = load_output(run_or_output)
    elif hasattr(run_or_output, "measured"):
        output, reference = run_or_output.output, run_or_output.reference
        recorded = run_or_output.meta.get("preset")
    else:
        output = run_or_output
    if output.r.shape[1] != 2:
        raise PrecompError(f"evaluate: the output must have 2 axes (x, y), it has {output.r.shape[1]}")
    if limits is None and isinstance(recorded, dict):
        check_preset(recorded, "the run log's machine file")
        limits = preset_limits(recorded)
    loaded = load_part_checked(part, origin_m, limits or default_limits())
    contours = select_contours(loaded, contour)
    index = build_index(contours)
    c_out = closest(output.r, index)
    c_ref = closest(reference.r, index) if reference is not None else None
    return Evaluation(
        metrics=norms(c_out.distance_m, output.duration_s),
        output=output,
        closest=c_out,
        contours=contours,
        part=loaded,
        reference=reference,
        reference_closest=c_ref,
    )


def baseline_for_part(
    part: Part | str | Path,
    time_s: float,
    rate_hz: float = DEFAULT_RATE_HZ,
    origin_m: tuple[float, float] | None = None,
    contour_index: int = 0,
    limits: Limits | None = None,
) -> Trajectory:
    """The paper's constant-speed baseline (time ``time_s``, s) for one contour of a part, checked against limits.

    ``limits`` default to the default machine's. A reference leaving the workspace
    raises :class:`~precomp.errors.LimitViolation`; velocity or acceleration above
    the limits is allowed (the machine's setpoint limiter acts) and recorded as
    one-line descriptions in ``meta["limit_warnings"]``, first violation first.
    """

    if not (rate_hz > 0 and np.isfinite(rate_hz)):
        raise PrecompError(f"baseline: the rate must be a positive number of Hz, got {rate_hz}", option="rate_hz")
    limits = limits or default_limits()
    loaded = load_part_checked(part, origin_m, limits)
    (target,) = select_contours(loaded, contour_index)
    traj = baseline(target, time_s, rate_hz)
    found = sorted(check_limits(traj, limits), key=lambda v: v.sample)
    position = [v for v in found if v.kind == "position"]
    if position:
        raise LimitViolation(f"baseline leaves the workspace: {position[0].describe()}")
    meta: dict[str, Any] = {
        "part": getattr(loaded, "name", ""),
        "contour_index": contour_index,
        "path_length_m": float(target.length),
        "limit_warnings": [v.describe() for v in found],
    }
    return traj.with_meta(**meta)
