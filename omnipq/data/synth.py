"""Synthetic two-domain room scans with exact wall labels (numpy only).

Every result of the project is measured on these rooms, so they imitate what
real reconstructions look like rather than what is easy to fit:

* floor plans beyond boxes: rectangles, L/T/U shapes, chamfered and skewed
  polygons (non-right angles), pilasters and alcoves (short wall segments),
  and partial interior partitions (two-sided: one quad per face);
* walls with door and window openings, pictures, radiators and curtains in
  front of them, furniture standing against and in front of them that hides
  the wall behind it (wardrobes, shelves and cabinets are large vertical planes
  themselves, so walls are not the only planar points);
* floor (hidden under furniture), a mostly missing ceiling, scan holes, views
  through open doors into the next room, partial height and sector coverage,
  Gaussian sensor noise and outliers;
* point normals from the generating surface (oriented towards the room
  interior / the visible side), plus noise.

Ground truth follows the SceneCAD conventions (see
``reference_implementations.md``): one quad per planar wall segment
``[cx, cy, cz, nx, ny, nz, w, h]`` with the horizontal unit normal pointing
INTO the room, ``w`` the segment length and ``h`` the floor-to-ceiling height;
walls only, at most 32.

Two domains differ in their statistics (:data:`DOMAINS`, :func:`describe_domains`):
``scannet`` (complete, axis-aligned reconstructions, 50k points, ceiling mostly
missing) and ``arkit`` (30-80k points, heavier clutter and noise, partial
coverage, larger rooms, floor not at z = 0; walls axis-aligned as in ARKitScenes' labels).

Pure functions of a :class:`numpy.random.Generator`; the only I/O is in
:func:`synthesize_dataset`, :func:`ensure_synthetic_data` and :func:`run_synth`.
"""

from __future__ import annotations

import argparse
import logging
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from omnipq.config import DataConfig, SynthSpec
from omnipq.data.scan import MAX_WALLS, Scan, validate_scan
from omnipq.geometry.quads import quads_from_segment

log = logging.getLogger(__name__)

# ------------------------------------------------------------------ domains


@dataclass(frozen=True)
class DomainParams:
    """The statistics of one synthetic domain (ranges are sampled uniformly per scan).

    Fields:
        name: ``scannet`` or ``arkit``; scans get ``domain = "synthetic-" + name``.
        num_points: final point count range (inclusive).
        room_size: side length range of the plan's bounding box, metres.
        ceiling_height: floor-to-ceiling range, metres.
        floor_z: range of the floor height (ScanNet reconstructions put it at 0).
        random_yaw: rotate the whole room by a uniform yaw about z.
        noise_sigma: range of the isotropic Gaussian position noise, metres.
        normal_noise: std of the Gaussian added to unit normals before renormalising.
        outlier_fraction: range of the fraction of uniform outliers in the room's box.
        wall_bow: maximum amplitude of the low-frequency wall unevenness, metres.
        furniture_fill: range of the fraction of wall length with furniture against it.
        num_free_items: range of free-standing furniture groups.
        num_clutter: range of small clutter items (boxes, bags, plants) on floors and tops.
        num_holes: range of random missing patches (scan holes).
        hole_radius: range of their radii, metres.
        ceiling_probability: probability that any ceiling is reconstructed.
        ceiling_band: range of the width of the reconstructed ceiling band along walls, metres.
        height_cut_probability: probability that the scan stops below the ceiling.
        height_cut: range of that cut height above the floor, metres.
        sector_probability: probability that an angular sector of the room is mostly unscanned.
        sector_degrees: range of the unscanned sector's angle.
        density_jitter: log-normal sigma of per-surface density (uneven sensor coverage).
        door_leak_probability: probability per open door of seeing into the next room.
        partition_probability: probability of a partial interior wall.
        shape_weights: relative frequency of ``rect, L, T, U, poly`` plans.
        notch_probability: probability of a pilaster or alcove in a long wall.
    """

    name: str
    num_points: tuple[int, int]
    room_size: tuple[float, float]
    ceiling_height: tuple[float, float]
    floor_z: tuple[float, float]
    random_yaw: bool
    noise_sigma: tuple[float, float]
    normal_noise: float
    outlier_fraction: tuple[float, float]
    wall_bow: float
    furniture_fill: tuple[float, float]
    num_free_items: tuple[int, int]
    num_clutter: tuple[int, int]
    num_holes: tuple[int, int]
    hole_radius: tuple[float, float]
    ceiling_probability: float
    ceiling_band: tuple[float, float]
    height_cut_probability: float
    height_cut: tuple[float, float]
    sector_probability: float
    sector_degrees: tuple[float, float]
    density_jitter: float
    door_leak_probability: float
    partition_probability: float
    shape_weights: tuple[float, float, float, float, float]
    notch_probability: float


SHAPES = ("rect", "L", "T", "U", "poly")

DOMAINS: dict[str, DomainParams] = {
    "scannet": DomainParams(
        name="scannet",
        num_points=(50_000, 50_000),  # ScanNet scans are cut to 50k points
        room_size=(2.6, 7.5),
        ceiling_height=(2.2, 3.2),
        floor_z=(-0.03, 0.03),
        random_yaw=False,  # axis-aligned with each scan's axisAlignment
        noise_sigma=(0.006, 0.012),
        normal_noise=0.05,
        outlier_fraction=(0.0005, 0.002),
        wall_bow=0.01,
        furniture_fill=(0.4, 0.75),
        num_free_items=(1, 4),
        num_clutter=(6, 16),
        num_holes=(2, 6),
        hole_radius=(0.15, 0.45),
        ceiling_probability=0.5,
        ceiling_band=(0.1, 0.7),  # real ScanNet ceilings: a few % of points, next to walls
        height_cut_probability=0.3,
        height_cut=(1.6, 2.5),
        sector_probability=0.1,
        sector_degrees=(20.0, 50.0),
        density_jitter=0.25,
        door_leak_probability=0.4,
        partition_probability=0.25,
        shape_weights=(0.4, 0.2, 0.08, 0.07, 0.25),
        notch_probability=0.25,
    ),
    "arkit": DomainParams(
        name="arkit",
        num_points=(30_000, 80_000),
        room_size=(3.0, 9.5),
        ceiling_height=(2.3, 3.5),
        floor_z=(-0.6, 0.4),  # gravity-aligned, floor anywhere
        # Not rotated: ARKitScenes' wall labels are axis-aligned boxes (rotationYaw 0 in all
        # 3439 labels of the 536 files in shared/data/arkitscenes_layouts), so the scans they
        # label are wall-aligned too. A random yaw made this domain's gap to the scannet-like
        # one far wider than the paper's (1.3 % F1 transfer vs its 10.7 %).
        random_yaw=False,
        noise_sigma=(0.012, 0.025),  # LiDAR depth is noisier than ScanNet's fused meshes
        normal_noise=0.12,
        outlier_fraction=(0.004, 0.012),
        wall_bow=0.025,
        furniture_fill=(0.55, 0.9),
        num_free_items=(2, 6),
        num_clutter=(12, 28),
        num_holes=(4, 12),
        hole_radius=(0.2, 0.7),
        ceiling_probability=0.8,
        ceiling_band=(0.5, 3.0),
        height_cut_probability=0.35,
        height_cut=(1.5, 2.4),
        sector_probability=0.6,
        sector_degrees=(40.0, 110.0),
        density_jitter=0.6,
        door_leak_probability=0.6,
        partition_probability=0.35,
        shape_weights=(0.3, 0.25, 0.1, 0.1, 0.25),
        notch_probability=0.35,
    ),
}


def _fmt_range(r: tuple) -> str:
    lo, hi = r
    if isinstance(lo, int):
        return f"{lo:,}" if lo == hi else f"{lo:,}-{hi:,}"
    return f"{lo:g}" if lo == hi else f"{lo:g}-{hi:g}"


