"""HTMap overlay: distinguishable, deterministic location colours; loop segments; pose-count checks."""

from __future__ import annotations

import colorsys
import json
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from odoviz_server.errors import ConfError, ParseError
from odoviz_server.htmap.overlay import (
    LOOP_RGB,
    PALETTE,
    build_overlay,
    check_pose_count,
    colour_table,
    location_colour_indices,
    location_colours,
)
from odoviz_server.htmap.results import Loops, load_result


def hue_deg(rgb: np.ndarray) -> float:
    return colorsys.rgb_to_hsv(*(rgb / 255.0))[0] * 360.0


def hue_gap(a: float, b: float) -> float:
    d = abs(a - b) % 360.0
    return min(d, 360.0 - d)


def test_palette_neighbours_are_far_apart_and_not_red() -> None:
    hues = [hue_deg(c) for c in PALETTE.astype(float)]
    k = len(hues)
    assert k == 10 and len({tuple(c) for c in PALETTE.tolist()}) == k
    assert min(hue_gap(hues[i], hues[(i + 1) % k]) for i in range(k)) >= 90.0
    assert min(hue_gap(h, hue_deg(np.array(LOOP_RGB, float))) for h in hues) >= 39.0  # red is for loops


def htmap_like(steps: list[int]) -> np.ndarray:
    """A location sequence the way HTMap makes one: stay, open a new location, or jump back to an old one."""
    locs, top = [0], 0
    for s in steps:
        if s == 0:
            locs.append(locs[-1])
        elif s == 1:
            top += 1
            locs.append(top)
        else:
            locs.append(s % (top + 1))
    return np.array(locs, np.int32)


@settings(max_examples=80, deadline=None)
@given(st.lists(st.integers(0, 40), max_size=300))
def test_neighbouring_locations_always_differ(steps: list[int]) -> None:
    img2loc = htmap_like(steps)
    idx = location_colour_indices(img2loc)
    rgb = colour_table(idx)
    assert np.all(np.any(rgb[1:] != rgb[:-1], axis=1))  # location l and l + 1
    a, b = img2loc[:-1], img2loc[1:]
    moved = a != b
    assert np.all(np.any(rgb[a[moved]] != rgb[b[moved]], axis=1))  # one after the other on the trajectory
    assert np.array_equal(location_colours(img2loc), rgb[img2loc])
    assert np.array_equal(location_colour_indices(img2loc.copy()), idx)  # deterministic


def test_a_hub_location_gets_extra_colours() -> None:
    # locations 0..11 take the 10 palette entries; location 12 then touches all of them, so the
    # palette is used up and an extra colour keeps the colouring proper
    img2loc = np.array(list(range(12)) + [x for k in range(12) for x in (12, k)], np.int64)
    idx = location_colour_indices(img2loc)
    assert idx[:12].tolist() == [0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 0, 1] and idx[12] >= len(PALETTE)
    rgb = colour_table(idx)
    assert not any(np.array_equal(rgb[12], c) for c in rgb[:12])


def test_plain_sequence_cycles_the_palette() -> None:
    idx = location_colour_indices(np.repeat(np.arange(25), 3))
    assert idx.tolist() == [i % 10 for i in range(25)]


def test_real_overlay(shared_data: Path) -> None:
    r = load_result(shared_data / "htmap" / "odoviz_htmap_results")
    o = build_overlay(r.img2loc, r.loops, n_poses=870, source=r.files[0])
    assert o.colours_rgb.shape == (870, 3) and o.colours_rgb.dtype == np.uint8
    lines = (shared_data / "htmap" / "odoviz_htmap_results" / "htmap_loops_processed_45.txt").read_text()
    hand = [[i, int(t)] for i, line in enumerate(lines.split("\n")[:-1]) if line for t in line.split("\t")]
    assert o.segments.tolist() == hand and len(hand) == 21
    for loc in np.unique(r.img2loc):
        assert len(np.unique(o.colours_rgb[r.img2loc == loc], axis=0)) == 1
    d = o.to_dict()
    assert json.loads(json.dumps(d))["segments"][0] == [796, 48] and d["loop_rgb"] == [255, 0, 0]
    assert not o.colours_rgb.flags.writeable


def test_sampled_pose_mapping() -> None:
    loops = Loops.from_rows([[], [], [0], [1]])
    o = build_overlay(np.array([0, 0, 1, 1]), loops, sample_index=np.array([0, 7, 20, 31]))
    assert o.segments.tolist() == [[2, 0], [3, 1]] and o.segment_poses is not None
    assert o.segment_poses.tolist() == [[20, 0], [31, 7]]
    assert build_overlay(np.array([0]), Loops.from_rows([[]])).segments.shape == (0, 2)


def test_pose_count_errors_name_both_numbers(tmp_path: Path) -> None:
    with pytest.raises(ParseError, match="870 images but the trajectory has 869 sampled poses") as e:
        check_pose_count(870, 869, tmp_path / "htmap_img2loc_45.txt")
    assert e.value.file.endswith("htmap_img2loc_45.txt")
    with pytest.raises(ConfError, match="4 images but the trajectory has 3"):
        build_overlay(np.zeros(4, np.int64), Loops.from_rows([[]] * 4), n_poses=3)
    with pytest.raises(ConfError, match="4 images but the trajectory has 2"):
        build_overlay(np.zeros(4, np.int64), Loops.from_rows([[]] * 4), sample_index=np.array([0, 1]))
    with pytest.raises(ConfError, match="loops cover 3"):
        build_overlay(np.zeros(4, np.int64), Loops.from_rows([[]] * 3))
    with pytest.raises(ConfError):
        location_colours(np.array([-1, 0]))
