"""Contour deviation and the paper's L1, L2, L∞ norms (eq. 11).

For every output sample γ_i the deviation is the exact Euclidean distance to the
target geometry Ξ at full resolution: the distance to the nearest point on the
contour's segments (not to sample points). Distances are in m.

The search is exact and vectorised. Long segments are split into pieces no
longer than ``h`` (exact: the distance to a segment is the minimum over its
pieces) and a k-d tree indexes the piece midpoints. A point is settled by its k
nearest midpoints (k = 8, then 32) once its best exact distance is at most
``(distance to the k-th nearest midpoint) − h/2``, a lower bound for every other
piece. The few points left (far from the contour compared with the segment
length) are compared with every piece whose midpoint lies within ``u + h/2`` of
them, u being their best distance so far (a piece nearer than u must have its
midpoint there), or with all pieces when that ball holds a quarter of them or more
(e.g. the centre of a finely drawn circle). Memory stays bounded by chunking.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from precomp.errors import PrecompError

if TYPE_CHECKING:
    from precomp.trajectory import Trajectory

# candidates evaluated per chunk (points × k): bounds memory to some tens of MB
_CHUNK_ELEMENTS = 1 << 21
# candidates per round of the k-nearest search; most points near the contour settle in the first
_LADDER = (8, 32)


@dataclass(frozen=True)
class ContourMetrics:
    """The paper's normalised deviation norms (eq. 11) in m, and the trajectory time in s."""

    l1_m: float
    l2_m: float
    linf_m: float
    time_s: float | None

    def to_um_dict(self) -> dict[str, float | None]:
        """``{"time_s", "l1_um", "l2_um", "linf_um"}`` with the norms in µm (time in s)."""
        return {
            "time_s": self.time_s,
            "l1_um": self.l1_m * 1e6,
            "l2_um": self.l2_m * 1e6,
            "linf_um": self.linf_m * 1e6,
        }

    def norms_um(self) -> dict[str, float]:
        """``{"l1_um", "l2_um", "linf_um"}``: the norms in µm, as the reports give them."""
        return {"l1_um": self.l1_m * 1e6, "l2_um": self.l2_m * 1e6, "linf_um": self.linf_m * 1e6}

    def improvement_pct(self, baseline: ContourMetrics) -> dict[str, float]:
        """``{"l1", "l2", "linf"}``: 100 · (baseline − self) / baseline per norm, % (the paper's improvement)."""
        pairs = {
            "l1": (self.l1_m, baseline.l1_m),
            "l2": (self.l2_m, baseline.l2_m),
            "linf": (self.linf_m, baseline.linf_m),
        }
        return {k: 100.0 * (b - m) / b for k, (m, b) in pairs.items()}


@dataclass(frozen=True)
class Closest:
    """For each query point: distance to the target (m), arc length of the closest point (m), contour index.

    ``progress_m`` is measured along the closest point's own contour from that
    contour's first point; ``contour_index`` says which contour (in input order).
    """

    distance_m: np.ndarray
    progress_m: np.ndarray
    contour_index: np.ndarray


@dataclass(frozen=True)
class SegmentIndex:
    """The target contours as pieces of bounded length with a k-d tree on their midpoints (reusable)."""

    a: np.ndarray  # (P, 2) piece starts, m
    d: np.ndarray  # (P, 2) piece vectors end - start, m
    len2: np.ndarray  # (P,) squared piece lengths, m²
    s0: np.ndarray  # (P,) arc length of the piece start on its contour, m
    contour: np.ndarray  # (P,) contour index
    lengths: np.ndarray  # (n_contours,) contour lengths, m
    half_max: float  # half the longest piece, m
    tree: Any  # scipy.spatial.cKDTree over piece midpoints

    @property
    def n_pieces(self) -> int:
        """Number of pieces in the index."""
        return self.a.shape[0]