def describe_domains() -> str:
    """A markdown table of the documented differences between the domains."""
    rows = [
        ("points per scan", lambda p: _fmt_range(p.num_points)),
        ("room bounding box side (m)", lambda p: _fmt_range(p.room_size)),
        ("ceiling height (m)", lambda p: _fmt_range(p.ceiling_height)),
        ("floor z (m)", lambda p: _fmt_range(p.floor_z)),
        ("random yaw about z", lambda p: "yes" if p.random_yaw else "no (axis-aligned)"),
        ("position noise sigma (m)", lambda p: _fmt_range(p.noise_sigma)),
        ("normal noise sigma", lambda p: f"{p.normal_noise:g}"),
        ("outliers (fraction)", lambda p: _fmt_range(p.outlier_fraction)),
        ("wall length with furniture", lambda p: _fmt_range(p.furniture_fill)),
        (
            "free-standing groups / clutter items",
            lambda p: f"{_fmt_range(p.num_free_items)} / {_fmt_range(p.num_clutter)}",
        ),
        (
            "scan holes (count, radius m)",
            lambda p: f"{_fmt_range(p.num_holes)}, {_fmt_range(p.hole_radius)}",
        ),
        (
            "ceiling present (prob., band m)",
            lambda p: f"{p.ceiling_probability:g}, {_fmt_range(p.ceiling_band)}",
        ),
        (
            "scan stops below ceiling (prob., height m)",
            lambda p: f"{p.height_cut_probability:g}, {_fmt_range(p.height_cut)}",
        ),
        (
            "unscanned sector (prob., degrees)",
            lambda p: f"{p.sector_probability:g}, {_fmt_range(p.sector_degrees)}",
        ),
        ("density jitter (log-normal sigma)", lambda p: f"{p.density_jitter:g}"),
        ("partial interior wall (prob.)", lambda p: f"{p.partition_probability:g}"),
        ("plans rect/L/T/U/poly", lambda p: "/".join(f"{w:g}" for w in p.shape_weights)),
    ]
    names = list(DOMAINS)
    lines = [
        "| parameter | " + " | ".join(f"`{n}`" for n in names) + " |",
        "|---" * (len(names) + 1) + "|",
    ]
    for label, fmt in rows:
        lines.append(f"| {label} | " + " | ".join(fmt(DOMAINS[n]) for n in names) + " |")
    return "\n".join(lines)


# ------------------------------------------------------------------ 2D geometry


def points_in_polygon(xy: np.ndarray, polygon: np.ndarray) -> np.ndarray:
    """(N, 2) points, (V, 2) simple polygon -> (N,) bool, even-odd rule."""
    x, y = xy[:, 0, None], xy[:, 1, None]
    x0, y0 = polygon[:, 0], polygon[:, 1]
    x1, y1 = np.roll(x0, -1), np.roll(y0, -1)
    crosses = (y0 > y) != (y1 > y)  # (N, V)
    dy = np.where(y1 != y0, y1 - y0, 1.0)
    x_at = x0 + (y - y0) * (x1 - x0) / dy
    return (crosses & (x < x_at)).sum(axis=1) % 2 == 1


def distance_to_segments(xy: np.ndarray, starts: np.ndarray, ends: np.ndarray) -> np.ndarray:
    """(N, 2), (E, 2), (E, 2) -> (N, E) Euclidean distance from each point to each segment."""
    d = ends - starts  # (E, 2)
    rel = xy[:, None, :] - starts[None]  # (N, E, 2)
    t = np.clip((rel * d).sum(-1) / np.maximum((d * d).sum(-1), 1e-12), 0.0, 1.0)
    return np.linalg.norm(rel - t[..., None] * d, axis=-1)


def polygon_area(polygon: np.ndarray) -> float:
    """Signed shoelace area of (V, 2); positive for counter-clockwise."""
    x, y = polygon[:, 0], polygon[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y))


def _segments_cross(p1, p2, q1, q2) -> bool:
    def orient(a, b, c):
        return (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])

    return (orient(p1, p2, q1) * orient(p1, p2, q2) < 0) and (
        orient(q1, q2, p1) * orient(q1, q2, p2) < 0
    )


def _is_simple(polygon: np.ndarray, min_edge: float = 0.25) -> bool:
    """No two non-adjacent edges cross, every edge at least ``min_edge`` long."""
    v = len(polygon)
    nxt = np.roll(polygon, -1, axis=0)
    if (np.linalg.norm(nxt - polygon, axis=1) < min_edge).any():
        return False
    for i in range(v):
        for j in range(i + 2, v):
            if i == 0 and j == v - 1:
                continue
            if _segments_cross(polygon[i], nxt[i], polygon[j], nxt[j]):
                return False
    return polygon_area(polygon) > 0


def _left(d: np.ndarray) -> np.ndarray:
    """(..., 2) -> (..., 2) rotated by +90 degrees."""
    return np.stack([-d[..., 1], d[..., 0]], axis=-1)


def rect_corners(center: np.ndarray, yaw: float, length: float, depth: float) -> np.ndarray:
    """Footprint (4, 2) of a rectangle: ``length`` along (cos yaw, sin yaw), ``depth`` across."""
    ax = np.array([np.cos(yaw), np.sin(yaw)])
    ay = _left(ax)
    signs = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], dtype=np.float64)
    return center + signs[:, :1] * (length / 2) * ax + signs[:, 1:] * (depth / 2) * ay


def _rects_overlap(a: np.ndarray, b: np.ndarray) -> bool:
    """Separating-axis test for two convex (4, 2) footprints."""
    for poly in (a, b):
        edges = np.roll(poly, -1, axis=0) - poly
        for axis in _left(edges):
            pa, pb = a @ axis, b @ axis
            if pa.max() <= pb.min() or pb.max() <= pa.min():
                return False
    return True


# ------------------------------------------------------------------ floor plans


def _u(rng: np.random.Generator, r: tuple[float, float]) -> float:
    return float(rng.uniform(r[0], r[1]))


def _plan_rect(w: float, d: float) -> np.ndarray:
    return np.array([[0, 0], [w, 0], [w, d], [0, d]], dtype=np.float64)


def _plan_l(rng, w, d) -> np.ndarray:
    a, b = rng.uniform(0.3, 0.6) * w, rng.uniform(0.3, 0.6) * d
    return np.array(
        [[0, 0], [w, 0], [w, d - b], [w - a, d - b], [w - a, d], [0, d]], dtype=np.float64
    )


def _plan_t(rng, w, d) -> np.ndarray:
    a, b = rng.uniform(0.4, 0.7) * w, rng.uniform(0.35, 0.6) * d
    x0 = rng.uniform(0.15 * w, w - a - 0.15 * w)
    return np.array(
        [
            [x0, 0],
            [x0 + a, 0],
            [x0 + a, d - b],
            [w, d - b],
            [w, d],
            [0, d],
            [0, d - b],
            [x0, d - b],
        ],
        dtype=np.float64,
    )


def _plan_u(rng, w, d) -> np.ndarray:
    a0, a1 = rng.uniform(0.25, 0.35) * w, rng.uniform(0.25, 0.35) * w
    c = rng.uniform(0.25, 0.5) * d
    return np.array(
        [[0, 0], [w, 0], [w, d], [w - a1, d], [w - a1, d - c], [a0, d - c], [a0, d], [0, d]],
        dtype=np.float64,
    )


def _plan_poly(rng, w, d) -> np.ndarray:
    """A rectangle with chamfered corners and/or a skewed wall: non-right angles."""
    if rng.random() < 0.15:
        # A general convex room: vertices on a jittered ellipse.
        k = int(rng.integers(5, 8))
        ang = np.sort(rng.uniform(0, 2 * np.pi, k))
        ang = (
            np.linspace(0, 2 * np.pi, k, endpoint=False)
            + rng.uniform(-0.25, 0.25, k)
            + rng.uniform(0, 6.3)
        )
        pts = np.stack([w / 2 * np.cos(ang), d / 2 * np.sin(ang)], axis=1) * rng.uniform(
            0.85, 1.0, (k, 1)
        )
        return pts - pts.min(axis=0)
    poly = _plan_rect(w, d)
    if rng.random() < 0.5:
        # Skew one wall: move one corner along its edge (trapezoid room).
        i = int(rng.integers(4))
        along = poly[(i + 1) % 4] - poly[i]
        poly[i] = poly[i] + along / np.linalg.norm(along) * rng.uniform(0.4, 0.3 * min(w, d) + 0.4)
    verts: list[np.ndarray] = []
    chamfered = rng.choice(4, size=int(rng.integers(1, 3)), replace=False)
    for i in range(4):
        v, prev, nxt = poly[i], poly[i - 1], poly[(i + 1) % 4]
        if i in chamfered:
            lim = 0.35 * min(np.linalg.norm(v - prev), np.linalg.norm(nxt - v))
            c1, c2 = rng.uniform(0.4, max(0.45, lim), 2)
            verts.append(v + (prev - v) / np.linalg.norm(prev - v) * c1)
            verts.append(v + (nxt - v) / np.linalg.norm(nxt - v) * c2)
        else:
            verts.append(v)
    return np.array(verts)


