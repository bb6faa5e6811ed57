"""The embedded demo: generation (atomic, idempotent, deterministic) and the native formats it writes."""

from __future__ import annotations

import functools
import hashlib
import json
import re
from pathlib import Path

import cv2
import numpy as np
import pytest

from odoviz_server import demo
from odoviz_server.demo import build, lazy, pool, render, robotcar, scenes
from odoviz_server.errors import PathError
from odoviz_server.io import pending
from odoviz_server.model.geo import lla_to_enu, lla_to_utm
from odoviz_server.model.rotations import euler_zyx_to_matrix
from odoviz_server.registry import build_registry
from odoviz_server.settings import Settings, settings_from_env

INS_HEADER = ("timestamp,ins_status,latitude,longitude,altitude,northing,easting,down,utm_zone,"
              "velocity_north,velocity_east,velocity_down,roll,pitch,yaw")
GPS_HEADER = ("timestamp,num_satellites,latitude,longitude,altitude,latitude_sigma,longitude_sigma,"
              "altitude_sigma,northing,easting,down,utm_zone")
VO_HEADER = "source_timestamp,destination_timestamp,x,y,z,roll,pitch,yaw"
INS_STATUSES = {"INS_ALIGNMENT_COMPLETE", "INS_SOLUTION_GOOD", "INS_BAD_GPS_AGREEMENT"}


# -- fixtures -------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def generated(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[tuple[float, str]]]:
    """The full default demo, generated once for this module, and the progress reports it made."""
    calls: list[tuple[float, str]] = []
    dest = tmp_path_factory.mktemp("demo_parent") / "demo"
    out = demo.generate(dest, lambda f, m: calls.append((f, m)))
    assert out == dest
    return dest, calls


@pytest.fixture(scope="module")
def root(generated: tuple[Path, list[tuple[float, str]]]) -> Path:
    return generated[0]


@pytest.fixture(scope="module")
def runs(root: Path) -> list[Path]:
    found = sorted((root / "oxford_robotcar").iterdir())
    assert len(found) == 3
    return found


def _csv(path: Path) -> tuple[str, list[list[str]]]:
    lines = path.read_text().splitlines()
    return lines[0], [ln.split(",") for ln in lines[1:]]


@functools.lru_cache(maxsize=8)
def _ins(run: Path) -> dict[str, np.ndarray]:
    header, rows = _csv(run / "gps" / "ins.csv")
    cols = list(zip(*rows, strict=True))
    out = {"t_us": np.array(cols[0], np.int64), "status": np.array(cols[1]), "zone": np.array(cols[8])}
    for i, name in enumerate(header.split(",")):
        if i not in (0, 1, 8):
            out[name] = np.array(cols[i], np.float64)
    return out


def _enu(ins: dict[str, np.ndarray]) -> np.ndarray:
    lla = np.column_stack([ins["latitude"], ins["longitude"], ins["altitude"]])
    return lla_to_enu(lla, scenes.OXFORD_ORIGIN_LLA)


def _stereo(run: Path) -> np.ndarray:
    return np.array([int(ln.split()[0]) for ln in (run / "stereo.timestamps").read_text().splitlines()], np.int64)


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _text_files(root: Path) -> dict[str, str]:
    """Hashes of every file but the images and the marker (whose contents list differs with images)."""
    return {str(p.relative_to(root)): _sha(p) for p in sorted(root.rglob("*"))
            if p.is_file() and p.suffix not in (".png", ".jpg") and p.name != build.MARKER}


# -- generation -----------------------------------------------------------------------------------

def test_generate_writes_marker_readme_and_reports_progress(generated: tuple[Path, list[tuple[float, str]]]) -> None:
    dest, calls = generated
    marker = json.loads((dest / "demo.json").read_text())
    assert marker["version"] == scenes.DEMO_VERSION and marker["seed"] == scenes.SEED and marker["images"] is True
    assert "synthetic" in (dest / "README.txt").read_text().lower()
    fractions = [f for f, _ in calls]
    assert fractions == sorted(fractions) and fractions[-1] == 1.0
    assert not [p for p in dest.parent.iterdir() if p.name != "demo"], "temporary folders left behind"


