"""The Scene folder: preset views, grid, light, point and marker sizes, camera frustums around the
selection, and the NVM point cloud coloured by viridis of depth. Widgets are driven through their
callbacks on viser's server-level GUI (see test_viewer_offsets_panel.py for the stand-in client)."""

from __future__ import annotations

import numpy as np
import test_viewer_offsets_panel as stand_in

from odoviz_server.model.rotations import wxyz_to_matrix
from odoviz_server.viewer.geometry import ViewOffsets, apply_offsets, viridis_colors
from odoviz_server.viewer.layers import cloud_depths, frustum_window, frustum_wxyzs
from odoviz_server.viewer.scene_panel import MAX_WINDOW, grid_cell, scene_extent, top_camera
from odoviz_server.viewer.session import Session

NVM = "cmu_seasons/slice2/model.nvm"
INS, KITTI = stand_in.INS, stand_in.KITTI
#: The stand-in client's fixtures (a fresh viser server and session per test).
context, session = stand_in.context, stand_in.session


def test_top_and_oblique_views(session: Session) -> None:
    assert session.load(INS) is not None
    camera = session.client.camera
    oblique = np.array(camera.position) - np.array(camera.look_at)
    assert oblique[1] < 0 < oblique[2]  # from the south, above
    session.scene_panel.preset_view("top")
    top = np.array(camera.position) - np.array(camera.look_at)
    assert top[2] > 0 and abs(top[0]) < 1e-9 and abs(top[1]) < 1e-2 * top[2]  # straight down
    session.scene_panel.preset_view("oblique")
    np.testing.assert_allclose(np.array(camera.position) - np.array(camera.look_at), oblique)


def test_top_camera_sees_the_whole_extent() -> None:
    low, high = np.array([-100.0, -50.0, 0.0]), np.array([300.0, 50.0, 20.0])
    position, look_at = top_camera(low, high)
    assert position[2] - look_at[2] >= 400.0  # far enough for a ~50° field of view
    assert scene_extent([]) is None
    got = scene_extent([(low, high), (np.array([-200.0, 0, 0]), np.array([0.0, 80, 5]))])
    assert got is not None
    np.testing.assert_array_equal(got[0], [-200, -50, 0])
    np.testing.assert_array_equal(got[1], [300, 80, 20])
    assert grid_cell(5.0) == 1.0 and grid_cell(400.0) == 10.0 and grid_cell(5000.0) == 100.0


def test_grid_follows_the_extent_and_toggles(session: Session) -> None:
    panel = session.scene_panel
    assert panel._grid is None
    layer = session.load(INS)
    assert layer is not None
    low, high = layer.extent_m()
    assert panel._grid is not None
    assert abs(float(panel._grid.width) - 1.2 * float(np.max(high[:2] - low[:2]))) < 1e-3
    panel.grid.value = False
    assert panel._grid is None
    panel.grid.value = True
    assert panel._grid is not None


def test_light_point_size_and_marker_scale(session: Session) -> None:
    layer = session.load(KITTI)
    assert layer is not None and session.sizes is not None
    point, marker = session.sizes
    panel = session.scene_panel
    panel.light.value = 2.5
    assert panel._light.intensity == 2.5 and panel._light.visible
    panel.light.value = 0.0
    assert not panel._light.visible
    panel.point_scale.value = 2.0
    assert layer._cloud.point_size == 2.0 * point
    before = layer._marker_handle
    panel.marker_scale.value = 3.0
    assert layer.marker_size == 3.0 * marker
    assert layer._marker_handle is not before  # the batch was redrawn with bigger boxes
    np.testing.assert_allclose(np.ptp(layer._marker_handle.vertices[:, 0]), 3.0 * marker, rtol=1e-6)