def _add_notch(rng, polygon: np.ndarray) -> np.ndarray:
    """Insert a pilaster (inward bump) or alcove (outward niche) into one long edge."""
    nxt = np.roll(polygon, -1, axis=0)
    lengths = np.linalg.norm(nxt - polygon, axis=1)
    long_edges = np.flatnonzero(lengths > 2.5)
    if len(long_edges) == 0:
        return polygon
    i = int(rng.choice(long_edges))
    t = (nxt[i] - polygon[i]) / lengths[i]
    inward = _left(t)
    if rng.random() < 0.6:
        width, depth = rng.uniform(0.3, 0.8), rng.uniform(0.2, 0.5)  # pilaster / column
    else:
        width, depth = (
            rng.uniform(1.0, min(2.2, lengths[i] - 1.0)),
            -rng.uniform(0.4, 1.0),
        )  # alcove
    s0 = rng.uniform(0.5, lengths[i] - width - 0.5)
    a, b = polygon[i] + s0 * t, polygon[i] + (s0 + width) * t
    notch = np.array([a, a + depth * inward, b + depth * inward, b])
    return np.concatenate([polygon[: i + 1], notch, polygon[i + 1 :]], axis=0)


@dataclass(frozen=True)
class RoomPlan:
    """The geometry a scan is generated from (before the domain's yaw and noise).

    Fields:
        shape: one of :data:`SHAPES`.
        polygon: (V, 2) counter-clockwise outline.
        wall_starts, wall_ends: (G, 2) wall segments with the room interior on their left.
        is_partition: (G,) bool, True for the two faces of the interior wall.
        partition: (4, 2) footprint of the interior wall, or None.
        floor_z, height: floor height and floor-to-ceiling height.
    """

    shape: str
    polygon: np.ndarray
    wall_starts: np.ndarray
    wall_ends: np.ndarray
    is_partition: np.ndarray
    partition: np.ndarray | None
    floor_z: float
    height: float

    @property
    def num_walls(self) -> int:
        return int(self.wall_starts.shape[0])

    def wall_quads(self) -> np.ndarray:
        """(G, 8) SceneCAD-convention quads, normals pointing into the room."""
        return np.stack(
            [
                quads_from_segment(
                    s, e, self.floor_z, self.floor_z + self.height, interior_side=1.0
                )
                for s, e in zip(self.wall_starts, self.wall_ends, strict=True)
            ]
        ).astype(np.float32)

    def free_space(self, xy: np.ndarray) -> np.ndarray:
        """(N, 2) -> (N,) bool: inside the outline and outside the interior wall."""
        inside = points_in_polygon(xy, self.polygon)
        if self.partition is not None:
            inside &= ~points_in_polygon(xy, self.partition)
        return inside


def _add_partition(rng, polygon: np.ndarray) -> tuple[np.ndarray, list] | None:
    """A partial interior wall from a point on a long edge into the room, or None."""
    nxt = np.roll(polygon, -1, axis=0)
    lengths = np.linalg.norm(nxt - polygon, axis=1)
    candidates = np.flatnonzero(lengths > 2.8)
    thickness = rng.uniform(0.08, 0.15)
    for _ in range(8):
        if len(candidates) == 0:
            return None
        i = int(rng.choice(candidates))
        t = (nxt[i] - polygon[i]) / lengths[i]
        inward = _left(t)
        base = polygon[i] + rng.uniform(1.2, lengths[i] - 1.2) * t
        # Room depth along the inward direction from the base point.
        probe = base + inward * np.linspace(0.05, 12, 240)[:, None]
        inside = points_in_polygon(probe, polygon)
        depth = 0.05 + (np.argmin(inside) if not inside.all() else 240) * (12 - 0.05) / 239
        length = rng.uniform(0.3, 0.6) * depth
        if length < 0.8:
            continue
        tip = base + length * inward
        along = base + inward * np.linspace(0.05, length + 0.7, 30)[:, None]
        others = np.delete(np.arange(len(polygon)), i)
        clearance = distance_to_segments(along[-12:], polygon[others], nxt[others]).min()
        if not points_in_polygon(along, polygon).all() or clearance < 0.7:
            continue
        h = thickness / 2
        footprint = np.array([base - h * t, base + h * t, tip + h * t, tip - h * t])
        # Face on the +t side faces +t: its start->end must have +t on the left.
        faces = [(tip + h * t, base + h * t), (base - h * t, tip - h * t)]
        return footprint, faces
    return None


def generate_plan(params: DomainParams, rng: np.random.Generator) -> RoomPlan:
    """Sample a floor plan: outline, walls (with interior on the left), heights."""
    weights = np.asarray(params.shape_weights, np.float64)
    shape = SHAPES[int(rng.choice(len(SHAPES), p=weights / weights.sum()))]
    for _ in range(20):
        w, d = _u(rng, params.room_size), _u(rng, params.room_size)
        if shape in ("L", "T", "U"):
            w, d = max(w, 3.5), max(d, 3.5)
        match shape:
            case "rect":
                poly = _plan_rect(w, d)
            case "L":
                poly = _plan_l(rng, w, d)
            case "T":
                poly = _plan_t(rng, w, d)
            case "U":
                poly = _plan_u(rng, w, d)
            case _:
                poly = _plan_poly(rng, w, d)
        if rng.random() < params.notch_probability:
            poly = _add_notch(rng, poly)
        if _is_simple(poly):
            break
    else:
        shape, poly = "rect", _plan_rect(w, d)
    # Random quarter turn, then centre on the bounding box like ScanNet's aligned scans.
    k = int(rng.integers(4))
    rot = np.array([[0, -1], [1, 0]], dtype=np.float64)
    poly = poly @ np.linalg.matrix_power(rot, k).T
    poly = poly - (poly.min(0) + poly.max(0)) / 2 + rng.uniform(-0.3, 0.3, 2)
    starts, ends = poly, np.roll(poly, -1, axis=0)
    is_partition = np.zeros(len(poly), bool)
    partition = None
    if rng.random() < params.partition_probability:
        added = _add_partition(rng, poly)
        if added is not None:
            partition, faces = added
            starts = np.concatenate([starts, np.array([f[0] for f in faces])])
            ends = np.concatenate([ends, np.array([f[1] for f in faces])])
            is_partition = np.concatenate([is_partition, [True, True]])
    assert len(starts) <= MAX_WALLS
    return RoomPlan(
        shape=shape,
        polygon=poly,
        wall_starts=starts,
        wall_ends=ends,
        is_partition=is_partition,
        partition=partition,
        floor_z=_u(rng, params.floor_z),
        height=_u(rng, params.ceiling_height),
    )


# ------------------------------------------------------------------ surfaces

# Surface kinds (per point, for the sampler's removal rules).
WALL, FLOOR, CEILING, FURNITURE, OUTSIDE, WALL_ITEM = range(6)
# Relative sampling density: reconstructed meshes carry more vertices on detailed furniture.
WALL_DENSITY, FURNITURE_DENSITY = 0.7, 2.0

_WALL_COLORS = np.array(
    [[228, 224, 214], [210, 214, 218], [236, 230, 210], [196, 190, 180], [220, 208, 190]]
)
_FLOOR_COLORS = np.array(
    [[150, 110, 75], [120, 120, 118], [170, 140, 100], [90, 80, 70], [185, 175, 160]]
)
_ITEM_COLORS = np.array(
    [
        [90, 60, 40],
        [160, 130, 95],
        [200, 200, 200],
        [60, 60, 65],
        [120, 40, 40],
        [40, 70, 110],
        [180, 160, 120],
        [80, 110, 80],
        [230, 230, 225],
        [30, 30, 30],
    ]
)


