"""Machine files: TOML descriptions of a machine, bundled in ``precomp/machine/presets/`` or anywhere on disk.

A machine file has ``[machine]`` (``name``, ``kind``, ``axes``, optional ``rate_hz``: the rate at which the
machine takes reference samples, default 400 Hz), ``[limits]`` (``workspace_m`` per axis [min, max],
``velocity_m_s``, ``acceleration_m_s2``, optional ``jerk_m_s3``; scalars apply to every axis), an optional
``[motor]`` table (``magnet_pitch_m``, ``pole_pair_period_m``: what is known of the motors, per axis) and, for the
simulated kinds, one table per simulated effect. :func:`load_preset` checks the common part once, where the file
enters; the simulated kinds check their own tables when they are built.
"""

from __future__ import annotations

import hashlib
import json
import math
import tomllib
from pathlib import Path
from typing import Any

import numpy as np

from precomp.errors import PrecompError
from precomp.trajectory import DEFAULT_RATE_HZ, Limits

PRESET_DIR = Path(__file__).with_name("presets")
DEFAULT_PRESET = "xy_linear_motor"
#: the commented machine file ``precomp machine new`` writes: an external machine to fill in
TEMPLATE = Path(__file__).with_name("templates") / "external.toml"
#: the kinds of machine precomp knows: two it simulates, and a real machine it cannot drive
KINDS = ("simulated_stage", "feed_drive", "external")
#: the largest machine file read (a machine description is a few kB)
MAX_MACHINE_FILE_BYTES = 1 << 20


def bundled_presets() -> list[str]:
    """The names of the bundled machine files."""
    return sorted(q.stem for q in PRESET_DIR.glob("*.toml"))


def preset_path(name_or_path: str | Path) -> Path:
    """Resolve a machine name (bundled) or a path to a TOML file."""
    p = Path(name_or_path)
    if p.suffix == ".toml" and p.is_file():
        return p
    bundled = PRESET_DIR / f"{name_or_path}.toml"
    if "/" not in str(name_or_path) and bundled.is_file():
        return bundled
    if p.suffix == ".toml":
        raise PrecompError(f"{p}: no such machine file")
    raise PrecompError(
        f"unknown machine {str(name_or_path)!r} (bundled: {', '.join(bundled_presets())}; or a .toml file)"
    )


def load_preset(name_or_path: str | Path = DEFAULT_PRESET) -> dict[str, Any]:
    """The machine file as a dict (TOML parsed), its common tables checked."""
    path = preset_path(name_or_path)
    try:
        if path.stat().st_size > MAX_MACHINE_FILE_BYTES:
            raise PrecompError(f"{path}: {path.stat().st_size} bytes, too large for a machine file")
        preset = tomllib.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError) as exc:
        raise PrecompError(f"{path}: cannot read the machine file ({exc})") from None
    except tomllib.TOMLDecodeError as exc:
        raise PrecompError(f"{path}: invalid TOML ({exc})") from None
    check_preset(preset, str(path))
    return preset


def check_preset(preset: dict[str, Any], where: str = "machine file") -> None:
    """Refuse a machine description whose ``[machine]``, ``[limits]`` or ``[motor]`` table is malformed."""
    head = preset.get("machine")
    if not isinstance(head, dict):
        raise PrecompError(f"{where}: no [machine] table")
    for key in ("name", "kind"):
        if not isinstance(head.get(key), str) or not head[key]:
            raise PrecompError(f"{where}: [machine] {key} must be a non-empty string")
    if head["kind"] not in KINDS:
        raise PrecompError(f"{where}: [machine] kind {head['kind']!r} is not known (known: {', '.join(KINDS)})")
    axes = head.get("axes")
    if not (isinstance(axes, list) and axes and all(isinstance(a, str) and a for a in axes)) or len(set(axes)) != len(
        axes
    ):
        raise PrecompError(f'{where}: [machine] axes must be a list of distinct axis names, e.g. ["x", "y"]')
    if "rate_hz" in head:
        _positive(head["rate_hz"], f"{where}: [machine] rate_hz", 1)
    limits = preset.get("limits")
    if not isinstance(limits, dict):
        raise PrecompError(f"{where}: no [limits] table")
    n = len(axes)
    workspace = _per_axis(limits.get("workspace_m"), f"{where}: [limits] workspace_m", n, pair=True)
    if not np.all(workspace[:, 0] < workspace[:, 1]):
        raise PrecompError(f"{where}: [limits] workspace_m: each axis needs min < max")
    for key in ("velocity_m_s", "acceleration_m_s2"):
        _positive(limits.get(key), f"{where}: [limits] {key}", n)
    if "jerk_m_s3" in limits:
        _positive(limits["jerk_m_s3"], f"{where}: [limits] jerk_m_s3", n)
    motor = preset.get("motor", {})
    if not isinstance(motor, dict):
        raise PrecompError(f"{where}: [motor] must be a table")
    for key, value in motor.items():
        if key not in ("magnet_pitch_m", "pole_pair_period_m", "description"):
            raise PrecompError(f"{where}: [motor] {key}: unknown key (known: magnet_pitch_m, pole_pair_period_m)")
        if key != "description":
            _positive(value, f"{where}: [motor] {key}", n)


