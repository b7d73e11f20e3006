"""Parts from SVG files: closed contours in metres, arc-length sampling, tangent angles and curvature.

An SVG part is read with trimesh (``trimesh.load_path``), which parses the path data, shapes and transforms.
The curve entities it returns (lines, quadratic/cubic Béziers, circular arcs) are then discretised here,
not with trimesh's ``discrete`` polylines (whose resolution is global and not uniform in arc length): every
curve is cut into pieces of equal arc length whose chord error stays below ``chord_error_nm`` of
``geometry_config.toml`` (default 2 nm) and no piece is longer than ``max_segment_mm`` (default 0.1 mm).
That polyline is the contour "at full resolution" that metrics measure deviations from.

Conventions (all SI inside):

* Units: the root element's ``width``/``height``/``viewBox`` give the size of one user unit (mm, cm, in,
  px at 96 dpi, pt, pc, Q; a number without unit means mm). With a viewBox, one user unit is
  width / viewBox-width (uniform "meet" scaling unless ``preserveAspectRatio="none"``); without one,
  coordinates are in the unit of ``width`` (mm if it has none or there is no width).
* Axes: SVG's y points down; contours are returned with y up.
* Orientation: outer contours counter-clockwise, holes (contours nested in an odd number of others)
  clockwise. A reversed contour keeps its first point.
* Start: every contour starts at its subpath's own first point (the ``M`` of the path data, the
  origin of a ``rect``, ...), not wherever trimesh's graph traversal would start.
* Placement: the centre of the part's bounding box goes to ``origin_m`` (default: the centre of the
  machine's workspace when its limits are given, else (0, 0)).
"""

from __future__ import annotations

import functools
import io
import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from precomp import _config
from precomp.errors import PrecompError

if TYPE_CHECKING:
    from precomp.trajectory import Limits

CONFIG_PATH = Path(__file__).with_name("geometry_config.toml")
GEOMETRY_DIRS = (
    Path(__file__).resolve().parent.parent / "geometries",  # a source checkout
    Path(__file__).resolve().parent / "_bundled" / "geometries",  # an installed wheel
)

# trimesh copies attributes in its XML namespace into each entity's metadata; we tag every <path>
# with its index so that entities can be traced back to the element they came from.
_TRIMESH_NS = "https://github.com/mikedh/trimesh"
_SOURCE_KEY = "PRECOMP_SOURCE"  # upper case: trimesh lstrip()s the namespace's characters from the key
# mm per unit; a number without unit is mm (a project rule; SVG itself would say px)
_SVG_UNITS_MM = {"": 1.0, "mm": 1.0, "cm": 10.0, "q": 0.25, "in": 25.4, "px": 25.4 / 96, "pt": 25.4 / 72}
_SVG_UNITS_MM["pc"] = 25.4 / 6
_LENGTH_RE = re.compile(r"^\s*([+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?)\s*([A-Za-z%]*)\s*$")
_SHAPE_TAGS = ("circle", "rect", "line", "polyline", "polygon")


@dataclass(frozen=True)
class ResolutionSettings:
    """``geometry_config.toml [resolution]``: the full-resolution polyline's chord error (nm), longest piece (mm)
    and most pieces per curve."""

    chord_error_nm: float
    max_segment_mm: float
    max_pieces_per_curve: int


@dataclass(frozen=True)
class ClosureSettings:
    """``geometry_config.toml [closure]``: the largest gap (mm) between a subpath's end and start that closes it."""

    tolerance_mm: float


@dataclass(frozen=True)
class GeometrySettings:
    """All of ``geometry_config.toml``."""

    resolution: ResolutionSettings
    closure: ClosureSettings

    @classmethod
    def load(cls, path: str | Path = CONFIG_PATH) -> GeometrySettings:
        """The settings of ``path`` (default: the package's ``geometry_config.toml``), validated."""
        return _config.load(cls, path)

    def validate(self) -> None:
        """Refuse values that cannot work, in one line."""
        res = self.resolution
        if not (res.chord_error_nm > 0 and res.max_segment_mm > 0 and res.max_pieces_per_curve >= 1):
            raise PrecompError("geometry_config.toml [resolution]: every value must be positive")
        if self.closure.tolerance_mm < 0:
            tol = self.closure.tolerance_mm
            raise PrecompError(f"geometry_config.toml [closure]: tolerance_mm must be >= 0, got {tol}")


@functools.cache
def geometry_config() -> GeometrySettings:
    """The settings of ``geometry_config.toml`` (read once)."""
    return GeometrySettings.load()


# --------------------------------------------------------------------------- types


