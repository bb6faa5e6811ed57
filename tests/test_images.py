"""Pose images: Bayer demosaicing (OpenCV's pattern naming checked on synthetic mosaics), grey and
colour files, fitting, placeholders, resolving a pose's image, the JPEG cache."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from odoviz_server.demo.render import bayer_gbrg
from odoviz_server.errors import ConfError, NotFoundError, ParseError, PathError
from odoviz_server.model.pose_images import (
    BAYER_TO_RGB,
    PLACEHOLDER_SIZE,
    ImageCache,
    cameras_of,
    fit,
    load_image,
    placeholder,
    pose_image,
    pose_image_ref,
    pose_jpeg,
)
from odoviz_server.model.trajectory_store import LoadedTrajectory, TrajectoryStore
from odoviz_server.parsers.robotcar_ins import RobotCarInsParser
from odoviz_server.registry import build_registry

#: Four flat colour blocks (RGB), 16×16 pixels each: demosaicing is exact away from the block edges.
BLOCKS = ((255, 0, 0), (0, 255, 0), (0, 0, 255), (250, 200, 40))
INS_HEADER = ("timestamp,ins_status,latitude,longitude,altitude,northing,easting,down,utm_zone,"
              "velocity_north,velocity_east,velocity_down,roll,pitch,yaw")
T0_US = 1418235094380671


def blocks_rgb(h: int = 32, w: int = 32) -> np.ndarray:
    rgb = np.zeros((h, w, 3), np.uint8)
    rgb[: h // 2, : w // 2], rgb[: h // 2, w // 2:] = BLOCKS[0], BLOCKS[1]
    rgb[h // 2:, : w // 2], rgb[h // 2:, w // 2:] = BLOCKS[2], BLOCKS[3]
    return rgb


def mosaic(rgb: np.ndarray, pattern: str) -> np.ndarray:
    """(H, W) raw of an RGB image: ``pattern`` lists the colours of the 2×2 cell row by row."""
    channel = {"R": 0, "G": 1, "B": 2}
    raw = np.empty(rgb.shape[:2], rgb.dtype)
    for k, letter in enumerate(pattern):
        r, c = divmod(k, 2)
        raw[r::2, c::2] = rgb[r::2, c::2, channel[letter]]
    return raw


def block_centres(image: np.ndarray) -> list[tuple[int, ...]]:
    h, w = image.shape[:2]
    return [tuple(int(v) for v in image[r, c]) for r in (h // 4, 3 * h // 4) for c in (w // 4, 3 * w // 4)]


# -- load_image ------------------------------------------------------------------------------------
@pytest.mark.parametrize("pattern", list(BAYER_TO_RGB))
def test_demosaic_recovers_the_colours(tmp_path: Path, pattern: str) -> None:
    path = tmp_path / "raw.png"
    cv2.imwrite(str(path), mosaic(blocks_rgb(), pattern))
    image = load_image(path, pattern)
    assert image.shape == (32, 32, 3) and image.dtype == np.uint8
    assert block_centres(image) == list(BLOCKS)


def test_gbrg_is_opencv_bayer_gr(tmp_path: Path) -> None:
    # The RobotCar stereo camera's GBRG mosaic: OpenCV names it from the second row/column.
    assert BAYER_TO_RGB["GBRG"] == cv2.COLOR_BayerGR2RGB
    path = tmp_path / "raw.png"
    cv2.imwrite(str(path), mosaic(blocks_rgb(), "GBRG"))
    assert block_centres(load_image(path, "RGGB")) != list(BLOCKS)  # the wrong pattern is visibly wrong


def test_reads_what_the_demo_writes(tmp_path: Path) -> None:
    path = tmp_path / "demo.png"
    cv2.imwrite(str(path), bayer_gbrg(blocks_rgb()))
    assert block_centres(load_image(path, RobotCarInsParser.bayer_patterns["stereo_centre"])) == list(BLOCKS)


def test_demosaic_16_bit(tmp_path: Path) -> None:
    path = tmp_path / "raw16.png"
    cv2.imwrite(str(path), mosaic(blocks_rgb().astype(np.uint16) * 257, "GBRG"))
    image = load_image(path, "GBRG")
    assert image.dtype == np.uint8 and block_centres(image) == list(BLOCKS)


def test_grey_without_pattern_becomes_three_equal_channels(tmp_path: Path) -> None:
    path = tmp_path / "grey.png"
    grey = np.arange(64, dtype=np.uint8).reshape(8, 8)
    cv2.imwrite(str(path), grey)
    image = load_image(path, None)
    assert image.shape == (8, 8, 3)
    for c in range(3):
        np.testing.assert_array_equal(image[:, :, c], grey)


def test_colour_files_are_rgb_and_ignore_the_pattern(tmp_path: Path) -> None:
    rgb = blocks_rgb()
    cv2.imwrite(str(tmp_path / "c.png"), rgb[:, :, ::-1])
    np.testing.assert_array_equal(load_image(tmp_path / "c.png", "GBRG"), rgb)
    bgra = np.dstack([rgb[:, :, ::-1], np.full(rgb.shape[:2], 128, np.uint8)])
    cv2.imwrite(str(tmp_path / "a.png"), bgra)
    np.testing.assert_array_equal(load_image(tmp_path / "a.png", None), rgb)


def test_unreadable_missing_and_unknown_pattern(tmp_path: Path) -> None:
    (tmp_path / "bad.png").write_bytes(b"not a png at all")
    with pytest.raises(ParseError):
        load_image(tmp_path / "bad.png", None)
    with pytest.raises(NotFoundError):
        load_image(tmp_path / "missing.png", None)
    with pytest.raises(ConfError):
        load_image(tmp_path / "bad.png", "RGBG")


# -- fit and placeholder -----------------------------------------------------------------------------
def test_fit_shrinks_keeping_aspect_and_never_enlarges() -> None:
    image = np.zeros((100, 400, 3), np.uint8)
    assert fit(image, 200).shape == (50, 200, 3)
    assert fit(image, 1000) is image and fit(image, None) is image
    assert fit(np.zeros((3, 1000, 3), np.uint8), 100).shape == (1, 100, 3)
    with pytest.raises(ConfError):
        fit(image, 0)


def test_placeholder_shows_text_and_fits() -> None:
    full = placeholder("1418235094390671.png")
    assert full.shape == (PLACEHOLDER_SIZE[1], PLACEHOLDER_SIZE[0], 3)
    assert (full > 150).any() and (full == 60).mean() > 0.8  # light text on a grey background
    assert placeholder("x" * 500, max_size=160).shape == (120, 160, 3)


# -- pose images through a loaded RobotCar run ----------------------------------------------------------
def write_robotcar_run(run: Path) -> list[int]:
    """A tiny RobotCar run: 20 INS records (50 Hz) and 4 stereo timestamps; image 0 and 1 are raw GBRG
    PNGs of :func:`blocks_rgb` (64×48), image 2 is only a colour ``.jpg``, image 3 is missing.
    Returns the image timestamps (µs)."""
    (run / "gps").mkdir(parents=True)
    rows = [f"{T0_US + 20_000 * k},INS_SOLUTION_GOOD,{51.760643 + 1e-6 * k:.9f},-1.261250,116.87,"
            f"5735847.0,619997.4,-116.87,30U,0.1,0.0,0.0,0.05,0.0,{4.68 + 0.001 * k:.6f}" for k in range(20)]
    (run / "gps" / "ins.csv").write_text("\n".join([INS_HEADER, *rows]) + "\n")
    stamps = [T0_US + 10_000 + 80_000 * k for k in range(4)]
    (run / "stereo.timestamps").write_text("".join(f"{t} 1\n" for t in stamps))
    images = run / "stereo" / "centre"
    images.mkdir(parents=True)
    for t in stamps[:2]:
        cv2.imwrite(str(images / f"{t}.png"), mosaic(blocks_rgb(48, 64), "GBRG"))
    cv2.imwrite(str(images / f"{stamps[2]}.jpg"), blocks_rgb(48, 64)[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, 100])
    return stamps


@pytest.fixture()
def robotcar(tmp_path: Path) -> tuple[LoadedTrajectory, Path, list[int]]:
    root = tmp_path / "data"
    stamps = write_robotcar_run(root / "oxford_robotcar" / "run")
    store = TrajectoryStore(build_registry(use_entry_points=False), tmp_path / "cache", data_root=root)
    loaded = store.open(root / "oxford_robotcar" / "run" / "gps" / "ins.csv", "robotcar_ins")
    return loaded, root, stamps


def test_pose_image_demosaics_with_the_parsers_pattern(robotcar) -> None:
    loaded, root, stamps = robotcar
    assert len(loaded.trajectory) == 4 and loaded.trajectory.valid.all()
    ref = pose_image_ref(loaded, 0, None, root)
    assert ref.camera == "stereo_centre" and ref.bayer == "GBRG" and ref.name == f"{stamps[0]}.png" and ref.exists
    image = pose_image(loaded, 1, "stereo_centre", None, data_root=root)
    assert image.shape == (48, 64, 3) and block_centres(image) == list(BLOCKS)
    assert pose_image(loaded, 1, None, 32).shape == (24, 32, 3)


def test_pose_image_prefers_the_jpg_and_shows_a_placeholder_when_missing(robotcar) -> None:
    loaded, root, stamps = robotcar
    jpg = pose_image(loaded, 2, None, None)
    assert all(np.abs(np.subtract(got, want)).max() <= 3
               for got, want in zip(block_centres(jpg), BLOCKS, strict=True))
    ref = pose_image_ref(loaded, 3, None)
    assert not ref.exists and ref.name == f"{stamps[3]}.png"
    assert pose_image(loaded, 3, None, None).shape == (480, 640, 3)
    # a camera the parser knows but this run has no images for: a placeholder saying so
    other = pose_image_ref(loaded, 0, "mono_left")
    assert other.path is None and "no mono_left image" in other.name
    assert pose_image(loaded, 0, "mono_left", 100).shape == (75, 100, 3)


def test_pose_image_rejects_bad_index_and_camera(robotcar) -> None:
    loaded, _, _ = robotcar
    for index in (-1, 4):
        with pytest.raises(ConfError, match="out of range"):
            pose_image(loaded, index, None, None)
    with pytest.raises(ConfError, match="cameras: stereo_centre, stereo_left"):
        pose_image(loaded, 0, "thermal", None)
    assert cameras_of(loaded)[:3] == ("stereo_centre", "stereo_left", "stereo_right")


def test_pose_image_refuses_files_outside_the_data_root(robotcar, tmp_path: Path) -> None:
    loaded, _, _ = robotcar
    with pytest.raises(PathError):
        pose_image_ref(loaded, 0, None, tmp_path / "elsewhere")


def test_unreadable_pose_image_is_a_parse_error(robotcar, tmp_path: Path) -> None:
    loaded, _, stamps = robotcar
    bad = tmp_path / "data" / "oxford_robotcar" / "run" / "stereo" / "centre" / f"{stamps[3]}.png"
    bad.write_bytes(b"\x89PNG broken")
    with pytest.raises(ParseError):
        pose_image(loaded, 3, None, None)


# -- cache ---------------------------------------------------------------------------------------------
def test_pose_jpeg_cache_hits_and_notices_a_changed_file(robotcar) -> None:
    loaded, root, _ = robotcar
    cache = ImageCache()
    ref = pose_image_ref(loaded, 0, None, root)
    first = pose_jpeg(ref, 32, cache)
    assert first[:2] == b"\xff\xd8" and len(cache) == 1
    assert pose_jpeg(ref, 32, cache) is first  # served from the cache
    assert pose_jpeg(ref, None, cache) is not first and len(cache) == 2  # another size, another entry
    assert ref.path is not None
    cv2.imwrite(str(ref.path), np.zeros((10, 20), np.uint8))  # the file changes: size and mtime
    changed = pose_jpeg(ref, 32, cache)
    assert changed != first and cv2.imdecode(np.frombuffer(changed, np.uint8), cv2.IMREAD_COLOR).shape == (10, 20, 3)  # not enlarged
    with pytest.raises(NotFoundError):
        pose_jpeg(pose_image_ref(loaded, 3, None), None, cache)


def test_cache_is_bounded_by_bytes() -> None:
    cache = ImageCache(max_bytes=10)
    cache.put(("a",), b"12345")
    cache.put(("b",), b"12345")
    assert cache.get(("a",)) == b"12345"  # a is now the most recent
    cache.put(("c",), b"123")
    assert cache.get(("b",)) is None and cache.get(("a",)) is not None and len(cache) == 2
    cache.put(("big",), b"x" * 11)  # larger than the whole cache: not kept
    assert cache.get(("big",)) is None
