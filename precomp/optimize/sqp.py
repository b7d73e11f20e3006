"""Stage 2's Gauss-Newton SQP backend (``[stage2] solver = "sqp"``): one sparse convex QP per iteration.

The window's problem (:class:`precomp.optimize.stage2._WindowNLP`) has a quadratic objective with a constant
Hessian, linear rows, and one nonlinear constraint, e = F(δr), the models' outputs. The networks are
piecewise linear, so linearising F at the current iterate (its banded Jacobian, evaluated batched) gives a
convex QP whose solution is the Gauss-Newton step; the QP is solved by OSQP (set up once per window: only the
Jacobian's values and the bounds change, and each QP starts from the previous one's primal and dual).
Each step is accepted only if the true model (F evaluated at the new reference) lowers the penalised
objective and keeps r and γ admissible; otherwise it is halved, and a box trust region on the change of δr
shrinks. It stops when two accepted steps together improve the objective by less than ``sqp_rtol`` (relative), at
``sqp_max_iter`` iterations, or when the trust region has shrunk below a nanometre.

Status names: "Solve_Succeeded" (converged), "Maximum_Iterations_Exceeded", "Search_Direction_Becomes_Too_Small"
(no admissible descent left), as IPOPT's, so :func:`precomp.optimize.ipopt.windows_status` reads both.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import scipy.sparse as sps

from precomp._workers import interruptible

if TYPE_CHECKING:
    from precomp.optimize.stage2 import _WindowNLP

_MIN_RADIUS_UM = 1e-3  # a nanometre: below it no step changes the reference
_GAIN_STEPS = 2  # the convergence test's span of accepted steps
_OSQP_SIGINT = 10  # OSQP's status_val when a Ctrl-C stopped the solve (osqp.constant("OSQP_SIGINT"))


class _QP:
    """The window's QP, set up once: min ½ xᵀHx + qᵀx s.t. lba ≤ Ĝ x ≤ uba, lbx ≤ x ≤ ubx.

    Ĝ is g's Jacobian with the models' band cut to its ``sqp_band_samples`` most recent inputs (all of it when
    0): the KKT factorization OSQP redoes for every new Jacobian costs about the band's width squared, and the
    response to inputs further back is a few per cent of it. What the cut leaves out enters the linear cost as
    the adjoint correction (G − Ĝ)ᵀ y of the previous QP's multipliers y, so that a fixed point of the iteration
    is a stationary point of the full Gauss-Newton problem (an inexact-Jacobian SQP with adjoint correction).
    OSQP keeps its factorization's symbolic part and the problem's scaling between the SQP's QPs; each QP only
    updates Ĝ's values, the bounds and the linear cost, and starts from the previous QP's primal and dual.
    """

    def __init__(self, nlp: _WindowNLP, a_values: np.ndarray) -> None:
        import osqp

        cfg, con = nlp.pb.cfg, nlp.con
        self.nx, self.ng = con.nx, con.ng
        self.indptr, self.indices = con.indptr, con.indices
        self.q = nlp.linear_cost
        self.keep = _band_mask(con.indptr, con.indices, nlp.L, cfg.sqp_band_samples)
        self.cut = not bool(np.all(self.keep))
        kept = sps.csc_matrix((np.ones(len(a_values)), con.indices, con.indptr), (con.ng, con.nx), copy=True)
        kept.data = self.keep.astype(float)
        kept.eliminate_zeros()  # in place: hence the copy, which leaves con's pattern alone
        # [Ĝ; I] with a fixed pattern; tag each entry to find where Ĝ's values land after the stacking
        tags = kept.copy()
        tags.data = np.arange(1, kept.nnz + 1, dtype=float)
        stacked = sps.vstack([tags, sps.identity(self.nx, format="csc") * -1.0]).tocsc()
        stacked.sort_indices()
        self.slots = np.flatnonzero(stacked.data > 0)
        self.order = stacked.data[self.slots].astype(np.int64) - 1
        self.data = np.where(stacked.data > 0, 0.0, 1.0)
        self.data[self.slots] = a_values[self.keep][self.order]
        self.A = sps.csc_matrix((self.data.copy(), stacked.indices, stacked.indptr), stacked.shape)
        self.y: np.ndarray | None = None  # the last QP's multipliers: the next QP starts from them
        self.solver = osqp.OSQP()
        inf = np.full(self.ng + self.nx, np.inf)
        self.solver.setup(
            P=sps.triu(nlp.hessian, format="csc"),
            q=self.q,
            A=self.A,
            l=-inf,
            u=inf,
            eps_abs=cfg.qp_tol,
            eps_rel=cfg.qp_tol,
            max_iter=cfg.qp_max_iter,
            polishing=False,  # the step is checked on the true models anyway; polishing cost a factorization
            verbose=False,
        )

    def solve(
        self,
        a_values: np.ndarray | None,
        lba: np.ndarray,
        uba: np.ndarray,
        lbx: np.ndarray,
        ubx: np.ndarray,
        x0: np.ndarray,
    ) -> tuple[np.ndarray, bool]:
        """The QP's minimiser for g's Jacobian values ``a_values`` (its full pattern; None: the last QP's, only the
        bounds change, so OSQP keeps its factorization) and these bounds about the iterate ``x0`` (lba/uba already
        hold Ĝ x0, as the constraint's linearisation there needs), and whether OSQP says it converged."""
        update: dict[str, np.ndarray] = {"l": np.concatenate([lba, lbx]), "u": np.concatenate([uba, ubx])}
        if a_values is not None:
            self.data[self.slots] = a_values[self.keep][self.order]
            update["Ax"] = self.data
            if self.cut and self.y is not None:
                update["q"] = self.q + self.rest(a_values).T @ self.y[: self.ng]
        self.solver.update(**update)
        if self.y is None:
            self.solver.warm_start(x=x0)
        else:
            self.solver.warm_start(x=x0, y=self.y)
        with interruptible():
            res = self.solver.solve(raise_error=False)  # a failed QP is a rejected step, not an exception
        if res.info.status_val == _OSQP_SIGINT:  # OSQP catches Ctrl-C itself: stop, as for any other Ctrl-C
            raise KeyboardInterrupt
        converged = res.info.status_val in (1, 2)  # solved, solved inaccurate
        if converged:
            self.y = res.y
        return np.asarray(res.x, dtype=float), converged

    def matrix(self, a_values: np.ndarray) -> sps.csc_matrix:
        """Ĝ as a scipy matrix: g's Jacobian with the models' band cut (the QP's constraint matrix)."""
        return sps.csc_matrix((np.where(self.keep, a_values, 0.0), self.indices, self.indptr), (self.ng, self.nx))

    def rest(self, a_values: np.ndarray) -> sps.csc_matrix:
        """G − Ĝ: the part of the models' band the QP leaves out."""
        return sps.csc_matrix((np.where(self.keep, 0.0, a_values), self.indices, self.indptr), (self.ng, self.nx))


def _band_mask(indptr: np.ndarray, indices: np.ndarray, L: int, band: int) -> np.ndarray:
    """Which of g's Jacobian entries the QP keeps: all but the models' entries with an input more than ``band``
    samples before the output (rows and columns below 2L are the models' e − F(δr) against δr, axis by axis)."""
    rows = np.asarray(indices, dtype=np.int64)
    cols = np.repeat(np.arange(len(indptr) - 1, dtype=np.int64), np.diff(indptr))
    if band <= 0:
        return np.ones(len(rows), dtype=bool)
    model = (rows < 2 * L) & (cols < 2 * L)
    return ~model | ((rows % L) - (cols % L) <= band)


def _tightened_step(
    nlp: _WindowNLP,
    qp: _QP,
    a_values: np.ndarray,
    lba: np.ndarray,
    uba: np.ndarray,
    lbx: np.ndarray,
    ubx: np.ndarray,
    x: np.ndarray,
) -> tuple[np.ndarray, np.ndarray | None]:
    """(the QP's solution, its lifted x through the true models or None), the QP solved again (at most
    ``sqp_resolves`` times, same factorization: only bounds change) with the linear rows the step breaks
    tightened by their excess. r's limit rows: OSQP meets its constraints only to its tolerance, more than the
    half margin r may use on a binding limit (r's rows are linear in δr: the QP's excess is the step's). γ's
    bound rows: the true models' γ differs from the linearisation's, and a step beyond what admissible() allows
    would be refused; the excess measured on the models is taken off those rows' bounds."""
    on_r = nlp.on_input
    rows = 2 * nlp.L + np.arange(len(on_r))  # the linear rows' places in g
    lba, uba = lba.copy(), uba.copy()
    y, _ = qp.solve(a_values, lba, uba, lbx, ubx, x)
    if not np.all(np.isfinite(y)):
        return y, None
    lifted = nlp.lift(y[: nlp.i_e])
    for _ in range(nlp.pb.cfg.sqp_resolves):
        v, excess = nlp.linear_excess(lifted)
        bad = np.zeros(len(on_r), dtype=bool)
        bad[on_r] = excess[on_r] > 0.5 * nlp.r_allow
        bad[~on_r] = excess[~on_r] > nlp.allowed
        if not bad.any():
            break
        shift = np.where(on_r, 2.0, 1.0)[bad] * excess[bad]
        upper = (v > nlp.ub_lin)[bad]
        uba[rows[bad][upper]] -= shift[upper]
        lba[rows[bad][~upper]] += shift[~upper]
        crossed = lba > uba  # a row tightened past its other bound: pinned between them (OSQP refuses l > u)
        lba[crossed] = uba[crossed] = 0.5 * (lba[crossed] + uba[crossed])
        tightened, _ = qp.solve(None, lba, uba, lbx, ubx, x)
        if not np.all(np.isfinite(tightened)):  # the tightened QP failed: the last step solved stands
            break
        y, lifted = tightened, nlp.lift(tightened[: nlp.i_e])
    return y, lifted


def solve(nlp: _WindowNLP) -> tuple[np.ndarray, str, int]:
    """(best admissible x, status, iterations) of the window's Gauss-Newton SQP from its warm start."""
    cfg = nlp.pb.cfg
    x, value = nlp.x0.copy(), nlp.track.value
    qp = _QP(nlp, nlp.con.jac_values(x))
    radius = cfg.sqp_trust_um
    status, iterations = "Maximum_Iterations_Exceeded", 0
    accepted_values = [value]
    n_dr = nlp.i_e
    while iterations < cfg.sqp_max_iter:
        iterations += 1
        if nlp.on_iter is not None:
            nlp.on_iter()
        g, a_values = nlp.con.g(x), nlp.con.jac_values(x)
        Ax = qp.matrix(a_values) @ x
        lbx, ubx = nlp.lbx.copy(), nlp.ubx.copy()
        lbx[:n_dr] = np.maximum(lbx[:n_dr], x[:n_dr] - radius)
        ubx[:n_dr] = np.minimum(ubx[:n_dr], x[:n_dr] + radius)
        lbx[:n_dr] = np.minimum(lbx[:n_dr], ubx[:n_dr])  # an iterate past a bound by the QP's tolerance: no l > u
        y, lifted = _tightened_step(nlp, qp, a_values, nlp.lbg - g + Ax, nlp.ubg - g + Ax, lbx, ubx, x)
        step = y[:n_dr] - x[:n_dr]
        if not np.all(np.isfinite(step)):
            status = "Search_Direction_Becomes_Too_Small"
            break
        accepted = None
        for alpha in (1.0, 0.5, 0.25):
            candidate = lifted if alpha == 1.0 and lifted is not None else nlp.lift(x[:n_dr] + alpha * step)
            val, ok = nlp.admissible(candidate)
            if ok and val < value:
                accepted = (candidate, val, alpha)
                break
        if accepted is None:
            radius = 0.25 * min(radius, float(np.max(np.abs(step), initial=0.0)))
            if radius < _MIN_RADIUS_UM:
                status = "Search_Direction_Becomes_Too_Small"
                break
            continue
        candidate, val, alpha = accepted
        accepted_values.append(val)
        x, value = candidate, val
        if alpha == 1.0 and float(np.max(np.abs(step), initial=0.0)) >= 0.99 * radius:
            radius *= 2.0  # a full step to the trust region's edge: let the next one go further
        # converged when the last _GAIN_STEPS accepted steps together gained less than sqp_rtol (one small
        # step is not enough: a step cut short by the trust region or by a rejected γ bound gains little)
        if len(accepted_values) > _GAIN_STEPS:
            before = accepted_values[-1 - _GAIN_STEPS]
            if (before - val) / max(abs(val), 1e-300) < cfg.sqp_rtol:
                status = "Solve_Succeeded"
                break
    nlp.track.iterations += iterations
    if value < nlp.track.value:
        nlp.track.x, nlp.track.value = x, value
    return nlp.track.x, status, iterations
