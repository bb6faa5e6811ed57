"""Build the demo data root, atomically, and skip the work when it is already there.

The demo is built in a sibling temporary folder; the marker ``demo.json`` (generator version, seed,
options, contents) is written last, and the folder is then renamed into place. A folder holding a
marker of the same version and options is complete: :func:`generate` returns it untouched.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from odoviz_server.demo import datasets, pool, retrieval_example, robotcar, scenes
from odoviz_server.demo.datasets import ImageBatch
from odoviz_server.demo.lazy import LazyImages
from odoviz_server.demo.world import World
from odoviz_server.errors import PathError

MARKER = "demo.json"
GENERATOR = "odoviz_server.demo"
Progress = Callable[[float, str], None]


def read_marker(dest: Path) -> dict[str, Any] | None:
    """The parsed ``demo.json`` of ``dest``, or None when it is missing or unreadable."""
    try:
        marker = json.loads((Path(dest) / MARKER).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return marker if isinstance(marker, dict) else None


def is_complete(dest: Path, images: bool = True) -> bool:
    """Whether ``dest`` holds a finished demo of this generator version and seed, with images when
    ``images`` (a demo with images also serves a request without them)."""
    marker = read_marker(dest)
    return marker is not None and marker.get("generator") == GENERATOR and \
        marker.get("version") == scenes.DEMO_VERSION and marker.get("seed") == scenes.SEED and \
        marker.get("images") in ((True,) if images else (True, False))


def generate(dest: Path, progress: Progress | None = None, *, images: bool = True,
             workers: int | None = None) -> Path:
    """Write the demo data root into ``dest`` (atomically) and return ``dest``.

    Args:
        dest: the folder to create. If it already holds a complete demo of this version, nothing is
            written. An older demo there is replaced; any other non-empty folder is refused.
        progress: called with (fraction done in [0, 1], message).
        images: render the image files (the default). Without them only the text files are written,
            which is fast; tests use it.
        workers: processes that render images (default: the available CPUs, at most 8).

    Raises:
        PathError: ``dest`` exists, is not empty and is not a demo folder.
    """
    dest = Path(dest)
    report = progress or (lambda fraction, message: None)
    if is_complete(dest, images):
        report(1.0, f"demo already present in {dest}")
        return dest
    _check_replaceable(dest)
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{dest.name}.building-", dir=dest.parent))
    try:
        contents = build_into(tmp, report, images=images, workers=workers)
        marker = _marker(contents, images)
        (tmp / MARKER).write_text(json.dumps(marker, indent=2, sort_keys=True) + "\n", encoding="utf-8")
        _install(tmp, dest, images)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    report(1.0, f"demo written to {dest}")
    return dest


def generate_text_first(dest: Path, progress: Progress | None = None, *, workers: int | None = None
                        ) -> LazyImages | None:
    """Install the demo's text files in ``dest`` now (atomically, as :func:`generate` does) and
    return its images still to make, or None when ``dest`` already holds the complete demo.

    The text files take about 1 s; the images (tens of seconds) are made by the returned
    :class:`~odoviz_server.demo.lazy.LazyImages`: ``start()`` renders them in the background and
    makes any one at once when a reader asks for it. A demo left without its images (a server
    stopped while rendering, or ``generate(images=False)``) is kept and completed, not rebuilt.

    Raises:
        PathError: as :func:`generate`.
    """
    dest = Path(dest)
    report = progress or (lambda fraction, message: None)
    if is_complete(dest, images=True):
        report(1.0, f"demo already present in {dest}")
        return None
    if is_complete(dest, images=False):
        marker = read_marker(dest) or {}
        # The worlds and batches are rebuilt from the seed (the same bytes) in a scratch folder.
        scratch = Path(tempfile.mkdtemp(prefix=f".{dest.name}.plan-", dir=dest.parent))
        try:
            worlds, batches, _ = write_text_files(scratch, _scaled(report, 0.0, 1.0))
        finally:
            shutil.rmtree(scratch, ignore_errors=True)
        report(1.0, f"demo text files present in {dest}; images still to make")
        return LazyImages(dest, worlds, batches, _marker(marker.get("contents", {}), images=True), workers)
    _check_replaceable(dest)
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{dest.name}.building-", dir=dest.parent))
    try:
        worlds, batches, contents = write_text_files(tmp, _scaled(report, 0.0, 1.0))
        (tmp / MARKER).write_text(json.dumps(_marker(contents, images=False), indent=2, sort_keys=True) + "\n",
                                  encoding="utf-8")
        _install(tmp, dest, images=False)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    report(1.0, f"demo text files written to {dest}; images follow")
    return LazyImages(dest, worlds, batches, _marker(contents, images=True), workers)


def _marker(contents: dict[str, Any], images: bool) -> dict[str, Any]:
    return {"generator": GENERATOR, "version": scenes.DEMO_VERSION, "seed": scenes.SEED, "images": images,
            "contents": contents}


def _scaled(report: Progress, low: float, high: float) -> Progress:
    """``report`` with the text phase's fractions (0–0.15 of the eager build) spread over [low, high]."""
    return lambda fraction, message: report(low + (high - low) * min(fraction / 0.15, 1.0), message)