def test_second_call_returns_without_rewriting(root: Path) -> None:
    probes = [root / "demo.json", next((root / "kitti" / "sequences" / "00" / "image_2").iterdir()),
              root / "kitti" / "poses" / "00.txt"]
    before = [p.stat().st_mtime_ns for p in probes]
    calls: list[tuple[float, str]] = []
    assert demo.generate(root, lambda f, m: calls.append((f, m))) == root
    assert [p.stat().st_mtime_ns for p in probes] == before
    assert calls == [(1.0, f"demo already present in {root}")]
    # The full demo also serves a request for the text files only; the reverse is not true.
    assert demo.generate(root, images=False) == root and build.is_complete(root, images=False)
    assert [p.stat().st_mtime_ns for p in probes] == before


def test_text_files_are_deterministic(root: Path, tmp_path: Path) -> None:
    a = demo.generate(tmp_path / "a", images=False)
    b = demo.generate(tmp_path / "b", images=False)
    assert _text_files(a) == _text_files(b)
    # Rendering draws no randomness from the streams the text files use: the full demo matches.
    assert _text_files(a) == _text_files(root)
    assert not list((a / "kitti").rglob("*.png"))


def test_images_are_deterministic_and_bayer_gbrg(root: Path, tmp_path: Path) -> None:
    worlds, batches, _ = build.write_text_files(tmp_path / "plan")
    # A few frames of each batch re-rendered here, in this process, one by one.
    few = [piece for b in batches for piece in b.split(len(b.paths) // 3 + 1)[1:2]]
    few = [type(p)(p.world, p.camera, p.condition, p.encoding, p.xy_m[:3], p.heading_rad[:3], p.paths[:3], p.seed,
                   p.offset) for p in few]
    assert pool.render_all(tmp_path / "plan", worlds, few, lambda done, total: None, workers=1) == 3 * len(few)
    for piece in few:
        for rel in piece.paths:
            assert _sha(tmp_path / "plan" / rel) == _sha(root / rel), rel
    robotcar_piece = few[0]
    assert robotcar_piece.encoding == "bayer_png"
    rgb = render.Renderer(worlds["oxford"], robotcar_piece.camera, robotcar_piece.condition).render(
        robotcar_piece.xy_m[0], float(robotcar_piece.heading_rad[0]), [robotcar_piece.seed, robotcar_piece.offset])
    raw = cv2.imread(str(root / robotcar_piece.paths[0]), cv2.IMREAD_UNCHANGED)
    assert raw.shape == rgb.shape[:2] and raw.dtype == np.uint8
    assert (raw[0::2, 0::2] == rgb[0::2, 0::2, 1]).all() and (raw[0::2, 1::2] == rgb[0::2, 1::2, 2]).all()
    assert (raw[1::2, 0::2] == rgb[1::2, 0::2, 0]).all() and (raw[1::2, 1::2] == rgb[1::2, 1::2, 1]).all()
    assert (cv2.cvtColor(raw, cv2.COLOR_BayerGR2RGB)[2:-2, 2:-2].astype(int) - rgb[2:-2, 2:-2]).__abs__().mean() < 12


def _all_files(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): _sha(p) for p in sorted(root.rglob("*")) if p.is_file()}


def test_text_first_then_images_is_the_same_demo(root: Path, tmp_path: Path) -> None:
    """``odoviz serve``'s path: text files installed first, images rendered later, any one on request;
    the files are byte for byte the eager demo's, and so is the finished marker."""
    dest = tmp_path / "demo"
    images = demo.generate_text_first(dest, workers=1)
    assert images is not None and build.read_marker(dest)["images"] is False
    assert _text_files(dest) == _text_files(root)
    assert not list(dest.rglob("*.png")) and images.total == build.read_marker(root)["contents"]["images_written"]
    # Asked for before the background gets there: made at once, through io/pending.py, the same bytes.
    early = dest / images.batches[-1].paths[7]
    assert not pending.ensure(early)  # nobody registered yet: a plain missing file
    pending.register(images)
    try:
        assert pending.ensure(early) and _sha(early) == _sha(root / images.batches[-1].paths[7])
        assert not pending.ensure(dest / "kitti" / "nothing.png")  # not a demo image: still missing
    finally:
        pending.unregister(images)
    # The background run over a few frames of every batch (all of them is the eager build's work,
    # checked above frame by frame): the same bytes, then the marker the eager build writes.
    few = [type(p)(p.world, p.camera, p.condition, p.encoding, p.xy_m[:4], p.heading_rad[:4], p.paths[:4], p.seed,
                   p.offset) for b in images.batches for p in b.split(len(b.paths) // 2 + 1)[1:2]]
    part = lazy.LazyImages(dest, images.worlds, few, images.marker, workers=1)
    made: list[tuple[int, int]] = []
    part.run(lambda done, total: made.append((done, total)))
    assert part.finished.is_set() and made[-1] == (4 * len(few), 4 * len(few))
    for piece in few:
        for rel in piece.paths:
            assert _sha(dest / rel) == _sha(root / rel), rel
    finished, eager = build.read_marker(dest), build.read_marker(root)
    assert finished is not None and eager is not None and finished["contents"].pop("images_written") == 4 * len(few)
    eager["contents"].pop("images_written")
    assert finished == eager
    assert not pending._makers  # unregistered once finished


def test_text_first_keeps_a_demo_without_its_images(tmp_path: Path) -> None:
    """A demo left without images (a server stopped while rendering) is completed, not rebuilt."""
    dest = demo.generate(tmp_path / "demo", images=False)
    before = {p: p.stat().st_mtime_ns for p in dest.rglob("*") if p.is_file()}
    images = demo.generate_text_first(dest)
    assert images is not None and images.total > 20_000
    assert {p: p.stat().st_mtime_ns for p in dest.rglob("*") if p.is_file()} == before
    assert not [p for p in dest.parent.iterdir() if p.name != "demo"], "scratch folders left behind"


def test_failure_leaves_no_partial_demo(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    def boom(*args: object, **kwargs: object) -> None:
        raise RuntimeError("disk full")

    monkeypatch.setattr(robotcar, "write_run", boom)
    with pytest.raises(RuntimeError, match="disk full"):
        demo.generate(tmp_path / "demo", images=False)
    assert list(tmp_path.iterdir()) == []


def test_failure_keeps_an_older_demo(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    dest = tmp_path / "demo"
    dest.mkdir()
    (dest / "demo.json").write_text(json.dumps({"generator": build.GENERATOR, "version": "0"}))
    (dest / "old.txt").write_text("old")
    def interrupted(*args: object, **kwargs: object) -> None:
        raise KeyboardInterrupt

    monkeypatch.setattr(pool, "render_all", interrupted)
    with pytest.raises(KeyboardInterrupt):
        demo.generate(dest)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["demo"]
    assert (dest / "old.txt").read_text() == "old"


def test_older_demo_is_replaced(tmp_path: Path) -> None:
    dest = tmp_path / "demo"
    dest.mkdir()
    (dest / "demo.json").write_text(json.dumps({"generator": build.GENERATOR, "version": "0"}))
    (dest / "old.txt").write_text("old")
    demo.generate(dest, images=False)
    assert not (dest / "old.txt").exists() and build.is_complete(dest, images=False)
    assert not build.is_complete(dest, images=True)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["demo"]


def test_a_demo_finished_meanwhile_by_another_process_is_kept(tmp_path: Path) -> None:
    dest = demo.generate(tmp_path / "demo", images=False)
    before = (dest / "demo.json").stat().st_mtime_ns
    ours = tmp_path / ".demo.building-x"
    ours.mkdir()
    build._install(ours, dest, images=False)
    assert not ours.exists() and (dest / "demo.json").stat().st_mtime_ns == before


def test_refuses_to_replace_a_folder_that_is_not_a_demo(tmp_path: Path) -> None:
    (tmp_path / "mine.txt").write_text("user data")
    with pytest.raises(PathError, match="refusing"):
        demo.generate(tmp_path, images=False)
    assert (tmp_path / "mine.txt").read_text() == "user data"


def test_default_demo_dir_is_in_the_settings_state_dir(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    given = Settings(data_root=tmp_path, state_dir=tmp_path / "given")
    assert demo.default_demo_dir(given) == tmp_path / "given" / f"demo-{scenes.DEMO_VERSION}"
    # The environment reaches the demo only through settings_from_env (the CLI's settings).
    monkeypatch.setenv("ODOVIZ_STATE_DIR", str(tmp_path / "env-state"))
    assert demo.default_demo_dir(given) == tmp_path / "given" / f"demo-{scenes.DEMO_VERSION}"
    assert demo.default_demo_dir(settings_from_env()) == tmp_path / "env-state" / f"demo-{scenes.DEMO_VERSION}"
    monkeypatch.delenv("ODOVIZ_STATE_DIR")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    home = tmp_path / "home" / ".cache" / "odoviz-server" / f"demo-{scenes.DEMO_VERSION}"
    assert demo.default_demo_dir(settings_from_env()) == home


# -- RobotCar formats -----------------------------------------------------------------------------

def test_run_folders_are_named_after_their_first_ins_record(runs: list[Path]) -> None:
    for run in runs:
        assert re.fullmatch(r"\d{4}-\d\d-\d\d-\d\d-\d\d-\d\d", run.name)
        assert robotcar.run_folder_name(int(_ins(run)["t_us"][0])) == run.name


def test_ins_csv_format(runs: list[Path]) -> None:
    for run in runs:
        header, rows = _csv(run / "gps" / "ins.csv")
        assert header == INS_HEADER and {len(r) for r in rows} == {15}
        assert all(re.fullmatch(r"\d{16}", r[0]) for r in rows)
        ins = _ins(run)
        dt = np.diff(ins["t_us"])
        assert dt.min() > 0 and abs(np.median(dt) - 20_000) <= 2  # 50 Hz
        assert set(ins["status"]) == INS_STATUSES and set(ins["zone"]) == {"30U"}
        assert abs(ins["latitude"].mean() - 51.76) < 0.02 and abs(ins["longitude"].mean() + 1.26) < 0.02
        assert np.all((ins["yaw"] >= 0) & (ins["yaw"] < 2 * np.pi))
        assert np.allclose(ins["down"], -ins["altitude"], atol=1e-6)
        easting, northing, _ = lla_to_utm(ins["latitude"], ins["longitude"], 32630)
        # lat/lon have 6 decimals (~0.1 m), as in the real files
        assert np.abs(easting - ins["easting"]).max() < 0.15 and np.abs(northing - ins["northing"]).max() < 0.15


def test_ins_velocity_and_yaw_follow_the_motion(runs: list[Path]) -> None:
    for run in runs:
        ins = _ins(run)
        enu = _enu(ins)
        t = (ins["t_us"] - ins["t_us"][0]) / 1e6
        step = 50  # 1 s
        v_pos = (enu[step:, :2] - enu[:-step, :2]) / (t[step:] - t[:-step])[:, None]
        mid = np.arange(len(v_pos)) + step // 2
        v_ins = np.column_stack([ins["velocity_east"], ins["velocity_north"]])[mid]
        assert np.median(np.linalg.norm(v_pos - v_ins, axis=1)) < 0.2
        moving = np.linalg.norm(v_ins, axis=1) > 3.0
        course = np.arctan2(v_ins[:, 0], v_ins[:, 1])
        diff = np.angle(np.exp(1j * (course - ins["yaw"][mid])))
        assert np.degrees(np.abs(diff[moving])).max() < 6.0


def test_gps_csv_format(runs: list[Path]) -> None:
    for run in runs:
        header, rows = _csv(run / "gps" / "gps.csv")
        assert header == GPS_HEADER and {len(r) for r in rows} == {12}
        assert all(re.fullmatch(r"\d{16}", r[0]) and r[1].isdigit() and r[11] == "30U" for r in rows)
        t = np.array([int(r[0]) for r in rows])
        assert np.diff(t).min() > 0 and abs(np.median(np.diff(t)) - 200_000) <= 5  # 5 Hz


def test_stereo_timestamps_16_hz_with_drops_inside_the_ins_span(runs: list[Path]) -> None:
    for run in runs:
        lines = (run / "stereo.timestamps").read_text().splitlines()
        assert all(re.fullmatch(r"\d{16} \d+", ln) for ln in lines)
        t = _stereo(run)
        dt = np.diff(t)
        assert dt.min() > 0 and abs(np.median(dt) - 62_500) < 100  # 16 Hz
        drops = np.sum(dt > 1.5 * np.median(dt))
        assert 0.005 * len(t) < drops < 0.05 * len(t)
        ins_t = _ins(run)["t_us"]
        assert ins_t[0] < t[0] and t[-1] < ins_t[-1]


def test_an_image_for_every_stereo_timestamp(runs: list[Path]) -> None:
    for run in runs:
        names = {p.name for p in (run / "stereo" / "centre").iterdir()}
        assert names == {f"{t}.png" for t in _stereo(run).tolist()}
    sample = sorted((runs[0] / "stereo" / "centre").iterdir())[::997]
    for path in sample:
        data = path.read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and data[24:26] == b"\x08\x00"  # 8-bit greyscale: raw Bayer
        assert cv2.imread(str(path), cv2.IMREAD_UNCHANGED).shape == (120, 160)


def _chain(rows: np.ndarray) -> np.ndarray:
    """(N+1, 4, 4) running products of the VO rows (N, 6): pose of each frame in the first one."""
    out = [np.eye(4)]
    rot = euler_zyx_to_matrix(rows[:, 3], rows[:, 4], rows[:, 5])
    for r, xyz in zip(rot, rows[:, :3], strict=True):
        step = np.eye(4)
        step[:3, :3], step[:3, 3] = r, xyz
        out.append(out[-1] @ step)
    return np.stack(out)


def test_vo_rows_chain_into_the_driven_path(runs: list[Path]) -> None:
    for run in runs:
        header, rows = _csv(run / "vo" / "vo.csv")
        assert header == VO_HEADER and {len(r) for r in rows} == {8}
        t = _stereo(run)
        src, dst = np.array([int(r[0]) for r in rows]), np.array([int(r[1]) for r in rows])
        assert np.array_equal(src, t[1:]) and np.array_equal(dst, t[:-1])
        poses = _chain(np.array([[float(v) for v in r[2:]] for r in rows]))
        # Truth: the INS path at the image times (in NED, like the VO frame x forward, y right, z down).
        ins = _ins(run)
        enu = _enu(ins)
        ned = np.column_stack([np.interp(t, ins["t_us"], enu[:, 1]), np.interp(t, ins["t_us"], enu[:, 0])])
        yaw0 = np.interp(t[0], ins["t_us"], ins["yaw"])
        rot0 = np.array([[np.cos(yaw0), -np.sin(yaw0)], [np.sin(yaw0), np.cos(yaw0)]])
        vo_ned = ned[0] + poses[:, :2, 3] @ rot0.T
        length = np.sum(np.linalg.norm(np.diff(ned, axis=0), axis=1))
        assert length > 3000
        assert np.linalg.norm(vo_ned - ned, axis=1).max() < 0.03 * length
        # Locally (200 frames, ~12 s) the VO agrees with the INS to within a metre.
        for k in range(0, len(t) - 200, 1500):
            local = np.linalg.inv(poses[k]) @ poses[k + 200]
            assert abs(np.linalg.norm(local[:2, 3]) - np.linalg.norm(ned[k + 200] - ned[k])) < 1.0


# -- the route: shared, with a stop, a revisit and tight corners ---------------------------------

def _path(run: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Positions (N, 2), times (N,) s, yaw (N,) and arc length (N,) of a run, from ins.csv at 5 Hz."""
    ins = _ins(run)
    enu = _enu(ins)[::10, :2]
    t = (ins["t_us"][::10] - ins["t_us"][0]) / 1e6
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(enu, axis=0), axis=1))])
    return enu, t, ins["yaw"][::10], s


def test_traversals_share_the_route(runs: list[Path]) -> None:
    ref, _, _, ref_s = _path(runs[0])
    for run in runs[1:]:
        xy, _, _, s = _path(run)
        assert abs(s[-1] - ref_s[-1]) < 0.01 * ref_s[-1]
        for target in np.arange(50.0, min(s[-1], ref_s[-1]) - 50.0, 50.0):
            a = np.array([np.interp(target, ref_s, ref[:, i]) for i in range(2)])
            b = np.array([np.interp(target, s, xy[:, i]) for i in range(2)])
            assert np.linalg.norm(a - b) < 5.0, (run.name, target)


def test_each_traversal_stops_at_the_junction(runs: list[Path]) -> None:
    places = []
    for run in runs:
        xy, t, _, _ = _path(run)
        speed = np.linalg.norm(np.gradient(xy, t, axis=0), axis=1)
        still = speed < 0.3
        # Longest stationary span away from the start and the end of the run.
        edges = np.flatnonzero(np.diff(np.r_[0, still.astype(int), 0]))
        spans = [(a, b) for a, b in zip(edges[::2], edges[1::2], strict=True) if t[a] > 10 and t[b - 1] < t[-1] - 10]
        a, b = max(spans, key=lambda ab: ab[1] - ab[0])
        assert t[b - 1] - t[a] > 15.0
        places.append(xy[(a + b) // 2])
    assert max(np.linalg.norm(p - places[0]) for p in places) < 5.0


def test_each_traversal_revisits_a_stretch_in_the_same_direction(runs: list[Path]) -> None:
    for run in runs:
        xy, t, yaw, s = (a[::2] for a in _path(run))  # 2.5 Hz is plenty
        d = np.linalg.norm(xy[:, None] - xy[None], axis=-1)
        dyaw = np.abs(np.angle(np.exp(1j * (yaw[:, None] - yaw[None]))))
        later = t[None] - t[:, None] > 60.0
        first_visit = np.any((d < 3.0) & (dyaw < np.radians(20)) & later, axis=1)
        revisited_m = np.sum(np.diff(s)[first_visit[:-1]])
        assert revisited_m > 200.0, run.name


def test_route_has_tight_corners(runs: list[Path]) -> None:
    xy, _, yaw, s = _path(runs[0])
    turns = 0
    for i in range(len(s)):
        j = np.searchsorted(s, s[i] + 25.0)
        if j < len(s) and abs(np.angle(np.exp(1j * (yaw[j] - yaw[i])))) > np.radians(75):
            turns += 1
    assert turns > 0


def _tiny_descriptors(run: Path, stamps: np.ndarray) -> np.ndarray:
    """(N, D) unit descriptors: the demosaiced image shrunk to 32×24, each channel standardised."""
    out = []
    for t in stamps.tolist():
        rgb = cv2.cvtColor(cv2.imread(str(run / "stereo" / "centre" / f"{t}.png"), cv2.IMREAD_UNCHANGED),
                           cv2.COLOR_BayerGR2RGB).astype(np.float32)
        small = cv2.resize(rgb, (32, 24), interpolation=cv2.INTER_AREA)
        small = (small - small.mean(axis=(0, 1))) / (small.std(axis=(0, 1)) + 1e-6)
        out.append(small.ravel() / np.linalg.norm(small))
    return np.array(out)


def test_places_are_recognisable_across_conditions(runs: list[Path]) -> None:
    """Place identity is in the pixels: even a 32×24 thumbnail finds the same place in another
    traversal (day → dusk, day → snow) far more often than chance."""
    def positions(run: Path, stamps: np.ndarray) -> np.ndarray:
        ins = _ins(run)
        enu = _enu(ins)
        return np.column_stack([np.interp(stamps, ins["t_us"], enu[:, i]) for i in range(2)])

    ref_t = _stereo(runs[0])[::8]
    ref_xy, ref_d = positions(runs[0], ref_t), _tiny_descriptors(runs[0], ref_t)
    for run in runs[1:]:
        q_t = _stereo(run)[::60]
        q_xy, q_d = positions(run, q_t), _tiny_descriptors(run, q_t)
        best = np.argmax(q_d @ ref_d.T, axis=1)
        recall = np.mean(np.linalg.norm(ref_xy[best] - q_xy, axis=1) < 15.0)
        chance = np.mean(np.linalg.norm(ref_xy[np.random.default_rng(0).permutation(best)] - q_xy, axis=1) < 15.0)
        assert recall > 0.4 and chance < 0.1, (run.name, recall, chance)


# -- the other datasets ---------------------------------------------------------------------------

def test_kitti_files(root: Path) -> None:
    lines = (root / "kitti" / "poses" / "00.txt").read_text().splitlines()
    number = r"-?\d\.\d{6}e[+-]\d\d"
    assert all(re.fullmatch(" ".join([number] * 12), ln) for ln in lines)
    poses = np.array([[float(v) for v in ln.split()] for ln in lines]).reshape(-1, 3, 4)
    assert 300 <= len(poses) <= 1100
    assert np.allclose(poses[0], np.eye(4)[:3], atol=1e-6)
    rot = poses[:, :, :3]
    assert np.allclose(rot @ rot.transpose(0, 2, 1), np.eye(3), atol=1e-5)
    times = np.array([float(v) for v in (root / "kitti" / "sequences" / "00" / "times.txt").read_text().split()])
    assert len(times) == len(poses) and np.diff(times).min() > 0 and abs(np.median(np.diff(times)) - 0.1037) < 0.002
    xz = poses[:, [0, 2], 3]
    assert np.abs(poses[:, 1, 3]).max() < 5.0  # y is down: the ground stays near the camera height
    far_apart = np.abs(times[:, None] - times[None]) > 30.0
    assert np.any((np.linalg.norm(xz[:, None] - xz[None], axis=-1) < 3.0) & far_apart), "no loop closure"
    for folder, channels in (("image_2", 3), ("image_0", None)):
        images = sorted((root / "kitti" / "sequences" / "00" / folder).iterdir())
        assert [p.name for p in images] == [f"{i:06d}.png" for i in range(len(poses))]
        assert cv2.imread(str(images[0]), cv2.IMREAD_UNCHANGED).ndim == (3 if channels else 2)


def test_new_college_files(root: Path) -> None:
    data = (root / "new_college" / "ImageCollectionCoordinates.txt").read_bytes()
    lines = data.split(b"\r\n")
    assert lines[-1] == b"" and b"\n" not in data.replace(b"\r\n", b"")
    rows = [ln.decode() for ln in lines[:-1]]
    assert all(r.endswith(" ") for r in rows)
    fields = [r.split() for r in rows]
    assert [f[0] for f in fields] == [f"{i + 1:04d}.jpg" for i in range(len(fields))]
    nan_rows = [i for i, f in enumerate(fields) if f[1:] == ["NaN", "NaN"]]
    assert nan_rows == list(range(len(fields) - scenes.NEW_COLLEGE_NO_FIX, len(fields)))
    xy = np.array([[float(v) for v in f[1:]] for f in fields[: nan_rows[0]]])
    assert abs(np.median(np.linalg.norm(np.diff(xy, axis=0), axis=1)) - 0.75) < 0.1
    assert sorted(p.name for p in (root / "new_college" / "Images").iterdir()) == [f[0] for f in fields]


def test_nvm_structure_and_projections(root: Path) -> None:
    lines = (root / "cmu_seasons" / scenes.CMU_SLICE / "model.nvm").read_text().splitlines()
    assert lines[0].strip() == "NVM_V3"
    n_cams = int(lines[2])
    cams = [ln.split() for ln in lines[3:3 + n_cams]]
    assert all("\t" in ln for ln in lines[3:3 + n_cams]) and {len(c) for c in cams} == {11}
    names = [c[0] for c in cams]
    assert all((root / "cmu_seasons" / scenes.CMU_SLICE / "images" / n).is_file() for n in names)
    q = np.array([[float(v) for v in c[2:6]] for c in cams])
    centre = np.array([[float(v) for v in c[6:9]] for c in cams])
    assert np.allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-9)
    n_points = int(lines[4 + n_cams])
    points = [ln.split() for ln in lines[5 + n_cams:5 + n_cams + n_points]]
    assert len(points) == n_points > 500
    assert lines[5 + n_cams + n_points:][2] == "0"  # the model count that ends the models
    from odoviz_server.model.rotations import wxyz_to_matrix

    rot = wxyz_to_matrix(q)
    errors = []
    for p in points[::25]:
        xyz, n = np.array([float(v) for v in p[:3]]), int(p[6])
        assert len(p) == 7 + 4 * n and n >= 2
        for i, _, u, v in np.array(p[7:], float).reshape(n, 4):
            cam = rot[int(i)] @ (xyz - centre[int(i)])  # world-to-camera rotation about the centre
            f = float(cams[int(i)][1])
            errors.append(np.hypot(f * cam[0] / cam[2] - u, f * cam[1] / cam[2] - v))
    assert np.median(errors) < 0.5 and max(errors) < 3.0


# -- the real parsers read the demo ---------------------------------------------------------------

def _expected_counts(root: Path, runs: list[Path]) -> dict[str, list[tuple[Path, int]]]:
    kitti = len((root / "kitti" / "poses" / "00.txt").read_text().splitlines())
    nc = len((root / "new_college" / "ImageCollectionCoordinates.txt").read_bytes().split(b"\r\n")) - 1
    nvm = root / "cmu_seasons" / scenes.CMU_SLICE / "model.nvm"
    return {
        "robotcar_ins": [(r / "gps" / "ins.csv", len(_stereo(r))) for r in runs],
        "robotcar_gps": [(r / "gps" / "gps.csv", len(_stereo(r))) for r in runs],
        "robotcar_vo": [(r / "vo" / "vo.csv", len(_stereo(r))) for r in runs],
        "kitti": [(root / "kitti" / "poses" / "00.txt", kitti)],
        "new_college": [(root / "new_college" / "ImageCollectionCoordinates.txt", nc)],
        "nvm": [(nvm, int(nvm.read_text().splitlines()[2]))],
    }


@pytest.mark.parametrize("parser", ["robotcar_ins", "robotcar_gps", "robotcar_vo", "kitti", "new_college", "nvm"])
def test_registered_parsers_load_the_demo(parser: str, root: Path, runs: list[Path]) -> None:
    registry = build_registry(use_entry_points=False)
    if parser not in registry.parsers:
        pytest.skip(f"parser {parser!r} is not registered yet")
    for path, count in _expected_counts(root, runs)[parser]:
        cls = registry.detect(path)
        assert cls.name == parser, path
        instance = cls()
        trajectory = instance.load(path, cls.resolve_conf({}))
        assert len(trajectory) == count, path
        camera = trajectory.cameras[0]
        image = instance.image_path(trajectory, len(trajectory) // 2, camera)
        assert image is not None and image.is_file(), (path, camera, image)


def test_retrieval_example_reads_and_improves_with_the_epochs(demo_root: Path) -> None:
    """The review page's demo input: the readers accept it, its images are the demo's rendered
    stereo frames of all three traversals, and the later epochs retrieve better."""
    from odoviz_server.review.metrics import epoch_metrics
    from odoviz_server.review.readers import check_epoch_images, find_epochs, load_epoch, load_image_index

    folder = demo_root / "retrieval"
    index = load_image_index(folder / "data.json")
    assert len(index) == 8 and all((demo_root / p).is_file() for paths in index.values() for p in paths)
    assert {p.split("/")[1] for paths in index.values() for p in paths} == \
        {p.name for p in (demo_root / "oxford_robotcar").iterdir()}
    epochs = [load_epoch(p) for p in find_epochs(folder)]
    assert [e.epoch for e in epochs] == [10, 100, 400]
    for e in epochs:
        check_epoch_images(e, index)
    recall_at_1 = [epoch_metrics(e, 5)["recall_at_k"][0] for e in epochs]
    assert recall_at_1 == sorted(recall_at_1) and recall_at_1[0] < recall_at_1[-1]