@dataclass(frozen=True, eq=False)
class ContourSamples:
    """N points equally spaced in arc length along a contour, starting at its first point.

    ``s`` (N,) arc length in m; ``xy`` (N, 2) in m; ``alpha`` (N,) tangent angle of eq. (6) in rad
    (direction of increasing s, measured from the x axis, unwrapped so it is continuous along the
    contour); ``curvature`` (N,) in 1/m, signed (positive turning left), defined as the turning of the
    tangent over the window [s - h/2, s + h/2] divided by the spacing h: it equals the geometric
    curvature on smooth curves, and a sharp corner of turning angle θ shows as θ / h at the sample
    nearest to it. Over the whole contour, sum(curvature) · h = ±2π. ``spacing_m`` is h = length / N.
    """

    s: np.ndarray
    xy: np.ndarray
    alpha: np.ndarray
    curvature: np.ndarray
    spacing_m: float

    @property
    def n(self) -> int:
        """Number of samples."""
        return self.s.shape[0]

    @property
    def tangent(self) -> np.ndarray:
        """(N, 2) unit tangents (local x axis of eq. 6)."""
        return np.column_stack([np.cos(self.alpha), np.sin(self.alpha)])

    @property
    def normal(self) -> np.ndarray:
        """(N, 2) unit normals pointing to the port (left) side (local y axis of eq. 6)."""
        return np.column_stack([-np.sin(self.alpha), np.cos(self.alpha)])


@dataclass(frozen=True, eq=False)
class Contour:
    """A closed polyline in m at full resolution; the closing segment (last point to first) is implicit.

    ``points[0]`` is the SVG subpath's own first point. Outer contours run counter-clockwise, holes
    clockwise.
    """

    points: np.ndarray
    name: str = ""
    is_hole: bool = False

    def __post_init__(self) -> None:
        pts = np.asarray(self.points, dtype=float)
        if pts.ndim != 2 or pts.shape[1] != 2 or pts.shape[0] < 3:
            raise PrecompError(f"contour {self.name}: needs at least 3 points (K x 2), got shape {pts.shape}")
        pts = np.ascontiguousarray(pts)
        pts.setflags(write=False)
        object.__setattr__(self, "points", pts)

    @functools.cached_property
    def _seg(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        start = self.points
        end = np.roll(self.points, -1, axis=0)
        seg_len = np.hypot(*(end - start).T)
        cum = np.concatenate([[0.0], np.cumsum(seg_len)])
        return start, end, seg_len, cum

    @property
    def length(self) -> float:
        """Perimeter in m, closing segment included."""
        return float(self._seg[3][-1])

    @property
    def signed_area(self) -> float:
        """Signed area in m² (positive for counter-clockwise)."""
        x, y = self.points.T
        return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y))

    def segments(self) -> tuple[np.ndarray, np.ndarray]:
        """(K, 2) segment starts and (K, 2) segment ends in m, the closing segment included (last)."""
        start, end, _, _ = self._seg
        return start, end

    def at(self, s: np.ndarray | float) -> np.ndarray:
        """Points (n, 2) in m at arc lengths ``s`` in m (taken modulo the length; s = length is points[0])."""
        s_arr = np.asarray(s, dtype=float)
        start, end, seg_len, cum = self._seg
        sm = np.mod(s_arr.reshape(-1), self.length)
        i = np.clip(np.searchsorted(cum, sm, side="right") - 1, 0, len(seg_len) - 1)
        frac = np.divide(sm - cum[i], seg_len[i], out=np.zeros_like(sm), where=seg_len[i] > 0)
        xy = start[i] + frac[:, None] * (end[i] - start[i])
        return xy[0] if s_arr.ndim == 0 else xy

    @functools.cached_property
    def _turning(self) -> tuple[np.ndarray, np.ndarray, int]:
        """Tangent angle at segment midpoints (unwrapped), midpoint arc lengths, winding number (±1)."""
        start, end, seg_len, cum = self._seg
        d = end - start
        theta = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
        closing = math.remainder(theta[0] - theta[-1], 2 * math.pi)
        winding = round((theta[-1] - theta[0] + closing) / (2 * math.pi))
        s_mid = cum[:-1] + 0.5 * seg_len
        return theta, s_mid, winding

    def tangent_angle(self, s: np.ndarray) -> np.ndarray:
        """Tangent angle in rad at arc lengths ``s`` (m, any real; continuous, grows by 2π·winding per lap).

        Interpolated linearly between the segment directions at the segment midpoints, which is exact
        to second order on smooth curves; at a corner it turns over the two adjacent half-segments.
        """
        theta, s_mid, winding = self._turning
        L = self.length
        s = np.asarray(s, dtype=float)
        lap = np.floor(s / L)
        sm = s - lap * L
        turn = 2 * math.pi * winding
        xp = np.concatenate([[s_mid[-1] - L], s_mid, [s_mid[0] + L]])
        fp = np.concatenate([[theta[-1] - turn], theta, [theta[0] + turn]])
        return np.interp(sm, xp, fp) + lap * turn

    def sample(self, spacing_m: float) -> ContourSamples:
        """N = max(3, round(length / spacing_m)) points equally spaced in arc length from s = 0."""
        if not (spacing_m > 0 and math.isfinite(spacing_m)):
            raise PrecompError(f"contour {self.name}: sample spacing must be positive, got {spacing_m} m")
        n = max(3, round(self.length / spacing_m))
        h = self.length / n
        s = np.arange(n) * h
        alpha = self.tangent_angle(s)
        curvature = (self.tangent_angle(s + 0.5 * h) - self.tangent_angle(s - 0.5 * h)) / h
        return ContourSamples(s=s, xy=self.at(s), alpha=alpha, curvature=curvature, spacing_m=h)