def _per_axis(value: Any, what: str, n: int, pair: bool = False) -> np.ndarray:
    """``value`` broadcast to (n,) or, with ``pair``, (n, 2) finite floats; anything else is refused."""
    shape = (n, 2) if pair else (n,)
    try:
        arr = np.asarray(value, dtype=float)
        out = np.broadcast_to(arr, shape).astype(float)
    except (TypeError, ValueError):
        form = "[min, max] per axis" if pair else "a number or one per axis"
        raise PrecompError(f"{what}: expected {form}, got {value!r}") from None
    if arr.ndim > len(shape) or not np.all(np.isfinite(out)):
        raise PrecompError(f"{what}: expected finite numbers, got {value!r}")
    return out


def _positive(value: Any, what: str, n: int) -> np.ndarray:
    """``value`` as (n,) finite floats > 0."""
    if isinstance(value, bool):
        raise PrecompError(f"{what}: expected a positive number, got {value!r}")
    out = _per_axis(value, what, n)
    if not np.all(out > 0):
        raise PrecompError(f"{what}: must be positive, got {value!r}")
    return out


def preset_hash(preset: dict[str, Any]) -> str:
    """A short stable hash of a machine description's content (sha256 of its canonical JSON, 16 hex digits)."""
    canon = json.dumps(preset, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(canon.encode()).hexdigest()[:16]


def preset_limits(preset: dict[str, Any]) -> Limits:
    """The machine's limits from a machine description's ``[limits]`` table."""
    lim = preset["limits"]
    axes = tuple(preset["machine"]["axes"])
    return Limits.from_values(lim["workspace_m"], lim["velocity_m_s"], lim["acceleration_m_s2"], axes)


def preset_rate_hz(preset: dict[str, Any]) -> float:
    """The rate (Hz) at which the machine takes reference samples: ``[machine] rate_hz``, default 400 Hz."""
    rate = float(preset["machine"].get("rate_hz", DEFAULT_RATE_HZ))
    if not (math.isfinite(rate) and rate > 0):
        raise PrecompError(f"{preset['machine'].get('name')}: [machine] rate_hz must be positive, got {rate}")
    return rate


def preset_jerk(preset: dict[str, Any]) -> np.ndarray | None:
    """The jerk limit per axis (m/s³) of ``[limits] jerk_m_s3``, or None where the file gives none."""
    jerk = preset["limits"].get("jerk_m_s3")
    if jerk is None:
        return None
    return np.broadcast_to(np.asarray(jerk, dtype=float), (len(preset["machine"]["axes"]),)).astype(float)


def preset_motor(preset: dict[str, Any]) -> dict[str, list[float]]:
    """What the machine file says of the motors (``[motor]``: ``magnet_pitch_m``, ``pole_pair_period_m``, per axis,
    m); empty where it says nothing."""
    n = len(preset["machine"]["axes"])
    table = preset.get("motor", {})
    return {
        k: np.broadcast_to(np.asarray(v, dtype=float), (n,)).tolist() for k, v in table.items() if k != "description"
    }


def motor_periods(preset: dict[str, Any]) -> dict[str, list[list[float]]]:
    """The position periods (m) of each axis's motor forces that precomp's models have features for:
    ``{"position_m": [[...], ...], "force_m": [[...], ...]}``, one list per axis.

    ``position_m``: forces that depend on the position alone (cogging): ``[motor] magnet_pitch_m`` and its second
    harmonic (a detent force is not a pure sine), or, for a simulated stage, its ``[cogging]`` period and the
    harmonics that table gives. ``force_m``: a ripple in proportion to the motor force, at ``[motor]
    pole_pair_period_m`` or a simulated stage's ``[ripple]`` period. Empty lists where the file says nothing.
    """
    n = len(preset["machine"]["axes"])
    motor = preset.get("motor", {})

    def per_axis(value: Any) -> list[float]:
        return [float(v) for v in np.broadcast_to(np.asarray(value, dtype=float), (n,))]

    position: list[list[float]] = [[] for _ in range(n)]
    force: list[list[float]] = [[] for _ in range(n)]
    if "magnet_pitch_m" in motor:
        position = [[p, p / 2] for p in per_axis(motor["magnet_pitch_m"])]
    elif preset["machine"]["kind"] == "simulated_stage" and preset.get("cogging", {}).get("enabled", False):
        table = preset["cogging"]
        orders = [k + 1 for k, amp in enumerate(table.get("harmonics", [1.0])) if amp]
        position = [[p / k for k in orders] for p in per_axis(table["period_m"])]
    if "pole_pair_period_m" in motor:
        force = [[p] for p in per_axis(motor["pole_pair_period_m"])]
    elif preset["machine"]["kind"] == "simulated_stage" and preset.get("ripple", {}).get("enabled", False):
        force = [[p] for p in per_axis(preset["ripple"]["period_m"])]
    return {"position_m": position, "force_m": force}