def _check_replaceable(dest: Path) -> None:
    """Refuse to replace a folder that is neither empty nor a demo (it may hold the user's data)."""
    if dest.exists() and not dest.is_dir():
        raise PathError(f"{dest} exists and is not a folder: cannot write the demo there")
    if dest.is_dir() and read_marker(dest) is None and any(dest.iterdir()):
        raise PathError(f"{dest} exists, is not empty and holds no {MARKER}: refusing to replace it with the demo")


def _install(tmp: Path, dest: Path, images: bool) -> None:
    """Rename the finished ``tmp`` to ``dest``, moving an older demo out of the way first."""
    if is_complete(dest, images):  # another process finished the same demo meanwhile
        shutil.rmtree(tmp, ignore_errors=True)
        return
    old = None
    if dest.exists():
        old = Path(tempfile.mkdtemp(prefix=f".{dest.name}.old-", dir=dest.parent))
        os.replace(dest, old / dest.name)
    try:
        os.rename(tmp, dest)
    except OSError:
        # Another process installed a demo at the same moment: keep whichever is complete.
        if not is_complete(dest, images):
            raise
        shutil.rmtree(tmp, ignore_errors=True)
    finally:
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)


def build_into(root: Path, report: Progress, *, images: bool = True, workers: int | None = None
               ) -> dict[str, Any]:
    """Write every dataset of the demo under ``root`` (an existing, empty folder); return its contents summary."""
    worlds, batches, contents = write_text_files(root, report)
    if images:
        total = pool.render_all(root, worlds, batches, lambda done, all_: report(
            0.15 + 0.84 * done / all_, f"rendered {done} of {all_} images"), workers)
        contents["images_written"] = total
    return contents