@dataclass(frozen=True, eq=False)
class Part:
    """A part: its closed contours (m, placed in the workspace), a name and the SVG it came from.

    ``contours``: the outer contours first, then the holes, each group in the order of the file.
    """

    contours: list[Contour]
    name: str
    source: Path | None = None
    svg_bytes: bytes | None = None

    @property
    def bounds(self) -> np.ndarray:
        """(2, 2) bounding box [[xmin, xmax], [ymin, ymax]] in m."""
        pts = np.vstack([c.points for c in self.contours])
        return np.array([[pts[:, 0].min(), pts[:, 0].max()], [pts[:, 1].min(), pts[:, 1].max()]])

    @property
    def outer(self) -> Contour:
        """The outer contour enclosing the largest area (the one to trace for a single-contour part)."""
        outers = [c for c in self.contours if not c.is_hole] or self.contours
        return max(outers, key=lambda c: abs(c.signed_area))


# --------------------------------------------------------------------------- loading


def bundled_geometry(name: str) -> Path | None:
    """The path of a bundled part (``"letter_r.svg"`` or ``"letter_r"``), or None."""
    file_name = name if name.lower().endswith(".svg") else f"{name}.svg"
    if Path(file_name).name != file_name:
        return None
    for folder in GEOMETRY_DIRS:
        candidate = folder / file_name
        if candidate.is_file():
            return candidate
    return None


def bundled_geometries() -> list[str]:
    """Names (without .svg) of the bundled parts."""
    names: set[str] = set()
    for folder in GEOMETRY_DIRS:
        if folder.is_dir():
            names.update(p.stem for p in folder.glob("*.svg"))
    return sorted(names)


def load_part(
    path: str | Path,
    origin_m: tuple[float, float] | None = None,
    limits: Limits | None = None,
) -> Part:
    """Load an SVG file as a :class:`Part` (contours in m, y up, bounding-box centre at ``origin_m``).

    ``limits``: the machine whose workspace the placed part must fit (None: placed without a check). Raises
    :class:`PrecompError` for a missing or unparsable file, no closed contour, an
    open path, crossing contours, or a part that does not fit the workspace.
    """
    path = Path(path)
    if not path.is_file():
        raise PrecompError(f"{path}: no such file")
    data = path.read_bytes()
    return part_from_svg(data, name=path.name, source=path, origin_m=origin_m, limits=limits)


def part_from_svg(
    data: bytes,
    name: str = "part.svg",
    source: Path | None = None,
    origin_m: tuple[float, float] | None = None,
    limits: Limits | None = None,
) -> Part:
    """Build a :class:`Part` from SVG bytes; ``name`` labels the contours (``name#i``) and messages."""
    root = _parse_svg(data, name)
    _refuse_unsupported(root, name)
    scale = _user_unit_m(root, name)
    entities, vertices, labels = _trimesh_entities(root, name)
    if not entities:
        raise PrecompError(f"{name}: no closed contour (no path or shape the loader understands){_ignored(root)}")
    # Béziers are affine invariant, so scaling and flipping the control points is exact.
    vertices = vertices * np.array([scale[0], -scale[1]])
    loops, loop_labels = _chain(entities, vertices, labels, name, scale)
    if not loops:
        raise PrecompError(f"{name}: no closed contour (only degenerate paths){_ignored(root)}")
    _check_simple(loops, loop_labels, name, scale)
    holes = _nesting_parity(loops)
    loops = [_orient(p, want_ccw=not hole) for p, hole in zip(loops, holes, strict=True)]
    loops = _place(loops, name, origin_m, limits)
    order = sorted(range(len(loops)), key=lambda i: holes[i])  # outer contours first, each group in file order
    contours = [Contour(loops[k], name=f"{name}#{i}", is_hole=holes[k]) for i, k in enumerate(order)]
    return Part(contours=contours, name=Path(name).stem, source=source, svg_bytes=data)


