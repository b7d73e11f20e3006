"""Stage 2 of the reference optimizer (the paper's §4.2, eq. 9–10): refine r through the per-axis models.

The time grid is fixed (400 Hz along stage 1's time law); the decision variable is the
input r (both axes), the outputs γ_i = f_axis(r_{i-h..i-1}) come from the per-axis
sequence models (the ANNs of eq. 4), and the problem is

    min Σ ‖γ_i − Ξ̄_i‖² + ρ Σ σ_i + λ Σ ‖Δ²δr_i‖²     (λ: smooth_weight; δr = r − stage 1's r)
    s.t. γ = f(r),
         |n_i · (γ_i − Ξ̄_i)| ≤ μ_i + σ_i,  σ ≥ 0     (tolerance as an exact L1 penalty;
                                                     optionally the tangential part too at the ends)
         γ in the workspace, |∂γ| ≤ v_max, |∂²γ| ≤ a_max  (per axis, finite differences; with
                                                     relax_output_bounds, where the initial guess's γ
                                                     exceeds them, that value × (1 + margin) instead)
         r within the machine's limits (position, velocity, acceleration, with rest
         before the first and after the last sample, as :func:`precomp.trajectory.check_limits`).

How it is solved (Gauss-Newton interior point): γ is lifted to variables, so the cost is
quadratic with a constant Hessian, and the only nonlinear constraint is γ = f(r). The
models are LeakyReLU networks, piecewise linear, so that constraint's second derivative
vanishes and the Hessian of the Lagrangian is constant: IPOPT gets it as such
(``hessian_constant``); the periodic terms of the ANNs' linear part (cogging, force ripple:
µm-sized sines of r) curve it slightly, which this Gauss-Newton Hessian neglects. f and its
banded Jacobian are evaluated batched in numpy/torch and passed to IPOPT through
``casadi.Callback`` objects (writing the network natively in CasADi makes every iteration take
about a minute). Internally every variable is in µm and relative
to the current guess (δr = r − r_guess, e = γ − Ξ̄), which keeps IPOPT well scaled.

Long parts are solved in overlapping windows (a receding horizon with a long preview, see
``optimize.toml``); the samples before a window are fixed and enter the models as history.

Guarantees: the result's predicted penalised cost and L2 error are never above the initial
guess's (the best iterate is kept, else the initial guess); its r passes
``check_limits`` with the machine's limits, or ``success`` is False and ``message`` says why.
"""

from __future__ import annotations

import inspect
import math
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

from precomp._workers import in_worker, interruptible
from precomp.errors import PrecompError
from precomp.metrics import deviation
from precomp.optimize import ipopt, sqp
from precomp.optimize.problem import ContourProblem
from precomp.optimize.qp import solve_output_qp
from precomp.optimize.settings import OptimizerSettings, Stage2Settings, default_settings
from precomp.timelaw import resample
from precomp.trajectory import Limits, Trajectory, check_limits

UM = 1e6  # m -> µm: the solver's internal unit


@runtime_checkable
class SequenceModel(Protocol):
    """A single-axis causal sequence model at a fixed sample rate (e.g. :class:`precomp.ident.ann.AxisModel`).

    ``predict(r)`` maps a reference (M,) in m to predicted positions (M,) in m, output i from
    r_{i-lag-history+1} .. r_{i-lag} with samples before the start taken as r_0 (rest).
    ``jacobian(r)`` is d predict / d r as a dense (M, M) lower-triangular band (m/m). A model
    that also has an integer ``lag`` and accepts ``jacobian(r, dense=False)`` returning the
    band (M, history) (entry [i, k] = d γ_i / d r_{i-lag-history+1+k}, indices below 0 meaning
    r_0) is used in that cheaper form. ``lag`` defaults to 1 (the paper's eq. 4).
    """

    history: int

    def predict(self, r: np.ndarray) -> np.ndarray: ...

    def jacobian(self, r: np.ndarray) -> np.ndarray: ...


# --------------------------------------------------------------------------- result


@dataclass(frozen=True)
class Stage2Result:
    """Stage 2's answer. Positions in m, costs in m² (Σ‖γ − Ξ̄‖², eq. 10a), slack in m.

    ``objective_*`` = cost + ``penalty_m`` × slack sum (the penalised problem that is solved);
    ``lower_bound`` is the output-only QP's optimum of that objective (NaN when not computed; with
    ``relax_output_bounds`` the QP bounds γ per axis by the loosest of the relaxed bounds).
    ``deviation`` is each predicted output's distance to the target (the contour when given,
    else the polyline through Ξ̄). ``success`` is True when ``r`` passes the machine's limits
    strictly; ``improved`` when it beats the initial guess (otherwise r is the initial guess).
    ``status``: "solved" (IPOPT converged in every window), "stalled" (stopped when the best iterate
    stopped improving, see ``stall_*`` in optimize.toml) or "not converged: <IPOPT status>" (iteration
    or time limit; the best iterate is still kept). ``window_status`` has IPOPT's status per window;
    ``windows_beside`` how many of the windows were solved beside stage 1 (:mod:`precomp.optimize.beside`).
    """

    r: np.ndarray
    gamma: np.ndarray
    deviation: np.ndarray
    cost_initial: float
    cost_final: float
    objective_initial: float
    objective_final: float
    lower_bound: float
    slack_sum: float
    penalty_m: float
    status: str
    seconds: float
    success: bool
    improved: bool
    message: str = ""
    iterations: int = 0
    windows: int = 1
    window_status: list[str] = field(default_factory=list)
    windows_beside: int = 0

    def l2_m(self) -> float:
        """RMS of the predicted deviation, m (the paper's eq. 11b)."""
        return float(np.sqrt(np.mean(self.deviation**2)))


# --------------------------------------------------------------------------- models


