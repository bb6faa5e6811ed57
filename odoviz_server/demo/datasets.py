"""The non-RobotCar parts of the demo: a KITTI sequence, a New College walk and a CMU Seasons slice.

Each ``*_part`` function writes the dataset's text files under the demo root and returns the
:class:`ImageBatch` es its images are rendered from (rendering happens later, possibly in parallel).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from odoviz_server.demo import scenes, writers
from odoviz_server.demo.motion import make_drive, sample_drive
from odoviz_server.demo.render import FACES, Camera, Condition, Renderer, lit_face_colours, view_axes
from odoviz_server.demo.scenes import Scene
from odoviz_server.demo.world import World
from odoviz_server.model.rotations import matrix_to_wxyz


@dataclass(frozen=True)
class ImageBatch:
    """Images to render: one world, camera, condition and file encoding for all of them.

    Attributes:
        world: key of the world in the worlds mapping given to the renderer.
        xy_m: (n, 2) camera ground positions; ``heading_rad`` (n,) viewing directions (from north).
        paths: (n,) file paths relative to the demo root.
        seed: base of the per-frame seeds: frame i of the batch uses ``[seed, offset + i]``.
        offset: index of this batch's first frame in the batch it was split from.
    """

    world: str
    camera: Camera
    condition: Condition
    encoding: str
    xy_m: np.ndarray
    heading_rad: np.ndarray
    paths: tuple[str, ...]
    seed: int
    offset: int = 0

    def split(self, size: int) -> list[ImageBatch]:
        """Consecutive pieces of at most ``size`` images (seeds stay those of the whole batch)."""
        return [ImageBatch(self.world, self.camera, self.condition, self.encoding, self.xy_m[i:i + size],
                           self.heading_rad[i:i + size], self.paths[i:i + size], self.seed, self.offset + i)
                for i in range(0, len(self.paths), size)]


# -- KITTI ----------------------------------------------------------------------------------------

def kitti_part(root: Path, scene: Scene, rng: np.random.Generator, seed: int) -> list[ImageBatch]:
    """``kitti/poses/00.txt``, ``kitti/sequences/00/times.txt``; images ``image_2/`` (colour) and
    ``image_0/`` (grey) ``NNNNNN.png``."""
    drive = make_drive(scene.route, [], v_max=9.0, a_lat=2.5)
    n = int(drive.duration_s // scenes.KITTI_PERIOD_S) + 1
    t_s = np.arange(n) * scenes.KITTI_PERIOD_S + rng.normal(0, 2e-4, n)
    t_s[0] = 0.0
    t_s = np.maximum.accumulate(t_s)
    poses = sample_drive(drive, t_s)
    writers.write_kitti_poses(root / "kitti" / "poses" / "00.txt", kitti_relative_poses(poses.xy_m, poses.heading_rad))
    writers.write_kitti_times(root / "kitti" / "sequences" / "00" / "times.txt", t_s)
    # image_2 is the left colour camera; image_0, the grey camera beside it (the poses' camera 0),
    # is the same view in grey (the 6 cm between them is below a pixel at this size).
    return [ImageBatch("kitti", scenes.KITTI_CAMERA, scenes.DAY, encoding, poses.xy_m, poses.heading_rad,
                       tuple(f"kitti/sequences/00/{folder}/{i:06d}.png" for i in range(n)), seed)
            for folder, encoding in (("image_2", "png"), ("image_0", "png_grey"))]


def kitti_relative_poses(xy_m: np.ndarray, heading_rad: np.ndarray) -> np.ndarray:
    """(N, 3, 4) camera-0 poses [R|t] in the frame of the first camera (x right, y down, z forward)."""
    height = scenes.KITTI_CAMERA.height_m + scenes.terrain_m(xy_m)
    world = np.zeros((len(xy_m), 4, 4))
    world[:, :3, :3] = np.stack([view_axes(h).T for h in heading_rad])  # columns: camera axes in ENU
    world[:, :3, 3] = np.column_stack([xy_m, height])
    world[:, 3, 3] = 1.0
    rel = np.linalg.inv(world[0]) @ world
    return rel[:, :3, :]


# -- New College ----------------------------------------------------------------------------------

def new_college_part(root: Path, scene: Scene, rng: np.random.Generator, seed: int) -> list[ImageBatch]:
    """``new_college/ImageCollectionCoordinates.txt`` and ``Images/NNNN.jpg``: one image every 0.75 m,
    alternately from the right (odd numbers) and left (even) camera; the last rows have no fix."""
    s = np.arange(1.0, scene.route.length_m - 1.0, scenes.NEW_COLLEGE_STEP_M)
    xy, heading = scene.route.at(s)
    xy = xy + rng.normal(0, 0.05, xy.shape)
    right = np.arange(len(s)) % 2 == 0
    look = np.where(right, 1.0, -1.0) * np.radians(scenes.NEW_COLLEGE_LOOK_DEG)
    names = [f"{i + 1:04d}.jpg" for i in range(len(s))]
    coords = xy + np.asarray(scenes.NEW_COLLEGE_OFFSET_M)
    coords[len(s) - scenes.NEW_COLLEGE_NO_FIX:] = np.nan
    writers.write_new_college_coordinates(root / "new_college" / "ImageCollectionCoordinates.txt", names, coords)
    paths = tuple(f"new_college/Images/{n}" for n in names)
    return [ImageBatch("new_college", scenes.NEW_COLLEGE_CAMERA, scenes.NEW_COLLEGE_CONDITION, "jpg", xy,
                       np.mod(heading + look, 2 * np.pi), paths, seed)]


# -- CMU Seasons ----------------------------------------------------------------------------------

def cmu_part(root: Path, scene: Scene, rng: np.random.Generator, seed: int) -> list[ImageBatch]:
    """``cmu_seasons/<slice>/model.nvm`` and its images in ``cmu_seasons/<slice>/images/``: two cameras
    at ±45° every 3 m, and the landmarks they see as the point cloud."""
    drive = make_drive(scene.route, [], v_max=8.0)
    s = np.arange(5.0, scene.route.length_m - 5.0, scenes.CMU_STEP_M)
    t_us = scenes.CMU_START_US + np.round(np.interp(s, drive.s_m, drive.t_s) * 1e6).astype(np.int64)
    xy, heading = scene.route.at(s)
    views, names = [], []
    for cam, yaw_deg in enumerate(scenes.CMU_CAMERA_YAW_DEG):
        views.append(np.mod(heading + np.radians(yaw_deg), 2 * np.pi))
        names.append([f"img_{i:05d}_c{cam}_{t}us.jpg" for i, t in enumerate(t_us.tolist())])
    # Interleave c0 and c1 per position, as the CMU lists do.
    cam_xy = np.repeat(xy, 2, axis=0)
    cam_heading = np.column_stack(views).reshape(-1)
    cam_names = [n for pair in zip(*names, strict=True) for n in pair]
    model = nvm_model(scene.world, scenes.CMU_CAMERA, scenes.CMU_CONDITION, cam_xy, cam_heading, cam_names, rng)
    folder = f"cmu_seasons/{scenes.CMU_SLICE}"
    writers.write_nvm(root / folder / "model.nvm", model)
    paths = tuple(f"{folder}/images/{n}" for n in cam_names)
    return [ImageBatch("cmu", scenes.CMU_CAMERA, scenes.CMU_CONDITION, "jpg", cam_xy, cam_heading, paths, seed)]


def nvm_model(world: World, camera: Camera, cond: Condition, xy_m: np.ndarray, heading_rad: np.ndarray,
              names: list[str], rng: np.random.Generator, max_range_m: float = 50.0) -> writers.NvmModel:
    """An SfM-like model of ``world`` seen by cameras at ``xy_m`` (C, 2) facing ``heading_rad`` (C,).

    Points are a grid on every landmark side face within ``max_range_m`` of a camera, coloured as
    lit; a point is measured by a camera when an id-buffer render shows its face there (so hidden
    points are not measured). Points seen by fewer than two cameras are dropped, as SfM would.
    """
    points, face_of = _face_points(world, xy_m, max_range_m)
    colours = lit_face_colours(world, cond)[face_of // 6, face_of % 6]
    renderer = Renderer(world, camera, cond)
    obs: list[list[tuple[int, int, float, float]]] = [[] for _ in range(len(points))]
    for c, (pos, h) in enumerate(zip(xy_m, heading_rad, strict=True)):
        ids = renderer.face_ids(pos, float(h))
        rel = (points - [pos[0], pos[1], camera.height_m]) @ view_axes(float(h)).T
        z = np.maximum(rel[:, 2], 1e-6)
        u = camera.cx + camera.fx * rel[:, 0] / z
        v = camera.cy + camera.fx * rel[:, 1] / z
        ok = (rel[:, 2] > 0.5) & (rel[:, 2] < max_range_m) & (u >= 0) & (u < camera.width) & (v >= 0) \
            & (v < camera.height)
        hit = np.flatnonzero(ok)
        hit = hit[ids[v[hit].astype(int), u[hit].astype(int)] == face_of[hit] + 1]
        for feature, p in enumerate(hit.tolist()):
            obs[p].append((c, feature, float(u[p] - camera.cx), float(v[p] - camera.cy)))
    keep = [i for i, o in enumerate(obs) if len(o) >= 2]
    rot = np.stack([view_axes(float(h)) for h in heading_rad])  # world-to-camera: rows = camera axes
    centres = np.column_stack([xy_m, np.full(len(xy_m), camera.height_m)])
    xyz = points[keep] + rng.normal(0, 0.02, (len(keep), 3))  # SfM points are not exactly on the faces
    return writers.NvmModel(names=names, focal_px=np.full(len(names), camera.fx), q_wxyz=matrix_to_wxyz(rot),
                            centres_m=centres, xyz_m=xyz, rgb=np.clip(np.round(colours[keep]), 0, 255).astype(np.uint8),
                            measurements=[obs[i] for i in keep])


def _face_points(world: World, xy_m: np.ndarray, max_range_m: float) -> tuple[np.ndarray, np.ndarray]:
    """(P, 3) grid points on the side faces of boxes near the cameras, and (P,) their ``6·box + face``."""
    boxes = world.boxes
    near = np.flatnonzero(np.min(np.linalg.norm(boxes.centre_xy_m[:, None] - xy_m[None], axis=-1), axis=1)
                          < max_range_m)
    corners = boxes.corners()
    pts, ids = [], []
    for k in near.tolist():
        for f, (a, b, _, top) in enumerate(FACES[:4].tolist()):
            p0, p1, p_top = corners[k, a], corners[k, b], corners[k, top]
            width, height = np.linalg.norm(p1 - p0), p_top[2] - p0[2]
            na, nz = int(np.clip(round(width / 2.5), 1, 6)), int(np.clip(round(height / 2.5), 1, 5))
            ga, gz = np.meshgrid((np.arange(na) + 0.5) / na, (np.arange(nz) + 0.5) / nz)
            grid = p0 + ga.reshape(-1, 1) * (p1 - p0) + gz.reshape(-1, 1) * (p_top - p0)
            pts.append(grid)
            ids.append(np.full(len(grid), 6 * k + f))
    return np.concatenate(pts), np.concatenate(ids)