def _parse_svg(data: bytes, name: str) -> Any:
    from lxml import etree

    try:
        root = etree.fromstring(data, parser=etree.XMLParser(resolve_entities=False, no_network=True, huge_tree=True))
    except (etree.XMLSyntaxError, ValueError) as exc:
        raise PrecompError(f"{name}: not an SVG file (XML parse error: {' '.join(str(exc).split())})") from None
    tag = etree.QName(root).localname if isinstance(root.tag, str) else ""
    if tag != "svg":
        raise PrecompError(f"{name}: not an SVG file (root element is <{tag}>, expected <svg>)")
    return root


def _length_mm(text: str | None, what: str, name: str) -> tuple[float, str] | None:
    """An SVG length attribute as (value in mm, unit); None when absent or relative (%)."""
    if text is None or not text.strip():
        return None
    m = _LENGTH_RE.match(text)
    if m is None:
        raise PrecompError(f"{name}: cannot read the root element's {what}={text!r}")
    value, unit = float(m.group(1)), m.group(2).lower()
    if unit == "%":
        return None
    if unit not in _SVG_UNITS_MM:
        raise PrecompError(f"{name}: unsupported unit {unit!r} in {what}={text!r} (use mm, cm, in, px or pt)")
    if not (value > 0 and math.isfinite(value)):
        raise PrecompError(f"{name}: the root element's {what}={text!r} must be positive")
    return value * _SVG_UNITS_MM[unit], unit


def _user_unit_m(root: Any, name: str) -> tuple[float, float]:
    """Size of one SVG user unit in m along x and y, from the root's width/height/viewBox."""
    width = _length_mm(root.get("width"), "width", name)
    height = _length_mm(root.get("height"), "height", name)
    box = root.get("viewBox")
    if box is None:
        unit = (width or height or (1.0, "mm"))[1]
        s = _SVG_UNITS_MM[unit] * 1e-3
        return s, s
    try:
        vb = [float(v) for v in box.replace(",", " ").split()]
    except ValueError:
        vb = []
    if len(vb) != 4 or not (vb[2] > 0 and vb[3] > 0):
        raise PrecompError(f"{name}: invalid viewBox={box!r} (expected 4 numbers, positive width and height)")
    sx = width[0] / vb[2] if width else None
    sy = height[0] / vb[3] if height else None
    if sx is None and sy is None:
        return 1e-3, 1e-3
    if sx is None or sy is None:
        s = (sx or sy) * 1e-3
        return s, s
    if (root.get("preserveAspectRatio") or "").strip().startswith("none"):
        return sx * 1e-3, sy * 1e-3
    s = min(sx, sy) * 1e-3  # SVG's default xMidYMid meet: uniform scale
    return s, s


def _label(element: Any, index: int) -> str:
    """How messages name an element: its id if it has one, else its kind and index in the document."""
    from lxml import etree

    tag = etree.QName(element).localname
    ident = element.get("id")
    return f"{tag} {ident!r}" if ident else f"{tag} #{index}"


def _trimesh_entities(root: Any, name: str) -> tuple[list[Any], np.ndarray, list[str]]:
    """Parse with trimesh: its curve entities (document order), their vertices (user units), element labels."""
    import trimesh
    from lxml import etree

    flat = _flat_copy(root)  # a private copy to tag, that trimesh's own parser reads back whole
    path_labels = []
    for i, element in enumerate(flat.iter("{*}path")):
        element.set(f"{{{_TRIMESH_NS}}}{_SOURCE_KEY}", str(i))
        path_labels.append(_label(element, i))
    shape_labels = [_label(e, i) for i, e in enumerate(flat.iter(tuple(f"{{*}}{t}" for t in _SHAPE_TAGS)))]
    try:
        loaded = trimesh.load_path(io.BytesIO(etree.tostring(flat)), file_type="svg", process=False)
    except Exception as exc:  # trimesh raises many kinds on malformed path data
        detail = " ".join(str(exc).split())[:300]
        raise PrecompError(f"{name}: cannot read the SVG's paths ({type(exc).__name__}: {detail})") from None
    if not isinstance(loaded, trimesh.path.Path2D):
        raise PrecompError(f"{name}: expected one 2D drawing, got a {type(loaded).__name__}")
    entities = list(loaded.entities)
    labels, n_shape = [], 0
    for e in entities:
        src = e.metadata.get(_SOURCE_KEY)
        if src is not None:
            labels.append(path_labels[int(src)])
        else:  # shapes carry no metadata; trimesh appends them after all paths, in document order
            labels.append(shape_labels[n_shape] if n_shape < len(shape_labels) else f"shape #{n_shape}")
            n_shape += 1
    return entities, np.asarray(loaded.vertices, dtype=float).reshape(-1, 2), labels


