"""The procedural world of the demo: roads, box-shaped landmarks, and routes along the roads.

Everything is in a local metric frame, x east, y north, z up (metres). A world is built from a
road graph (nodes and the edges a route drives along); landmarks are placed once per *edge*, not
per visit, so a stretch that a route drives twice shows the same landmarks both times.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

#: Landmark kinds (a tree is a trunk box plus a canopy box of kind CANOPY).
BUILDING, SHOPFRONT, POLE, TRUNK, CANOPY, HEDGE, SIGN = range(7)


@dataclass(frozen=True)
class Boxes:
    """M upright boxes, the only primitive the renderer knows.

    Attributes:
        centre_xy_m: (M, 2) footprint centre, metres.
        half_m: (M, 2) half extents along the box's own axes (along, across), metres.
        yaw_rad: (M,) angle of the box's "along" axis from east, counter-clockwise, radians.
        z_m: (M, 2) bottom and top height above ground, metres.
        rgb: (M, 3) float32 base colour in [0, 255].
        kind: (M,) int8, one of the kind constants of this module.
        group: (M,) int32, the landmark each box belongs to (a tree is two boxes of one group).
    """

    centre_xy_m: np.ndarray
    half_m: np.ndarray
    yaw_rad: np.ndarray
    z_m: np.ndarray
    rgb: np.ndarray
    kind: np.ndarray
    group: np.ndarray

    def __len__(self) -> int:
        return len(self.centre_xy_m)

    def corners(self) -> np.ndarray:
        """(M, 8, 3) corners: indices 0-3 the bottom ring (counter-clockwise seen from above), 4-7 the top."""
        c, s = np.cos(self.yaw_rad), np.sin(self.yaw_rad)
        along = np.stack([c, s], -1) * self.half_m[:, :1]
        across = np.stack([-s, c], -1) * self.half_m[:, 1:]
        ring = np.stack([-along - across, along - across, along + across, -along + across], 1)
        ring = ring + self.centre_xy_m[:, None, :]
        bottom = np.concatenate([ring, np.repeat(self.z_m[:, None, :1], 4, 1)], -1)
        top = np.concatenate([ring, np.repeat(self.z_m[:, None, 1:], 4, 1)], -1)
        return np.concatenate([bottom, top], 1)

    @staticmethod
    def concat(parts: Sequence[Boxes]) -> Boxes:
        """One Boxes holding all of ``parts`` in order."""
        return Boxes(*(np.concatenate([getattr(p, f) for p in parts]) for f in
                       ("centre_xy_m", "half_m", "yaw_rad", "z_m", "rgb", "kind", "group")))


@dataclass(frozen=True)
class World:
    """A named world: its landmarks and its road segments ((E, 2, 2) metres, ``road_half_m`` wide each side)."""

    name: str
    boxes: Boxes
    roads_m: np.ndarray
    road_half_m: float


@dataclass(frozen=True)
class Route:
    """A drivable centreline sampled densely.

    Attributes:
        xy_m: (P, 2) points about ``step_m`` apart, metres.
        s_m: (P,) arc length from the start, metres.
        heading_rad: (P,) direction of travel, clockwise from north, radians in [0, 2π).
        curvature: (P,) signed curvature 1/m, positive turning right (clockwise).
    """

    xy_m: np.ndarray
    s_m: np.ndarray
    heading_rad: np.ndarray
    curvature: np.ndarray

    @property
    def length_m(self) -> float:
        return float(self.s_m[-1])

    def at(self, s_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Position (N, 2) and heading (N,) (radians from north) at arc lengths ``s_m`` (N,)."""
        s_m = np.clip(np.asarray(s_m, np.float64), 0.0, self.length_m)
        xy = np.column_stack([np.interp(s_m, self.s_m, self.xy_m[:, i]) for i in range(2)])
        # Interpolate the heading through its unit vector so it wraps correctly at north.
        sx = np.interp(s_m, self.s_m, np.sin(self.heading_rad))
        cy = np.interp(s_m, self.s_m, np.cos(self.heading_rad))
        return xy, np.mod(np.arctan2(sx, cy), 2 * np.pi)