@dataclass
class _Surfaces:
    """Rectangular patches ``origin + a u + b v`` (a, b in [0, 1]) with their attributes."""

    origin: list = field(default_factory=list)
    u: list = field(default_factory=list)
    v: list = field(default_factory=list)
    normal: list = field(default_factory=list)
    kind: list = field(default_factory=list)
    wall: list = field(default_factory=list)
    color: list = field(default_factory=list)
    density: list = field(default_factory=list)
    wave: list = field(
        default_factory=list
    )  # (amplitude, period, phase) of a displacement along the normal

    def add(self, origin, u, v, normal, kind, color, density=1.0, wall=-1, wave=(0.0, 1.0, 0.0)):
        self.origin.append(np.asarray(origin, np.float64))
        self.u.append(np.asarray(u, np.float64))
        self.v.append(np.asarray(v, np.float64))
        self.normal.append(np.asarray(normal, np.float64))
        self.kind.append(kind)
        self.wall.append(wall)
        self.color.append(np.asarray(color, np.float64))
        self.density.append(density)
        self.wave.append(wave)

    def add_box(
        self, center_xy, z0, yaw, length, depth, height, color, density=FURNITURE_DENSITY, skip=()
    ):
        """An oriented box standing at ``z0``; faces ``+x -x +y -y top`` unless in ``skip``."""
        ax = np.array([np.cos(yaw), np.sin(yaw), 0.0])
        ay = np.array([-np.sin(yaw), np.cos(yaw), 0.0])
        z = np.array([0.0, 0.0, 1.0])
        c = np.array([center_xy[0], center_xy[1], z0])
        hl, hd = length / 2, depth / 2
        faces = {
            "+x": (c + hl * ax - hd * ay, depth * ay, height * z, ax),
            "-x": (c - hl * ax - hd * ay, depth * ay, height * z, -ax),
            "+y": (c - hl * ax + hd * ay, length * ax, height * z, ay),
            "-y": (c - hl * ax - hd * ay, length * ax, height * z, -ay),
            "top": (c - hl * ax - hd * ay + height * z, length * ax, depth * ay, z),
        }
        for name, (o, u, v, n) in faces.items():
            if name not in skip:
                self.add(o, u, v, n, FURNITURE, color, density)


@dataclass(frozen=True)
class _Opening:
    """A region of one wall in its local coordinates (s along the wall, z above the floor)."""

    wall: int
    s0: float
    s1: float
    z0: float
    z1: float


@dataclass
class _Scene:
    plan: RoomPlan
    surfaces: _Surfaces
    openings: list  # wall regions with no surface (doors, windows)
    occluders: list  # wall regions hidden behind something
    footprints: list  # (4, 2) floor regions hidden under something standing on it
    blobs: list  # (center (3,), radii (3,), color) irregular clutter


def _wall_frame(plan: RoomPlan, i: int):
    s, e = plan.wall_starts[i], plan.wall_ends[i]
    length = float(np.linalg.norm(e - s))
    t = (e - s) / length
    return s, t, _left(t), length


def _project_occluder(
    plan: RoomPlan, corners: np.ndarray, z_top: float, max_gap: float = 0.3
) -> list:
    """Wall regions hidden by a footprint standing within ``max_gap`` in front of a wall."""
    out = []
    for i in range(plan.num_walls):
        s, t, n, length = _wall_frame(plan, i)
        rel = corners - s
        dist, along = rel @ n, rel @ t
        if dist.min() < -0.05 or dist.min() > max_gap:
            continue
        s0, s1 = max(along.min(), 0.0), min(along.max(), length)
        if s1 > s0:
            out.append(_Opening(i, s0, s1, -1.0, z_top))
    return out


def _footprint_ok(plan: RoomPlan, corners: np.ndarray, obstacles: list) -> bool:
    center = corners.mean(0, keepdims=True)
    shrunk = center + 0.97 * (corners - center)
    if not plan.free_space(np.concatenate([shrunk, center])).all():
        return False
    if points_in_polygon(plan.polygon, shrunk).any():
        return False
    if not obstacles:
        return True
    stacked = np.asarray(obstacles)  # (K, 4, 2)
    lo, hi = shrunk.min(0), shrunk.max(0)
    # Bounding boxes first; the separating-axis test only for the few that touch.
    near = np.flatnonzero(((stacked.min(1) < hi) & (stacked.max(1) > lo)).all(1))
    return not any(_rects_overlap(shrunk, stacked[k]) for k in near)


# Furniture against walls: (name, length along wall, depth, height) ranges.
_WALL_ITEMS = (
    ("cabinet", (0.4, 1.2), (0.35, 0.6), (0.7, 1.0)),
    ("wardrobe", (0.8, 2.0), (0.5, 0.65), (1.8, 2.2)),
    ("shelf", (0.6, 1.6), (0.25, 0.45), (1.0, 2.1)),
    ("desk", (1.0, 1.8), (0.5, 0.8), (0.72, 0.78)),
    ("bed", (1.4, 2.0), (1.9, 2.1), (0.45, 0.6)),
    ("sofa", (1.6, 2.4), (0.8, 1.0), (0.8, 0.9)),
    ("appliance", (0.6, 0.9), (0.6, 0.7), (0.85, 1.9)),
    ("box", (0.3, 0.7), (0.3, 0.6), (0.2, 0.7)),
)
_WALL_ITEM_P = np.array([0.2, 0.1, 0.15, 0.15, 0.08, 0.1, 0.07, 0.15])


def _add_item(
    scene: _Scene, rng, name: str, center_xy, yaw, length, depth, height, z0, against_wall
):
    """Geometry of one furniture item; returns the surfaces on top (for clutter)."""
    surf = scene.surfaces
    color = _ITEM_COLORS[int(rng.integers(len(_ITEM_COLORS)))]
    ax = np.array([np.cos(yaw), np.sin(yaw)])
    ay = _left(ax)
    back = ("-y",) if against_wall else ()
    tops = []
    match name:
        case "desk" | "table":
            top_t = rng.uniform(0.03, 0.05)
            surf.add_box(center_xy, z0 + height - top_t, yaw, length, depth, top_t, color)
            leg = rng.uniform(0.04, 0.06)
            for sx in (-1, 1):
                for sy in (-1, 1):
                    p = center_xy + sx * (length / 2 - leg) * ax + sy * (depth / 2 - leg) * ay
                    surf.add_box(p, z0, yaw, leg, leg, height - top_t, color, skip=("top",))
            tops.append((center_xy, yaw, length, depth, z0 + height))
        case "chair":
            seat = 0.45
            surf.add_box(center_xy, z0 + seat - 0.04, yaw, length, depth, 0.04, color)
            surf.add_box(
                center_xy - (depth / 2 - 0.03) * ay,
                z0 + seat,
                yaw,
                length,
                0.04,
                rng.uniform(0.35, 0.5),
                color,
            )
            for sx in (-1, 1):
                for sy in (-1, 1):
                    p = center_xy + sx * (length / 2 - 0.03) * ax + sy * (depth / 2 - 0.03) * ay
                    surf.add_box(p, z0, yaw, 0.03, 0.03, seat - 0.04, color, skip=("top",))
        case "shelf":
            board = 0.02
            # Open front: the back panel and the boards are visible, not a closed box.
            surf.add_box(
                center_xy - (depth / 2 - 0.01) * ay,
                z0,
                yaw,
                length,
                0.02,
                height,
                color,
                skip=("-y",) if against_wall else (),
            )
            for sx in (-1, 1):
                surf.add_box(
                    center_xy + sx * (length / 2 - board / 2) * ax,
                    z0,
                    yaw,
                    board,
                    depth,
                    height,
                    color,
                )
            for zb in np.linspace(z0 + 0.05, z0 + height - board, int(rng.integers(3, 6))):
                surf.add_box(
                    center_xy, zb, yaw, length - 2 * board, depth, board, color, density=0.7
                )
                if rng.random() < 0.6:  # books and boxes on the boards
                    fill = rng.uniform(0.2, 0.9) * (length - 0.1)
                    off = rng.uniform(-(length - 0.1 - fill) / 2, (length - 0.1 - fill) / 2)
                    surf.add_box(
                        center_xy + off * ax,
                        zb + board,
                        yaw,
                        fill,
                        depth * 0.8,
                        rng.uniform(0.12, 0.3),
                        _ITEM_COLORS[int(rng.integers(len(_ITEM_COLORS)))],
                        skip=back,
                    )
        case "bed":
            surf.add_box(center_xy, z0, yaw, length, depth, height, color, skip=back)
            surf.add_box(
                center_xy - (depth / 2 - 0.04) * ay,
                z0,
                yaw,
                length + 0.05,
                0.06,
                height + rng.uniform(0.3, 0.6),
                color,
                skip=back,
            )
            if rng.random() < 0.7:  # pillows / duvet bulge
                scene.blobs.append(
                    (
                        np.r_[center_xy - (depth / 2 - 0.3) * ay, z0 + height + 0.06],
                        np.array([length * 0.35, 0.2, 0.07]),
                        color,
                    )
                )
        case "sofa":
            base = 0.42
            surf.add_box(center_xy, z0, yaw, length, depth, base, color, skip=back)
            surf.add_box(
                center_xy - (depth / 2 - 0.1) * ay, z0, yaw, length, 0.2, height, color, skip=back
            )
            for sx in (-1, 1):
                surf.add_box(
                    center_xy + sx * (length / 2 - 0.1) * ax,
                    z0,
                    yaw,
                    0.2,
                    depth,
                    base + 0.2,
                    color,
                    skip=back,
                )
        case _:
            surf.add_box(center_xy, z0, yaw, length, depth, height, color, skip=back)
            tops.append((center_xy, yaw, length, depth, z0 + height))
    return tops


