"""TUM, KITTI and CSV exports (curation/text_exports.py, docs/exports.md) on real files: our own
parsers and evo's readers get back the poses we wrote, correspondences come as line-paired files,
and the API serves each file with its media type and name."""

from __future__ import annotations

import csv
import io
from pathlib import Path

import numpy as np
import pytest
from evo.tools import file_interface as evo_io  # a test dependency: evo reads what we write
from fastapi.testclient import TestClient

from odoviz_server.app import create_app
from odoviz_server.curation import pipelines as curation
from odoviz_server.curation.exports import Traversal
from odoviz_server.curation.matching import MatchParams
from odoviz_server.curation.text_exports import (
    NED_TO_ENU_WXYZ,
    ORIENTATION_FROM_HEADING,
    ORIENTATION_IDENTITY,
    ORIENTATION_NED_TO_ENU,
    check_format,
    export_files,
    export_orientations,
    pose_rows,
    tum_text,
    write_export_files,
)
from odoviz_server.errors import ConfError
from odoviz_server.model.rotations import wxyz_to_matrix
from odoviz_server.model.trajectory import Trajectory, TrajectoryMeta
from odoviz_server.model.trajectory_store import TrajectoryStore
from odoviz_server.registry import build_registry
from odoviz_server.settings import Settings

KITTI = "kitti_odometry/KITTI_00_gt.txt"
DAY = "oxford_robotcar/2014-12-02-15-30-08/gps/ins.csv"
NIGHT = "oxford_robotcar/2014-12-10-18-10-50/gps/ins.csv"
DAY_GPS = "oxford_robotcar/2014-12-02-15-30-08/gps/gps.csv"


@pytest.fixture(scope="module")
def store(shared_data: Path, tmp_path_factory: pytest.TempPathFactory) -> TrajectoryStore:
    return TrajectoryStore(build_registry(use_entry_points=False), tmp_path_factory.mktemp("cache"),
                           data_root=shared_data)


def traversal(store: TrajectoryStore, root: Path, relative: str, conf: dict | None = None) -> Traversal:
    return Traversal.of(store.open(root / relative, None, conf))


def sampled(trav: Traversal) -> tuple[np.ndarray, dict]:
    kept = curation.sample(trav)
    return kept.indices, curation.sampled_export(trav, kept, None)


def same_rotation(a: np.ndarray, b: np.ndarray) -> float:
    """Largest |a·b| shortfall from 1 over rows of two (N, 4) quaternion arrays (q and −q are one rotation)."""
    return float(np.max(1.0 - np.abs(np.sum(a * b, axis=1))))


# -- TUM ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("relative", [DAY, KITTI, DAY_GPS])
def test_tum_export_reads_back_with_our_parser_and_evo(store: TrajectoryStore, shared_data: Path,
                                                       tmp_path: Path, relative: str) -> None:
    trav = traversal(store, shared_data, relative)
    indices, record = sampled(trav)
    (out,) = write_export_files(tmp_path / "poses.tum", record, [trav], "tum")
    traj = trav.trajectory
    wxyz, _ = export_orientations(traj)

    back = TrajectoryStore(build_registry(use_entry_points=False), tmp_path / "c").open(out, "tum").trajectory
    assert len(back) == len(indices) > 100
    np.testing.assert_allclose(back.timestamps_s, traj.timestamps_s[indices], rtol=0, atol=1e-6)
    np.testing.assert_allclose(back.positions_xyz_m, traj.positions_xyz_m[indices], rtol=0, atol=1e-6)
    assert same_rotation(back.orientations_wxyz, wxyz[indices]) < 1e-9

    evo = evo_io.read_tum_trajectory_file(str(out))
    np.testing.assert_allclose(evo.timestamps, traj.timestamps_s[indices], rtol=0, atol=1e-6)
    np.testing.assert_allclose(evo.positions_xyz, traj.positions_xyz_m[indices], rtol=0, atol=1e-6)
    assert same_rotation(evo.orientations_quat_wxyz, wxyz[indices]) < 1e-9


def test_tum_header_names_frame_origin_and_orientation(store: TrajectoryStore, shared_data: Path) -> None:
    trav = traversal(store, shared_data, DAY)
    record = curation.sampled_export(trav, curation.sample(trav), shared_data)
    (tum,) = export_files(record, [trav], "tum")
    header = [ln for ln in tum.data.decode().splitlines() if ln.startswith("#")]
    assert f"# source: {DAY} (parser robotcar_ins {trav.parser.version})" in header
    assert f"# frame: {trav.trajectory.meta.frame}" in header
    lat, lon, alt = trav.trajectory.meta.origin_lla  # type: ignore[misc]
    assert f"# origin_lla: {lat} {lon} {alt}" in header
    assert f"# orientation: {ORIENTATION_NED_TO_ENU}" in header
    assert tum.media_type.startswith("text/plain") and tum.suffix == ".tum"