def write_text_files(root: Path, report: Progress | None = None
                     ) -> tuple[dict[str, World], list[ImageBatch], dict[str, Any]]:
    """Write every text file of the demo under ``root`` and the README; return the worlds, the image
    batches still to render, and a summary of the contents."""
    report = report or (lambda fraction, message: None)
    # One stream per part; spawning more children keeps the earlier ones, so adding a part changes
    # none of the other files.
    rngs = [np.random.default_rng(s) for s in np.random.SeedSequence(scenes.SEED).spawn(11)]
    report(0.0, "building the worlds")
    oxford = scenes.oxford_scene(rngs[0])
    kitti, new_college, cmu = scenes.kitti_scene(rngs[1]), scenes.new_college_scene(rngs[2]), scenes.cmu_scene(rngs[3])
    worlds: dict[str, World] = {s.world.name: s.world for s in (oxford, kitti, new_college, cmu)}
    batches: list[ImageBatch] = []
    contents: dict[str, Any] = {"oxford_robotcar": {}}
    runs = []
    for j, trav in enumerate(scenes.TRAVERSALS):
        report(0.02 + 0.04 * j, f"RobotCar traversal {j + 1} of {len(scenes.TRAVERSALS)} ({trav.condition.name})")
        run = robotcar.synthesize_run(oxford, trav, rngs[4 + j])
        robotcar.write_run(root / "oxford_robotcar", run)
        runs.append(run)
        batches.append(_robotcar_batch(run, trav, seed=100 + j))
        contents["oxford_robotcar"][run.folder] = {
            "condition": trav.condition.name, "ins_rows": len(run.ins["t_us"]), "gps_rows": len(run.gps["t_us"]),
            "stereo_frames": len(run.stereo_us), "route_m": round(oxford.route.length_m, 1)}
    report(0.14, "KITTI, New College and CMU Seasons")
    for name, part, scene, k in (("kitti", datasets.kitti_part, kitti, 7),
                                 ("new_college", datasets.new_college_part, new_college, 8),
                                 ("cmu_seasons", datasets.cmu_part, cmu, 9)):
        made = part(root, scene, rngs[k], seed=100 + k)
        batches.extend(made)
        contents[name] = {"images": sum(len(b.paths) for b in made)}
    contents[retrieval_example.FOLDER] = retrieval_example.write_retrieval(root, runs, rngs[10])
    (root / "README.txt").write_text(README, encoding="utf-8")
    return worlds, batches, contents


def _robotcar_batch(run: robotcar.Run, trav: scenes.Traversal, seed: int) -> ImageBatch:
    """The stereo centre images of one run: ``stereo/centre/<µs>.png``, Bayer GBRG raw."""
    paths = tuple(f"oxford_robotcar/{run.folder}/stereo/centre/{t}.png" for t in run.stereo_us.tolist())
    return ImageBatch("oxford", scenes.ROBOTCAR_CAMERA, trav.condition, "bayer_png", run.stereo_poses.xy_m,
                      run.stereo_poses.heading_rad, paths, seed)


README = """\
odoviz-server demo data root
============================

Synthetic data, generated by odoviz_server.demo (deterministic: the same bytes on every run).
Nothing here is real sensor data: it is a small procedural world of coloured boxes (buildings,
shopfronts, trees, hedges, signs, street lamps) rendered from simulated vehicles, written in the
native file formats of the datasets the server reads, so every parser and view can be tried
without downloading anything.

oxford_robotcar/<YYYY-MM-DD-HH-MM-SS>/   three traversals of one ~3.2 km route near Oxford
    (day, dusk, snow): gps/ins.csv (50 Hz), gps/gps.csv (5 Hz), vo/vo.csv, stereo.timestamps
    (~16 Hz, a few dropped frames) and stereo/centre/<timestamp>.png (Bayer GBRG raw, 160x120).
    The car waits ~20 s at a T-junction and drives one 270 m stretch twice (a revisit).
kitti/poses/00.txt, kitti/sequences/00/{times.txt,image_2/}   a suburban block driven once
    round and partly again (a loop closure), ~10 Hz.
new_college/ImageCollectionCoordinates.txt, new_college/Images/   a walk twice round a college
    quad, images alternating right/left; the last rows have no position (NaN NaN).
cmu_seasons/slice2/model.nvm, cmu_seasons/slice2/images/   an NVM_V3 model: two cameras at
    +-45 degrees every 3 m and the landmarks they see as a coloured point cloud.
retrieval/data.json, retrieval/distances_<epoch>.npz   a top-k review example in OdoViz's format:
    8 places on the RobotCar route seen by all three traversals, 40 batch slots, 3 "epochs" of
    synthetic embeddings that separate the places better as they go (open /plugins/retrieval_review/review.html).

demo.json records the generator version and seed; delete this folder to regenerate it.
"""