def _place_wall_furniture(
    scene: _Scene, params: DomainParams, rng, obstacles: list, tops: list
) -> None:
    plan = scene.plan
    fill = _u(rng, params.furniture_fill)
    for i in range(plan.num_walls):
        s, t, n, length = _wall_frame(plan, i)
        if length < 0.8:
            continue
        covered, tries = 0.0, 0
        while covered < fill * length and tries < 12:
            tries += 1
            k = int(rng.choice(len(_WALL_ITEMS), p=_WALL_ITEM_P / _WALL_ITEM_P.sum()))
            name, lr, dr, hr = _WALL_ITEMS[k]
            lw, dp, ht = _u(rng, lr), _u(rng, dr), _u(rng, hr)
            if lw > length - 0.1:
                continue
            gap = rng.uniform(0.01, 0.06)
            sc = rng.uniform(lw / 2 + 0.02, length - lw / 2 - 0.02)
            center = s + sc * t + (gap + dp / 2) * n
            yaw = float(np.arctan2(t[1], t[0]))
            corners = rect_corners(center, yaw, lw, dp)
            if not _footprint_ok(plan, corners, obstacles):
                continue
            obstacles.append(corners)
            tops.extend(
                _add_item(
                    scene, rng, name, center, yaw, lw, dp, ht, plan.floor_z, against_wall=True
                )
            )
            if name not in ("desk",):
                scene.footprints.append(corners)
            scene.occluders.extend(_project_occluder(plan, corners, ht))
            covered += lw
            if name == "desk" and rng.random() < 0.8:
                _try_place(
                    scene,
                    rng,
                    "chair",
                    center + (dp / 2 + 0.1) * n,
                    yaw + np.pi + rng.normal(0, 0.3),
                    (0.42, 0.5),
                    (0.42, 0.5),
                    (0.8, 0.95),
                    obstacles,
                    tops,
                )


def _try_place(scene, rng, name, center, yaw, lr, dr, hr, obstacles, tops) -> bool:
    lw, dp, ht = _u(rng, lr), _u(rng, dr), _u(rng, hr)
    corners = rect_corners(center, yaw, lw, dp)
    if not _footprint_ok(scene.plan, corners, obstacles):
        return False
    obstacles.append(corners)
    tops.extend(
        _add_item(scene, rng, name, center, yaw, lw, dp, ht, scene.plan.floor_z, against_wall=False)
    )
    if name not in ("table", "chair"):
        scene.footprints.append(corners)
    scene.occluders.extend(_project_occluder(scene.plan, corners, ht))
    return True


def _random_free_point(plan: RoomPlan, rng, num: int = 64) -> np.ndarray | None:
    lo, hi = plan.polygon.min(0), plan.polygon.max(0)
    cand = rng.uniform(lo, hi, (num, 2))
    ok = cand[plan.free_space(cand)]
    return ok[0] if len(ok) else None


def _place_free_furniture(
    scene: _Scene, params: DomainParams, rng, obstacles: list, tops: list
) -> None:
    plan = scene.plan
    base_yaw = float(np.arctan2(*(plan.polygon[1] - plan.polygon[0])[::-1]))
    for _ in range(int(rng.integers(params.num_free_items[0], params.num_free_items[1] + 1))):
        for _attempt in range(6):
            p = _random_free_point(plan, rng)
            if p is None:
                break
            aligned = rng.random() < 0.8
            yaw = (
                base_yaw
                + int(rng.integers(4)) * np.pi / 2
                + (rng.normal(0, 0.05) if aligned else rng.uniform(0, np.pi))
            )
            kind = rng.choice(["table", "sofa", "bed", "cabinet", "table"])
            match kind:
                case "table":
                    ok = _try_place(
                        scene,
                        rng,
                        "table",
                        p,
                        yaw,
                        (0.8, 2.0),
                        (0.6, 1.1),
                        (0.7, 0.78),
                        obstacles,
                        tops,
                    )
                    if ok:
                        ax = np.array([np.cos(yaw), np.sin(yaw)])
                        for _c in range(int(rng.integers(1, 5))):
                            side = rng.choice([-1, 1])
                            cp = (
                                p
                                + side * _left(ax) * rng.uniform(0.55, 0.8)
                                + ax * rng.uniform(-0.6, 0.6)
                            )
                            _try_place(
                                scene,
                                rng,
                                "chair",
                                cp,
                                yaw + (np.pi if side > 0 else 0) + rng.normal(0, 0.3),
                                (0.42, 0.5),
                                (0.42, 0.5),
                                (0.8, 0.95),
                                obstacles,
                                tops,
                            )
                case "sofa":
                    ok = _try_place(
                        scene,
                        rng,
                        "sofa",
                        p,
                        yaw,
                        (1.6, 2.4),
                        (0.8, 1.0),
                        (0.8, 0.9),
                        obstacles,
                        tops,
                    )
                case "bed":
                    ok = _try_place(
                        scene,
                        rng,
                        "bed",
                        p,
                        yaw,
                        (1.4, 2.0),
                        (1.9, 2.1),
                        (0.45, 0.6),
                        obstacles,
                        tops,
                    )
                case _:
                    ok = _try_place(
                        scene,
                        rng,
                        "cabinet",
                        p,
                        yaw,
                        (0.5, 1.5),
                        (0.4, 0.8),
                        (0.6, 1.3),
                        obstacles,
                        tops,
                    )
            if ok:
                break


def _place_clutter(scene: _Scene, params: DomainParams, rng, obstacles: list, tops: list) -> None:
    """Small boxes and irregular blobs (bags, plants, clothes) on tops and on the floor."""
    plan = scene.plan
    for _ in range(int(rng.integers(params.num_clutter[0], params.num_clutter[1] + 1))):
        color = _ITEM_COLORS[int(rng.integers(len(_ITEM_COLORS)))]
        if tops and rng.random() < 0.5:
            c, yaw, lw, dp, z = tops[int(rng.integers(len(tops)))]
            ax = np.array([np.cos(yaw), np.sin(yaw)])
            p = c + ax * rng.uniform(-0.4, 0.4) * lw + _left(ax) * rng.uniform(-0.4, 0.4) * dp
        else:
            p = _random_free_point(plan, rng)
            if p is None:
                continue
            z = plan.floor_z
            if rng.random() < 0.6:
                # Things stand along walls more than in the middle of the room.
                i = int(rng.integers(plan.num_walls))
                s, t, n, length = _wall_frame(plan, i)
                p = s + rng.uniform(0.1, 0.9) * length * t + rng.uniform(0.1, 0.4) * n
                if not plan.free_space(p[None])[0]:
                    continue
        if rng.random() < 0.5:
            size = rng.uniform(0.1, 0.5, 3) * np.array([1, 1, 0.8])
            corners = rect_corners(p, rng.uniform(0, np.pi), size[0], size[1])
            scene.surfaces.add_box(p, z, rng.uniform(0, np.pi), size[0], size[1], size[2], color)
            if z == plan.floor_z:
                scene.occluders.extend(_project_occluder(plan, corners, size[2]))
        else:
            radii = rng.uniform(0.08, 0.35, 3)
            scene.blobs.append((np.r_[p, z + radii[2]], radii, color))


def _free_interval(rng, used: list, length: float, width: float, margin: float = 0.15):
    """Start of a free stretch ``width`` long on a wall (recorded in ``used``), or None."""
    if width > length - 2 * margin:
        return None
    for _ in range(6):
        a = rng.uniform(margin, length - width - margin)
        if all(a + width < u0 - 0.1 or a > u1 + 0.1 for u0, u1 in used):
            used.append((a, a + width))
            return a
    return None