# -- routes ---------------------------------------------------------------------------------------

def fillet_route(nodes_m: np.ndarray, radii_m: Sequence[float] | float, step_m: float = 0.5) -> Route:
    """A route through ``nodes_m`` (K, 2) with every interior corner rounded by a circular arc.

    Args:
        nodes_m: (K, 2) polyline vertices, metres; consecutive nodes must differ.
        radii_m: arc radius per interior node (K-2,) or one for all, metres. A corner whose legs are
            too short for its radius gets the largest radius that fits.
        step_m: spacing of the returned samples, metres.
    """
    nodes = np.asarray(nodes_m, np.float64)
    radii = np.broadcast_to(np.asarray(radii_m, np.float64), (max(len(nodes) - 2, 0),))
    pieces: list[np.ndarray] = [nodes[:1]]
    for i in range(1, len(nodes) - 1):
        pieces.append(_corner_arc(nodes[i - 1], nodes[i], nodes[i + 1], float(radii[i - 1]), step_m))
    pieces.append(nodes[-1:])
    return route_from_points(_resample(np.concatenate(pieces), step_m))


def _corner_arc(a: np.ndarray, p: np.ndarray, b: np.ndarray, radius: float, step_m: float) -> np.ndarray:
    """(n, 2) points of the arc rounding corner ``p`` between legs a→p and p→b (just ``p`` if straight)."""
    d1 = (p - a) / np.linalg.norm(p - a)
    d2 = (b - p) / np.linalg.norm(b - p)
    cross = d1[0] * d2[1] - d1[1] * d2[0]
    phi = float(np.arccos(np.clip(d1 @ d2, -1.0, 1.0)))  # turn angle
    if phi < 1e-3:
        return p[None]
    half_leg = 0.45 * min(np.linalg.norm(p - a), np.linalg.norm(b - p))
    radius = min(radius, half_leg / np.tan(phi / 2))
    t = radius * np.tan(phi / 2)
    start = p - d1 * t
    normal = np.array([-d1[1], d1[0]]) * np.sign(cross)  # towards the arc's centre
    centre = start + normal * radius
    a0 = np.arctan2(*(start - centre)[::-1])
    n = max(int(np.ceil(radius * phi / step_m)), 2)
    ang = a0 + np.sign(cross) * np.linspace(0.0, phi, n)
    return centre + radius * np.column_stack([np.cos(ang), np.sin(ang)])


def _resample(points: np.ndarray, step_m: float) -> np.ndarray:
    """(P, 2) points evenly spaced ``step_m`` apart along the polyline ``points``."""
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    keep = np.concatenate([[True], seg > 1e-9])
    points, s = points[keep], np.concatenate([[0.0], np.cumsum(seg[seg > 1e-9])])
    grid = np.linspace(0.0, s[-1], max(int(round(s[-1] / step_m)), 1) + 1)
    return np.column_stack([np.interp(grid, s, points[:, 0]), np.interp(grid, s, points[:, 1])])


def route_from_points(xy_m: np.ndarray) -> Route:
    """A :class:`Route` (arc length, heading, curvature) from (P, 2) evenly spaced points."""
    xy = np.asarray(xy_m, np.float64)
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
    d = np.gradient(xy, s, axis=0)
    heading = np.mod(np.arctan2(d[:, 0], d[:, 1]), 2 * np.pi)
    unwrapped = np.unwrap(heading)
    curvature = np.gradient(unwrapped, s)
    return Route(xy_m=xy, s_m=s, heading_rad=heading, curvature=curvature)


# -- landmarks ------------------------------------------------------------------------------------