def segment_sets(contours: Any) -> list[tuple[np.ndarray, np.ndarray]]:
    """Normalise target geometry to a list of (starts (K,2), ends (K,2)) segment arrays in m.

    Accepts a part (anything with ``.contours``), a contour (anything with
    ``.segments()``), a closed polyline as a (K, 2) array, a tuple ``(starts,
    ends)`` of two (K, 2) arrays, or a list of any of these.
    """
    if hasattr(contours, "contours"):
        return segment_sets(list(contours.contours))
    if hasattr(contours, "segments"):
        starts, ends = contours.segments()
        return [_checked_segments(starts, ends)]
    if isinstance(contours, np.ndarray):
        pts = _checked_points(contours, "contour polyline")
        return [_checked_segments(pts, np.roll(pts, -1, axis=0))]
    if isinstance(contours, tuple) and len(contours) == 2 and all(isinstance(c, np.ndarray) for c in contours):
        if contours[0].shape == contours[1].shape and contours[0].ndim == 2:
            return [_checked_segments(*contours)]
    if isinstance(contours, (list, tuple)):
        out: list[tuple[np.ndarray, np.ndarray]] = []
        for c in contours:
            out.extend(segment_sets(c))
        if not out:
            raise PrecompError("metrics: no target contour given")
        return out
    raise PrecompError(f"metrics: cannot use {type(contours).__name__} as target geometry")


def _checked_points(points: Any, what: str) -> np.ndarray:
    pts = np.asarray(points, dtype=float)
    if pts.ndim != 2 or pts.shape[1] != 2 or pts.shape[0] < 1:
        raise PrecompError(f"metrics: {what} must be an M x 2 array in m, got shape {pts.shape}")
    if not np.all(np.isfinite(pts)):
        raise PrecompError(f"metrics: {what} has NaN or infinite values")
    return pts


def _checked_segments(starts: Any, ends: Any) -> tuple[np.ndarray, np.ndarray]:
    a = _checked_points(starts, "segment starts")
    b = _checked_points(ends, "segment ends")
    if a.shape != b.shape:
        raise PrecompError(f"metrics: segment starts {a.shape} and ends {b.shape} differ in shape")
    return a, b


def build_index(contours: Any) -> SegmentIndex:
    """Split the target's segments into pieces of bounded length and index their midpoints."""
    from scipy.spatial import cKDTree

    sets = segment_sets(contours)
    a = np.concatenate([s for s, _ in sets])
    b = np.concatenate([e for _, e in sets])
    seg_len = np.hypot(*(b - a).T)
    cid = np.concatenate([np.full(len(s), i) for i, (s, _) in enumerate(sets)])
    lengths = np.array([np.hypot(*(e - s).T).sum() for s, e in sets])
    # arc length at each segment start, restarting at 0 on every contour
    cum = np.cumsum(seg_len) - seg_len
    first = np.concatenate([[0], np.cumsum([len(s) for s, _ in sets])[:-1]])
    s_seg = cum - cum[first][cid]

    h = _piece_length(seg_len)
    n_pieces = np.maximum(1, np.ceil(seg_len / h - 1e-12)).astype(np.int64) if h > 0 else np.ones(len(a), np.int64)
    parent = np.repeat(np.arange(len(a)), n_pieces)
    j = np.arange(parent.size) - np.repeat(np.cumsum(n_pieces) - n_pieces, n_pieces)
    frac0 = j / n_pieces[parent]
    frac1 = (j + 1) / n_pieces[parent]
    vec = b[parent] - a[parent]
    pa = a[parent] + frac0[:, None] * vec
    pb = a[parent] + frac1[:, None] * vec
    pd = pb - pa
    len2 = np.einsum("ij,ij->i", pd, pd)
    return SegmentIndex(
        a=pa,
        d=pd,
        len2=len2,
        s0=s_seg[parent] + frac0 * seg_len[parent],
        contour=cid[parent],
        lengths=lengths,
        half_max=0.5 * float(np.sqrt(len2.max())),
        tree=cKDTree(0.5 * (pa + pb)),
    )


def _piece_length(seg_len: np.ndarray) -> float:
    """Longest piece allowed: twice the median segment, raised so that there are at most 5× as many pieces."""
    positive = seg_len[seg_len > 0]
    if positive.size == 0:
        return 0.0
    h = 2.0 * float(np.median(positive))
    return max(h, float(positive.sum()) / (4 * seg_len.size))