def _add_openings(scene: _Scene, params: DomainParams, rng, obstacles: list) -> None:
    """Doors and windows (holes in the wall), plus what hangs on or in front of walls."""
    plan, surf = scene.plan, scene.surfaces
    h = plan.height
    door_wall = int(rng.integers(plan.num_walls))
    for i in range(plan.num_walls):
        s, t, n, length = _wall_frame(plan, i)
        s3, t3, n3 = np.r_[s, plan.floor_z], np.r_[t, 0.0], np.r_[n, 0.0]
        used: list[tuple[float, float]] = []

        if (i == door_wall or rng.random() < 0.2) and length > 1.2:
            dw, dh = rng.uniform(0.75, 1.0), min(rng.uniform(1.95, 2.15), h - 0.1)
            a = _free_interval(rng, used, length, dw)
            if a is not None:
                scene.openings.append(_Opening(i, a, a + dw, -1.0, dh))
                # Keep furniture out of the door's swing.
                obstacles.append(
                    rect_corners(
                        s + (a + dw / 2) * t + 0.45 * n,
                        float(np.arctan2(t[1], t[0])),
                        dw + 0.2,
                        0.9,
                    )
                )
                if rng.random() < 0.4:  # open door leaf standing in the room
                    ang = rng.uniform(1.2, 1.8)
                    hinge = s + a * t
                    leaf_dir = np.cos(ang) * t + np.sin(ang) * n
                    surf.add(
                        np.r_[hinge, plan.floor_z],
                        np.r_[leaf_dir * dw, 0],
                        [0, 0, dh],
                        np.r_[_left(leaf_dir), 0],
                        FURNITURE,
                        _ITEM_COLORS[1],
                    )
                if rng.random() < params.door_leak_probability:
                    # The next room seen through the doorway: floor and a far wall behind this wall.
                    depth, spread = rng.uniform(0.4, 1.2), rng.uniform(0.1, 0.4)
                    o = s3 + (a - spread) * t3 - 0.02 * n3
                    surf.add(
                        o,
                        t3 * (dw + 2 * spread),
                        -n3 * depth,
                        [0, 0, 1],
                        OUTSIDE,
                        _FLOOR_COLORS[int(rng.integers(5))],
                        0.4,
                    )
                    surf.add(
                        o - n3 * depth,
                        t3 * (dw + 2 * spread),
                        [0, 0, dh + 0.3],
                        n3,
                        OUTSIDE,
                        _WALL_COLORS[int(rng.integers(5))],
                        0.3,
                    )
        if length > 1.5 and rng.random() < 0.35 and not plan.is_partition[i]:
            for _ in range(int(rng.integers(1, 3))):
                ww = rng.uniform(0.6, min(2.2, length - 0.6))
                sill = rng.uniform(0.6, 1.0)
                top = min(sill + rng.uniform(0.9, 1.6), h - 0.15)
                a = _free_interval(rng, used, length, ww, 0.3)
                if a is None:
                    continue
                scene.openings.append(_Opening(i, a, a + ww, sill, top))
                # Window sill board and the frame give a few points in the opening.
                surf.add(
                    s3 + (a - 0.05) * t3 + sill * np.array([0, 0, 1]),
                    t3 * (ww + 0.1),
                    n3 * 0.2,
                    [0, 0, 1],
                    WALL_ITEM,
                    _WALL_COLORS[0],
                    0.8,
                )
                if rng.random() < 0.4:
                    # Curtains: a wavy surface in front of the window, hiding the wall behind.
                    off, c0, c1 = (
                        rng.uniform(0.06, 0.15),
                        a - rng.uniform(0.1, 0.3),
                        a + ww + rng.uniform(0.1, 0.3),
                    )
                    zb = rng.uniform(0.02, sill)
                    zt = min(top + 0.15, h - 0.02)
                    c0, c1 = max(c0, 0.0), min(c1, length)
                    color = _ITEM_COLORS[int(rng.integers(len(_ITEM_COLORS)))]
                    for part in (
                        (c0, c0 + rng.uniform(0.25, 0.45) * (c1 - c0)),
                        (c1 - rng.uniform(0.25, 0.45) * (c1 - c0), c1),
                    ):
                        surf.add(
                            s3 + part[0] * t3 + off * n3 + zb * np.array([0, 0, 1]),
                            t3 * (part[1] - part[0]),
                            [0, 0, zt - zb],
                            n3,
                            WALL_ITEM,
                            color,
                            1.2,
                            wave=(
                                rng.uniform(0.02, 0.05),
                                rng.uniform(0.12, 0.3),
                                rng.uniform(0, 6.3),
                            ),
                        )
                        scene.occluders.append(_Opening(i, part[0], part[1], zb, zt))
                elif rng.random() < 0.35:
                    # Radiator under the window.
                    rw = min(ww, rng.uniform(0.6, 1.4))
                    c = s + (a + ww / 2) * t + 0.07 * n
                    corners = rect_corners(c, float(np.arctan2(t[1], t[0])), rw, 0.1)
                    surf.add_box(
                        c,
                        plan.floor_z + 0.12,
                        float(np.arctan2(t[1], t[0])),
                        rw,
                        0.1,
                        min(sill - 0.2, 0.6),
                        _WALL_COLORS[0],
                        skip=("-y",),
                    )
                    scene.occluders.append(
                        _Opening(i, a + ww / 2 - rw / 2, a + ww / 2 + rw / 2, 0.1, sill - 0.08)
                    )
                    obstacles.append(corners)
        # Pictures, boards and screens hang a few cm in front of the wall.
        for _ in range(int(rng.poisson(0.5))):
            pw, ph = rng.uniform(0.3, 1.6), rng.uniform(0.3, 1.1)
            a = _free_interval(rng, used, length, pw, 0.1)
            if a is None:
                continue
            zc = rng.uniform(1.1, min(1.9, h - ph / 2 - 0.1))
            thick = rng.uniform(0.01, 0.06)
            color = _ITEM_COLORS[int(rng.integers(len(_ITEM_COLORS)))]
            surf.add(
                s3 + a * t3 + thick * n3 + (zc - ph / 2) * np.array([0, 0, 1]),
                t3 * pw,
                [0, 0, ph],
                n3,
                WALL_ITEM,
                color,
            )
            scene.occluders.append(_Opening(i, a, a + pw, zc - ph / 2, zc + ph / 2))


def build_scene(plan: RoomPlan, params: DomainParams, rng: np.random.Generator) -> _Scene:
    """All surfaces of a room: walls, floor, ceiling, openings, furniture, clutter."""
    scene = _Scene(plan, _Surfaces(), [], [], [], [])
    surf = scene.surfaces
    h = plan.height
    wall_color = _WALL_COLORS[int(rng.integers(len(_WALL_COLORS)))]
    for i in range(plan.num_walls):
        s, t, n, length = _wall_frame(plan, i)
        # Long-period unevenness: walls are not perfect planes in reconstructions.
        wave = (rng.uniform(0, params.wall_bow), rng.uniform(1.5, 5.0), rng.uniform(0, 6.3))
        surf.add(
            np.r_[s, plan.floor_z],
            np.r_[t * length, 0],
            [0, 0, h],
            np.r_[n, 0],
            WALL,
            wall_color,
            WALL_DENSITY,
            wall=i,
            wave=wave,
        )
    if plan.partition is not None:
        # End cap of the interior wall (not a GT wall: too narrow to be a SceneCAD quad).
        fp = plan.partition
        cap = fp[2] - fp[3]
        surf.add(
            np.r_[fp[3], plan.floor_z],
            np.r_[cap, 0],
            [0, 0, h],
            np.r_[_left(cap) / np.linalg.norm(cap), 0] * -1,
            FURNITURE,
            wall_color,
        )
    lo, hi = plan.polygon.min(0), plan.polygon.max(0)
    size = hi - lo
    surf.add(
        [lo[0], lo[1], plan.floor_z],
        [size[0], 0, 0],
        [0, size[1], 0],
        [0, 0, 1],
        FLOOR,
        _FLOOR_COLORS[int(rng.integers(5))],
    )
    surf.add(
        [lo[0], lo[1], plan.floor_z + h],
        [size[0], 0, 0],
        [0, size[1], 0],
        [0, 0, -1],
        CEILING,
        wall_color,
    )
    obstacles: list[np.ndarray] = [] if plan.partition is None else [plan.partition]
    tops: list = []
    _add_openings(scene, params, rng, obstacles)
    _place_wall_furniture(scene, params, rng, obstacles, tops)
    _place_free_furniture(scene, params, rng, obstacles, tops)
    _place_clutter(scene, params, rng, obstacles, tops)
    return scene