#: Base colours (RGB) the landmark kinds draw from; each landmark jitters its pick.
BUILDING_PALETTE = np.array([
    [150, 80, 60], [170, 120, 80], [200, 190, 160], [120, 110, 100], [220, 210, 190], [90, 60, 50],
    [180, 150, 110], [110, 130, 150], [230, 200, 140], [160, 60, 50], [70, 90, 110], [200, 170, 170],
], np.float32)
SHOP_PALETTE = np.array([
    [200, 30, 40], [30, 90, 200], [240, 200, 30], [30, 150, 70], [240, 120, 20], [130, 40, 160],
    [20, 170, 190], [250, 250, 250], [20, 20, 20], [220, 80, 150],
], np.float32)
GREEN_PALETTE = np.array([[50, 110, 40], [70, 130, 50], [40, 90, 50], [90, 120, 40], [60, 100, 70]], np.float32)


def road_segments(nodes_m: np.ndarray, edges: Sequence[tuple[int, int]]) -> np.ndarray:
    """(E, 2, 2) straight road segments between node pairs ``edges`` of ``nodes_m`` (K, 2)."""
    nodes = np.asarray(nodes_m, np.float64)
    return np.stack([nodes[[a, b]] for a, b in edges])


def route_edges(order: Sequence[int]) -> list[tuple[int, int]]:
    """The distinct undirected edges a route visiting node indices ``order`` drives along."""
    seen: dict[tuple[int, int], None] = {}
    for a, b in zip(order[:-1], order[1:], strict=True):
        seen.setdefault((min(a, b), max(a, b)), None)
    return list(seen)


def build_world(name: str, roads_m: np.ndarray, rng: np.random.Generator, *, road_half_m: float = 4.0,
                density: float = 1.0, style: str = "town") -> World:
    """Landmarks along both sides of every road segment of ``roads_m`` (E, 2, 2).

    Args:
        name: the world's name.
        roads_m: road segments, metres.
        rng: the seeded generator all randomness comes from.
        road_half_m: half the road width, metres; nothing is placed on any road.
        density: scales how often landmarks occur (1 = a town street).
        style: ``"town"`` (mostly buildings and shops), ``"suburb"`` (more trees, lower houses) or
            ``"campus"`` (stone buildings, hedges, trees; narrow paths).
    """
    parts: list[Boxes] = []
    for seg in roads_m:
        for side in (-1.0, 1.0):
            parts.extend(_street_side(seg, side, rng, road_half_m, density, style))
    # Each part is one landmark. Keep a landmark only where its ground footprint is free: not on
    # a road (near junctions the sides of two roads meet) and not on a landmark kept before it.
    occupancy = _Occupancy(roads_m, road_half_m + 0.3)
    keep = [occupancy.claim(part) for part in parts]
    for i, part in enumerate(parts):
        part.group[:] = i
    boxes = Boxes.concat(parts)
    return World(name=name, boxes=_select(boxes, np.asarray(keep)[boxes.group]), roads_m=roads_m,
                 road_half_m=road_half_m)


class _Occupancy:
    """A 0.5 m raster of the ground that roads and kept landmark footprints occupy."""

    CELL_M = 0.5

    def __init__(self, roads_m: np.ndarray, road_half_m: float) -> None:
        lo = roads_m.reshape(-1, 2).min(axis=0) - 80.0
        hi = roads_m.reshape(-1, 2).max(axis=0) + 80.0
        self.origin = lo
        w, h = np.ceil((hi - lo) / self.CELL_M).astype(int) + 1
        self.grid = np.zeros((h, w), np.uint8)
        a, b = roads_m[:, 0], roads_m[:, 1]
        u = (b - a) / np.linalg.norm(b - a, axis=1, keepdims=True)
        n = np.column_stack([-u[:, 1], u[:, 0]]) * road_half_m
        a, b = a - u * road_half_m, b + u * road_half_m
        for quad in np.stack([a - n, b - n, b + n, a + n], 1):
            cv2.fillConvexPoly(self.grid, self._cells(quad), 1)

    def _cells(self, xy: np.ndarray) -> np.ndarray:
        return np.round((xy - self.origin) / self.CELL_M).astype(np.int32)

    def claim(self, part: Boxes) -> bool:
        """Occupy the footprint of ``part``'s ground-standing boxes if all of it is free; say whether it was."""
        ground = part.z_m[:, 0] <= 0.0
        polys = [self._cells(c[:4, :2]) for c in part.corners()[ground]]
        if not polys:
            return True
        pts = np.concatenate(polys)
        x0, y0 = pts.min(axis=0)
        x1, y1 = pts.max(axis=0)
        if x0 < 0 or y0 < 0 or x1 >= self.grid.shape[1] or y1 >= self.grid.shape[0]:
            return False
        mask = np.zeros((y1 - y0 + 1, x1 - x0 + 1), np.uint8)
        for poly in polys:
            cv2.fillConvexPoly(mask, poly - [x0, y0], 1)
        window = self.grid[y0:y1 + 1, x0:x1 + 1]
        if (window & mask).any():
            return False
        window |= mask
        return True