@pytest.mark.parametrize("relative, how", [(DAY, ORIENTATION_NED_TO_ENU), (NIGHT, ORIENTATION_NED_TO_ENU),
                                           (DAY_GPS, ORIENTATION_FROM_HEADING)])
def test_exported_rotations_point_along_the_exported_track(store: TrajectoryStore, shared_data: Path,
                                                           tmp_path: Path, relative: str, how: str) -> None:
    """RobotCar's INS rotations are body-to-NED (true north) beside positions on a map grid: in the
    export both share one frame, so the body's forward axis, as evo reads it, points along the
    direction of travel of the exported positions (median signed angle ~0, not the ~1.37° of grid
    convergence or the 90° of an NED/ENU mix-up)."""
    trav = traversal(store, shared_data, relative)
    n = len(trav.trajectory)
    spread = curation.Sampled(np.arange(0, n, max(1, n // 3000)), 0.0, 0.0)  # ~3,000 poses over the whole run
    record = curation.sampled_export(trav, spread, None)
    assert export_orientations(trav.trajectory)[1] == how
    (out,) = write_export_files(tmp_path / "all.tum", record, [trav], "tum")
    evo = evo_io.read_tum_trajectory_file(str(out))
    forward = np.array(evo.poses_se3)[:, :2, 0]
    step = np.diff(evo.positions_xyz[:, :2], axis=0)
    moving = np.linalg.norm(step, axis=1) > 0.5
    angle = np.degrees(np.arctan2(step[:, 1], step[:, 0]) - np.arctan2(forward[:-1, 1], forward[:-1, 0]))
    angle = (angle + 180.0) % 360.0 - 180.0
    # Measured: 0.01°, 0.05°, 0.15°; without the turn onto the grid 1.2°–1.4°.
    assert moving.sum() > 1000 and abs(float(np.median(angle[moving]))) < 0.3
    # The NED -> ENU rotation maps the north and down axes onto y and -z.
    m = wxyz_to_matrix(NED_TO_ENU_WXYZ[None])[0]
    np.testing.assert_allclose(m @ [1, 0, 0], [0, 1, 0], atol=1e-15)
    np.testing.assert_allclose(m @ [0, 0, 1], [0, 0, -1], atol=1e-15)


def test_invalid_poses_are_left_out_and_identity_without_orientation(tmp_path: Path) -> None:
    meta = TrajectoryMeta(dataset="test", parser="tum", parser_version="2", frame="local")
    positions = np.array([[0, 0, 0], [np.nan, np.nan, 0], [2, 0, 0], [3, 1, 0]], float)
    traj = Trajectory(timestamps_s=np.arange(4.0), positions_xyz_m=positions, meta=meta,
                      valid=np.array([True, False, True, False]))
    rows = pose_rows(traj, np.arange(4))
    assert rows.dropped == 2 and rows.timestamps_s.tolist() == [0.0, 2.0]
    assert rows.orientation == ORIENTATION_IDENTITY and rows.orientations_wxyz.tolist() == [[1, 0, 0, 0]] * 2
    text = tum_text(rows, ["hello"])
    assert text.splitlines() == ["# hello", "0.000000 0.000000 0.000000 0.000000 0.000000000 0.000000000 "
                                 "0.000000000 1.000000000", "2.000000 2.000000 0.000000 0.000000 0.000000000 "
                                 "0.000000000 0.000000000 1.000000000"]


# -- KITTI --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("relative", [KITTI, DAY])
def test_kitti_export_reads_back_with_our_parser_and_evo(store: TrajectoryStore, shared_data: Path,
                                                         tmp_path: Path, relative: str) -> None:
    trav = traversal(store, shared_data, relative)
    indices, record = sampled(trav)
    poses, times = write_export_files(tmp_path / "poses.txt", record, [trav], "kitti")
    assert times == tmp_path / "poses_times.txt"  # where our KITTI parser looks beside poses.txt
    traj = trav.trajectory
    wxyz, _ = export_orientations(traj)
    matrices = np.concatenate([wxyz_to_matrix(wxyz[indices]), traj.positions_xyz_m[indices][:, :, None]], axis=2)

    back = TrajectoryStore(build_registry(use_entry_points=False), tmp_path / "c").open(poses, "kitti").trajectory
    assert len(back) == len(indices) and str(times) in back.meta.source_files
    np.testing.assert_allclose(back.timestamps_s, traj.timestamps_s[indices], rtol=0, atol=1e-6)
    np.testing.assert_allclose(back.positions_xyz_m, traj.positions_xyz_m[indices], rtol=1e-12, atol=1e-9)

    evo = evo_io.read_kitti_poses_file(str(poses))
    np.testing.assert_allclose(np.array(evo.poses_se3)[:, :3, :], matrices, rtol=1e-11, atol=1e-11)
    assert "#" not in poses.read_text()  # the format has no comments


def test_kitti_of_the_kitti_ground_truth_is_the_file_itself(store: TrajectoryStore, shared_data: Path) -> None:
    """KITTI in, KITTI out: the same 12 numbers as the original file, line by line (its first 1,000)."""
    trav = traversal(store, shared_data, KITTI)
    first = curation.Sampled(np.arange(1000), 0.0, 0.0)
    record = curation.sampled_export(trav, first, None)
    poses, times = export_files(record, [trav], "kitti")
    ours = np.loadtxt(io.BytesIO(poses.data))
    original = np.loadtxt(shared_data / KITTI)[:1000]
    np.testing.assert_allclose(ours, original, rtol=0, atol=2e-6)  # the original prints 7 digits
    original_times = np.loadtxt(shared_data / "kitti_odometry" / "KITTI_00_gt_times.txt")[:1000]
    np.testing.assert_allclose(np.loadtxt(io.BytesIO(times.data)), original_times, atol=1e-6)


# -- correspondences ----------------------------------------------------------------------------------
def test_correspondences_are_line_paired_files_in_one_frame(store: TrajectoryStore, shared_data: Path,
                                                            tmp_path: Path) -> None:
    """With both runs loaded about one origin, evo reads the reference and target files as paired
    poses whose ground-plane distances are the matches' Δd: the haversine of the 6-decimal latitudes
    and longitudes (a 0.11 × 0.07 m grid), so within 0.2 m; about their own origins they would be
    hundreds of metres apart."""
    day = traversal(store, shared_data, DAY)
    origin = list(day.trajectory.meta.origin_lla or ())
    ref = traversal(store, shared_data, DAY, {"origin_lla": origin})
    tgt = traversal(store, shared_data, NIGHT, {"origin_lla": origin})
    kept = curation.sample(ref)
    (found,) = curation.match(ref, kept.indices, [tgt], MatchParams())
    record = curation.correspondences_export(ref, [tgt], [found], kept.settings, MatchParams(), None, None)
    written = write_export_files(tmp_path / "pairs.txt", record, [ref, tgt], "kitti")
    assert [p.name for p in written] == ["pairs_t0_reference.txt", "pairs_t0_reference_times.txt",
                                         "pairs_t0_target.txt", "pairs_t0_target_times.txt"]
    a = evo_io.read_kitti_poses_file(str(written[0])).positions_xyz
    b = evo_io.read_kitti_poses_file(str(written[2])).positions_xyz
    hit = found.matches >= 0
    assert len(a) == len(b) == int(hit.sum()) > 100
    np.testing.assert_allclose(b, tgt.trajectory.positions_xyz_m[found.matches[hit]], atol=1e-9)
    ground = np.linalg.norm(a[:, :2] - b[:, :2], axis=1)
    assert np.all(np.abs(ground - found.delta_m[hit]) <= 0.005 * found.delta_m[hit] + 0.2)

    tum = write_export_files(tmp_path / "pairs.tum", record, [ref, tgt], "tum")
    assert [p.name for p in tum] == ["pairs_t0_reference.tum", "pairs_t0_target.tum"]
    evo_target = evo_io.read_tum_trajectory_file(str(tum[1]))
    np.testing.assert_allclose(evo_target.timestamps, tgt.trajectory.timestamps_s[found.matches[hit]], atol=1e-6)


# -- CSV ----------------------------------------------------------------------------------------------
def rows_of(data: bytes) -> list[dict[str, str]]:
    return list(csv.DictReader(io.StringIO(data.decode())))


def test_csv_of_each_kind(store: TrajectoryStore, shared_data: Path) -> None:
    day, night = traversal(store, shared_data, DAY), traversal(store, shared_data, NIGHT)
    indices, record = sampled(day)
    (samples,) = export_files(record, [day], "csv")
    assert samples.media_type.startswith("text/csv")
    rows = rows_of(samples.data)
    assert [int(r["index"]) for r in rows] == indices.tolist()
    positions = np.array([[float(r[k]) for k in ("x_m", "y_m", "z_m")] for r in rows])
    np.testing.assert_array_equal(positions, day.trajectory.positions_xyz_m[indices])  # repr: exact
    assert rows[0]["timestamp_us"] == str(int(day.trajectory.timestamps_us[indices[0]]))  # type: ignore[index]

    (found,) = curation.match(day, indices, [night], MatchParams())
    pairs = curation.correspondences_export(day, [night], [found], {}, MatchParams(), None, None)
    rows = rows_of(export_files(pairs, [day, night], "csv")[0].data)
    assert len(rows) == len(indices) and [int(r["match"]) for r in rows] == found.matches.tolist()
    hit = next(r for r in rows if int(r["match"]) >= 0)
    assert float(hit["delta_m"]) == found.delta_m[int(np.flatnonzero(found.matches >= 0)[0])]

    loc = curation.locations(day, [night])
    rows = rows_of(export_files(loc.record, [], "csv")[0].data)
    assert len(rows) == int(loc.classes.sizes().sum()) and set(rows[0]) == {"class", "location", "traversal",
                                                                             "pose", "image"}


def test_formats_that_do_not_apply_are_clear_errors() -> None:
    assert check_format("sampled_poses", "kitti") == "kitti"
    for kind, fmt in (("location_classes", "tum"), ("location_classes", "kitti"), ("sampled_poses", "xml")):
        with pytest.raises(ConfError, match="choose"):
            check_format(kind, fmt)


# -- API ----------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def client(shared_data: Path, tmp_path_factory: pytest.TempPathFactory) -> TestClient:
    settings = Settings(data_root=shared_data, state_dir=tmp_path_factory.mktemp("state"))
    return TestClient(create_app(settings), raise_server_exceptions=False)


def load(client: TestClient, path: str) -> str:
    answer = client.post("/api/trajectories", json={"path": path})
    assert answer.status_code == 200, answer.text
    return answer.json()["id"]


def test_api_serves_each_format_with_its_type_and_name(client: TestClient, tmp_path: Path) -> None:
    day, night = load(client, DAY), load(client, NIGHT)
    base = {"reference": day, "targets": [night]}

    def export(**body: object) -> tuple[str, str, bytes]:
        answer = client.post("/api/curation/export", json={**base, **body})
        assert answer.status_code == 200, answer.text
        name = answer.headers["content-disposition"].split("filename=")[1].strip('"')
        return answer.headers["content-type"], name, answer.content

    kind, name, tum = export(kind="sampled_poses", format="tum")
    assert kind.startswith("text/plain") and name == f"sampled_poses_{day}.tum"
    (tmp_path / name).write_bytes(tum)
    evo = evo_io.read_tum_trajectory_file(str(tmp_path / name))
    kind, name, kitti = export(kind="sampled_poses", format="kitti")
    assert name == f"sampled_poses_{day}.txt" and len(kitti.splitlines()) == len(evo.timestamps)
    _, name, times = export(kind="sampled_poses", format="kitti_times")
    assert name == f"sampled_poses_{day}_times.txt"
    np.testing.assert_allclose(np.loadtxt(io.BytesIO(times)), evo.timestamps, atol=1e-6)
    kind, name, table = export(kind="sampled_poses", format="csv")
    assert kind.startswith("text/csv") and name == f"sampled_poses_{day}.csv"
    assert len(rows_of(table)) == len(evo.timestamps)

    _, name, target_side = export(kind="correspondences", format="tum")
    assert name == f"correspondences_{day}_t0_target.tum"
    _, name, reference_side = export(kind="correspondences", format="tum", side="reference")
    assert name == f"correspondences_{day}_t0_reference.tum"
    assert len(target_side.splitlines()) == len(reference_side.splitlines())
    kind, name, _ = export(kind="location_classes", format="csv")
    assert kind.startswith("text/csv") and name == f"location_classes_{day}.csv"
    kind, name, _ = export(kind="sampled_poses")
    assert kind == "application/json" and name == f"sampled_poses_{day}.json"


@pytest.mark.parametrize("body, word", [
    ({"kind": "location_classes", "format": "tum"}, "does not apply"),
    ({"kind": "correspondences", "format": "kitti", "target_index": 3}, "target_index"),
    ({"kind": "sampled_poses", "format": "xml"}, "format"),
    ({"kind": "correspondences", "format": "tum", "side": "left"}, "side"),
])
def test_api_format_errors_are_422(client: TestClient, body: dict, word: str) -> None:
    day, night = load(client, DAY), load(client, NIGHT)
    answer = client.post("/api/curation/export", json={"reference": day, "targets": [night], **body})
    assert answer.status_code == 422 and word in answer.text, answer.text