# ------------------------------------------------------------------ sampling


@dataclass(frozen=True)
class _Coverage:
    """Scene-level removal rules, fixed once per scan so every sampling round agrees."""

    ceiling_band: float  # 0: no ceiling
    height_cut: float  # above floor; inf: none
    sector: tuple[float, float] | None  # (start angle, width) as seen from the room centre
    centre: np.ndarray
    holes: np.ndarray  # (K, 4) centre xyz, radius
    bumps: np.ndarray  # (J, 4) centre xyz, radius of density bumps
    patch_density: np.ndarray  # per-surface multiplier


def _sample_coverage(scene: _Scene, params: DomainParams, rng) -> _Coverage:
    plan = scene.plan
    lo, hi = plan.polygon.min(0), plan.polygon.max(0)
    num_holes = int(rng.integers(params.num_holes[0], params.num_holes[1] + 1))
    hole_xy = rng.uniform(lo, hi, (num_holes, 2))
    hole_z = plan.floor_z + rng.uniform(0, plan.height, num_holes)
    holes = np.column_stack([hole_xy, hole_z, rng.uniform(*params.hole_radius, num_holes)])
    bumps = np.column_stack(
        [
            rng.uniform(lo, hi, (4, 2)),
            plan.floor_z + rng.uniform(0, plan.height, 4),
            rng.uniform(1.0, 3.0, 4),
        ]
    )
    sector = None
    if rng.random() < params.sector_probability:
        sector = (rng.uniform(0, 2 * np.pi), np.deg2rad(_u(rng, params.sector_degrees)))
    return _Coverage(
        ceiling_band=_u(rng, params.ceiling_band)
        if rng.random() < params.ceiling_probability
        else 0.0,
        height_cut=_u(rng, params.height_cut)
        if rng.random() < params.height_cut_probability
        else np.inf,
        sector=sector,
        centre=plan.polygon.mean(0),
        holes=holes,
        bumps=bumps,
        patch_density=np.exp(rng.normal(0, params.density_jitter, len(scene.surfaces.kind))),
    )


def _in_regions(wall_idx: np.ndarray, s: np.ndarray, z: np.ndarray, regions: list) -> np.ndarray:
    """(M,) wall ids and local coordinates of wall points -> (M,) bool inside any region."""
    hit = np.zeros(len(s), bool)
    order = np.argsort(wall_idx, kind="stable")
    bounds = np.searchsorted(wall_idx[order], np.arange(wall_idx.max() + 2))
    for r in regions:
        sel = order[bounds[r.wall] : bounds[r.wall + 1]]
        hit[sel] |= (s[sel] >= r.s0) & (s[sel] <= r.s1) & (z[sel] >= r.z0) & (z[sel] <= r.z1)
    return hit


def _sample_round(scene: _Scene, cov: _Coverage, params: DomainParams, num: int, rng):
    """Sample ``num`` raw surface points and apply every removal rule.

    Returns (points (M, 3), normals (M, 3), colors (M, 3)) with M <= num.
    """
    surf, plan = scene.surfaces, scene.plan
    origin, u, v = np.array(surf.origin), np.array(surf.u), np.array(surf.v)
    normal = np.array(surf.normal)
    kinds, walls = np.array(surf.kind), np.array(surf.wall)
    area = np.linalg.norm(np.cross(u, v), axis=1)
    weight = area * np.array(surf.density) * cov.patch_density
    counts = rng.multinomial(num, weight / weight.sum())
    idx = np.repeat(np.arange(len(area)), counts)
    a, b = rng.random(len(idx)), rng.random(len(idx))
    pts = origin[idx] + a[:, None] * u[idx] + b[:, None] * v[idx]
    nrm = normal[idx].copy()
    wave = np.array(surf.wave)[idx]  # (M, 3)
    ulen = np.linalg.norm(u[idx], axis=1)
    phase = 2 * np.pi * a * ulen / wave[:, 1] + wave[:, 2]
    pts += (wave[:, 0] * np.sin(phase))[:, None] * nrm
    slope = wave[:, 0] * 2 * np.pi / wave[:, 1] * np.cos(phase)
    nrm -= slope[:, None] * u[idx] / np.maximum(ulen, 1e-9)[:, None]
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    kind, wall = kinds[idx], walls[idx]
    col = np.array(surf.color)[idx]

    # Irregular blobs: points on ellipsoids, normals from the ellipsoid gradient.
    if scene.blobs:
        per_blob = max(1, int(num * 0.004))
        for centre, radii, color in scene.blobs:
            d = rng.normal(size=(per_blob, 3))
            d /= np.linalg.norm(d, axis=1, keepdims=True)
            d[:, 2] = np.abs(d[:, 2]) * 0.8 + d[:, 2] * 0.2  # mostly the visible upper half
            p = centre + d * radii * rng.uniform(0.85, 1.1, (per_blob, 1))
            n = d / radii
            pts = np.concatenate([pts, p])
            nrm = np.concatenate([nrm, n / np.linalg.norm(n, axis=1, keepdims=True)])
            kind = np.concatenate([kind, np.full(per_blob, FURNITURE)])
            wall = np.concatenate([wall, np.full(per_blob, -1)])
            col = np.concatenate([col, np.broadcast_to(color, (per_blob, 3))])

    keep = np.ones(len(pts), bool)
    xy = pts[:, :2]
    z_rel = pts[:, 2] - plan.floor_z
    flat = (kind == FLOOR) | (kind == CEILING)
    keep[flat] = plan.free_space(xy[flat])
    # The floor is hidden under furniture standing on it.
    floor_idx = np.flatnonzero(keep & (kind == FLOOR))
    floor_xy = xy[floor_idx]
    for fp in scene.footprints:
        lo, hi = fp.min(0), fp.max(0)
        near = np.flatnonzero(((floor_xy >= lo) & (floor_xy <= hi)).all(1))
        keep[floor_idx[near[points_in_polygon(floor_xy[near], fp)]]] = False
    # Ceiling: only a band next to the walls is reconstructed (ScanNet) or wider patches (ARKit).
    ceil = np.flatnonzero(keep & (kind == CEILING))
    if len(ceil):
        if cov.ceiling_band <= 0:
            keep[ceil] = False
        else:
            d = distance_to_segments(xy[ceil], plan.wall_starts, plan.wall_ends).min(1)
            keep[ceil] &= (d < cov.ceiling_band) & (rng.random(len(ceil)) < 0.6)
    # Wall openings and occlusion, in each wall's local coordinates.
    wall_idx = np.flatnonzero(kind == WALL)
    if len(wall_idx):
        wi = wall[wall_idx]
        s = (
            (xy[wall_idx] - plan.wall_starts[wi]) * _unit(plan.wall_ends[wi] - plan.wall_starts[wi])
        ).sum(1)
        hidden = _in_regions(wi, s, z_rel[wall_idx], scene.openings + scene.occluders)
        keep[wall_idx[hidden]] = False
    # The sensor never reached above the cut height (except the ceiling band, seen looking up).
    keep &= (z_rel < cov.height_cut) | (kind == CEILING)
    if cov.sector is not None:
        ang = np.mod(
            np.arctan2(xy[:, 1] - cov.centre[1], xy[:, 0] - cov.centre[0]) - cov.sector[0],
            2 * np.pi,
        )
        keep &= (ang > cov.sector[1]) | (rng.random(len(pts)) < 0.04)
    for hole in cov.holes:
        near = np.flatnonzero(np.abs(pts[:, 0] - hole[0]) < hole[3])
        keep[near[np.sum((pts[near] - hole[:3]) ** 2, axis=1) < hole[3] ** 2]] = False
    # Uneven coverage: density falls off away from where the sensor lingered.
    if params.density_jitter > 0.3:
        dens = np.zeros(len(pts))
        for bump in cov.bumps:
            dens += np.exp(-np.sum((pts - bump[:3]) ** 2, axis=1) / (2 * bump[3] ** 2))
        keep &= rng.random(len(pts)) < np.clip(0.25 + dens, 0, 1)
    return pts[keep], nrm[keep], col[keep]


