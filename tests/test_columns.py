"""Columnar pose JSON: field selection, exact integers, NaN as null, image names."""

from __future__ import annotations

import numpy as np
import orjson
import pytest

from odoviz_server.errors import ConfError
from odoviz_server.model.columns import field_names, pose_columns, to_json
from odoviz_server.model.trajectory import Trajectory, TrajectoryMeta

META = TrajectoryMeta(dataset="T", parser="t", parser_version="1")


def trajectory(n: int = 4, gps: bool = True) -> Trajectory:
    us = 1418235050123456 + np.arange(n, dtype=np.int64)
    pos = np.c_[np.arange(n, dtype=float), np.zeros(n), np.ones(n)]
    pos[1] = [np.nan, np.nan, 0.0]
    return Trajectory(
        timestamps_s=us / 1e6, positions_xyz_m=pos, meta=META, timestamps_us=us,
        headings_deg=np.full(n, 90.0), gps_lla=np.c_[np.full(n, 51.7), np.full(n, -1.2), np.zeros(n)] if gps else None,
        images={"stereo_centre": np.array([f"{u}.png" for u in us]), "mono_left": np.array([""] * n)},
        valid=np.array([True, False] + [True] * (n - 2)), indices=np.arange(n) * 2,
    )


def decoded(t: Trajectory, fields: list[str] | None = None) -> dict:
    return orjson.loads(to_json(pose_columns(t, fields)))


def test_all_fields_by_default() -> None:
    out = decoded(trajectory())
    assert out["n"] == 4
    assert list(out["fields"]) == field_names(trajectory())
    assert "image.stereo_centre" in out["fields"] and "image.mono_left" in out["fields"]


def test_selected_fields_in_the_order_asked() -> None:
    out = decoded(trajectory(), ["image.stereo_centre", "index", "position", "index"])
    assert list(out["fields"]) == ["image.stereo_centre", "index", "position"]
    assert out["fields"]["index"] == [0, 2, 4, 6]
    assert out["fields"]["position"][0] == [0.0, 0.0, 1.0]


def test_nan_becomes_null() -> None:
    assert decoded(trajectory(), ["position"])["fields"]["position"][1] == [None, None, 0.0]


def test_microsecond_timestamps_stay_exact() -> None:
    us = decoded(trajectory(), ["timestamp_us"])["fields"]["timestamp_us"]
    assert us == [1418235050123456, 1418235050123457, 1418235050123458, 1418235050123459]


def test_valid_and_images() -> None:
    out = decoded(trajectory(), ["valid", "image.stereo_centre", "image.mono_left"])["fields"]
    assert out["valid"] == [True, False, True, True]
    assert out["image.stereo_centre"][0] == "1418235050123456.png"
    assert out["image.mono_left"] == ["", "", "", ""]


def test_known_but_absent_field_is_null() -> None:
    out = decoded(trajectory(gps=False), ["gps_lla", "orientation_wxyz"])["fields"]
    assert out == {"gps_lla": None, "orientation_wxyz": None}


def test_unknown_field_lists_the_valid_ones() -> None:
    with pytest.raises(ConfError, match="'speed'") as info:
        pose_columns(trajectory(), ["position", "speed"])
    assert "image.stereo_centre" in str(info.value) and "heading_deg" in str(info.value)


def test_unknown_camera_is_an_unknown_field() -> None:
    with pytest.raises(ConfError, match="image.cam_9"):
        pose_columns(trajectory(), ["image.cam_9"])


def test_non_contiguous_columns_serialise() -> None:
    t = trajectory(10).select(np.arange(0, 10, 3))
    assert decoded(t, ["position", "index"])["fields"]["index"] == [0, 6, 12, 18]


def test_empty_field_list_gives_no_columns() -> None:
    assert decoded(trajectory(), []) == {"n": 4, "fields": {}}