def test_cameras_around_the_selection(session: Session) -> None:
    layer = session.load(INS)
    assert layer is not None
    panel = session.scene_panel
    panel.window.value = 3
    panel.cameras.value = True
    assert layer._frustums == []  # nothing selected yet
    pose = int(layer.sampled[len(layer.sampled) // 2])
    session.select(layer, pose)
    assert len(layer._frustums) == 7
    shown = layer.frustum_poses
    np.testing.assert_array_equal(shown, layer.sampled[len(layer.sampled) // 2 - 3:len(layer.sampled) // 2 + 4])
    for handle, p in zip(layer._frustums, shown, strict=True):
        np.testing.assert_allclose(handle.position, layer.positions[p], atol=1e-4)
    # each frustum looks (its +z) along the travel direction to the next one
    forward = wxyz_to_matrix(np.array([h.wxyz for h in layer._frustums]))[:, :, 2]
    step = np.diff(layer.positions[shown].astype(np.float64), axis=0)
    step[:, 2] = 0
    step /= np.linalg.norm(step, axis=1, keepdims=True)
    np.testing.assert_allclose(forward[:-1], step, atol=1e-6)
    panel.window.value = 100  # clamped: at most 2·24 + 1 frustums
    assert session.scene_panel.read().window == MAX_WINDOW and len(layer._frustums) <= 2 * MAX_WINDOW + 1
    panel.cameras.value = False
    assert layer._frustums == []


def test_frustum_window_and_orientation_pure() -> None:
    sampled = np.array([0, 10, 20, 30, 40])
    np.testing.assert_array_equal(frustum_window(sampled, 20, 1), [10, 20, 30])
    np.testing.assert_array_equal(frustum_window(sampled, 25, 1), [20, 25, 30])  # an unsampled pick
    np.testing.assert_array_equal(frustum_window(sampled, 0, 2), [0, 10, 20])
    assert len(frustum_window(sampled, None, 3)) == 0 and len(frustum_window(sampled, 20, 0)) == 0
    positions = np.array([[0.0, 0, 0], [0, 1, 0], [0, 2, 0]])  # travelling north (+y)
    r = wxyz_to_matrix(frustum_wxyzs(positions, np.array([1])))[0]
    np.testing.assert_allclose(r[:, 2], [0, 1, 0], atol=1e-12)  # forward
    np.testing.assert_allclose(r[:, 1], [0, 0, -1], atol=1e-12)  # image down = scene down
    np.testing.assert_allclose(r[:, 0], [1, 0, 0], atol=1e-12)  # image right = east


def test_nvm_point_cloud_viridis_by_depth(session: Session) -> None:
    panel = session.scene_panel
    assert not panel.cloud.visible  # no point cloud loaded yet
    layer = session.load(NVM)
    assert layer is not None and layer._depth_cloud is not None
    assert panel.cloud.visible and panel.percentile.visible
    trajectory = layer.loaded.trajectory
    assert trajectory.point_cloud is not None
    depths = cloud_depths(trajectory, layer.offsets)
    cameras_z = apply_offsets(trajectory.positions_xyz_m, layer.offsets)[:, 2].mean()
    np.testing.assert_allclose(depths, np.abs(trajectory.point_cloud.xyz_m[:, 2] - cameras_z))
    np.testing.assert_array_equal(layer._depth_cloud.colors, viridis_colors(depths, 90.0))
    panel.percentile.value = 50.0
    np.testing.assert_array_equal(layer._depth_cloud.colors, viridis_colors(depths, 50.0))
    assert (viridis_colors(depths, 50.0) != viridis_colors(depths, 90.0)).any()
    # the cloud moves with the offsets, like the poses
    session.set_offsets(ViewOffsets(position_m=(10.0, 0.0, 0.0)))
    moved = apply_offsets(trajectory.point_cloud.xyz_m, layer.offsets)[:, :2] - session.origin[:2]  # type: ignore[index]
    np.testing.assert_allclose(layer._depth_cloud.points[:, :2], moved, atol=1e-3)
    panel.cloud.value = False
    assert not layer._depth_cloud.visible


def test_shader_warm_up_nodes_until_the_first_load(session: Session) -> None:
    """A tiny point cloud and marker are drawn at connect (their shaders compile while the user
    browses) and removed when the first trajectory is drawn."""
    kinds = sorted(type(h).__name__ for h in session._warm_up)
    assert kinds == ["BatchedMeshHandle", "PointCloudHandle"]
    handles = list(session._warm_up)
    assert session.load(INS) is not None
    assert session._warm_up == [] and all(h._impl.removed for h in handles)