def _flat_copy(root: Any) -> Any:
    """A one-level copy of the document for trimesh: the root's attributes, then every path and shape in document
    order, each with the transforms of all its ancestors (outermost first) in its own ``transform``.

    trimesh re-parses what it is given with its own parser (entities resolved, depth limited to 256) and follows
    only 10 ancestors' transforms; the copy holds no text, no entity and no nesting, so neither matters.
    """
    from lxml import etree

    flat = etree.Element(root.tag, nsmap=root.nsmap)
    for key, value in root.attrib.items():
        flat.set(key, value)
    wanted = {"path", *_SHAPE_TAGS}
    for element in root.iter("{*}*"):
        if element is root or etree.QName(element).localname not in wanted:
            continue
        chain = [a.get("transform") for a in element.iterancestors() if a is not root]
        transforms = [t for t in (*reversed(chain), element.get("transform")) if t and t.strip()]
        copy = etree.SubElement(flat, element.tag)
        for key, value in element.attrib.items():
            copy.set(key, value)
        if transforms:
            copy.set("transform", _composed(transforms))
    return flat


def _composed(transforms: list[str]) -> str:
    """One ``matrix(...)`` for a list of SVG transform attributes, outermost first (trimesh parses each)."""
    from trimesh.path.exchange.svg_io import transform_to_matrices

    m = np.eye(3)
    for text in transforms:
        for t in transform_to_matrices(text):
            m = m @ t
    a, c, e, b, d, f = m[0, 0], m[0, 1], m[0, 2], m[1, 0], m[1, 1], m[1, 2]
    return "matrix(" + ",".join(repr(float(v)) for v in (a, b, c, d, e, f)) + ")"


def _refuse_unsupported(root: Any, name: str) -> None:
    """Refuse what trimesh would drop or get wrong silently: ellipses, <use>, rounded rects, elliptical arcs."""
    from svg.path import Arc, parse_path

    for i, element in enumerate(root.iter("{*}ellipse", "{*}use")):
        raise PrecompError(f"{name}: {_label(element, i)} is not supported (convert it to a path)")
    for i, element in enumerate(root.iter("{*}rect")):
        for radius in (element.get("rx"), element.get("ry")):
            m = _LENGTH_RE.match(radius or "")
            if m and float(m.group(1)) > 0:
                raise PrecompError(f"{name}: {_label(element, i)} has rounded corners, not supported (use a path)")
    for i, element in enumerate(root.iter("{*}path")):
        d = element.get("d") or ""
        if "a" not in d.lower():
            continue
        try:
            arcs = [seg for seg in parse_path(d) if isinstance(seg, Arc)]
        except Exception:  # malformed data: trimesh's parser reports it
            continue
        for arc in arcs:
            rx, ry = abs(arc.radius.real), abs(arc.radius.imag)
            if abs(rx - ry) > 1e-9 * max(rx, ry):
                raise PrecompError(
                    f"{name}: {_label(element, i)} has an elliptical arc (rx={rx:g}, ry={ry:g}); only circular arcs"
                    " are supported (convert it to Béziers)"
                )


def _ignored(root: Any) -> str:
    kinds = sorted({t for t in ("text", "ellipse", "use", "image") if next(root.iter(f"{{*}}{t}"), None) is not None})
    return f"; ignored: {', '.join(f'<{k}>' for k in kinds)} (convert them to paths)" if kinds else ""


# --------------------------------------------------------------------------- discretisation


def _resolution() -> tuple[float, float, int]:
    res = geometry_config().resolution
    return res.chord_error_nm * 1e-9, res.max_segment_mm * 1e-3, int(res.max_pieces_per_curve)


def _pieces(length: float, kappa_max: float) -> int:
    """Number of equal pieces for a curve of ``length`` m whose curvature is at most ``kappa_max`` 1/m."""
    err, max_seg, cap = _resolution()
    h = max_seg if kappa_max <= 0 else min(max_seg, math.sqrt(8 * err / kappa_max))
    return int(min(max(1, math.ceil(length / h - 1e-9)), cap))  # the tolerance keeps exact multiples exact


def _bernstein(n: int, t: np.ndarray) -> np.ndarray:
    k = np.arange(n + 1)
    binom = np.array([math.comb(n, i) for i in k], dtype=float)
    return binom * t[:, None] ** k * (1 - t[:, None]) ** (n - k)


