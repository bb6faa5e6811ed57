"""The trajectory type: immutable, shape-checked, selection returns new objects."""

from __future__ import annotations

import numpy as np
import pytest

from odoviz_server.errors import OdovizError
from odoviz_server.model.trajectory import PointCloud, Trajectory, TrajectoryMeta

META = TrajectoryMeta(dataset="test", parser="tum", parser_version="1")


def make(n=5, **kw):
    return Trajectory(timestamps_s=np.arange(n, dtype=float), positions_xyz_m=np.arange(n * 3.0).reshape(n, 3),
                      meta=META, images={"cam": [f"{i:03d}.png" for i in range(n)]}, **kw)


def test_defaults_and_dtypes():
    t = make(timestamps_us=np.arange(5) * 10**6)
    assert len(t) == 5 and t.valid.all() and t.indices.tolist() == [0, 1, 2, 3, 4]
    assert t.timestamps_us.dtype == np.int64 and t.images["cam"].dtype.kind == "U"
    assert t.cameras == ["cam"] and not t.has_gps


def test_arrays_are_read_only():
    source = np.zeros((3, 3))
    t = Trajectory(timestamps_s=np.arange(3.0), positions_xyz_m=source, meta=META)
    with pytest.raises(ValueError):
        t.positions_xyz_m[0, 0] = 1.0
    with pytest.raises(ValueError):
        t.valid[0] = False
    source[0, 0] = 7.0  # the caller's array stays theirs to change, and does not leak in
    assert t.positions_xyz_m[0, 0] == 0.0
    with pytest.raises(AttributeError):
        t.meta = META  # type: ignore[misc]


def test_shape_mismatch_is_an_error():
    with pytest.raises(OdovizError, match="positions_xyz_m"):
        Trajectory(timestamps_s=np.arange(3.0), positions_xyz_m=np.zeros((4, 3)), meta=META)
    with pytest.raises(OdovizError, match="gps_lla"):
        make(gps_lla=np.zeros((5, 2)))


def test_select_by_index_and_mask_returns_new_trajectory():
    t = make(valid=[True, False, True, True, False])
    sub = t.select(np.array([0, 3]))
    assert sub.indices.tolist() == [0, 3] and sub.images["cam"].tolist() == ["000.png", "003.png"]
    assert len(t) == 5
    masked = t.select(t.valid)
    assert masked.indices.tolist() == [0, 2, 3]


def test_point_cloud_shapes():
    pc = PointCloud(xyz_m=np.zeros((2, 3)), rgb=[[255, 0, 0], [0, 255, 0]])
    assert len(pc) == 2 and pc.rgb.dtype == np.uint8
    with pytest.raises(OdovizError):
        PointCloud(xyz_m=np.zeros((2, 3)), rgb=np.zeros((3, 3)))
