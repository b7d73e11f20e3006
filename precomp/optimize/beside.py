"""Stage 2's windows solved beside stage 1's, on a second thread, for long contours (``[stage2] beside_stage1``).

Stage 1 solves a long contour in receding windows and commits their points one window after the other; stage 2
solves its own windows in turn. A stage-2 window [s, e) reads stage 1's result only up to sample
:func:`~precomp.optimize.stage2.window_span` (its warm start and the two samples r must join after it), so it can
be solved as soon as the committed time law reaches that far, while stage 1 goes on with later points.
IPOPT (stage 1), the networks (torch) and OSQP (stage 2) run without Python's lock, so the two stages share the
machine's two cores (measured: a 0.6 m meander's stage 1 beside three stage-2 solves of letter r took 19.0 s
against 31.6 s one after the other).

Each window is solved from the same numbers the sequential stage 2 would give it (the start's first ``span``
samples, the windows before it, the models' outputs over the span), and stage 2 afterwards takes a window from
here only where the whole problem's start agrees with what it read (a stage-1 backtrack over a committed window
makes it solve that window again): the result does not depend on the threads' timing.
"""

from __future__ import annotations

import _thread
import threading
from collections.abc import Sequence
from typing import Any

import numpy as np

from precomp._workers import in_worker
from precomp.optimize.problem import ContourProblem
from precomp.optimize.settings import Stage2Settings
from precomp.optimize.stage2 import (
    Stage2Start,
    WindowResult,
    problem_of,
    solve_window,
    torch_threads,
    window_reach,
)


class _Stopped(Exception):
    """Raised inside the thread's solve when the stages are cancelled."""


class Stage2Beside:
    """Stage 2's windows solved on a thread as stage 1 commits points (:meth:`offer`); :meth:`finish` (stage 1
    is done: the window under way is completed) or :meth:`cancel` (stop at the next iteration) ends the thread
    and returns the windows solved, in order.

    ``models``: the two axis models; ``cfg``: stage 2's settings. Windows are solved ahead only where stage 2
    will be windowed: where the committed samples, or the kinematic guess's duration, exceed
    ``full_horizon_max_samples`` (a guess that errs only wastes the second core's time: stage 2 takes what matches).
    """

    def __init__(self, problem: ContourProblem, models: Sequence[Any], cfg: Stage2Settings) -> None:
        self.problem, self.models, self.cfg = problem, tuple(models), cfg
        self.done: list[WindowResult] = []
        self.error: BaseException | None = None
        self._latest: Any = None
        self._stop = False  # finish: no window after the one under way
        self._cancel = False  # cancel: not even that one
        self._wake = threading.Condition()
        self._thread: threading.Thread | None = None

    @staticmethod
    def wanted(cfg: Stage2Settings) -> bool:
        """Whether to solve beside stage 1: enabled, and not inside a pool's worker (its siblings have the cores)."""
        return cfg.beside_stage1 and not in_worker()

    def offer(self, committed: Any) -> None:
        """Stage 1's committed points so far (``s``, ``t``, ``r``, a :class:`~precomp.optimize.stage1.Committed`)."""
        with self._wake:
            self._latest = committed
            self._wake.notify()
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="precomp-stage2-beside", daemon=True)
            self._thread.start()

    def finish(self) -> list[WindowResult]:
        """Stage 1 is done: let the window under way end, then the windows solved (none after an error)."""
        return self._end(cancel=False)

    def cancel(self) -> None:
        """Stop now (an interrupt or an error in stage 1)."""
        self._end(cancel=True)

    def _end(self, cancel: bool) -> list[WindowResult]:
        with self._wake:
            self._stop = True
            self._cancel = self._cancel or cancel
            self._wake.notify()
        if self._thread is not None:
            self._thread.join()
        return [] if self.error is not None else list(self.done)

    # ----------------------------------------------------------------------- the thread

    def _run(self) -> None:
        try:
            with torch_threads(self.cfg.torch_threads):
                self._loop()
        except _Stopped:
            pass
        except KeyboardInterrupt as exc:  # OSQP caught a Ctrl-C meant for the command: pass it on
            self.error = exc
            _thread.interrupt_main()
        except Exception as exc:  # stage 2 proper solves those windows again and reports what goes wrong there
            self.error = exc

    def _next(self, seen: Any) -> Any:
        """The newest committed points once they differ from ``seen``; None when told to stop."""
        with self._wake:
            while not self._stop and self._latest is seen:
                self._wake.wait()
            return None if self._stop else self._latest

    def _loop(self) -> None:
        cfg, rate = self.cfg, self.problem.rate_hz
        step = cfg.window_samples - cfg.overlap_samples
        solved = np.empty((0, 2))  # r over [0, e) of the windows so far
        committed: Any = None
        while True:
            committed = self._next(committed)
            if committed is None:
                return
            # samples i with i / rate within the committed time; one fewer, for the floating-point edge
            have = int(np.floor(committed.t[-1] * rate)) if committed.t[-1] > 0 else 0
            if max(have, committed.guess_T_s * rate) <= cfg.full_horizon_max_samples:
                continue  # stage 2 will most likely be one problem: no windows to solve ahead
            while not self._stop:
                s = len(self.done) * step
                e = s + cfg.window_samples
                span = e + window_reach(cfg)  # window_span() of any start that goes on beyond it
                if span > have:
                    break
                start = Stage2Start.from_committed(self.problem, committed, span)
                pb = problem_of(self.problem, self.models, start, cfg)
                r = start.r0.copy()
                r[: len(solved)] = solved
                r_win, status, iterations = solve_window(pb, r, s, e, self._check)
                r[s:e] = r_win
                solved = r[:e].copy()
                self.done.append(WindowResult(s, e, span, r_win, status, iterations, start))

    def _check(self) -> None:
        """Called at every iteration of the window's solve: stop there when cancelled."""
        if self._cancel:
            raise _Stopped