def _unit(d: np.ndarray) -> np.ndarray:
    return d / np.maximum(np.linalg.norm(d, axis=-1, keepdims=True), 1e-12)


def _yaw_matrix(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def generate_room(
    domain: str, rng: np.random.Generator, scan_id: str, params: DomainParams | None = None
) -> Scan:
    """One synthetic scan of ``domain`` (``scannet`` or ``arkit``), fully determined by ``rng``;
    ``params`` replaces the domain's statistics (diagnostics: :func:`domain_params`)."""
    scan, _ = generate_room_with_plan(domain, rng, scan_id, params)
    return scan


def generate_room_with_plan(
    domain: str, rng: np.random.Generator, scan_id: str, params: DomainParams | None = None
) -> tuple[Scan, RoomPlan]:
    """:func:`generate_room` plus the plan it was drawn from, expressed in the scan's frame
    (rotated by the domain's yaw), for tests and figures."""
    params = params or domain_params(domain)
    plan = generate_plan(params, rng)
    scene = build_scene(plan, params, rng)
    cov = _sample_coverage(scene, params, rng)
    target = int(rng.integers(params.num_points[0], params.num_points[1] + 1))
    noise = _u(rng, params.noise_sigma)
    outlier_frac = _u(rng, params.outlier_fraction)
    num_inliers = target - int(round(outlier_frac * target))
    parts, total, request = [], 0, int(1.8 * num_inliers)
    for _ in range(6):
        p, n, c = _sample_round(scene, cov, params, request, rng)
        parts.append((p, n, c))
        total += len(p)
        if total >= num_inliers:
            break
        # Size the next round from this round's keep rate (heavy removal in partial scans).
        request = int(1.2 * (num_inliers - total) / max(len(p) / request, 0.05)) + 1000
    pts = np.concatenate([q[0] for q in parts])
    nrm = np.concatenate([q[1] for q in parts])
    col = np.concatenate([q[2] for q in parts])
    pick = rng.permutation(len(pts))[:num_inliers]
    pts, nrm, col = pts[pick], nrm[pick], col[pick]
    pts = pts + rng.normal(0, noise, pts.shape)
    nrm = _unit(nrm + rng.normal(0, params.normal_noise, nrm.shape))
    # Shading and per-point jitter so colours look like a reconstruction, not flat paint.
    col = col * (0.8 + 0.2 * np.abs(nrm[:, 2:3])) + rng.normal(0, 8, col.shape)
    # Outliers: uniform in the room's box, random normals, grey.
    num_out = target - num_inliers
    lo = np.r_[plan.polygon.min(0) - 0.3, plan.floor_z - 0.2]
    hi = np.r_[plan.polygon.max(0) + 0.3, plan.floor_z + plan.height + 0.2]
    out_p = rng.uniform(lo, hi, (num_out, 3))
    out_n = _unit(rng.normal(size=(num_out, 3)))
    order = rng.permutation(target)
    pts = np.concatenate([pts, out_p])[order]
    nrm = np.concatenate([nrm, out_n])[order]
    col = np.concatenate([col, np.full((num_out, 3), 128.0)])[order]
    walls = plan.wall_quads()
    yaw = float(rng.uniform(0, 2 * np.pi)) if params.random_yaw else 0.0
    if yaw:
        rot = _yaw_matrix(yaw)
        pts, nrm = pts @ rot.T, nrm @ rot.T
        walls = walls.copy()
        walls[:, 0:3] = walls[:, 0:3].astype(np.float64) @ rot.T
        walls[:, 3:6] = walls[:, 3:6].astype(np.float64) @ rot.T
        walls[:, 5] = 0.0
    scan = Scan(
        scan_id=scan_id,
        points=pts.astype(np.float32),
        colors=np.clip(col, 0, 255).astype(np.uint8),
        normals=_unit(nrm).astype(np.float32),
        walls=walls.astype(np.float32),
        domain=f"synthetic-{domain}",
        source=scan_id,
    )
    return validate_scan(scan), _with_yaw(plan, yaw)


def _with_yaw(plan: RoomPlan, yaw: float) -> RoomPlan:
    """The plan expressed in the scan's (rotated) frame."""
    if not yaw:
        return plan
    rot = _yaw_matrix(yaw)[:2, :2]
    return RoomPlan(
        shape=plan.shape,
        polygon=plan.polygon @ rot.T,
        wall_starts=plan.wall_starts @ rot.T,
        wall_ends=plan.wall_ends @ rot.T,
        is_partition=plan.is_partition,
        partition=None if plan.partition is None else plan.partition @ rot.T,
        floor_z=plan.floor_z,
        height=plan.height,
    )


# ------------------------------------------------------------------ datasets (I/O)


def scan_id_for(domain: str, seed: int, index: int) -> str:
    return f"synth-{domain}-{seed}-{index:05d}"


def scan_rng(seed: int, index: int) -> np.random.Generator:
    """The child generator of scan ``index``: independent of how many scans are made."""
    return np.random.default_rng(np.random.SeedSequence([seed, index]))


SYNTH_MANIFEST = "synth.json"


def domain_params(domain: str, random_yaw: bool | None = None) -> DomainParams:
    """The statistics of ``domain``, optionally with the yaw rotation switched (the rooms are
    the same either way: the yaw is drawn after everything else)."""
    if domain not in DOMAINS:
        raise ValueError(f"unknown synthetic domain {domain!r}; expected one of {sorted(DOMAINS)}")
    params = DOMAINS[domain]
    return params if random_yaw is None else replace(params, random_yaw=random_yaw)


def synth_manifest(domain: str, seed: int, params: DomainParams | None = None) -> dict:
    """What a generated folder was made from: domain, seed and the statistics, so a folder
    made by an older version of :data:`DOMAINS` is recognised (scans are a pure function of
    these and the scan index)."""
    fields = asdict(params or domain_params(domain))
    return {
        "domain": domain,
        "seed": seed,
        "params": {k: list(v) if isinstance(v, tuple) else v for k, v in fields.items()},
    }


def synthesize_dataset(
    domain: str,
    num_scans: int,
    seed: int,
    out: str,
    fs=None,
    progress: bool = True,
    random_yaw: bool | None = None,
) -> list[str]:
    """Write ``<out>/<scan_id>.npz`` for scans 0..num_scans-1 and return their paths, and
    ``<out>/synth.json`` (:func:`synth_manifest`) once all are written. ``random_yaw``
    overrides the domain's (None: keep it)."""
    import json
    import posixpath

    from omnipq.data.store import resolve_location, write_scan

    params = domain_params(domain, random_yaw)
    indices = range(num_scans)
    if progress:
        from tqdm import tqdm

        indices = tqdm(indices, desc=f"synth {domain}", unit="scan")
    paths = []
    for i in indices:
        scan = generate_room(domain, scan_rng(seed, i), scan_id_for(domain, seed, i), params)
        paths.append(write_scan(scan, out, fs=fs))
    store, folder = resolve_location(out, fs, None)
    store.makedirs(folder, exist_ok=True)
    manifest = {**synth_manifest(domain, seed, params), "num_scans": num_scans}
    store.pipe_file(posixpath.join(folder, SYNTH_MANIFEST), json.dumps(manifest).encode())
    return paths


def ensure_synthetic_data(data: DataConfig, specs: dict[str, SynthSpec]) -> None:
    """Generate each ``[synthesize]`` folder of a job file that is missing (local folders
    only: an S3 pool is the user's data, never generated)."""
    for key, spec in specs.items():
        location = getattr(data, key)
        if not location or "://" in location or Path(location).is_dir():
            continue
        log.info("generating %d synthetic %s rooms into %s", spec.num_scans, spec.domain, location)
        synthesize_dataset(spec.domain, spec.num_scans, spec.seed, location)


def run_synth(args: argparse.Namespace) -> int:
    """``omnipq data synth --domain D --num-scans N --seed S --out DIR``."""
    if args.num_scans < 0:
        raise SystemExit("--num-scans must be >= 0")
    paths = synthesize_dataset(
        args.domain, args.num_scans, args.seed, args.out, random_yaw=args.random_yaw
    )
    print(f"wrote {len(paths)} synthetic-{args.domain} scans to {args.out}")
    return 0
