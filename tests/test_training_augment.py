"""Augmentation (rotation with the largest inscribed crop, zoom, translation; p = 0.5): no torch needed."""

from __future__ import annotations

import math

import numpy as np
import pytest

from odoviz_server.training.augment import Augment, augment, inscribed_scale


@pytest.mark.parametrize("angle_deg", [0.0, 3.0, 10.0, -25.0])
def test_inscribed_scale_is_the_largest_fitting_rectangle(angle_deg):
    w, h, t = 960.0, 540.0, math.radians(angle_deg)
    s = inscribed_scale(w, h, t)

    def fits(scale: float) -> bool:  # corners of the scaled rectangle, rotated back into the image
        c, sn = math.cos(t), math.sin(t)
        return all(abs(x * c + y * sn) <= w / 2 + 1e-9 and abs(-x * sn + y * c) <= h / 2 + 1e-9
                   for x in (-scale * w / 2, scale * w / 2) for y in (-scale * h / 2, scale * h / 2))

    assert fits(s) and not fits(s * 1.001)
    assert s == pytest.approx(1.0) if angle_deg == 0 else s < 1


def test_augmented_images_have_no_filled_border():
    # A white image rotated by up to 20 degrees: any filled border (black or reflected edge) would show.
    image = np.full((270, 480, 3), 255, np.uint8)
    image[0, :] = image[-1, :] = image[:, 0] = image[:, -1] = 0  # a black frame marks the image edge
    rng = np.random.default_rng(0)
    settings = Augment(p=1.0, rotation_deg=20.0, translate=0.2, zoom=0.3)
    for _ in range(50):
        out = augment(image, (240, 135), settings, rng)
        assert out.shape == (135, 240, 3)
        assert out.min() >= 250  # only the white inside: neither the frame nor a fill value


def test_probability_and_repeatability():
    image = np.random.default_rng(1).integers(0, 256, (54, 96, 3), dtype=np.uint8)
    settings = Augment(p=0.5, rotation_deg=10.0)
    rng = np.random.default_rng(3)
    plain = augment(image, (48, 27), Augment(p=0.0), rng)
    outs = [augment(image, (48, 27), settings, rng) for _ in range(400)]
    changed = np.mean([not np.array_equal(o, plain) for o in outs])
    assert 0.4 < changed < 0.6  # p = 0.5, drawn anew for each image
    again = np.random.default_rng(3)
    augment(image, (48, 27), Augment(p=0.0), again)
    assert all(np.array_equal(a, augment(image, (48, 27), settings, again)) for a in outs[:20])
