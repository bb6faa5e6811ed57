"""Render small images of a :class:`~odoviz_server.demo.world.World` from a pinhole camera.

Painter's algorithm with OpenCV polygon fills: a sky/ground gradient, the roads, then every box
face that faces the camera, far to near, shaded by a condition's light and fogged by distance.
Only the geometry and the condition decide the pixels (plus a per-frame seed for snow flakes and
exposure flicker), so the same place looks alike on every visit and different places differ.

Camera frame: x right, y down, z forward (metres); the camera looks horizontally along a heading.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from odoviz_server.demo.world import CANOPY, HEDGE, Boxes, World
from odoviz_server.io.atomic import write_atomic

#: Corner indices of the six faces of a box (see :meth:`Boxes.corners`): four sides, top, bottom.
FACES = np.array([[0, 1, 5, 4], [1, 2, 6, 5], [2, 3, 7, 6], [3, 0, 4, 7], [4, 5, 6, 7], [0, 3, 2, 1]])
NEAR_M = 0.3
FAR_M = 160.0
_SHIFT = 4  # fixed-point bits of the polygon coordinates given to OpenCV (sub-pixel edges)


@dataclass(frozen=True)
class Camera:
    """A pinhole camera: ``width`` × ``height`` pixels, focal ``fx`` pixels (square pixels, centred
    principal point), mounted ``height_m`` above the ground."""

    width: int
    height: int
    fx: float
    height_m: float = 1.5

    @property
    def cx(self) -> float:
        return self.width / 2.0

    @property
    def cy(self) -> float:
        return self.height / 2.0


@dataclass(frozen=True)
class Condition:
    """Lighting and weather of one traversal (colours RGB in [0, 255]).

    Attributes:
        name: e.g. ``"day"``.
        sky_top, sky_horizon, ground: background colours.
        road: road surface colour.
        light: unit vector towards the light (east, north, up).
        ambient, diffuse: shading weights.
        tint: per-channel gain applied to landmark colours (after desaturation by ``saturation``).
        fog: fog colour; ``fog_m`` the distance at which a colour is 63 % fog.
        snow: snow lies on tops and trees, and flakes fall.
        exposure_jitter: standard deviation of the per-frame brightness gain.
    """

    name: str
    sky_top: tuple[float, float, float]
    sky_horizon: tuple[float, float, float]
    ground: tuple[float, float, float]
    road: tuple[float, float, float]
    light: tuple[float, float, float]
    ambient: float
    diffuse: float
    tint: tuple[float, float, float] = (1.0, 1.0, 1.0)
    saturation: float = 1.0
    fog: tuple[float, float, float] = (200.0, 210.0, 220.0)
    fog_m: float = 500.0
    snow: bool = False
    exposure_jitter: float = 0.02


DAY = Condition("day", sky_top=(90, 140, 215), sky_horizon=(185, 210, 235), ground=(105, 115, 85),
                road=(105, 105, 110), light=(0.45, -0.55, 0.70), ambient=0.55, diffuse=0.5,
                fog=(190, 205, 225), fog_m=450.0)
DUSK = Condition("dusk", sky_top=(35, 35, 80), sky_horizon=(225, 130, 80), ground=(55, 50, 45),
                 road=(60, 58, 62), light=(-0.85, 0.1, 0.25), ambient=0.32, diffuse=0.45,
                 tint=(1.0, 0.78, 0.62), saturation=0.8, fog=(120, 80, 70), fog_m=220.0)
SNOW = Condition("snow", sky_top=(175, 178, 185), sky_horizon=(215, 217, 222), ground=(232, 234, 238),
                 road=(150, 150, 156), light=(0.2, -0.3, 0.93), ambient=0.72, diffuse=0.22,
                 saturation=0.55, fog=(218, 220, 225), fog_m=160.0, snow=True)
OVERCAST = Condition("overcast", sky_top=(150, 160, 175), sky_horizon=(200, 205, 212), ground=(95, 110, 80),
                     road=(120, 118, 115), light=(0.3, 0.3, 0.9), ambient=0.62, diffuse=0.35,
                     saturation=0.85, fog=(195, 200, 208), fog_m=300.0)


# -- per world / condition precomputation ----------------------------------------------------------

@dataclass(frozen=True)
class _Prepared:
    corners: np.ndarray   # (M, 8, 3) world corners
    centres: np.ndarray   # (M, 3)
    normals: np.ndarray   # (M, 6, 3) outward face normals
    face_rgb: np.ndarray  # (M, 6, 3) shaded colours before fog


def _prepare(world: World, cond: Condition) -> _Prepared:
    """Corners, normals and lit face colours of every box of ``world`` under ``cond``."""
    boxes = world.boxes
    corners = boxes.corners()
    ring = corners[:, :4, :2]
    edge = np.roll(ring, -1, axis=1) - ring
    side_n = np.concatenate([edge[..., 1:], -edge[..., :1], np.zeros_like(edge[..., :1])], -1)
    side_n /= np.maximum(np.linalg.norm(side_n, axis=-1, keepdims=True), 1e-12)
    m = len(boxes)
    up = np.broadcast_to([0.0, 0.0, 1.0], (m, 1, 3))
    normals = np.concatenate([side_n, up, -up], 1)
    light = np.asarray(cond.light, np.float64)
    shade = cond.ambient + cond.diffuse * np.clip(normals @ light, 0.0, None)
    base = _condition_colours(boxes, cond)
    face_rgb = base[:, None, :] * shade[..., None]
    if cond.snow:  # snow settles on top faces
        face_rgb[:, 4] = 0.25 * face_rgb[:, 4] + 0.75 * np.array([240.0, 242.0, 246.0])
    centres = np.column_stack([boxes.centre_xy_m, boxes.z_m.mean(axis=1)])
    return _Prepared(corners, centres, normals, np.clip(face_rgb, 0, 255))


def _condition_colours(boxes: Boxes, cond: Condition) -> np.ndarray:
    """(M, 3) landmark colours desaturated and tinted for ``cond`` (snowy canopies turn pale)."""
    rgb = boxes.rgb.astype(np.float64)
    grey = rgb.mean(axis=1, keepdims=True)
    rgb = grey + (rgb - grey) * cond.saturation
    rgb = rgb * np.asarray(cond.tint)
    if cond.snow:
        leafy = np.isin(boxes.kind, (CANOPY, HEDGE))
        rgb[leafy] = 0.45 * rgb[leafy] + 0.55 * 235.0
    return rgb


def lit_face_colours(world: World, cond: Condition) -> np.ndarray:
    """(M, 6, 3) float RGB of every box face of ``world`` lit by ``cond``, before fog (FACES order)."""
    return _prepare(world, cond).face_rgb


def background(camera: Camera, cond: Condition) -> np.ndarray:
    """(H, W, 3) uint8 RGB sky gradient above the horizon row, fogged ground below it."""
    rows = np.arange(camera.height, dtype=np.float64) + 0.5
    above = rows < camera.cy
    img = np.empty((camera.height, 3))
    t = np.clip(rows / max(camera.cy, 1.0), 0.0, 1.0)[:, None]
    img[:] = (1 - t) * np.asarray(cond.sky_top) + t * np.asarray(cond.sky_horizon)
    # A ground row v sees the ground at distance h·f/(v − cy): farther rows are foggier.
    dist = camera.height_m * camera.fx / np.maximum(rows - camera.cy, 1e-3)
    fog = (1 - np.exp(-dist / cond.fog_m))[:, None]
    ground = (1 - fog) * np.asarray(cond.ground) + fog * np.asarray(cond.fog)
    img[~above] = ground[~above]
    return np.repeat(np.clip(img, 0, 255).astype(np.uint8)[:, None, :], camera.width, axis=1)


# -- geometry --------------------------------------------------------------------------------------

def view_axes(heading_rad: float) -> np.ndarray:
    """(3, 3) rows = camera x (right), y (down), z (forward) in world ENU for a level camera facing
    ``heading_rad`` (clockwise from north)."""
    s, c = np.sin(heading_rad), np.cos(heading_rad)
    return np.array([[c, -s, 0.0], [0.0, 0.0, -1.0], [s, c, 0.0]])


def _clip_near(poly: np.ndarray) -> np.ndarray:
    """Sutherland-Hodgman clip of a polygon (n, 3) in camera coordinates against z ≥ NEAR_M."""
    out: list[np.ndarray] = []
    n = len(poly)
    for i in range(n):
        a, b = poly[i], poly[(i + 1) % n]
        a_in, b_in = a[2] >= NEAR_M, b[2] >= NEAR_M
        if a_in:
            out.append(a)
        if a_in != b_in:
            t = (NEAR_M - a[2]) / (b[2] - a[2])
            out.append(a + t * (b - a))
    return np.array(out) if out else np.zeros((0, 3))


def _project(camera: Camera, pts: np.ndarray) -> np.ndarray:
    """(..., 2) int32 fixed-point pixel coordinates of camera-frame points (..., 3) with z > 0."""
    u = camera.cx + camera.fx * pts[..., 0] / pts[..., 2]
    v = camera.cy + camera.fx * pts[..., 1] / pts[..., 2]
    uv = np.stack([u, v], -1) * (1 << _SHIFT)
    return np.clip(np.round(uv), -(1 << 26), 1 << 26).astype(np.int32)


def _fill(img: np.ndarray, camera: Camera, poly_cam: np.ndarray, rgb: tuple[float, ...]) -> None:
    """Fill one convex polygon given in camera coordinates, clipped at the near plane."""
    if poly_cam[:, 2].min() < NEAR_M:
        poly_cam = _clip_near(poly_cam)
        if len(poly_cam) < 3:
            return
    cv2.fillConvexPoly(img, _project(camera, poly_cam), rgb, lineType=cv2.LINE_8, shift=_SHIFT)


# -- rendering -------------------------------------------------------------------------------------

class Renderer:
    """Renders one world under one condition; caches what does not depend on the view."""

    def __init__(self, world: World, camera: Camera, cond: Condition) -> None:
        self.world, self.camera, self.cond = world, camera, cond
        self.prep = _prepare(world, cond)
        self.bg = background(camera, cond)
        self.road_rgb = tuple(float(c) for c in cond.road)
        self._roads = _road_quads(world)
        self._tan_half = (camera.width / 2 + 2) / camera.fx

    def render(self, xy_m: np.ndarray, heading_rad: float, seed: int | Sequence[int]) -> np.ndarray:
        """(H, W, 3) uint8 RGB view from ground position ``xy_m`` (2,) facing ``heading_rad``; ``seed``
        drives the per-frame effects (exposure flicker, snow flakes)."""
        cam = self.camera
        img = self.bg.copy()
        eye = np.array([xy_m[0], xy_m[1], cam.height_m])
        axes = view_axes(heading_rad)
        for quad in (self._roads - eye) @ axes.T:
            if quad[:, 2].max() > NEAR_M:
                _fill(img, cam, quad, self.road_rgb)
        self._draw_boxes(img, eye, axes)
        return self._finish(img, np.random.default_rng(seed))

    def _visible_boxes(self, eye: np.ndarray, axes: np.ndarray) -> np.ndarray:
        """Indices of boxes that may be in view, sorted far to near."""
        rel = (self.prep.centres - eye) @ axes.T
        dist = np.hypot(rel[:, 0], rel[:, 2])
        reach = np.linalg.norm(self.world.boxes.half_m, axis=1) + 1.0
        cand = np.flatnonzero((dist < FAR_M) & (rel[:, 2] > -reach)
                              & (np.abs(rel[:, 0]) < np.maximum(rel[:, 2], 0) * self._tan_half + reach))
        return cand[np.argsort(-dist[cand], kind="stable")]

    def face_ids(self, xy_m: np.ndarray, heading_rad: float) -> np.ndarray:
        """(H, W) int32 id buffer of the same view: ``6·box + face + 1`` where a box face is the
        nearest surface, 0 on sky, ground and road (used to decide which points a camera sees)."""
        cam = self.camera
        ids = np.zeros((cam.height, cam.width), np.int32)
        eye = np.array([xy_m[0], xy_m[1], cam.height_m])
        self._draw_boxes(ids, eye, view_axes(heading_rad), ids_only=True)
        return ids

    def _draw_boxes(self, img: np.ndarray, eye: np.ndarray, axes: np.ndarray, ids_only: bool = False) -> None:
        idx = self._visible_boxes(eye, axes)
        if not len(idx):
            return
        prep = self.prep
        corners = prep.corners[idx]                                      # (K, 8, 3)
        faces = corners[:, FACES]                                        # (K, 6, 4, 3)
        facing = np.einsum("kfi,kfi->kf", prep.normals[idx], eye - faces[:, :, 0]) > 1e-6
        cam = (faces - eye) @ axes.T                                     # (K, 6, 4, 3)
        dist = np.linalg.norm(prep.centres[idx, :2] - eye[:2], axis=1)
        fog = (1 - np.exp(-dist / self.cond.fog_m))[:, None, None]
        rgb = (1 - fog) * prep.face_rgb[idx] + fog * np.asarray(self.cond.fog)
        in_front = cam[..., 2].max(axis=-1) > NEAR_M
        ks, fs = np.nonzero(facing & in_front)
        polys = cam[ks, fs]                                              # (F, 4, 3)
        clip = polys[..., 2].min(axis=-1) < NEAR_M
        # Project every face at once; the few crossing the near plane are clipped one by one.
        safe = np.where(clip[:, None, None], 1.0, polys)
        pixels = _project(self.camera, safe)
        colours = (6 * idx[ks] + fs + 1)[:, None].tolist() if ids_only else rgb[ks, fs].tolist()
        for i in range(len(polys)):
            if clip[i]:
                _fill(img, self.camera, polys[i], tuple(colours[i]))
            else:
                cv2.fillConvexPoly(img, pixels[i], colours[i], lineType=cv2.LINE_8, shift=_SHIFT)

    def _finish(self, img: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Per-frame exposure flicker and, in snow, falling flakes."""
        gain = 1.0 + float(rng.normal(0.0, self.cond.exposure_jitter))
        out = np.clip(img.astype(np.float32) * gain, 0, 255).astype(np.uint8)
        if self.cond.snow:
            # 2×2 flakes on even pixels: a whole Bayer cell, so they stay white once demosaiced.
            h, w = out.shape[:2]
            n = max(w * h // 400, 1)
            ys, xs = 2 * rng.integers(0, h // 2, n), 2 * rng.integers(0, w // 2, n)
            for dy in (0, 1):
                for dx in (0, 1):
                    out[ys + dy, xs + dx] = 245
        return out


def _road_quads(world: World) -> np.ndarray:
    """(E, 4, 3) road rectangles on the ground (z = 0), extended by the half width at each end so
    that roads meeting at a junction join without gaps."""
    a, b = world.roads_m[:, 0], world.roads_m[:, 1]
    u = (b - a) / np.linalg.norm(b - a, axis=1, keepdims=True)
    n = np.column_stack([-u[:, 1], u[:, 0]]) * world.road_half_m
    a, b = a - u * world.road_half_m, b + u * world.road_half_m
    quads = np.stack([a - n, b - n, b + n, a + n], 1)
    return np.concatenate([quads, np.zeros(quads.shape[:2] + (1,))], -1)


# -- encoding --------------------------------------------------------------------------------------

def bayer_gbrg(rgb: np.ndarray) -> np.ndarray:
    """(H, W) uint8 raw mosaic of an (H, W, 3) RGB image in the GBRG layout of the RobotCar stereo
    camera: even rows G B G B …, odd rows R G R G … (OpenCV demosaics it with COLOR_BayerGR2RGB:
    its Bayer codes name the pattern from the second row and column)."""
    raw = np.empty(rgb.shape[:2], np.uint8)
    raw[0::2, 0::2] = rgb[0::2, 0::2, 1]
    raw[0::2, 1::2] = rgb[0::2, 1::2, 2]
    raw[1::2, 0::2] = rgb[1::2, 0::2, 0]
    raw[1::2, 1::2] = rgb[1::2, 1::2, 1]
    return raw


def encode(rgb: np.ndarray, encoding: str) -> bytes:
    """The bytes of the image file: ``"bayer_png"`` (GBRG raw, single channel), ``"png"`` (colour),
    ``"png_grey"`` or ``"jpg"``."""
    if encoding == "bayer_png":
        ok, buf = cv2.imencode(".png", bayer_gbrg(rgb), [cv2.IMWRITE_PNG_COMPRESSION, 3])
    elif encoding == "png":
        ok, buf = cv2.imencode(".png", rgb[..., ::-1], [cv2.IMWRITE_PNG_COMPRESSION, 3])
    elif encoding == "png_grey":
        grey = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
        ok, buf = cv2.imencode(".png", grey, [cv2.IMWRITE_PNG_COMPRESSION, 3])
    elif encoding == "jpg":
        ok, buf = cv2.imencode(".jpg", rgb[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, 90])
    else:
        raise ValueError(f"unknown image encoding {encoding!r}")
    if not ok:
        raise RuntimeError(f"OpenCV could not encode a {encoding} image")
    return buf.tobytes()


def write_image(path: Path, rgb: np.ndarray, encoding: str) -> None:
    """Encode ``rgb`` (H, W, 3) and write it to ``path`` atomically: the server may read the demo's
    images while they are being made (lazy.py), and must never see half a file."""
    write_atomic(path, encode(rgb, encoding))