def _select(boxes: Boxes, mask: np.ndarray) -> Boxes:
    return Boxes(boxes.centre_xy_m[mask], boxes.half_m[mask], boxes.yaw_rad[mask], boxes.z_m[mask],
                 boxes.rgb[mask], boxes.kind[mask], boxes.group[mask])


def _street_side(seg: np.ndarray, side: float, rng: np.random.Generator, road_half: float,
                 density: float, style: str) -> list[Boxes]:
    """Landmarks along one side (``side`` = -1 left, +1 right of a→b) of one road segment."""
    a, b = seg
    length = float(np.linalg.norm(b - a))
    u = (b - a) / length
    right = np.array([u[1], -u[0]]) * side
    yaw = float(np.arctan2(u[1], u[0]))
    out: list[Boxes] = []
    s = float(rng.uniform(2.0, 8.0))
    weights = {"town": [0.5, 0.18, 0.1, 0.1, 0.12], "suburb": [0.3, 0.35, 0.15, 0.1, 0.1],
               "campus": [0.45, 0.3, 0.2, 0.0, 0.05]}[style]
    while s < length:
        kind = int(rng.choice(5, p=weights))
        box, width = _landmark(kind, rng, style)
        centre_s = s + width / 2
        if centre_s + width / 2 > length:
            break
        offset = road_half + 1.5 + box.half_m[0, 1] + float(rng.uniform(0.0, 2.0 if kind == 0 else 1.0))
        xy = a + u * centre_s + right * offset
        # Local offsets are (along the road, away from the road); rotate them into the world.
        local = box.centre_xy_m
        centres = xy + local[:, :1] * u + local[:, 1:] * right
        out.append(Boxes(centres, box.half_m, box.yaw_rad + yaw, box.z_m, box.rgb, box.kind, box.group))
        s += width + float(rng.uniform(1.0, 7.0)) / density
    # Street lamps at a steady pitch on this side: tall thin poles, the same colour everywhere.
    for ls in np.arange(float(rng.uniform(5, 20)), length, 28.0 / density):
        xy = a + u * ls + right * (road_half + 0.6)
        out.append(Boxes(xy[None], np.array([[0.12, 0.12]]), np.array([yaw]), np.array([[0.0, 6.0]]),
                         np.array([[90, 90, 95]], np.float32), np.array([POLE], np.int8),
                         np.zeros(1, np.int32)))
    return out


def _landmark(kind: int, rng: np.random.Generator, style: str) -> tuple[Boxes, float]:
    """One landmark of ``kind`` (0 building, 1 tree, 2 hedge, 3 sign, 4 pole) about the origin, and its width."""
    if kind == 0:
        return _building(rng, style)
    if kind == 1:
        return _tree(rng)
    if kind == 2:
        w = float(rng.uniform(4, 14))
        h = float(rng.uniform(0.8, 1.6)) if style != "campus" else float(rng.uniform(1.0, 2.2))
        colour = GREEN_PALETTE[rng.integers(len(GREEN_PALETTE))] if rng.random() < 0.7 else \
            BUILDING_PALETTE[rng.integers(len(BUILDING_PALETTE))]
        return _one(0, 0, w / 2, 0.5, 0, 0, h, _jitter(colour, rng), HEDGE), w
    if kind == 3:
        colour = SHOP_PALETTE[rng.integers(len(SHOP_PALETTE))]
        pole = _one(0, 0, 0.08, 0.08, 0, 0, 3.0, np.array([70, 70, 75], np.float32), POLE)
        panel = _one(0, -0.15, float(rng.uniform(0.4, 0.9)), 0.05, 0, float(rng.uniform(1.8, 2.2)),
                     float(rng.uniform(2.6, 3.2)), _jitter(colour, rng), SIGN)
        return Boxes.concat([pole, panel]), 2.0
    h = float(rng.uniform(3.5, 8.0))
    return _one(0, 0, 0.2, 0.2, 0, 0, h, _jitter(np.array([60, 60, 70], np.float32), rng), POLE), 1.0


