"""Describing image sequences (odoviz_server.htmap.describe): order, workers, progress, cancel, errors, Bayer."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from odoviz_server.demo.render import bayer_gbrg
from odoviz_server.errors import ConfError, NotFoundError, ParseError
from odoviz_server.htmap.describe import (
    DescribeConf,
    describe_image,
    describe_images,
    iter_describe,
    read_bgr,
)
from odoviz_server.htmap.global_descriptors import PHOGDescriptor, PrecomputedDescriptor
from odoviz_server.htmap.local_features import LocalFeatureConf, local_features
from odoviz_server.htmap.phog import phog
from odoviz_server.htmap.records import ImageRecord


def _scene(seed: int, shift: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    small = rng.integers(0, 256, (30, 50, 3), dtype=np.uint8)
    big = cv2.resize(small, (400, 240), interpolation=cv2.INTER_NEAREST)
    return np.ascontiguousarray(np.roll(cv2.GaussianBlur(big, (3, 3), 0), shift, axis=1))


@pytest.fixture()
def images(tmp_path: Path) -> list[Path]:
    paths = []
    for i in range(6):
        p = tmp_path / f"{i:04d}.png"
        cv2.imwrite(str(p), _scene(i // 2, shift=3 * (i % 2)))
        paths.append(p)
    return paths


def _same(a: list[ImageRecord], b: list[ImageRecord]) -> None:
    assert len(a) == len(b)
    for x, y in zip(a, b, strict=True):
        assert (x.image_id, x.name) == (y.image_id, y.name)
        for field in ("gdesc", "kp_xy", "kp_response", "desc"):
            np.testing.assert_array_equal(getattr(x, field), getattr(y, field))


def test_records_in_image_order_with_timings(images: list[Path]) -> None:
    recs = describe_images(images, DescribeConf(PHOGDescriptor()))
    assert [r.image_id for r in recs] == list(range(6))
    assert [r.name for r in recs] == [str(p) for p in images]
    image = cv2.imread(str(images[3]))
    assert image is not None
    np.testing.assert_array_equal(recs[3].gdesc, phog(image))
    np.testing.assert_array_equal(recs[3].desc, local_features(image).desc)
    assert all(len(r.times_s) == 3 and min(r.times_s) >= 0 for r in recs)
    assert recs[0].n_keypoints > 50 and recs[0].desc.shape == (recs[0].n_keypoints, 32)


def test_two_workers_equal_one(images: list[Path]) -> None:
    conf = DescribeConf(PHOGDescriptor(), LocalFeatureConf(max_total_kps=300))
    seen: list[tuple[int, int]] = []
    pooled = describe_images(images, conf, workers=2, chunk_size=2, progress=lambda d, t: seen.append((d, t)))
    _same(describe_images(images, conf, workers=1), pooled)
    assert seen == [(i, 6) for i in range(1, 7)]


def test_cancel_stops_early(images: list[Path]) -> None:
    conf = DescribeConf(PHOGDescriptor(), None)
    done: list[int] = []
    recs = describe_images(images, conf, progress=lambda d, t: done.append(d), cancel=lambda: len(done) >= 2)
    assert [r.image_id for r in recs] == [0, 1]
    pooled = describe_images(images, conf, workers=2, chunk_size=1, cancel=lambda: True)
    assert pooled == []


def test_unreadable_image_names_it(images: list[Path], tmp_path: Path) -> None:
    bad = tmp_path / "0003_bad.png"
    bad.write_bytes(b"not a png")
    conf = DescribeConf(PHOGDescriptor(), None)
    for workers in (1, 2):
        with pytest.raises(ParseError, match="0003_bad.png") as err:
            describe_images([*images[:3], bad, *images[3:]], conf, workers=workers, chunk_size=2)
        assert err.value.file == str(bad)
    for workers in (1, 2):
        with pytest.raises(NotFoundError, match="nope.png"):
            describe_images([*images, tmp_path / "nope.png"], conf, workers=workers, chunk_size=2)
    tiny = tmp_path / "tiny.png"
    cv2.imwrite(str(tiny), np.zeros((2, 2, 3), np.uint8))
    with pytest.raises(ParseError, match="tiny.png: image .* too small"):
        describe_images([tiny], conf)


def test_bayer_images_are_demosaiced(tmp_path: Path) -> None:
    rgb = cv2.cvtColor(_scene(7), cv2.COLOR_BGR2RGB)
    raw = tmp_path / "raw.png"
    cv2.imwrite(str(raw), bayer_gbrg(rgb))
    bgr = read_bgr(raw, "GBRG")
    assert bgr.shape == (240, 400, 3)
    assert np.abs(bgr.astype(int) - _scene(7)).mean() < 40  # close to the scene that was mosaiced
    conf = DescribeConf(PHOGDescriptor(), None)
    [demosaiced] = describe_images([raw], conf, bayer=["GBRG"])
    np.testing.assert_array_equal(demosaiced.gdesc, phog(bgr))
    [as_grey] = describe_images([raw], conf)
    assert not np.array_equal(as_grey.gdesc, demosaiced.gdesc)
    with pytest.raises(ConfError):
        describe_images([raw, raw], conf, bayer=["GBRG"])
    with pytest.raises(ConfError):
        describe_images([raw], conf, bayer="XYZW")


def test_precomputed_needs_no_pixels(tmp_path: Path) -> None:
    names = np.array(["a/0000.png", "a/0001.png", "a/0002.png"])
    np.savez(tmp_path / "d.npz", descriptors=np.arange(6.0).reshape(3, 2), paths=names)
    conf = DescribeConf(PrecomputedDescriptor(tmp_path / "d.npz"), None)
    paths = [tmp_path / "a" / f"{i:04d}.png" for i in (2, 0)]  # no such files: never read
    recs = list(iter_describe(paths, conf, workers=2))
    assert [r.gdesc.tolist() for r in recs] == [[4.0, 5.0], [0.0, 1.0]]
    assert [r.image_id for r in recs] == [0, 1] and recs[0].n_keypoints == 0
    assert recs[0].times_s[1:] == (0.0, 0.0)


def test_bad_parameters(images: list[Path]) -> None:
    conf = DescribeConf(PHOGDescriptor(), None)
    with pytest.raises(ConfError):
        describe_images(images, conf, workers=0)
    with pytest.raises(ConfError):
        describe_images(images, conf, chunk_size=0)
    assert describe_image(images[0], 5, conf).image_id == 5