def _bezier_points(ctrl: np.ndarray) -> np.ndarray:
    """Points of a Bézier (control points (d+1, 2), m) at equal arc length, start included, end excluded."""
    deg = len(ctrl) - 1
    d1 = deg * np.diff(ctrl, axis=0)
    d2 = (deg - 1) * np.diff(d1, axis=0) if deg >= 2 else np.zeros((1, 2))
    # arc length table: 128 intervals, 4-point Gauss–Legendre on each
    m = 128
    gx, gw = np.polynomial.legendre.leggauss(4)
    knots = np.linspace(0.0, 1.0, m + 1)
    tq = (knots[:-1, None] + (gx + 1) / (2 * m)).reshape(-1)
    v = _bernstein(deg - 1, tq) @ d1
    a = _bernstein(max(deg - 2, 0), tq) @ d2
    speed = np.hypot(v[:, 0], v[:, 1])
    s_knots = np.concatenate([[0.0], np.cumsum((speed.reshape(m, 4) @ gw) / (2 * m))])
    length = s_knots[-1]
    if length <= 0:
        return ctrl[:1]
    cross = np.abs(v[:, 0] * a[:, 1] - v[:, 1] * a[:, 0])
    kappa = np.divide(cross, speed**3, out=np.zeros_like(cross), where=speed > 1e-12 * length)
    n = _pieces(length, float(kappa.max()))
    t = np.interp(np.arange(n) * (length / n), s_knots, knots)
    return _bernstein(deg, t) @ ctrl


def _arc_points(p: np.ndarray, closed: bool) -> np.ndarray:
    """Points of a circular arc through 3 points (start, middle, end; m), or a full circle, start included."""
    a, b, c = p
    d = 2 * ((a[0] - c[0]) * (b[1] - c[1]) - (b[0] - c[0]) * (a[1] - c[1]))
    if abs(d) < 1e-18:  # collinear: a straight line through the middle point
        return _line_points(p)
    aa, bb, cc = a @ a, b @ b, c @ c
    centre = np.array(
        [
            (aa * (b[1] - c[1]) + bb * (c[1] - a[1]) + cc * (a[1] - b[1])) / d,
            (aa * (c[0] - b[0]) + bb * (a[0] - c[0]) + cc * (b[0] - a[0])) / d,
        ]
    )
    radius = float(np.hypot(*(a - centre)))
    ang = [math.atan2(q[1] - centre[1], q[0] - centre[0]) for q in (a, b, c)]
    ccw_end = (ang[2] - ang[0]) % (2 * math.pi)
    ccw_mid = (ang[1] - ang[0]) % (2 * math.pi)
    if closed:
        sweep = 2 * math.pi if ccw_mid < math.pi else -2 * math.pi
    else:
        sweep = ccw_end if ccw_mid <= ccw_end else ccw_end - 2 * math.pi
    n = _pieces(radius * abs(sweep), 1.0 / radius)
    phi = ang[0] + sweep * np.arange(n) / n
    return centre + radius * np.column_stack([np.cos(phi), np.sin(phi)])


def _line_points(v: np.ndarray) -> np.ndarray:
    """Points of a polyline (vertices (k, 2), m) with each segment cut into equal pieces, end excluded."""
    _, max_seg, _ = _resolution()
    d = np.diff(v, axis=0)
    n = np.maximum(1, np.ceil(np.hypot(d[:, 0], d[:, 1]) / max_seg - 1e-9)).astype(int)
    seg = np.repeat(np.arange(len(d)), n)
    frac = (np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n)) / np.repeat(n, n)
    return v[seg] + frac[:, None] * d[seg]


def _entity_points(entity: Any, v: np.ndarray) -> np.ndarray:
    kind = type(entity).__name__
    if kind == "Bezier":
        return _bezier_points(v)
    if kind == "Arc":
        return _arc_points(v, bool(getattr(entity, "closed", False)))
    return _line_points(v)