def _building(rng: np.random.Generator, style: str) -> tuple[Boxes, float]:
    """A building (and perhaps a shopfront box in front of it) and its width along the road."""
    w = float(rng.uniform(7, 24) if style != "suburb" else rng.uniform(7, 12))
    depth = float(rng.uniform(6, 14))
    low, high = {"town": (5, 20), "suburb": (4, 8), "campus": (7, 16)}[style]
    h = float(rng.uniform(low, high))
    pal = BUILDING_PALETTE[:6] if style == "campus" else BUILDING_PALETTE
    body = _one(0, 0, w / 2, depth / 2, 0, 0, h, _jitter(pal[rng.integers(len(pal))], rng), BUILDING)
    parts = [body]
    if style == "town" and rng.random() < 0.6:
        shop = SHOP_PALETTE[rng.integers(len(SHOP_PALETTE))]
        # The shopfront sits on the road side of the body: -y is towards the road (see _street_side).
        parts.append(_one(0, -depth / 2 - 0.15, w / 2 * float(rng.uniform(0.6, 0.98)), 0.15, 0, 0,
                          float(rng.uniform(2.6, 3.6)), _jitter(shop, rng), SHOPFRONT))
    if rng.random() < 0.35:  # a roof storey of another colour makes the skyline distinctive
        top = BUILDING_PALETTE[rng.integers(len(BUILDING_PALETTE))]
        parts.append(_one(0, 0.5, w / 2 * 0.8, depth / 2 * 0.7, 0, h, h + float(rng.uniform(1.5, 4)),
                          _jitter(top, rng), BUILDING))
    return Boxes.concat(parts), w


def _tree(rng: np.random.Generator) -> tuple[Boxes, float]:
    """A trunk and its canopy (kept adjacent: the canopy follows its trunk) and the tree's width."""
    r = float(rng.uniform(1.5, 3.2))
    trunk_top = float(rng.uniform(2.0, 3.2))
    trunk = _one(0, 0, 0.2, 0.2, 0, 0, trunk_top + 0.5, np.array([90, 65, 45], np.float32), TRUNK)
    canopy = _one(0, 0, r, r, float(rng.uniform(0, np.pi / 2)), trunk_top, trunk_top + float(rng.uniform(2.5, 6)),
                  _jitter(GREEN_PALETTE[rng.integers(len(GREEN_PALETTE))], rng), CANOPY)
    return Boxes.concat([trunk, canopy]), 2 * r


def _one(x: float, y: float, half_along: float, half_across: float, yaw: float, z0: float, z1: float,
         rgb: np.ndarray, kind: int) -> Boxes:
    # In _street_side the local frame is (along, across-away-from-road); -y faces the road.
    return Boxes(np.array([[x, y]]), np.array([[half_along, half_across]]), np.array([yaw]),
                 np.array([[z0, z1]]), np.asarray(rgb, np.float32)[None], np.array([kind], np.int8),
                 np.zeros(1, np.int32))


def _jitter(rgb: np.ndarray, rng: np.random.Generator, amount: float = 18.0) -> np.ndarray:
    """``rgb`` moved by a random offset of up to ``amount`` per channel, clipped to [0, 255]."""
    return np.clip(rgb + rng.uniform(-amount, amount, 3), 0, 255).astype(np.float32)