class _AxisEvaluator:
    """One axis's model on a window: outputs of samples [s, e) from a fixed prefix + the window's r."""

    def __init__(self, model: Any, length: int, prefix: int) -> None:
        self.model = model
        self.history = int(model.history)
        self.lag = int(getattr(model, "lag", 1))
        self.length = length
        self.prefix = prefix
        self.band = _has_band_jacobian(model)
        L, h, lag, P = length, self.history, self.lag, prefix
        # pattern of d e_i / d r_j inside the window (window-local rows/cols), all inputs that can matter
        i = np.arange(L)[:, None]
        j = i - lag - h + 1 + np.arange(h)[None, :]  # window-local input index of band entry k
        self._band_rows = np.broadcast_to(i, j.shape)
        if P == 0:
            jj = np.maximum(j, 0)  # padding before the start is r_0
            keep = np.ones(j.shape, dtype=bool)
        else:
            jj = j
            keep = j >= 0  # below 0: fixed prefix samples
        keep &= jj < L
        self._band_keep = keep
        self._band_cols = jj
        rows, cols = self._band_rows[keep], jj[keep]
        key = np.unique(cols.astype(np.int64) * L + rows)
        self.pattern_rows = (key % L).astype(np.int64)
        self.pattern_cols = (key // L).astype(np.int64)
        self._pattern_key = key
        self._band_target = np.searchsorted(key, cols.astype(np.int64) * L + rows)

    def outputs(self, seq: np.ndarray) -> np.ndarray:
        """Predicted outputs (L,) in m for the full sequence prefix + window (P + L,) in m."""
        return np.asarray(self.model.predict(seq), dtype=float)[self.prefix :]

    def jacobian_values(self, seq: np.ndarray) -> tuple[np.ndarray | None, np.ndarray]:
        """(outputs (L,) m or None, d outputs / d window inputs at the pattern's entries, column-major, m/m).

        A model with ``jacobian_windows``/``windows`` (as AxisModel) gives the outputs of the same pass.
        """
        P = self.prefix
        out = None
        if self.band and hasattr(self.model, "jacobian_windows") and hasattr(self.model, "windows"):
            y, band = self.model.jacobian_windows(self.model.windows(seq))
            out, band = np.asarray(y, dtype=float)[P:], np.asarray(band, dtype=float)[P:]
        elif self.band:
            band = np.asarray(self.model.jacobian(seq, dense=False), dtype=float)[P:]
        else:
            dense = np.asarray(self.model.jacobian(seq), dtype=float)
            return None, dense[P + self.pattern_rows, P + self.pattern_cols]
        vals = np.bincount(self._band_target, weights=band[self._band_keep], minlength=len(self._pattern_key))
        return out, vals


def _has_band_jacobian(model: Any) -> bool:
    if not hasattr(model, "lag"):
        return False
    try:
        return "dense" in inspect.signature(model.jacobian).parameters
    except (TypeError, ValueError):
        return False


_AXIS_POOL: ThreadPoolExecutor | None = None
_SQP_FALLBACK_EXCESS_UM = 0.01  # an excess over μ the SQP left (µm) above which IPOPT goes on from its result


def _per_axis(fn: Callable[[int], Any], n_axes: int, threads: int) -> list[Any]:
    """[fn(0), …, fn(n_axes − 1)], on up to ``threads`` threads (torch runs the networks without the GIL), one
    thread in a pool's worker process (its siblings have the other cores)."""
    global _AXIS_POOL
    if threads <= 1 or n_axes < 2 or in_worker():
        return [fn(a) for a in range(n_axes)]
    if _AXIS_POOL is None:
        _AXIS_POOL = ThreadPoolExecutor(max_workers=threads, thread_name_prefix="precomp-axis")
    return list(_AXIS_POOL.map(fn, range(n_axes)))


class _WindowModel:
    """Both axes on one window: e(δr) = (f(r_base + δr) − Ξ̄) in µm and its sparse Jacobian, cached; the axes'
    networks run side by side on ``threads`` threads."""

    def __init__(
        self, models: Sequence[Any], prefix_r: np.ndarray, base_r: np.ndarray, target: np.ndarray, threads: int = 1
    ) -> None:
        self.threads = threads
        self.L = base_r.shape[0]
        self.prefix_r = prefix_r  # (P, 2) m, fixed
        self.base_r = base_r  # (L, 2) m
        self.target = target  # (L, 2) m
        self.axes = [_AxisEvaluator(m, self.L, prefix_r.shape[0]) for m in models]
        L = self.L
        rows = np.concatenate([ev.pattern_rows + a * L for a, ev in enumerate(self.axes)])
        cols = np.concatenate([ev.pattern_cols + a * L for a, ev in enumerate(self.axes)])
        order = np.lexsort((rows, cols))  # casadi stores column-major
        self.jac_rows, self.jac_cols, self._order = rows[order], cols[order], order
        self._cache_f: tuple[bytes, np.ndarray] | None = None
        self._cache_j: tuple[bytes, np.ndarray] | None = None
        self.n_f = 0
        self.n_j = 0

    def seq(self, dr_um: np.ndarray, axis: int) -> np.ndarray:
        L = self.L
        return np.concatenate([self.prefix_r[:, axis], self.base_r[:, axis] + dr_um[axis * L : (axis + 1) * L] / UM])

    def e(self, dr_um: np.ndarray) -> np.ndarray:
        """Model error e = f(r) − Ξ̄ (2L,) in µm, x block then y block."""
        key = dr_um.tobytes()
        if self._cache_f is not None and self._cache_f[0] == key:
            return self._cache_f[1]
        self.n_f += 1
        outs = _per_axis(lambda a: self.axes[a].outputs(self.seq(dr_um, a)), len(self.axes), self.threads)
        out = np.concatenate([(y - self.target[:, a]) * UM for a, y in enumerate(outs)])
        self._cache_f = (key, out)
        return out

    def jac(self, dr_um: np.ndarray) -> np.ndarray:
        """Nonzeros of d e / d δr (column-major order of the pattern), µm/µm."""
        key = dr_um.tobytes()
        if self._cache_j is not None and self._cache_j[0] == key:
            return self._cache_j[1]
        self.n_j += 1
        both = _per_axis(lambda a: self.axes[a].jacobian_values(self.seq(dr_um, a)), len(self.axes), self.threads)
        out = np.concatenate([v for _, v in both])[self._order]
        if all(y is not None for y, _ in both):
            e = np.concatenate([(y - self.target[:, a]) * UM for a, (y, _) in enumerate(both)])
            self._cache_f = (key, e)
        self._cache_j = (key, out)
        return out


class _Constraints:
    """g(x) = [e − F(δr); A x] (µm) for x = [δr, e, σ] and its sparse Jacobian, in numpy.

    The Jacobian's pattern is fixed: −dF/dδr (the models' bands), the identity on e, and the
    constant linear rows A; only the band's values change between calls.
    """

    def __init__(self, wm: _WindowModel, A_lin: Any, nx: int) -> None:
        import scipy.sparse as sps

        self.wm, self.A, self.nx = wm, A_lin.tocsr(), nx
        n2 = 2 * wm.L
        self.ng = n2 + A_lin.shape[0]
        a = A_lin.tocoo()
        rows = np.concatenate([wm.jac_rows, np.arange(n2), n2 + a.row])
        cols = np.concatenate([wm.jac_cols, n2 + np.arange(n2), a.col])
        n_model = len(wm.jac_rows)
        self._const = np.concatenate([np.zeros(n_model), np.ones(n2), a.data])
        tag = sps.csc_matrix((np.arange(1, len(rows) + 1, dtype=float), (rows, cols)), shape=(self.ng, nx))
        tag.sort_indices()
        self.indptr, self.indices = tag.indptr, tag.indices
        self._perm = tag.data.astype(np.int64) - 1  # CSC slot -> position in (model, identity, linear)
        self._n_model = n_model

    def g(self, x: np.ndarray) -> np.ndarray:
        n2 = 2 * self.wm.L
        return np.concatenate([x[n2 : 2 * n2] - self.wm.e(x[:n2]), self.A @ x])

    def jac_values(self, x: np.ndarray) -> np.ndarray:
        vals = self._const.copy()
        vals[: self._n_model] = -self.wm.jac(x[: 2 * self.wm.L])
        return vals[self._perm]


def _constraint_function(con: _Constraints) -> Any:
    """A casadi Callback G(x) = g whose Jacobian is another Callback with the fixed sparse pattern."""
    import casadi as ca

    nx, ng = con.nx, con.ng
    sp = ca.Sparsity(ng, nx, con.indptr.tolist(), con.indices.tolist())

    class _Jac(ca.Callback):
        def __init__(self, name: str, opts: dict) -> None:
            ca.Callback.__init__(self)
            self.construct(name, opts)

        def get_n_in(self) -> int:
            return 2

        def get_n_out(self) -> int:
            return 1

        def get_sparsity_in(self, i: int) -> Any:
            return ca.Sparsity.dense(nx, 1) if i == 0 else ca.Sparsity.dense(ng, 1)

        def get_sparsity_out(self, i: int) -> Any:
            return sp

        def eval(self, arg: list) -> list:
            return [ca.DM(sp, con.jac_values(np.asarray(arg[0], dtype=float).ravel()))]

    class _G(ca.Callback):
        def __init__(self, name: str, opts: dict) -> None:
            ca.Callback.__init__(self)
            self._jac: Any = None
            self.construct(name, opts)

        def get_n_in(self) -> int:
            return 1

        def get_n_out(self) -> int:
            return 1

        def get_sparsity_in(self, i: int) -> Any:
            return ca.Sparsity.dense(nx, 1)

        def get_sparsity_out(self, i: int) -> Any:
            return ca.Sparsity.dense(ng, 1)

        def eval(self, arg: list) -> list:
            return [ca.DM(con.g(np.asarray(arg[0], dtype=float).ravel()))]

        def has_jacobian(self) -> bool:
            return True

        def has_jac_sparsity(self, oind: int, iind: int) -> bool:
            return True

        def get_jac_sparsity(self, oind: int, iind: int, symmetric: bool) -> Any:
            return sp  # without it casadi assumes a dense Jacobian

        def get_jacobian(self, name: str, inames: list, onames: list, opts: dict) -> Any:
            self._jac = _Jac(name, opts)  # keep a reference: casadi does not own Python callbacks
            return self._jac

    return _G("stage2_constraints", {"enable_fd": False})


def _jac_g_function(con: _Constraints) -> Any:
    """IPOPT's ``jac_g`` as one Callback (x, p) -> (g, dg/dx): skips CasADi's own Jacobian graph."""
    import casadi as ca

    nx, ng = con.nx, con.ng
    sp = ca.Sparsity(ng, nx, con.indptr.tolist(), con.indices.tolist())

    class _JacG(ca.Callback):
        def __init__(self) -> None:
            ca.Callback.__init__(self)
            self.construct("stage2_jac_g", {})

        def get_n_in(self) -> int:
            return 2

        def get_n_out(self) -> int:
            return 2

        def get_name_in(self, i: int) -> str:
            return ("x", "p")[i]

        def get_name_out(self, i: int) -> str:
            return ("g", "jac_g_x")[i]

        def get_sparsity_in(self, i: int) -> Any:
            return ca.Sparsity.dense(nx, 1) if i == 0 else ca.Sparsity(0, 1)

        def get_sparsity_out(self, i: int) -> Any:
            return ca.Sparsity.dense(ng, 1) if i == 0 else sp

        def eval(self, arg: list) -> list:
            x = np.asarray(arg[0], dtype=float).ravel()
            vals = con.jac_values(x)  # first: it may fill the model's output cache for g
            return [ca.DM(con.g(x)), ca.DM(sp, vals)]

    return _JacG()


# --------------------------------------------------------------------------- linear constraints


def _difference_rows(var: np.ndarray, base: np.ndarray, order: int, nx: int) -> tuple[Any, np.ndarray]:
    """Finite differences of a sequence whose entries are base_k + x[var_k] (var_k < 0: fixed base_k).

    Returns (A (rows × nx) sparse, c (rows,)) with difference = A x + c; rows that involve no
    variable are dropped (fixed history, already decided).
    """
    import scipy.sparse as sps

    coef = np.array([-1.0, 1.0]) if order == 1 else np.array([1.0, -2.0, 1.0])
    k = len(var) - order
    if k <= 0:
        return sps.csr_matrix((0, nx)), np.zeros(0)
    rows = np.repeat(np.arange(k), order + 1)
    idx = (np.arange(k)[:, None] + np.arange(order + 1)[None, :]).ravel()
    vals = np.tile(coef, k)
    c = (base[idx] * vals).reshape(k, order + 1).sum(axis=1)
    isvar = var[idx] >= 0
    A = sps.csr_matrix((vals[isvar], (rows[isvar], var[idx][isvar])), shape=(k, nx))
    A.sum_duplicates()
    A.eliminate_zeros()
    used = np.diff(A.indptr) > 0
    return A[used], c[used]


@dataclass
class _Linear:
    """Linear constraints lb ≤ A x + c ≤ ub, assembled block by block."""

    nx: int
    blocks: list[tuple[Any, np.ndarray, np.ndarray, np.ndarray, bool]] = field(default_factory=list)

    def add(self, A: Any, c: np.ndarray, lb: Any, ub: Any, on_input: bool = False) -> None:
        """Add rows; ``on_input`` marks constraints on r (the machine's limits, which must hold strictly)."""
        n = A.shape[0]
        if n:
            lo = np.broadcast_to(lb, (n,)).astype(float)
            hi = np.broadcast_to(ub, (n,)).astype(float)
            self.blocks.append((A, c, lo, hi, on_input))

    def assemble(self) -> tuple[Any, np.ndarray, np.ndarray, np.ndarray]:
        """(A, lb − c, ub − c, on_input mask)."""
        import scipy.sparse as sps

        if not self.blocks:
            return sps.csc_matrix((0, self.nx)), np.zeros(0), np.zeros(0), np.zeros(0, dtype=bool)
        A = sps.vstack([b[0] for b in self.blocks]).tocsc()
        A.sort_indices()
        c = np.concatenate([b[1] for b in self.blocks])
        lb = np.concatenate([b[2] for b in self.blocks]) - c
        ub = np.concatenate([b[3] for b in self.blocks]) - c
        mask = np.concatenate([np.full(b[0].shape[0], b[4]) for b in self.blocks])
        return A, lb, ub, mask


# --------------------------------------------------------------------------- one window


@dataclass
class _Problem:
    """Everything stage 2 needs, in SI, for the whole horizon (from the contour problem and stage 1's start)."""

    models: tuple[Any, Any]
    target: np.ndarray  # (M, 2) m
    normal: np.ndarray  # (M, 2)
    alpha: np.ndarray  # (M,) rad
    tol: np.ndarray  # (M,) m, the band stage 2 aims within
    v_out: np.ndarray  # (2,) m/s, output velocity bound (with margin)
    a_out: np.ndarray  # (2,) m/s², output acceleration bound (with margin)
    limits: Limits
    rate_hz: float
    cfg: Stage2Settings
    start_sign: np.ndarray  # (M − 1, 2): per step, the sign an axis's reference may not step against (0: free)

    @property
    def M(self) -> int:
        return self.target.shape[0]

    @property
    def history(self) -> int:
        return max(int(m.history) + int(getattr(m, "lag", 1)) for m in self.models)


class _WindowNLP:
    """One window's Gauss-Newton NLP: optimise r[s:e] with r[:s] fixed.

    :meth:`setup` builds the linear rows, bounds, objective and IPOPT solver once; :meth:`solve` runs it and
    returns the best admissible iterate. Variables (µm, relative to the warm start): δr_x, δr_y, e_x, e_y, σ.
    """

    def __init__(self, pb: _Problem, r: np.ndarray, gamma_fixed: np.ndarray, s: int, e: int) -> None:
        self.pb, self.r, self.gamma_fixed, self.s, self.e = pb, r, gamma_fixed, s, e
        self.L = L = e - s
        self.nx = 5 * L
        self.i_dr, self.i_e, self.i_sig = 0, 2 * L, 4 * L
        p0 = max(0, s - pb.history)
        self.wm = _WindowModel(pb.models, r[p0:s], r[s:e].copy(), pb.target[s:e], pb.cfg.axis_threads)
        self.nrm = pb.normal[s:e]
        self.mu_um = pb.tol[s:e] * UM
        self.ends = _end_samples(s, e, pb.M, pb.cfg.end_samples)

    # ----------------------------------------------------------------------- build

    def setup(self) -> _WindowNLP:
        """Assemble the constraints g(x) = [e − F(δr); A x], the variable bounds, the objective and the start."""
        import scipy.sparse as sps

        cfg = self.pb.cfg
        lin = _Linear(self.nx)
        self._tolerance_rows(lin)
        for a in range(2):
            self._output_rows(lin, a)
            self._input_rows(lin, a)
        self.A_lin, self.lb_lin, self.ub_lin, self.on_input = lin.assemble()
        half_margin = 0.5 * cfg.bound_margin / (1.0 - cfg.bound_margin)
        self.r_allow = half_margin * 0.5 * (self.ub_lin - self.lb_lin)[self.on_input]  # |Δr| ≤ bound rows
        self.ws_allow = 0.5 * cfg.workspace_margin_m * UM
        self._variable_bounds()
        self.w = 1.0 / self.L  # objective scale: per sample
        self.rough = _roughness(self.L, self.nx, self.i_dr, cfg.smooth_weight)  # δrᵀ S δr = λ Σ‖Δ²δr‖² (µm²)
        # the objective w (‖e‖² + ρ Σσ + δrᵀ S δr) = ½ xᵀ H x + qᵀ x, H constant
        hdiag = np.zeros(self.nx)
        hdiag[self.i_e : self.i_sig] = 2.0 * self.w
        self.hessian = sps.diags(hdiag).tocsc()
        if self.rough is not None:
            self.hessian = (self.hessian + 2.0 * self.w * self.rough).tocsc()
        self.linear_cost = np.zeros(self.nx)
        self.linear_cost[self.i_sig :] = self.w * cfg.penalty_per_um
        self.con = _Constraints(self.wm, self.A_lin, self.nx)
        self.lbg = np.concatenate([np.zeros(2 * self.L), self.lb_lin])
        self.ubg = np.concatenate([np.zeros(2 * self.L), self.ub_lin])
        self.x0 = self._start()
        value0, _, excess0 = self.evaluate(self.x0)
        self.allowed = max(excess0, cfg.output_bound_slack_um)
        self.track = _Best(self.x0, value0, value0)
        return self

    def _tolerance_rows(self, lin: _Linear) -> None:
        """|n·e| − σ ≤ μ, and at the end samples the tangential part too (|t·e| − σ ≤ μ, t = (n_y, −n_x))."""
        import scipy.sparse as sps

        L, nx, i_e, i_sig, nrm = self.L, self.nx, self.i_e, self.i_sig, self.nrm
        ar = np.arange(L)
        cols = (np.tile(ar, 3), np.concatenate([i_e + ar, i_e + L + ar, i_sig + ar]))
        for sign in (1.0, -1.0):
            data = np.concatenate([sign * nrm[:, 0], sign * nrm[:, 1], -np.ones(L)])
            lin.add(sps.csr_matrix((data, cols), shape=(L, nx)), np.zeros(L), -np.inf, self.mu_um)
        if self.ends.size:
            k = self.ends - self.s
            n_k = len(k)
            for sign in (1.0, -1.0):
                A_t = sps.csr_matrix(
                    (
                        np.concatenate([sign * nrm[k, 1], -sign * nrm[k, 0], -np.ones(n_k)]),
                        (np.tile(np.arange(n_k), 3), np.concatenate([i_e + k, i_e + L + k, i_sig + k])),
                    ),
                    shape=(n_k, nx),
                )
                lin.add(A_t, np.zeros(n_k), -np.inf, self.mu_um[k])

    def _output_rows(self, lin: _Linear, a: int) -> None:
        """Axis ``a``'s output γ = Ξ̄ + e: velocity and acceleration bounds; the two samples before s are fixed."""
        pb, s, e, L = self.pb, self.s, self.e, self.L
        dt = 1.0 / pb.rate_hz
        nfix = min(s, 2)
        var = np.concatenate([-np.ones(nfix, dtype=int), self.i_e + a * L + np.arange(L)])
        base = np.concatenate([self.gamma_fixed[s - nfix : s, a] * UM, pb.target[s:e, a] * UM])
        now = np.concatenate([self.gamma_fixed[s - nfix : s, a], self.gamma_fixed[s:e, a]]) * UM  # the warm start
        for order, bound in ((1, pb.v_out[a] * dt), (2, pb.a_out[a] * dt * dt)):
            A, c = _difference_rows(var, base, order, self.nx)
            every_row = A.shape[0] == len(now) - order  # no row dropped (always, with at most 2 fixed samples)
            b = _output_bound(now, order, bound * UM, pb.cfg) if every_row else np.full(A.shape[0], bound * UM)
            lin.add(A, c, -b, b)

    def _input_rows(self, lin: _Linear, a: int) -> None:
        """Axis ``a``'s input r = r_base + δr within the machine's velocity/acceleration, at rest outside [0, M),
        joined within them to the fixed samples before the window and to the warm start after it."""
        pb, s, e, L, base_r = self.pb, self.s, self.e, self.L, self.wm.base_r
        i0 = self.i_dr + a * L
        if s == 0:
            var = np.concatenate([[i0], i0 + np.arange(L)])
            base = np.concatenate([[base_r[0, a] * UM], base_r[:, a] * UM])
        else:
            var = np.concatenate([-np.ones(2, dtype=int), i0 + np.arange(L)])
            base = np.concatenate([self.r[s - 2 : s, a] * UM, base_r[:, a] * UM])
        if e == pb.M:
            var = np.concatenate([var, [i0 + L - 1]])
            base = np.concatenate([base, [base_r[-1, a] * UM]])
        else:  # the samples after the window (the next window's warm start) must follow on within the limits too
            after = self.r[e : e + 2, a]
            var = np.concatenate([var, -np.ones(len(after), dtype=int)])
            base = np.concatenate([base, after * UM])
        dt, keep = 1.0 / pb.rate_hz, 1.0 - pb.cfg.bound_margin
        vlim = pb.limits.velocity_m_s[a] * keep * dt * UM
        alim = pb.limits.acceleration_m_s2[a] * keep * dt * dt * UM
        for order, bound in ((1, vlim), (2, alim)):
            A, c = _difference_rows(var, base, order, self.nx)
            lin.add(A, c, -bound, bound, on_input=True)
        sign = pb.start_sign[s : e - 1, a]  # no pull-back before the target starts the axis (window's own steps)
        held = sign != 0
        if held.any():
            A, c = _difference_rows(i0 + np.arange(L), base_r[:, a] * UM, 1, self.nx)
            lin.add(A[held], c[held], np.where(sign > 0, 0.0, -np.inf)[held], np.where(sign < 0, 0.0, np.inf)[held])

    def _variable_bounds(self) -> None:
        """r and γ in the workspace (r a margin inside it), σ ≥ 0."""
        pb, L, s, e = self.pb, self.L, self.s, self.e
        lo_m, hi_m = pb.limits.position_m[:, 0], pb.limits.position_m[:, 1]
        wsm = pb.cfg.workspace_margin_m
        self.lbx, self.ubx = np.full(self.nx, -np.inf), np.full(self.nx, np.inf)
        for a in range(2):
            sl = slice(self.i_dr + a * L, self.i_dr + (a + 1) * L)
            self.lbx[sl] = (lo_m[a] + wsm - self.wm.base_r[:, a]) * UM
            self.ubx[sl] = (hi_m[a] - wsm - self.wm.base_r[:, a]) * UM
            sl = slice(self.i_e + a * L, self.i_e + (a + 1) * L)
            self.lbx[sl] = (lo_m[a] - pb.target[s:e, a]) * UM
            self.ubx[sl] = (hi_m[a] - pb.target[s:e, a]) * UM
        self.lbx[self.i_sig :] = 0.0

    def _start(self) -> np.ndarray:
        """The warm start: r as given (clipped into its bounds), e and σ consistent with it."""
        i_e, i_sig, L = self.i_e, self.i_sig, self.L
        x0 = np.zeros(self.nx)
        # a base r slightly outside the (margin-shrunk) workspace would make the start infeasible
        x0[:i_e] = np.clip(0.0, self.lbx[:i_e], self.ubx[:i_e])
        e0 = self.wm.e(x0[:i_e])
        x0[i_e:i_sig] = e0
        x0[i_sig:] = tolerance_excess(np.column_stack([e0[:L], e0[L:]]), self.nrm, self.mu_um, self.ends - self.s)
        return x0

    # ----------------------------------------------------------------------- solve

    def objective(self, x: np.ndarray) -> float:
        """The penalised objective (per sample) at ``x``."""
        ee = x[self.i_e : self.i_sig]
        value = float(ee @ ee) + self.pb.cfg.penalty_per_um * float(x[self.i_sig :].sum())
        if self.rough is not None:
            value += float(x @ (self.rough @ x))
        return self.w * value

    def lift(self, dr: np.ndarray) -> np.ndarray:
        """The full x for a correction δr (µm): e through the models, σ the tolerance excess."""
        i_e, i_sig, L = self.i_e, self.i_sig, self.L
        z = np.zeros(self.nx)
        z[:i_e] = dr
        ee = self.wm.e(dr)
        z[i_e:i_sig] = ee
        z[i_sig:] = tolerance_excess(np.column_stack([ee[:L], ee[L:]]), self.nrm, self.mu_um, self.ends - self.s)
        return z

    def linear_excess(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(the linear rows' values A z, µm, and by how much each is outside its bounds; ≤ 0 inside)."""
        v = self.A_lin @ z
        return v, np.maximum(v - self.ub_lin, self.lb_lin - v)

    def evaluate(self, xc: np.ndarray) -> tuple[float, bool, float]:
        """(penalised objective with γ = f(r), r within its bounds, worst output-bound excess in µm)."""
        i_e = self.i_e
        dr = xc[:i_e]
        z = self.lift(dr)
        _, excess = self.linear_excess(z)
        # r's bounds were tightened by the margins; an iterate may use half of them (check_limits decides at the end)
        r_ok = bool(
            np.all(dr >= self.lbx[:i_e] - self.ws_allow)
            and np.all(dr <= self.ubx[:i_e] + self.ws_allow)
            and np.all(excess[self.on_input] <= self.r_allow)
        )
        return self.objective(z), r_ok, float(excess[~self.on_input].max(initial=0.0))

    def _judge(self, xc: np.ndarray, gc: np.ndarray) -> bool:
        """Keep the best admissible iterate; stop IPOPT when it has stalled (True)."""
        if self.on_iter is not None:
            self.on_iter()
        cfg, track = self.pb.cfg, self.track
        val, r_ok, out_excess = self.evaluate(xc)
        track.iterations += 1
        if r_ok and out_excess <= self.allowed and val < track.value:
            track.x, track.value = xc.copy(), val
        # stalling counts only on (nearly) primal-feasible iterates: early ones wander by design
        infeasibility = float(np.max(np.maximum(gc - self.ubg, self.lbg - gc), initial=0.0))
        if infeasibility <= cfg.stall_feasibility_um:
            track.history.append(track.value)
        return track.stalled(cfg.stall_iterations, cfg.stall_rtol)

    def admissible(self, xc: np.ndarray) -> tuple[float, bool]:
        """(penalised objective through the models, whether r is within its bounds and γ within the allowed excess)."""
        val, r_ok, out_excess = self.evaluate(xc)
        return val, r_ok and out_excess <= self.allowed

    def solve(self, on_iter: Callable[[], None] | None) -> tuple[np.ndarray, str, int]:
        """(r_window (L, 2) m, solver status, iterations) from the backend of ``[stage2] solver``: the best
        candidate found, never worse than the warm start on the window's penalised objective and within r's
        limits as far as the window can tell."""
        self.on_iter = on_iter
        if self.pb.cfg.solver == "sqp":
            best_x, status, iters = sqp.solve(self)
            # σ is the excess over the aim band (aim_band_fraction · μ); beyond μ itself the SQP has stalled outside
            # the tolerance (seen with barely trained models): the interior point, from where it stopped, got
            # there where the SQP's trust region could not
            beyond_mu = best_x[self.i_sig :] - self.mu_um * (1.0 / self.pb.cfg.aim_band_fraction - 1.0)
            if float(beyond_mu.max(initial=0.0)) > _SQP_FALLBACK_EXCESS_UM:
                best_x, status, more = self._solve_ipopt(start=best_x)
                iters += more
        else:
            best_x, status, iters = self._solve_ipopt()
        return self.wm.base_r + best_x[: self.i_e].reshape(2, self.L).T / UM, status, iters

    def _solve_ipopt(self, start: np.ndarray | None = None) -> tuple[np.ndarray, str, int]:
        """IPOPT on the lifted problem, with the constant (Gauss-Newton) Hessian and the models' band Jacobian, from
        ``start`` (default: the warm start)."""
        import casadi as ca

        cfg = self.pb.cfg
        x = ca.MX.sym("x", self.nx)
        # the callbacks must outlive the solver that calls them: keep them on the object
        self.constraint_fn, self.jac_g_fn = _constraint_function(self.con), _jac_g_function(self.con)
        g = self.constraint_fn(x)
        i_e, i_sig, w = self.i_e, self.i_sig, self.w
        f = w * (ca.sumsqr(x[i_e:i_sig]) + cfg.penalty_per_um * ca.sum1(x[i_sig:]))  # = ½ xᵀ H x + qᵀ x
        if self.rough is not None:
            f = f + w * ca.dot(x, _casadi_sparse(self.rough) @ x)
        self.recorder = _Recorder(self.nx, g.shape[0], self._judge)
        opts = ipopt.stage2_options(cfg)
        opts.update(
            hess_lag=_constant_hessian(x, g.shape[0], self.hessian),
            jac_g=self.jac_g_fn,
            iteration_callback=self.recorder,
        )
        solver = ca.nlpsol("stage2", "ipopt", {"x": x, "f": f, "g": g}, opts)
        with interruptible():  # CasADi turns Ctrl-C into a failed solve: stop instead of keeping its iterate
            x0 = self.x0 if start is None else start
            sol = solver(x0=x0, lbx=self.lbx, ubx=self.ubx, lbg=self.lbg, ubg=self.ubg)
        status, iters, _ = ipopt.outcome(solver.stats())
        final = np.asarray(sol["x"], dtype=float).ravel()
        val, ok = self.admissible(final)
        return (final if ok and val <= self.track.value else self.track.x), status, iters


def _constant_hessian(x: Any, ng: int, h_const: Any) -> Any:
    """The Lagrangian's Hessian IPOPT is given: the objective's constant one (upper triangle); γ = f(r) adds none
    (piecewise-linear networks), the Gauss-Newton approximation."""
    import casadi as ca
    import scipy.sparse as sps

    lam_f, lam_g, p = ca.MX.sym("lam_f"), ca.MX.sym("lam_g", ng), ca.MX.sym("p", 0)
    return ca.Function(
        "stage2_hess",
        [x, p, lam_f, lam_g],
        [lam_f * _casadi_sparse(sps.triu(h_const))],
        ["x", "p", "lam_f", "lam_g"],
        ["triu_hess_gamma_x_x"],
    )


def _output_bound(values: np.ndarray, order: int, bound: float, cfg: Stage2Settings) -> np.ndarray:
    """Per row, the bound on |Δ^order γ| (units of ``bound``) for a sequence whose current outputs are ``values``.

    ``bound`` (v_max·dt or a_max·dt²), or with ``relax_output_bounds`` where the current outputs already exceed
    it their own |Δ^order| × (1 + ``relax_output_margin``).
    """
    b = np.full(len(values) - order, bound)
    if cfg.relax_output_bounds:
        b = np.maximum(b, (1.0 + cfg.relax_output_margin) * np.abs(np.diff(values, order)))
    return b


def _roughness(L: int, nx: int, i_dr: int, weight: float) -> Any:
    """Sparse nx × nx matrix S with xᵀ S x = weight · Σ_axes Σ_k (δr_{k+1} − 2 δr_k + δr_{k−1})² (None if 0).

    Penalising the correction's second differences keeps r as smooth as the stage-1 input it starts from:
    the machine would accept corrections up to its 40 m/s² (250 µm per sample² at 400 Hz), but the ANNs
    learned only smooth references and mispredict jagged ones, which the optimizer otherwise exploits.
    """
    import scipy.sparse as sps

    if weight <= 0 or L < 3:
        return None
    d2 = sps.diags([1.0, -2.0, 1.0], [0, 1, 2], shape=(L - 2, L))
    block = (d2.T @ d2) * weight
    out = sps.lil_matrix((nx, nx))
    out[i_dr : i_dr + 2 * L, i_dr : i_dr + 2 * L] = sps.block_diag([block, block])
    return out.tocsr()


def _casadi_sparse(m: Any) -> Any:
    """A scipy sparse matrix as a casadi DM with the same sparsity."""
    import casadi as ca

    c = m.tocsc()
    c.sort_indices()
    return ca.DM(ca.Sparsity(c.shape[0], c.shape[1], c.indptr.tolist(), c.indices.tolist()), c.data)


@dataclass
class _Best:
    """The best admissible iterate of one window's solve, and the best value after each iteration."""

    x: np.ndarray
    value: float
    initial: float = math.inf
    iterations: int = 0
    history: list[float] = field(default_factory=list)

    def stalled(self, window: int, rtol: float) -> bool:
        """True when the last ``window`` feasible iterations improved the best value by less than ``rtol``.

        Only after an improvement on the initial guess.
        """
        if window <= 0 or len(self.history) <= window or self.value >= self.initial:
            return False
        old, new = self.history[-1 - window], self.history[-1]
        return old - new <= rtol * abs(new)


class _Recorder:
    """An IPOPT iteration callback (casadi.Callback) that hands each iterate's x to ``judge``; True stops IPOPT."""

    def __new__(cls, nx: int, ng: int, judge: Callable[[np.ndarray, np.ndarray], bool]) -> Any:
        import casadi as ca

        class _Rec(ca.Callback):
            def __init__(self) -> None:
                ca.Callback.__init__(self)
                self.construct("stage2_iterations", {})

            def get_n_in(self) -> int:
                return ca.nlpsol_n_out()

            def get_n_out(self) -> int:
                return 1

            def get_name_in(self, i: int) -> str:
                return ca.nlpsol_out(i)

            def get_name_out(self, i: int) -> str:
                return "ret"

            def get_sparsity_in(self, i: int) -> Any:
                name = ca.nlpsol_out(i)
                if name == "f":
                    return ca.Sparsity.scalar()
                if name in ("x", "lam_x"):
                    return ca.Sparsity.dense(nx)
                if name in ("g", "lam_g"):
                    return ca.Sparsity.dense(ng)
                return ca.Sparsity(0, 0)

            def eval(self, arg: list) -> list:
                x = np.asarray(arg[0], dtype=float).ravel()
                g = np.asarray(arg[ca.nlpsol_out().index("g")], dtype=float).ravel()
                return [1 if judge(x, g) else 0]

        return _Rec()


# --------------------------------------------------------------------------- driver


def windows(m: int, cfg: Stage2Settings) -> list[tuple[int, int, int]]:
    """The horizon's windows as (start, end, commit): solve [start, end), keep [start, commit)."""
    if m <= cfg.full_horizon_max_samples:
        return [(0, m, m)]
    step = cfg.window_samples - cfg.overlap_samples
    out = []
    s = 0
    while True:
        e = min(s + cfg.window_samples, m)
        commit = e if e == m else s + step
        out.append((s, e, commit))
        if e == m:
            return out
        s = commit


def predict(models: Sequence[Any], r: np.ndarray) -> np.ndarray:
    """Predicted outputs (M, 2) in m of both axes' models for an input r (M, 2) in m."""
    return np.column_stack([np.asarray(models[a].predict(r[:, a]), dtype=float) for a in range(2)])


def normals(alpha: np.ndarray) -> np.ndarray:
    """Unit normals (M, 2) of the local frames with tangent angle alpha (M,) in rad (eq. 6)."""
    return np.column_stack([-np.sin(alpha), np.cos(alpha)])


def tolerance_excess(
    err: np.ndarray, normal: np.ndarray, tol: np.ndarray, both: np.ndarray | None = None
) -> np.ndarray:
    """Per sample, how far the error (M, 2) leaves the tolerance: max(0, |n·e| − μ), and at the samples
    ``both`` (indices) also the tangential component's excess |t·e| − μ."""
    excess = np.maximum(0.0, np.abs(np.sum(normal * err, axis=1)) - tol)
    if both is not None and len(both):
        dt = np.abs(normal[both, 1] * err[both, 0] - normal[both, 0] * err[both, 1])
        excess[both] = np.maximum(excess[both], dt - np.broadcast_to(tol, excess.shape)[both])
    return excess


def _end_samples(s: int, e: int, M: int, n: int) -> np.ndarray:
    """Indices in [s, e) among the first and last ``n`` samples of the M-sample trajectory."""
    idx = np.unique(np.concatenate([np.arange(min(n, M)), np.arange(max(M - n, 0), M)]))
    return idx[(idx >= s) & (idx < e)]


def penalised(
    gamma: np.ndarray, target: np.ndarray, normal: np.ndarray, tol: np.ndarray, end_samples: int = 0
) -> tuple[float, float]:
    """(cost Σ‖γ − Ξ̄‖² in m², slack Σ tolerance_excess in m, both components at the ``end_samples``)."""
    err = gamma - target
    both = _end_samples(0, len(err), len(err), end_samples)
    return float(np.sum(err * err)), float(np.sum(tolerance_excess(err, normal, tol, both)))


def target_deviation(gamma: np.ndarray, target: np.ndarray, contours: Any = None) -> np.ndarray:
    """Distance (M,) in m from each output to the contour(s) if given, else to the polyline through the target."""
    if contours is not None:
        return np.asarray(deviation(gamma, contours), dtype=float)
    keep = np.ones(len(target), dtype=bool)
    keep[1:] = np.any(np.diff(target, axis=0) != 0, axis=1)
    pts = target[keep]
    if len(pts) < 2:
        return np.linalg.norm(gamma - pts[0], axis=1)
    return np.asarray(deviation(gamma, (pts[:-1], pts[1:])), dtype=float)


def _rms(d: np.ndarray) -> float:
    return float(np.sqrt(np.mean(d * d)))


@dataclass(frozen=True, eq=False)
class Stage2Start:
    """Where stage 2 starts, at the reference rate: the target Ξ̄ (M, 2) m, the initial reference r⁰ (M, 2) m and
    the contour's tangent angle α (M,) rad at each target sample (the local frame of eq. 6)."""

    target: np.ndarray
    r0: np.ndarray
    alpha: np.ndarray

    def __post_init__(self) -> None:
        tgt = np.asarray(self.target, dtype=float)
        r = np.asarray(self.r0, dtype=float)
        if tgt.ndim != 2 or tgt.shape[1] != 2 or tgt.shape[0] < 3:
            raise PrecompError(f"stage 2: target must be M x 2 (m) with M >= 3, got shape {tgt.shape}")
        if r.shape != tgt.shape:
            raise PrecompError(f"stage 2: initial guess shape {r.shape} differs from the target's {tgt.shape}")
        al = np.broadcast_to(np.asarray(self.alpha, dtype=float), (tgt.shape[0],)).copy()
        for name, v in (("target", tgt), ("initial guess", r), ("alpha", al)):
            if not np.all(np.isfinite(v)):
                raise PrecompError(f"stage 2: {name} has NaN or infinite values")
        object.__setattr__(self, "target", tgt)
        object.__setattr__(self, "r0", r)
        object.__setattr__(self, "alpha", al)

    @classmethod
    def from_stage1(cls, problem: ContourProblem, s1: Any) -> Stage2Start:
        """Stage 1's time law resampled at the problem's rate: target and tangent along the contour, r⁰ its input."""
        t, _ = resample(s1, problem.contour, problem.rate_hz)
        return cls._along(problem, t, s1)

    @classmethod
    def from_committed(cls, problem: ContourProblem, committed: Any, samples: int) -> Stage2Start:
        """The first ``samples`` samples of :meth:`from_stage1`, from the points a receding stage 1 has committed
        (``committed.s``, ``.t``, ``.r``); they must reach the last sample's time."""
        t = np.arange(samples) / problem.rate_hz
        if t[-1] > committed.t[-1]:
            raise PrecompError(f"stage 2: {samples} samples need {t[-1]:.4f} s, stage 1 has {committed.t[-1]:.4f} s")
        return cls._along(problem, t, committed)

    @classmethod
    def _along(cls, problem: ContourProblem, t: np.ndarray, law: Any) -> Stage2Start:
        """Target, r⁰ and tangent at times ``t`` (s) of a time law ``law`` (``s``, ``t``, ``r`` at its points)."""
        contour = problem.contour
        s = np.minimum(np.interp(t, law.t, law.s), contour.length)
        r0 = np.column_stack([np.interp(t, law.t, law.r[:, a]) for a in range(2)])
        return cls(contour.at(s), r0, contour.tangent_angle(s))


def _settings(settings: OptimizerSettings | Stage2Settings | None) -> Stage2Settings:
    """Stage 2's table of ``settings`` (default: the package's ``optimize.toml``)."""
    if settings is None:
        return default_settings().stage2
    return settings.stage2 if isinstance(settings, OptimizerSettings) else settings


def solve_stage2(
    problem: ContourProblem,
    models: Sequence[SequenceModel],
    start: Stage2Start | Any,
    settings: OptimizerSettings | Stage2Settings | None = None,
    *,
    progress: Callable[[int, int, int], None] | None = None,
    lower_bound: bool = False,
    ahead: Sequence[WindowResult] = (),
) -> Stage2Result:
    """Refine the reference so that the models' outputs track the target, eq. (10).

    ``models``: (model_x, model_y), :class:`SequenceModel` at the problem's rate. ``start``: a
    :class:`Stage2Start`, or stage 1's result (resampled here). The outputs are bounded by the problem's
    a_max / v_max per axis and aimed within ``aim_band_fraction`` · μ; r itself respects the machine's
    limits (checked with :func:`check_limits` at the end). ``progress(iterations, windows_done,
    windows_total)`` is called after every IPOPT iteration. ``lower_bound``: also solve the output-only QP
    (:mod:`precomp.optimize.qp`, a diagnostic) for ``Stage2Result.lower_bound``. ``ahead``: the first windows
    already solved beside stage 1 (:mod:`precomp.optimize.beside`), each used where it read this start.
    """
    t_start = time.perf_counter()
    cfg = _settings(settings)
    if not isinstance(start, Stage2Start):
        start = Stage2Start.from_stage1(problem, start)
    pb = problem_of(problem, models, start, cfg)
    with torch_threads(cfg.torch_threads):
        return _solve(pb, start, problem.contour, progress, lower_bound, t_start, ahead)


def problem_of(
    problem: ContourProblem, models: Sequence[SequenceModel], start: Stage2Start, cfg: Stage2Settings
) -> _Problem:
    """Stage 2's problem over the start's samples: the target's frames, the band aimed within, the bounds."""
    if len(models) != 2:
        raise PrecompError(f"stage 2: expected two axis models (x, y), got {len(models)}")
    keep = 1.0 - cfg.bound_margin
    tol = np.full(start.target.shape[0], problem.tol_m * cfg.aim_band_fraction)
    return _Problem(
        tuple(models),  # type: ignore[arg-type]
        start.target,
        normals(start.alpha),
        start.alpha,
        tol,
        problem.v_max_m_s * keep,
        problem.a_max_m_s2 * keep,
        problem.limits,
        problem.rate_hz,
        cfg,
        np.column_stack(
            [
                start_directions(start.target[:, a], problem.rate_hz, cfg.start_rest_m_s, cfg.start_lead_s)
                for a in (0, 1)
            ]
        ),
    )


def start_directions(target_1d: np.ndarray, rate_hz: float, rest_m_s: float, lead_s: float) -> np.ndarray:
    """Per step k of one axis's target (M − 1,): the sign of the axis's next move where the target holds the axis
    at rest (slower than ``rest_m_s``, m/s) and starts it within ``lead_s`` s, else 0 (``[stage2] start_lead_s``)."""
    step = np.diff(np.asarray(target_1d, dtype=float))
    out = np.zeros(step.size)
    lead = int(round(lead_s * rate_hz))
    if lead <= 0 or step.size == 0:
        return out
    moving = np.flatnonzero(np.abs(step) * rate_hz > rest_m_s)
    if moving.size == 0:
        return out
    k = np.arange(step.size)
    at = np.searchsorted(moving, k)  # the first moving step at or after k
    has_next = at < moving.size
    nxt = moving[np.minimum(at, moving.size - 1)]
    held = has_next & (nxt != k) & (nxt - k <= lead)
    out[held] = np.sign(step[nxt[held]])
    return out


@contextmanager
def torch_threads(n: int) -> Iterator[None]:
    """Run torch (if it is loaded) on ``n`` threads meanwhile: the models' small batches lose with more."""
    torch = sys.modules.get("torch")
    if torch is None or n <= 0:
        yield
        return
    old = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(old)


def _lower_bound(pb: _Problem, gamma0: np.ndarray) -> float:
    """The output-only QP's optimum of the penalised objective, m² (NaN when its solver does not converge).

    With ``relax_output_bounds`` each axis's γ is bounded by the loosest of its relaxed bounds, so the QP's
    optimum stays below the relaxed problem's.
    """
    cfg, rate = pb.cfg, pb.rate_hz

    def loosest(bnd: np.ndarray, order: int) -> np.ndarray:
        per_row = [_output_bound(gamma0[:, a], order, bnd[a] / rate**order, cfg) for a in range(2)]
        return np.array([b.max() for b in per_row]) * rate**order

    try:
        return solve_output_qp(
            pb.target,
            pb.alpha,
            pb.tol,
            loosest(pb.v_out, 1),
            loosest(pb.a_out, 2),
            pb.limits.position_m,
            rate,
            cfg.penalty_per_um,
        ).objective
    except PrecompError:  # a diagnostic: a solver that does not converge must not stop stage 2
        return math.nan


def window_reach(cfg: Stage2Settings) -> int:
    """Samples after a window's end that it reads: the two r must join, and the end samples' rows (held by a
    window only where the trajectory ends within this many samples after it)."""
    return max(2, cfg.end_samples)


def window_span(e: int, m: int, cfg: Stage2Settings) -> int:
    """Samples [0, span) of an ``m``-sample start that the window ending at ``e`` reads."""
    return min(m, e + window_reach(cfg))


@dataclass(frozen=True)
class WindowResult:
    """One window [s, e) solved: its r (e − s, 2) m, status and iterations, and the start's first ``span``
    samples it read (so that it is used only where the whole problem's start agrees)."""

    s: int
    e: int
    span: int
    r: np.ndarray
    status: str
    iterations: int
    start: Stage2Start

    def read(self, start: Stage2Start, s: int, e: int, span: int) -> bool:
        """Whether this result is the window [s, e) of ``start`` (the same samples read, bit for bit)."""
        if (self.s, self.e, self.span) != (s, e, span) or start.target.shape[0] < span:
            return False
        mine, theirs = self.start, start
        return all(np.array_equal(getattr(mine, k), getattr(theirs, k)[:span]) for k in ("target", "r0", "alpha"))


def solve_window(
    pb: _Problem, r: np.ndarray, s: int, e: int, on_iter: Callable[[], None] | None
) -> tuple[np.ndarray, str, int]:
    """(r[s:e] solved, status, iterations) of the window [s, e) with r[:s] fixed and r after it the warm start;
    the models' outputs over the window's span only, so that a window solved beside stage 1 (on a shorter
    start) gets the same numbers."""
    gamma = predict(pb.models, r[: window_span(e, pb.M, pb.cfg)])
    return _WindowNLP(pb, r, gamma, s, e).setup().solve(on_iter)


def _solve_windows(
    pb: _Problem,
    start: Stage2Start,
    progress: Callable[[int, int, int], None] | None,
    ahead: Sequence[WindowResult] = (),
) -> tuple[np.ndarray, list[str], int, int, int]:
    """Each window's NLP built and solved in turn (receding horizon); (r, statuses, iterations, windows,
    windows taken from ``ahead``: its leading windows that read this start, as they are)."""
    wins = windows(pb.M, pb.cfg)
    r = start.r0.copy()
    statuses: list[str] = []
    count = {"iterations": 0, "done": 0, "ahead": 0}

    def on_iter() -> None:
        count["iterations"] += 1
        if progress is not None:
            progress(count["iterations"], count["done"], len(wins))

    for k, (s, e, _commit) in enumerate(wins):  # r[commit:e] stays as the next window's warm start
        done = ahead[k] if k < len(ahead) else None
        if done is not None and done.read(start, s, e, window_span(e, pb.M, pb.cfg)):
            r[s:e], status = done.r, done.status
            count["iterations"] += done.iterations
            count["ahead"] += 1
        else:
            ahead = ()  # a window solved anew: those after it read another warm start
            r[s:e], status, _ = solve_window(pb, r, s, e, on_iter)
        statuses.append(status)
        count["done"] += 1
        if progress is not None:
            progress(count["iterations"], count["done"], len(wins))
    return r, statuses, count["iterations"], len(wins), count["ahead"]


def _solve(
    pb: _Problem,
    start: Stage2Start,
    contour: Any,
    progress: Callable[[int, int, int], None] | None,
    lower_bound: bool,
    t_start: float,
    ahead: Sequence[WindowResult] = (),
) -> Stage2Result:
    """solve_stage2 once the problem is assembled: windows, then the never-worse-than-the-start promise."""
    cfg, tgt, tol, rate_hz, limits = pb.cfg, pb.target, pb.tol, pb.rate_hz, pb.limits
    r_init = start.r0
    penalty_m = cfg.penalty_per_um / UM
    gamma0 = predict(pb.models, r_init)
    cost0, slack0 = penalised(gamma0, tgt, pb.normal, tol, cfg.end_samples)
    obj0 = cost0 + penalty_m * slack0
    lb = _lower_bound(pb, gamma0) if lower_bound else math.nan
    r, statuses, iters_total, n_windows, n_ahead = _solve_windows(pb, start, progress, ahead)
    gamma = predict(pb.models, r)
    cost1, slack1 = penalised(gamma, tgt, pb.normal, tol, cfg.end_samples)
    obj1 = cost1 + penalty_m * slack1
    dev0 = target_deviation(gamma0, tgt, contour)
    dev1 = target_deviation(gamma, tgt, contour)
    viol = check_limits(Trajectory(r, rate_hz=rate_hz), limits)
    # the promise: never worse than the start in the solved objective, in Σ‖γ − Ξ̄‖², nor in the L2 deviation
    improved = obj1 < obj0 and cost1 <= cost0 and _rms(dev1) <= _rms(dev0) and not viol
    message = ""
    if not improved:
        reason = "breaks the machine's limits" if viol else "is not better than the initial guess"
        r, gamma, cost1, slack1, obj1, dev1 = r_init.copy(), gamma0, cost0, slack0, obj0, dev0
        viol = check_limits(Trajectory(r, rate_hz=rate_hz), limits)
        message = f"the optimised reference {reason}; kept the initial guess"
    if viol:
        message = (message + "; " if message else "") + "; ".join(v.describe() for v in viol)
    return Stage2Result(
        r=r,
        gamma=gamma,
        deviation=dev1,
        cost_initial=cost0,
        cost_final=cost1,
        objective_initial=obj0,
        objective_final=obj1,
        lower_bound=lb,
        slack_sum=slack1,
        penalty_m=penalty_m,
        status=ipopt.windows_status(statuses),
        seconds=time.perf_counter() - t_start,
        success=not viol,
        improved=improved,
        message=message,
        iterations=iters_total,
        windows=n_windows,
        window_status=statuses,
        windows_beside=n_ahead,
    )