def _chain(
    entities: list[Any], vertices: np.ndarray, labels: list[str], name: str, scale: tuple[float, float]
) -> tuple[list[np.ndarray], list[str]]:
    """Join consecutive entities of each element into closed loops (m); an unclosed subpath is an error."""
    tol = geometry_config().closure.tolerance_mm * 1e-3
    loops: list[np.ndarray] = []
    loop_labels: list[str] = []
    current: list[np.ndarray] = []
    start = end = np.zeros(2)
    owner = ""

    def open_error() -> PrecompError:
        gap_mm = float(np.hypot(*(end - start))) * 1e3
        x, y = start[0] / scale[0], -start[1] / scale[1]
        return PrecompError(
            f"{name}: {owner} is an open path: its subpath starting at ({x:.6g}, {y:.6g}) ends {gap_mm:.3f} mm"
            " from its start (close it, e.g. with Z)"
        )

    for entity, label in zip(entities, labels, strict=True):
        v = vertices[entity.points]
        closed_entity = bool(getattr(entity, "closed", False))
        e_start, e_end = v[0], (v[0] if closed_entity else v[-1])
        if current and (label != owner or np.hypot(*(e_start - end)) > tol):
            raise open_error()
        if not current:
            start, owner = e_start, label
        current.append(_entity_points(entity, v))
        end = e_end
        if np.hypot(*(end - start)) <= tol:
            pts = _dedupe(np.vstack(current))
            current = []
            if len(pts) >= 3:
                loops.append(pts)
                loop_labels.append(owner)
    if current:
        raise open_error()
    return loops, loop_labels


def _dedupe(pts: np.ndarray) -> np.ndarray:
    """Drop consecutive duplicate points (and a last point equal to the first)."""
    scale = max(float(np.ptp(pts, axis=0).max()), 1e-300)
    keep = np.hypot(*np.diff(pts, axis=0, append=pts[:1]).T) > 1e-12 * scale
    keep[0] = True
    return pts[keep]


# --------------------------------------------------------------------------- checks and placement


def _check_simple(loops: list[np.ndarray], labels: list[str], name: str, scale: tuple[float, float]) -> None:
    """Refuse a contour that crosses or touches itself or another contour (shapely)."""
    import shapely

    def where(point: Any) -> str:
        x, y = shapely.get_coordinates(point)[0]
        return f"near ({x / scale[0]:.6g}, {-y / scale[1]:.6g}) in the file's coordinates"

    rings = [shapely.LinearRing(p) for p in loops]
    for i in range(len(loops)):
        # a one-ring polygon is valid exactly when its ring is simple; GEOS's validity test stops at the first
        # crossing, its simplicity test finds them all (70 s for a 2-million-point loop that overlaps itself)
        if not shapely.is_valid(shapely.Polygon(loops[i])):
            point = _self_crossing_point(loops[i])
            point = shapely.Point(loops[i][0]) if point is None else point
            raise PrecompError(f"{name}: {labels[i]} crosses itself {where(point)} (contours must be simple)")
    tree = shapely.STRtree(rings)
    pairs = tree.query(rings, predicate="intersects")
    for i, j in pairs.T:
        if i < j:
            point = shapely.intersection(rings[i], rings[j]).representative_point()
            if labels[i] != labels[j]:
                what = f"{labels[i]} (contour #{i}) and {labels[j]} (contour #{j})"
            else:
                what = f"contours #{i} and #{j} of {labels[i]}"
            raise PrecompError(f"{name}: {what} cross or touch {where(point)} (contours must not intersect)")


def _self_crossing_point(points: np.ndarray) -> Any:
    """A point where a closed polyline crosses itself (shapely's validity report), or None."""
    import shapely

    reason = shapely.is_valid_reason(shapely.Polygon(points))
    m = re.search(r"\[\s*([-+0-9.eE]+)\s+([-+0-9.eE]+)", reason or "")
    return shapely.Point(float(m.group(1)), float(m.group(2))) if m else None


def _nesting_parity(loops: list[np.ndarray]) -> list[bool]:
    """True for each loop nested inside an odd number of other loops (a hole)."""
    import shapely

    # An R-tree of the polygons finds the candidates of each first point in O(log n): O(n log n) in all, plus one
    # test per actual nesting (the contours do not cross, so a loop's first point is inside exactly the loops
    # that enclose the loop).
    polygons = [shapely.Polygon(p) for p in loops]
    firsts = shapely.points(np.array([p[0] for p in loops]))
    point_index, polygon_index = shapely.STRtree(polygons).query(firsts, predicate="within")
    outside_self = point_index != polygon_index
    depth = np.bincount(point_index[outside_self], minlength=len(loops))
    return [bool(d % 2 == 1) for d in depth]


def _orient(points: np.ndarray, want_ccw: bool) -> np.ndarray:
    """The loop in the wanted direction, keeping its first point."""
    x, y = points.T
    ccw = np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y) > 0
    return points if ccw == want_ccw else np.vstack([points[:1], points[:0:-1]])


