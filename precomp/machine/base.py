"""The machine interface: what runs a reference and returns a measured run."""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import TYPE_CHECKING, Any

import numpy as np

from precomp import __version__
from precomp.errors import LimitViolation
from precomp.machine.presets import (
    check_preset,
    load_preset,
    preset_hash,
    preset_jerk,
    preset_limits,
    preset_motor,
    preset_rate_hz,
)
from precomp.trajectory import DEFAULT_RATE_HZ, Limits, Trajectory, Violation, check_limits

if TYPE_CHECKING:
    from precomp.logs import Run


class Machine(ABC):
    """A machine described by a machine file (a TOML table tree; see :mod:`precomp.machine.presets`).

    ``run(reference, seed)`` executes a reference trajectory and returns a
    :class:`~precomp.logs.Run` with the measured position on the reference's grid.
    A reference that leaves the workspace is refused before anything runs;
    velocity and acceleration above the limits are shaped by the machine's own
    setpoint limiter and recorded in the run.
    """

    #: lowest reference sample rate the machine accepts, Hz
    min_reference_rate_hz: float = DEFAULT_RATE_HZ
    #: whether precomp can run references on it (False for a real machine it only describes)
    can_run: bool = True

    def __init__(self, preset: str | dict[str, Any]) -> None:
        if isinstance(preset, str):
            self.preset: dict[str, Any] = load_preset(preset)
        else:
            check_preset(preset)
            self.preset = preset
        self.limits: Limits = preset_limits(self.preset)

    @property
    def kind(self) -> str:
        """The machine file's ``[machine] kind``."""
        return str(self.preset["machine"]["kind"])

    @property
    def rate_hz(self) -> float:
        """The rate (Hz) at which the machine takes reference samples (``[machine] rate_hz``, default 400)."""
        return preset_rate_hz(self.preset)

    @property
    def jerk_m_s3(self) -> np.ndarray | None:
        """Jerk limit per axis (m/s³) where the machine file gives one, else None."""
        return preset_jerk(self.preset)

    @property
    def motor(self) -> dict[str, list[float]]:
        """What the machine file says of the motors (``[motor]``: ``magnet_pitch_m``, ``pole_pair_period_m``, per
        axis, m); empty where it says nothing."""
        return preset_motor(self.preset)

    @property
    def name(self) -> str:
        """The preset's name."""
        return str(self.preset["machine"]["name"])

    @property
    def preset_hash(self) -> str:
        """A stable hash of the preset, stored with every run and model made for this machine."""
        return preset_hash(self.preset)

    @property
    def axes(self) -> tuple[str, ...]:
        """Axis names, e.g. ("x", "y")."""
        return tuple(self.preset["machine"]["axes"])

    def check(self, reference: Trajectory) -> list[Violation]:
        """Refuse a reference outside the workspace; return its velocity/acceleration violations.

        The returned violations are those the machine's setpoint limiter will act on.
        """
        if reference.rate_hz < self.min_reference_rate_hz * (1 - 1e-9):
            raise LimitViolation(
                f"reference sampled at {reference.rate_hz:g} Hz; {self.name} needs at least "
                f"{self.min_reference_rate_hz:g} Hz"
            )
        found = check_limits(reference, self.limits)
        for v in found:
            if v.kind == "position":
                raise LimitViolation(f"reference refused: {v.describe()}")
        return found

    def run_meta(self, seed: int, limiter: Any, violations: list[Violation], **extra: Any) -> dict[str, Any]:
        """The provenance every run records: machine, preset hash, seed, precomp version, limiter activity."""
        return {
            "machine": self.name,
            "preset_hash": self.preset_hash,
            "seed": int(seed),
            "precomp_version": __version__,
            "limiter_active": bool(limiter.any()),
            "limiter_samples": int(limiter.sum()),
            "violations": [v.describe() for v in violations],
            **extra,
        }

    @abstractmethod
    def run(self, reference: Trajectory, seed: int = 0) -> Run:
        """Execute ``reference`` and return the measured run (deterministic for a seed)."""
