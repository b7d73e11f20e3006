"""The optimizer's settings: one frozen dataclass per table of ``optimize.toml``, read one way (:mod:`precomp._config`).

The defaults live only in ``optimize.toml``, which documents every key; these classes name the fields and check
the values that cannot work. ``OptimizerSettings.load()`` reads the package's file (or another one) once;
``settings.with_stage1(...)`` / ``with_stage2(...)`` give validated copies for experiments.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from precomp import _config
from precomp.errors import PrecompError

CONFIG_PATH = Path(__file__).with_name("optimize.toml")
GUESS_STATES = ("inverse", "simulate", "static")
STAGE2_SOLVERS = ("ipopt", "sqp")


@dataclass(frozen=True)
class ProblemSettings:
    """``[problem]``: the defaults of a contour problem."""

    tol_um: float

    def validate(self) -> None:
        if not self.tol_um > 0:
            raise PrecompError(f"optimize.toml [problem]: tol_um must be positive, got {self.tol_um}")


@dataclass(frozen=True)
class Stage1Settings:
    """``[stage1]``: the minimum-time contouring NLP (keys documented in ``optimize.toml``)."""

    spacing_per_tolerance: float
    plan_band_fraction: float
    corner_snap_deg: float
    min_points: int
    full_horizon_max_points: int
    rk4_substeps: int
    rk4_max_lambda_h: float
    dtau_growth: float
    dtau_growth_at_rest: float
    rest_intervals: int
    squaring_from: int
    smooth_weight_s: float
    acceleration_operator: str
    end_at_rest: bool
    end_condition: str
    settle_samples: int
    settle_span: float
    guess_state: str
    guess_smooth: float
    retry_slower_than: float
    retry_guess_states: tuple[str, ...]
    guess_limit_margin: float
    max_iter: int
    tol: float
    acceptable_tol: float
    linear_solver: str
    print_level: int
    mu_strategy: str
    mu_init: float
    retry_mu_strategy: str
    deviation_rtol: float
    output_limit_margin: float
    ipopt: dict[str, Any]
    horizon_points: int
    overlap_points: int
    max_backtracks: int

    def validate(self) -> None:
        """Refuse values that cannot work, in one line."""
        for state in (self.guess_state, *self.retry_guess_states):
            if state not in GUESS_STATES:
                raise PrecompError(f"stage 1: guess states are {', '.join(GUESS_STATES)}; got {state!r}")
        if self.end_condition not in ("settle", "rest"):
            raise PrecompError(f"stage 1: end_condition is 'settle' or 'rest', got {self.end_condition!r}")
        if self.acceleration_operator not in ("chord", "paper"):
            op = self.acceleration_operator
            raise PrecompError(f"stage 1: acceleration_operator is 'chord' or 'paper', got {op!r}")
        if not 0 < self.plan_band_fraction <= 1:
            raise PrecompError(f"stage 1: plan_band_fraction must be in (0, 1], got {self.plan_band_fraction}")
        if self.rk4_substeps < 1 or self.min_points < 3 or self.full_horizon_max_points < self.min_points:
            raise PrecompError("stage 1: need rk4_substeps >= 1 and 3 <= min_points <= full_horizon_max_points")
        for name in ("output_limit_margin", "guess_limit_margin"):
            if not 0 <= getattr(self, name) < 0.5:
                raise PrecompError(f"stage 1: {name} must be in [0, 0.5), got {getattr(self, name)}")
        if self.horizon_points < 4 or not 0 <= self.overlap_points <= self.horizon_points - 3:
            raise PrecompError("stage 1: need horizon_points >= 4 and 0 <= overlap_points <= horizon_points - 3")


@dataclass(frozen=True)
class Stage2Settings:
    """``[stage2]``: the fixed-time refinement through the per-axis models (keys documented in ``optimize.toml``)."""

    solver: str
    qp_tol: float
    qp_max_iter: int
    sqp_max_iter: int
    sqp_trust_um: float
    sqp_rtol: float
    sqp_band_samples: int
    sqp_resolves: int
    penalty_per_um: float
    aim_band_fraction: float
    smooth_weight: float
    end_samples: int
    start_lead_s: float
    start_rest_m_s: float
    full_horizon_max_samples: int
    window_samples: int
    overlap_samples: int
    max_iter: int
    max_wall_time_s: float
    tol: float
    acceptable_tol: float
    stall_iterations: int
    stall_rtol: float
    stall_feasibility_um: float
    linear_solver: str
    mumps_pivot_order: int
    mu_strategy: str
    mu_oracle: str
    print_level: int
    torch_threads: int
    axis_threads: int
    beside_stage1: bool
    ipopt: dict[str, Any]
    bound_margin: float
    workspace_margin_m: float
    output_bound_slack_um: float
    relax_output_bounds: bool
    relax_output_margin: float

    def validate(self) -> None:
        """Refuse values that cannot work, in one line."""
        if self.solver not in STAGE2_SOLVERS:
            raise PrecompError(f"stage 2: solver is one of {', '.join(STAGE2_SOLVERS)}, got {self.solver!r}")
        if min(self.sqp_max_iter, self.qp_max_iter) < 1 or not self.sqp_trust_um > 0 or not self.qp_tol > 0:
            raise PrecompError("stage 2: need sqp_max_iter >= 1, qp_max_iter >= 1, sqp_trust_um > 0 and qp_tol > 0")
        if self.axis_threads < 1:
            raise PrecompError(f"stage 2: axis_threads must be >= 1, got {self.axis_threads}")
        if self.sqp_resolves < 0:
            raise PrecompError(f"stage 2: sqp_resolves must be >= 0, got {self.sqp_resolves}")
        if self.sqp_band_samples < 0:
            raise PrecompError(f"stage 2: sqp_band_samples must be >= 0, got {self.sqp_band_samples}")
        if self.window_samples < 2 or not 0 <= self.overlap_samples < self.window_samples:
            raise PrecompError(
                f"stage 2: need window_samples >= 2 and 0 <= overlap_samples < window_samples, "
                f"got {self.window_samples}, {self.overlap_samples}"
            )
        if self.penalty_per_um <= 0 or not 0 <= self.bound_margin < 0.5:
            raise PrecompError("stage 2: penalty_per_um must be > 0 and bound_margin in [0, 0.5)")
        if not 0 < self.aim_band_fraction <= 1:
            raise PrecompError(f"stage 2: aim_band_fraction must be in (0, 1], got {self.aim_band_fraction}")
        if self.smooth_weight < 0:
            raise PrecompError(f"stage 2: smooth_weight must be >= 0, got {self.smooth_weight}")
        if self.start_lead_s < 0 or not self.start_rest_m_s > 0:
            raise PrecompError(
                f"stage 2: need start_lead_s >= 0 and start_rest_m_s > 0, got {self.start_lead_s}, "
                f"{self.start_rest_m_s}"
            )


@dataclass(frozen=True)
class OptimizerSettings:
    """All of ``optimize.toml``: the problem defaults and both stages' settings."""

    problem: ProblemSettings
    stage1: Stage1Settings
    stage2: Stage2Settings
    source: str = field(default=CONFIG_PATH.name, compare=False)

    @classmethod
    def load(cls, path: str | Path | None = None) -> OptimizerSettings:
        """The settings of ``path`` (default: the package's ``optimize.toml``), validated."""
        p = Path(path) if path is not None else CONFIG_PATH
        data = _config.read_toml(p)
        tables = {name: data.get(name) for name in ("problem", "stage1", "stage2")}
        unknown = sorted(set(data) - set(tables))
        if unknown:
            raise PrecompError(f"{p.name}: unknown table(s) {', '.join(unknown)}")
        for name, table in tables.items():
            if table is None:
                raise PrecompError(f"{p.name}: no [{name}] table")
        settings = cls(
            problem=_config.build(ProblemSettings, tables["problem"], f"{p.name} [problem]"),
            stage1=_config.build(Stage1Settings, tables["stage1"], f"{p.name} [stage1]"),
            stage2=_config.build(Stage2Settings, tables["stage2"], f"{p.name} [stage2]"),
            source=p.name,
        )
        settings.validate()
        return settings

    def validate(self) -> None:
        """Each table's checks."""
        self.problem.validate()
        self.stage1.validate()
        self.stage2.validate()

    def with_stage1(self, **changes: Any) -> OptimizerSettings:
        """A copy with some ``[stage1]`` settings changed (validated)."""
        s1 = _config.replace(self.stage1, "stage 1", **changes)
        s1.validate()
        return OptimizerSettings(self.problem, s1, self.stage2, self.source)

    def with_stage2(self, **changes: Any) -> OptimizerSettings:
        """A copy with some ``[stage2]`` settings changed (validated)."""
        s2 = _config.replace(self.stage2, "stage 2", **changes)
        s2.validate()
        return OptimizerSettings(self.problem, self.stage1, s2, self.source)

    @property
    def default_tol_m(self) -> float:
        """The default contour tolerance μ, m."""
        return self.problem.tol_um * 1e-6


_DEFAULT: OptimizerSettings | None = None


def default_settings() -> OptimizerSettings:
    """The package's ``optimize.toml``, read once per process."""
    global _DEFAULT
    if _DEFAULT is None:
        _DEFAULT = OptimizerSettings.load()
    return _DEFAULT


def default_tol_m() -> float:
    """The default contour tolerance μ in m: ``optimize.toml`` ``[problem] tol_um``, its one definition."""
    return default_settings().default_tol_m