def _place(loops: list[np.ndarray], name: str, origin_m: tuple[float, float] | None, limits: Limits | None) -> list:
    """Shift the loops so the bounding-box centre is at ``origin_m`` (default: the workspace's centre, or (0, 0)
    without ``limits``); refuse a part outside ``limits``' workspace."""
    pts = np.vstack(loops)
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    if limits is not None and tuple(limits.axes) != ("x", "y"):
        raise PrecompError(
            f"{name}: a part is traced by an XY machine; this machine's axes are {', '.join(limits.axes)}"
        )
    ws = None if limits is None else np.asarray(limits.position_m, dtype=float)[:2]
    if origin_m is not None:
        target = np.asarray(origin_m, dtype=float).reshape(2)
    else:
        target = np.zeros(2) if ws is None else ws.mean(axis=1)
    shift = target - 0.5 * (lo + hi)
    if ws is None:
        return [p + shift for p in loops]
    size, room = hi - lo, ws[:, 1] - ws[:, 0]
    for k, axis in enumerate("xy"):
        if size[k] > room[k]:
            raise PrecompError(
                f"{name}: the part is {size[0] * 1e3:.3f} x {size[1] * 1e3:.3f} mm, larger than the workspace"
                f" ({room[0] * 1e3:.3f} x {room[1] * 1e3:.3f} mm) by {(size[k] - room[k]) * 1e3:.3f} mm in {axis}"
            )
    lo, hi = lo + shift, hi + shift
    for k, axis in enumerate("xy"):
        over_lo, over_hi = ws[k, 0] - lo[k], hi[k] - ws[k, 1]
        if max(over_lo, over_hi) > 0:
            side, by = ("-", over_lo) if over_lo > over_hi else ("+", over_hi)
            raise PrecompError(
                f"{name}: placed with its centre at ({target[0] * 1e3:.3f}, {target[1] * 1e3:.3f}) mm the part"
                f" leaves the workspace by {by * 1e3:.3f} mm on the {side}{axis} side"
            )
    return [p + shift for p in loops]


# --------------------------------------------------------------------------- making parts


def glyph_svg(char: str, height_mm: float = 40.0, family: str = "DejaVu Sans", weight: str = "bold") -> str:
    """SVG text (mm) of one glyph's outline, ``height_mm`` tall (bounding box), Bézier segments kept.

    Uses matplotlib's TextPath; with its bundled DejaVu fonts the output is deterministic.
    """
    from matplotlib.font_manager import FontProperties
    from matplotlib.path import Path as MplPath
    from matplotlib.textpath import TextPath

    path = TextPath((0, 0), char, size=100, prop=FontProperties(family=family, weight=weight))
    ext = path.get_extents()
    k = height_mm / ext.height
    margin = 1.0
    width_mm = ext.width * k + 2 * margin
    total_h = height_mm + 2 * margin

    def xy(p: np.ndarray) -> str:
        return f"{_num((p[0] - ext.x0) * k + margin)},{_num((ext.y1 - p[1]) * k + margin)}"

    cmds: list[str] = []
    verts, codes = path.vertices, path.codes
    i = 0
    while i < len(codes):
        code = codes[i]
        if code == MplPath.MOVETO:
            cmds.append(f"M{xy(verts[i])}")
            i += 1
        elif code == MplPath.LINETO:
            cmds.append(f"L{xy(verts[i])}")
            i += 1
        elif code == MplPath.CURVE3:
            cmds.append(f"Q{xy(verts[i])} {xy(verts[i + 1])}")
            i += 2
        elif code == MplPath.CURVE4:
            cmds.append(f"C{xy(verts[i])} {xy(verts[i + 1])} {xy(verts[i + 2])}")
            i += 3
        else:  # CLOSEPOLY (its vertex is ignored)
            cmds.append("Z")
            i += 1
    return svg_document(width_mm, total_h, [(f"glyph_{_glyph_id(char)}", " ".join(cmds))])


def _glyph_id(char: str) -> str:
    return char if char.isalnum() and char.isascii() else f"u{ord(char):04x}"


def _num(v: float) -> str:
    """A coordinate in mm with 6 decimals (1 nm), trailing zeros dropped, deterministic."""
    text = f"{v:.6f}".rstrip("0").rstrip(".")
    return "0" if text in ("-0", "") else text


def svg_document(width_mm: float, height_mm: float, paths: list[tuple[str, str]], comment: str = "") -> str:
    """A minimal SVG document in mm (viewBox = 0 0 width height, 1 user unit = 1 mm) with the given paths."""
    w, h = _num(width_mm), _num(height_mm)
    lines = ['<?xml version="1.0" encoding="UTF-8"?>']
    if comment:
        lines.append(f"<!-- {comment} -->")
    lines.append(f'<svg xmlns="http://www.w3.org/2000/svg" width="{w}mm" height="{h}mm" viewBox="0 0 {w} {h}">')
    for ident, d in paths:
        lines.append(f'  <path id="{ident}" fill="none" stroke="black" stroke-width="0.1" d="{d}"/>')
    lines.append("</svg>")
    return "\n".join(lines) + "\n"