def closest(points: Any, contours: Any, workers: int = 1) -> Closest:
    """Exact distance (m) from each point (M × 2, m) to the target, with the closest point's progress and contour.

    ``contours`` is anything :func:`segment_sets` accepts, or a prebuilt
    :class:`SegmentIndex`. ``workers`` is passed to the k-d tree query.
    """
    pts = _checked_points(points, "output points")
    index = contours if isinstance(contours, SegmentIndex) else build_index(contours)
    m = pts.shape[0]
    best_d2 = np.full(m, np.inf)
    best_piece = np.zeros(m, dtype=np.int64)
    best_t = np.zeros(m)
    todo = np.arange(m)
    for k in _LADDER:
        k = min(k, index.n_pieces)
        settled = np.zeros(todo.size, dtype=bool)
        step = max(1, _CHUNK_ELEMENTS // k)
        for lo in range(0, todo.size, step):
            sel = todo[lo : lo + step]
            best_d2[sel], best_piece[sel], best_t[sel], settled[lo : lo + step] = _nearest_k(
                pts[sel], index, k, workers
            )
        todo = todo[~settled]
        if not todo.size:
            break
    if todo.size:
        _settle_in_ball(pts, todo, index, best_d2, best_piece, best_t, workers)
    progress = index.s0[best_piece] + best_t * np.sqrt(index.len2[best_piece])
    return Closest(np.sqrt(best_d2), progress, index.contour[best_piece])


def _nearest_k(p: np.ndarray, index: SegmentIndex, k: int, workers: int) -> tuple[np.ndarray, ...]:
    """Best exact squared distance among the k nearest pieces, its piece and parameter, and whether it is proven."""
    if k >= index.n_pieces:
        d2, piece, t = _exact(p, index, np.broadcast_to(np.arange(index.n_pieces), (p.shape[0], index.n_pieces)))
        return d2, piece, t, np.ones(p.shape[0], dtype=bool)
    mid_dist, idx = index.tree.query(p, k=k, workers=workers)
    if k == 1:
        mid_dist, idx = mid_dist[:, None], idx[:, None]
    d2, piece, t = _exact(p, index, idx)
    # every piece outside the candidates has its midpoint at least mid_dist[:, -1] away
    bound = mid_dist[:, -1] - index.half_max
    return d2, piece, t, (bound > 0) & (np.sqrt(d2) <= bound)


def _settle_in_ball(
    pts: np.ndarray,
    todo: np.ndarray,
    index: SegmentIndex,
    best_d2: np.ndarray,
    best_piece: np.ndarray,
    best_t: np.ndarray,
    workers: int,
) -> None:
    """Finish the points ``todo``: compare each with every piece that could beat its best distance u so far."""
    # every piece closer than u has its midpoint within u + h/2 (the bound is met with equality at worst)
    radius = np.zeros(pts.shape[0])
    radius[todo] = (np.sqrt(best_d2[todo]) + index.half_max) * (1 + 1e-9) + 1e-15
    counts = np.asarray(index.tree.query_ball_point(pts[todo], radius[todo], return_length=True, workers=workers))
    brute = 4 * counts >= index.n_pieces
    # points whose ball holds a quarter of the pieces or more (far from the contour): compare with all
    every_point = todo[brute]
    step = max(1, _CHUNK_ELEMENTS // index.n_pieces)
    for lo in range(0, every_point.size, step):
        sel = every_point[lo : lo + step]
        every = np.broadcast_to(np.arange(index.n_pieces), (sel.size, index.n_pieces))
        best_d2[sel], best_piece[sel], best_t[sel] = _exact(pts[sel], index, every)
    # the others: exactly the pieces in their ball, in chunks of bounded total size
    rest, rest_counts = todo[~brute], counts[~brute]
    cum = np.cumsum(rest_counts)
    lo = 0
    while lo < rest.size:
        done = cum[lo - 1] if lo else 0
        hi = max(lo + 1, int(np.searchsorted(cum, done + _CHUNK_ELEMENTS, side="right")))
        _ball_candidates(pts, rest[lo:hi], radius, index, best_d2, best_piece, best_t, workers)
        lo = hi


def _ball_candidates(
    pts: np.ndarray,
    sel: np.ndarray,
    radius: np.ndarray,
    index: SegmentIndex,
    best_d2: np.ndarray,
    best_piece: np.ndarray,
    best_t: np.ndarray,
    workers: int,
) -> None:
    """Update the best piece of points ``sel`` with every piece whose midpoint lies within ``radius``."""
    lists = index.tree.query_ball_point(pts[sel], radius[sel], workers=workers)
    lens = np.fromiter((len(c) for c in lists), dtype=np.int64, count=sel.size)
    flat = np.fromiter(itertools.chain.from_iterable(lists), dtype=np.int64, count=int(lens.sum()))
    rows = np.repeat(np.arange(sel.size), lens)
    d2, t = _exact_pairs(pts[sel][rows], index, flat)
    # per row: the smallest d2 (sort by row, then distance; take each row's first)
    order = np.lexsort((d2, rows))
    first = order[np.concatenate([[0], np.cumsum(lens)[:-1]])[lens > 0]]
    r = sel[rows[first]]
    better = d2[first] < best_d2[r]
    r, first = r[better], first[better]
    best_d2[r], best_piece[r], best_t[r] = d2[first], flat[first], t[first]


def _exact_pairs(p: np.ndarray, index: SegmentIndex, piece: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Squared distance (m²) from each point p[i] to piece[i], and the parameter t in [0, 1] of the closest point."""
    a, d, len2 = index.a[piece], index.d[piece], index.len2[piece]
    r = p - a
    with np.errstate(invalid="ignore", divide="ignore"):
        t = np.where(len2 > 0, np.einsum("ij,ij->i", r, d) / len2, 0.0)
    np.clip(t, 0.0, 1.0, out=t)
    e = r - t[:, None] * d
    return np.einsum("ij,ij->i", e, e), t


def _exact(p: np.ndarray, index: SegmentIndex, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Exact squared distance (m²) from each point to its nearest piece among the row ``idx[i]``.

    Returns the squared distance, the piece and the parameter t in [0, 1] of the closest point on it.
    """
    ax, ay = index.a[idx, 0], index.a[idx, 1]
    dx, dy = index.d[idx, 0], index.d[idx, 1]
    len2 = index.len2[idx]
    rx = p[:, 0:1] - ax
    ry = p[:, 1:2] - ay
    with np.errstate(invalid="ignore", divide="ignore"):
        t = np.where(len2 > 0, (rx * dx + ry * dy) / len2, 0.0)
    np.clip(t, 0.0, 1.0, out=t)
    ex = rx - t * dx
    ey = ry - t * dy
    d2 = ex * ex + ey * ey
    j = np.argmin(d2, axis=1)
    rows = np.arange(p.shape[0])
    return d2[rows, j], idx[rows, j], t[rows, j]


def deviation(points: Any, contours: Any, return_progress: bool = False, workers: int = 1) -> Any:
    """Exact distance (M,) in m from each output sample (M × 2, m) to the nearest target contour segment.

    With ``return_progress`` also returns the arc length (m) of the closest point
    along its contour: ``(distance_m, progress_m)``.
    """
    c = closest(points, contours, workers=workers)
    return (c.distance_m, c.progress_m) if return_progress else c.distance_m


def norms(distance_m: np.ndarray, time_s: float | None = None) -> ContourMetrics:
    """Mean, RMS and maximum of deviations (eq. 11a–c), in m."""
    d = np.asarray(distance_m, dtype=float)
    if d.size == 0:
        raise PrecompError("metrics: no output samples")
    return ContourMetrics(
        l1_m=float(d.mean()),
        l2_m=float(math.sqrt(float(np.mean(d * d)))),
        linf_m=float(d.max()),
        time_s=None if time_s is None else float(time_s),
    )


def l1_l2_linf(output: Trajectory | np.ndarray, contours: Any, time_s: float | None = None) -> ContourMetrics:
    """Eq. (11) for an output trajectory (or M × 2 array, m) against the target contours.

    ``time_s`` defaults to the trajectory's duration (first to last sample); for a
    bare array it stays ``None`` unless given.
    """
    if hasattr(output, "r"):
        points = output.r
        if time_s is None:
            time_s = output.duration_s
    else:
        points = output
    return norms(deviation(points, contours), time_s)
