"""A real machine precomp describes but cannot drive: references go out as files, logs come back by import."""

from __future__ import annotations

from typing import TYPE_CHECKING

from precomp.errors import LimitViolation, PrecompError
from precomp.machine.base import Machine
from precomp.trajectory import Trajectory, Violation

if TYPE_CHECKING:
    from precomp.logs import Run


class ExternalMachine(Machine):
    """A machine of kind ``external``: its axes, reference rate, workspace and limits, and what is known of its
    motors; nothing to simulate. :meth:`check` holds a reference to the machine's limits and rate; :meth:`run`
    is refused (export the reference, play it on the machine, import the log)."""

    can_run = False

    def check(self, reference: Trajectory) -> list[Violation]:
        """Refuse a reference at another rate than the machine's, or outside the workspace; return the rest."""
        if abs(reference.rate_hz - self.rate_hz) > 1e-9 * self.rate_hz:
            raise LimitViolation(
                f"reference sampled at {reference.rate_hz:g} Hz; {self.name} takes references at {self.rate_hz:g} Hz"
            )
        return super().check(reference)

    def run(self, reference: Trajectory, seed: int = 0) -> Run:
        """Refused: precomp cannot drive an external machine."""
        raise PrecompError(
            f"{self.name} is an external machine: precomp cannot run it; write the reference (-o FILE.pvt.csv or "
            f".csv), play it on the machine and bring its log back with `precomp import`",
            option="run",
        )
