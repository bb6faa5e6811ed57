"""Every file a parser, plugin or job opens stays inside the data root (issue 12, item 1).

For each parser's companion files, a symlink planted in the data root points at a file outside it
that holds a recognisable secret: the load must fail with a PathError (403) whose message names the
companion by its data-root path, and no answer may contain the secret (nor, for listings, a line
count). A link that stays inside the data root (labs link runs) must keep working. The same for
the HTMap overlay's result listing and reading, the retrieval review's readers, the CLI on a
named file, and the opener itself.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient

from odoviz_server.app import create_app
from odoviz_server.cli.main import main
from odoviz_server.errors import NotFoundError, ParseError, PathError
from odoviz_server.io.confined import ConfinedFiles
from odoviz_server.jobs.executor import TaskSpec
from odoviz_server.jobs.kinds import InputSpec, JobEnv, JobKind, Reporter
from odoviz_server.jobs.worker import KindRef, run_task
from odoviz_server.registry import build_registry
from odoviz_server.settings import Settings

SECRET = "root:x:0:0:CANARY-7731-secret"
HTMAP = "/api/plugins/htmap"
REVIEW = "/api/plugins/retrieval_review"


# -- layouts --------------------------------------------------------------------------------------
@pytest.fixture()
def outside(tmp_path: Path) -> Path:
    """A folder beside the data root holding the secret, as text, as numbers and as image names."""
    folder = tmp_path / "outside"
    folder.mkdir()
    (folder / "passwd").write_text(f"{SECRET}\n" * 3)
    (folder / "pics").mkdir()
    for us in (1400000000100000, 1400000000200000):
        (folder / "pics" / f"{us}.png").write_bytes(b"")
    return folder


@pytest.fixture()
def root(tmp_path: Path) -> Path:
    folder = tmp_path / "data"
    folder.mkdir()
    return folder


def client_for(root: Path, tmp_path: Path) -> TestClient:
    app = create_app(Settings(data_root=root, state_dir=tmp_path / "state"), build_registry(use_entry_points=False))
    return TestClient(app, raise_server_exceptions=False)


def write(path: Path, text: str) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return path


def link(path: Path, target: Path) -> Path:
    """A symlink at ``path`` to ``target`` (relative when ``target`` is inside the same tree)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.symlink_to(os.path.relpath(target, path.parent))
    return path


def kitti_poses(n: int = 3) -> str:
    return "".join(f"1 0 0 {i} 0 1 0 0 0 0 1 {2 * i}\n" for i in range(n))


INS_HEADER = ("timestamp,ins_status,latitude,longitude,altitude,northing,easting,down,utm_zone,velocity_north,"
              "velocity_east,velocity_down,roll,pitch,yaw")
GPS_HEADER = ("timestamp,num_satellites,latitude,longitude,altitude,latitude_sigma,longitude_sigma,"
              "altitude_sigma,northing,easting,down,utm_zone")


def ins_csv(n: int = 4) -> str:
    rows = [f"{1400000000000000 + i * 100000},INS_SOLUTION_GOOD,{51.76 + i * 1e-4},-1.25,100,0,0,0,30U,0,0,0,0,0,0.1"
            for i in range(n)]
    return "\n".join([INS_HEADER, *rows]) + "\n"


def gps_csv(n: int = 4) -> str:
    rows = [f"{1400000000000000 + i * 100000},9,{51.76 + i * 1e-4},-1.25,100,1,1,1,0,0,0,30U" for i in range(n)]
    return "\n".join([GPS_HEADER, *rows]) + "\n"


def stereo_timestamps() -> str:
    return "1400000000100000 1\n1400000000200000 1\n"


T = 1250665500
CAM_HEADER = "cam0_s cam0_us cam0_gain cam0_shutter cam0_x cam1_s cam1_us cam1_gain cam1_shutter cam1_x path0 path1"


def st_lucia_log() -> str:
    return "".join(f"{T + i} 0 {-27.5 - i * 1e-4:.9f} 153.0 20.0 1 2 3 4 0.0 0.0 0.1 7\n" for i in range(3))


def camera_log() -> str:
    return CAM_HEADER + "\n" + f"{T} 500000 1 2 3 {T} 500040 1 2 3 images/a.png images/b.png\n"


def assert_refused(answer, companion: str) -> None:
    """A 403 PathError naming ``companion`` (data-root path) that says nothing of what it points to."""
    body = answer.json()
    assert answer.status_code == 403, body
    assert body["error"] == "PathError"
    assert companion in body["message"] and "outside" in body["message"]
    assert SECRET not in answer.text and "CANARY" not in answer.text
    assert "outside/passwd" not in answer.text and str(Path("/")) + "tmp" not in body["message"]


def load(client: TestClient, path: str, parser: str, conf: dict | None = None):
    return client.post("/api/trajectories", json={"path": path, "parser": parser, "conf": conf})


# -- parsers: a planted companion is refused, an in-root link works ---------------------------------
def test_kitti_times_file_link_out_is_refused(root: Path, outside: Path, tmp_path: Path) -> None:
    write(root / "kitti" / "poses" / "00.txt", kitti_poses())
    link(root / "kitti" / "sequences" / "00" / "times.txt", outside / "passwd")
    client = client_for(root, tmp_path)
    assert_refused(load(client, "kitti/poses/00.txt", "kitti"), "kitti/sequences/00/times.txt")
    # Listing what is loaded never shows it either.
    assert SECRET not in client.get("/api/trajectories").text


def test_kitti_link_out_even_to_a_missing_target_is_refused(root: Path, tmp_path: Path) -> None:
    """Whether the target outside exists must not change the answer (no existence oracle)."""
    write(root / "kitti" / "poses" / "00.txt", kitti_poses())
    link(root / "kitti" / "sequences" / "00" / "times.txt", tmp_path / "no" / "such" / "file")
    assert_refused(load(client_for(root, tmp_path), "kitti/poses/00.txt", "kitti"), "kitti/sequences/00/times.txt")


def test_kitti_folder_link_out_is_refused(root: Path, outside: Path, tmp_path: Path) -> None:
    """A link on a folder of the companion's path (sequences/ -> outside) is refused as well."""
    write(root / "kitti" / "poses" / "00.txt", kitti_poses())
    write(outside / "seq" / "00" / "times.txt", f"{SECRET}\n")
    link(root / "kitti" / "sequences", outside / "seq")
    assert_refused(load(client_for(root, tmp_path), "kitti/poses/00.txt", "kitti"), "kitti/sequences/00/times.txt")


def test_kitti_in_root_link_still_works(root: Path, tmp_path: Path) -> None:
    write(root / "kitti" / "poses" / "00.txt", kitti_poses())
    times = write(root / "store" / "kitti_00_times.txt", "0.0\n0.5\n1.0\n")
    link(root / "kitti" / "sequences" / "00" / "times.txt", times)
    answer = load(client_for(root, tmp_path), "kitti/poses/00.txt", "kitti")
    assert answer.status_code == 200, answer.text
    assert answer.json()["duration_s"] == pytest.approx(1.0)


@pytest.mark.parametrize("parser, data", [("robotcar_ins", ins_csv()), ("robotcar_gps", gps_csv())],
                         ids=["ins", "gps"])
def test_robotcar_stereo_timestamps_link_out_is_refused(root: Path, outside: Path, tmp_path: Path,
                                                        parser: str, data: str) -> None:
    name = "ins.csv" if parser == "robotcar_ins" else "gps.csv"
    write(root / "run" / "gps" / name, data)
    link(root / "run" / "stereo.timestamps", outside / "passwd")
    assert_refused(load(client_for(root, tmp_path), f"run/gps/{name}", parser), "run/stereo.timestamps")


def test_robotcar_mono_timestamps_link_out_is_refused(root: Path, outside: Path, tmp_path: Path) -> None:
    write(root / "run" / "gps" / "ins.csv", ins_csv())
    link(root / "run" / "mono_left.timestamps", outside / "passwd")
    answer = load(client_for(root, tmp_path), "run/gps/ins.csv", "robotcar_ins", {"camera": "mono_left"})
    assert_refused(answer, "run/mono_left.timestamps")


def test_robotcar_image_folder_link_out_is_refused(root: Path, outside: Path, tmp_path: Path) -> None:
    """Without a timestamps file the image folder's names are the times: a folder linked out is not listed."""
    write(root / "run" / "gps" / "ins.csv", ins_csv())
    link(root / "run" / "stereo" / "centre", outside / "pics")
    answer = load(client_for(root, tmp_path), "run/gps/ins.csv", "robotcar_ins", {"poses_at": "images"})
    assert_refused(answer, "run/stereo/centre")
    assert "1400000000100000" not in answer.text


def test_robotcar_in_root_links_still_work(root: Path, tmp_path: Path) -> None:
    """A lab links a run's files from a shared folder inside the data root."""
    ins = write(root / "shared" / "ins.csv", ins_csv())
    stamps = write(root / "shared" / "stereo.timestamps", stereo_timestamps())
    link(root / "run" / "gps" / "ins.csv", ins)
    link(root / "run" / "stereo.timestamps", stamps)
    answer = load(client_for(root, tmp_path), "run/gps/ins.csv", "robotcar_ins")
    assert answer.status_code == 200, answer.text
    assert answer.json()["poses"] == 2 and answer.json()["pose_source"] == "image timestamps"


def test_st_lucia_camera_log_link_out_is_refused(root: Path, outside: Path, tmp_path: Path) -> None:
    write(root / "st_lucia" / "run" / "090819_0845_Ins0.log", st_lucia_log())
    link(root / "st_lucia" / "run" / "090819_0845_MultiCamera0.log", outside / "passwd")
    answer = load(client_for(root, tmp_path), "st_lucia/run/090819_0845_Ins0.log", "st_lucia")
    assert_refused(answer, "st_lucia/run/090819_0845_MultiCamera0.log")
    named = load(client_for(root, tmp_path / "b"), "st_lucia/run/090819_0845_Ins0.log", "st_lucia",
                 {"camera_log": "090819_0845_MultiCamera0.log"})
    assert_refused(named, "st_lucia/run/090819_0845_MultiCamera0.log")


def test_st_lucia_in_root_link_still_works(root: Path, tmp_path: Path) -> None:
    write(root / "st_lucia" / "run" / "090819_0845_Ins0.log", st_lucia_log())
    cams = write(root / "logs" / "cams.log", camera_log())
    link(root / "st_lucia" / "run" / "090819_0845_MultiCamera0.log", cams)
    answer = load(client_for(root, tmp_path), "st_lucia/run/090819_0845_Ins0.log", "st_lucia")
    assert answer.status_code == 200, answer.text
    assert answer.json()["poses"] == 1


def nvm_text() -> str:
    return "NVM_V3\n2\nimg0.jpg 1000 1 0 0 0 0 0 0 0 0\nimg1.jpg 1000 1 0 0 0 1 0 0 0 0\n0\n0\n"


def test_nvm_image_folder_link_out_is_refused(root: Path, outside: Path, tmp_path: Path) -> None:
    """NVM reads no companion, but its image folder is looked for beside it: a link out is refused
    when a pose image is asked for, never served."""
    write(root / "cmu" / "slice.nvm", nvm_text())
    (outside / "pics" / "img0.jpg").write_bytes(b"not really a jpeg")
    link(root / "cmu" / "images", outside / "pics")
    client = client_for(root, tmp_path)
    loaded = load(client, "cmu/slice.nvm", "nvm")
    assert loaded.status_code == 200, loaded.text
    answer = client.get(f"/api/trajectories/{loaded.json()['id']}/image/0")
    assert_refused(answer, "cmu/images")


@pytest.mark.parametrize("parser, name, text", [
    ("tum", "tum/fr1.txt", "1.0 0 0 0 0 0 0 1\n2.0 1 0 0 0 0 0 1\n"),
    ("new_college", "nc/gps.txt", ""),
    ("bdd100k", "bdd/info/train/clip.json", json.dumps({"locations": []})),
    ("robotcar_vo", "run/vo/vo.csv", ""),
    ("kitti", "kitti/poses/01.txt", kitti_poses()),
])
def test_primary_file_link_out_is_refused_for_every_parser(root: Path, outside: Path, tmp_path: Path,
                                                           parser: str, name: str, text: str) -> None:
    """Parsers without companions read only the file they were given: linked out, it is refused too."""
    link(root / name, outside / "passwd")
    assert_refused(load(client_for(root, tmp_path), name, parser), name)


def test_every_registered_parser_reads_through_its_opener(root: Path, outside: Path) -> None:
    """A parser's load reads through ``self.files``: given an opener of another root, each built-in
    parser refuses its (otherwise fine) primary file."""
    elsewhere = ConfinedFiles(outside)
    files = {"kitti": kitti_poses(), "tum": "1.0 0 0 0 0 0 0 1\n", "robotcar_ins": ins_csv(),
             "robotcar_gps": gps_csv(), "st_lucia": st_lucia_log(), "nvm": nvm_text(),
             "bdd100k": json.dumps({"locations": [{"timestamp": 1, "latitude": 1.0, "longitude": 2.0}]})}
    registry = build_registry(use_entry_points=False)
    for name, parser in registry.parsers.items():
        path = write(root / name / "file.txt", files.get(name, "0 0 0\n"))
        with pytest.raises(PathError, match="outside"):
            parser(elsewhere).load(path, parser.resolve_conf(None))


# -- the HTMap overlay ------------------------------------------------------------------------------
def write_htmap(folder: Path, n: int = 3, inliers: int = 5) -> None:
    write(folder / f"htmap_img2loc_{inliers}.txt", "".join(f"{i}\t0\n" for i in range(n)))
    write(folder / f"htmap_loops_processed_{inliers}.txt", "\n" * n)


def test_htmap_results_listing_does_not_count_a_linked_out_file(root: Path, outside: Path, tmp_path: Path) -> None:
    write(root / "runs" / "htmap_loops_processed_5.txt", "\n\n\n")
    link(root / "runs" / "htmap_img2loc_5.txt", outside / "passwd")
    client = client_for(root, tmp_path)
    answer = client.get(f"{HTMAP}/results", params={"folder": "runs"})
    assert_refused(answer, "runs/htmap_img2loc_5.txt")
    assert "n_images" not in answer.text
    # The folder search does not offer it either.
    assert "runs" not in client.get(f"{HTMAP}/folders").json()["folders"]


def test_htmap_overlay_does_not_read_a_linked_out_loops_file(root: Path, outside: Path, tmp_path: Path) -> None:
    write(root / "runs" / "htmap_img2loc_5.txt", "0\t0\n1\t0\n")
    link(root / "runs" / "htmap_loops_processed_5.txt", outside / "passwd")
    write(root / "tum" / "t.txt", "1.0 0 0 0 0 0 0 1\n2.0 100 0 0 0 0 0 1\n")
    client = client_for(root, tmp_path)
    traj = load(client, "tum/t.txt", "tum").json()["id"]
    answer = client.post(f"{HTMAP}/overlay", json={"folder": "runs", "trajectory": traj, "inliers": 5})
    assert_refused(answer, "runs/htmap_loops_processed_5.txt")


def test_htmap_in_root_links_still_work(root: Path, tmp_path: Path) -> None:
    write_htmap(root / "store", n=3)
    for name in ("htmap_img2loc_5.txt", "htmap_loops_processed_5.txt"):
        link(root / "runs" / name, root / "store" / name)
    answer = client_for(root, tmp_path).get(f"{HTMAP}/results", params={"folder": "runs"})
    assert answer.status_code == 200, answer.text
    assert answer.json()["sets"][0]["n_images"] == 3


# -- the retrieval review ---------------------------------------------------------------------------
def write_epoch(path: Path, b: int = 4) -> None:
    labels = np.array([[i // 2, i % 2] for i in range(b)], np.int64)
    dist = np.abs(np.arange(b)[:, None] - np.arange(b)[None, :]).astype(np.float32)
    order = np.argsort(dist, axis=1, kind="stable")
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(path, labels=labels, distances=dist, top_k=labels[order])


@pytest.mark.parametrize("route", ["folder", "metrics", "table"])
def test_review_epoch_file_link_out_is_refused(root: Path, outside: Path, tmp_path: Path, route: str) -> None:
    write_epoch(outside / "distances_1.npz")
    write_epoch(root / "rev" / "distances_0.npz")
    link(root / "rev" / "distances_1.npz", outside / "distances_1.npz")
    params = {"folder": "rev", **({"epoch": 1} if route == "table" else {})}
    assert_refused(client_for(root, tmp_path).get(f"{REVIEW}/{route}", params=params), "rev/distances_1.npz")


def test_review_data_json_link_out_is_refused(root: Path, outside: Path, tmp_path: Path) -> None:
    write_epoch(root / "rev" / "distances_0.npz")
    write(outside / "data.json", json.dumps({"0": [SECRET, SECRET], "1": [SECRET, SECRET]}))
    link(root / "rev" / "data.json", outside / "data.json")
    answer = client_for(root, tmp_path).get(f"{REVIEW}/table", params={"folder": "rev", "epoch": 0})
    assert_refused(answer, "rev/data.json")


def test_review_in_root_links_still_work(root: Path, tmp_path: Path) -> None:
    write_epoch(root / "store" / "distances_3.npz")
    write(root / "store" / "data.json", json.dumps({"0": ["a.png", "b.png"], "1": ["c.png", "d.png"]}))
    link(root / "rev" / "distances_3.npz", root / "store" / "distances_3.npz")
    link(root / "rev" / "data.json", root / "store" / "data.json")
    answer = client_for(root, tmp_path).get(f"{REVIEW}/table", params={"folder": "rev", "epoch": 3, "k": 2})
    assert answer.status_code == 200, answer.text
    assert answer.json()["rows"][0]["path"] == "a.png" and len(answer.json()["rows"]) == 4


def test_review_descriptor_link_out_is_refused(root: Path, outside: Path, tmp_path: Path) -> None:
    np.save(outside / "q.npy", np.ones((2, 4), np.float32))
    np.save(root / "db.npy", np.ones((3, 4), np.float32))
    link(root / "q.npy", outside / "q.npy")
    answer = client_for(root, tmp_path).post(f"{REVIEW}/reviews", json={"query": "q.npy", "database": "db.npy"})
    assert answer.status_code == 403 and answer.json()["error"] == "PathError"


# -- jobs: an input swapped for a link out after submission -----------------------------------------
class FirstLineKind(JobKind):
    """Reads its input's first line with a plain open(): only the worker's second look at the inputs
    (when the job starts) stands between it and an input swapped for a link out."""

    name = "first_line"
    inputs = (InputSpec("file", type="file"),)

    def run(self, params: object, inputs: dict[str, Path], workdir: Path, reporter: Reporter) -> dict[str, str]:
        return {"line": inputs["file"].read_text().splitlines()[0]}


def run_first_line(root: Path, tmp_path: Path, file: Path) -> tuple[str, object]:
    import multiprocessing

    task = TaskSpec(KindRef.of(FirstLineKind), {}, {"file": str(file)}, str(tmp_path / "work"),
                    str(tmp_path / "output.txt"), JobEnv(Settings(data_root=root, state_dir=tmp_path / "state")))
    (tmp_path / "work").mkdir(exist_ok=True)
    parent, child = multiprocessing.Pipe()
    with parent, child:
        return run_task(child, multiprocessing.Event(), task)


def test_job_input_swapped_for_a_link_out_is_refused(root: Path, outside: Path, tmp_path: Path) -> None:
    file = write(root / "in.txt", "hello\n")
    assert run_first_line(root, tmp_path, file) == ("done", {"line": "hello"})
    file.unlink()
    link(file, outside / "passwd")  # after the submission resolved it
    status, message = run_first_line(root, tmp_path, file)
    assert status == "error" and "PathError" in str(message) and "in.txt" in str(message)
    assert "CANARY" not in str(message)


# -- the CLI: confined to the named file's companion folder ------------------------------------------
def test_cli_refuses_a_companion_outside_the_named_files_folder(tmp_path: Path, outside: Path,
                                                                capsys: pytest.CaptureFixture[str]) -> None:
    poses = write(tmp_path / "kitti" / "poses" / "00.txt", kitti_poses())
    link(tmp_path / "kitti" / "sequences" / "00" / "times.txt", outside / "passwd")
    assert main(["--state-dir", str(tmp_path / "state"), "info", str(poses), "--parser", "kitti"]) == 2
    err = capsys.readouterr().err
    assert "sequences/00/times.txt" in err and "outside" in err and "CANARY" not in err


def test_cli_reads_the_official_kitti_layout_and_a_linked_named_file(tmp_path: Path,
                                                                      capsys: pytest.CaptureFixture[str]) -> None:
    """The user named the file: it may be a link anywhere; its companions sit in its dataset folder."""
    real = write(tmp_path / "elsewhere" / "00.txt", kitti_poses())
    link(tmp_path / "kitti" / "poses" / "00.txt", real)
    write(tmp_path / "kitti" / "sequences" / "00" / "times.txt", "0.0\n0.1\n0.2\n")
    assert main(["--state-dir", str(tmp_path / "state"), "info", "--json", str(tmp_path / "kitti" / "poses" / "00.txt"),
                 "--parser", "kitti"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["duration_s"] == pytest.approx(0.2) and summary["poses"] == 3


# -- the opener itself ------------------------------------------------------------------------------
def test_opener_rules(root: Path, outside: Path) -> None:
    files = ConfinedFiles(root)
    inside = write(root / "a" / "x.txt", "hello\n")
    out_link = link(root / "a" / "out.txt", outside / "passwd")
    dangling = link(root / "a" / "gone.txt", outside / "missing")
    assert files.read_text(inside) == "hello\n" and files.read_text("a/x.txt") == "hello\n"
    assert files.is_file(inside) and not files.exists(root / "a" / "nothing.txt")
    # Lexically outside the root: it does not exist for the checks, and cannot be read.
    assert not files.exists(outside / "passwd") and not files.is_dir(root.parent)
    with pytest.raises(PathError, match="lies outside"):
        files.read_bytes(outside / "passwd")
    # A link leading out, whether its target exists or not, is refused by every check.
    for path in (out_link, dangling):
        assert not files.inside(path)
        for check in (files.exists, files.is_file, files.read_bytes, files.stat, files.load_npy):
            with pytest.raises(PathError) as info:
                check(path)
            assert "CANARY" not in info.value.message and str(outside) not in info.value.message
            assert f"a/{path.name}" in info.value.message
    with pytest.raises(PathError, match="'..' is not allowed"):
        files.read_text("a/../../outside/passwd")
    with pytest.raises(NotFoundError):
        files.read_bytes(root / "a" / "nothing.txt")
    assert [p.name for p in files.iterdir(root / "a")] == ["gone.txt", "out.txt", "x.txt"]
    assert files.glob(root / "a", "x.*") == [root / "a" / "x.txt"]


def test_opener_refuses_a_folder_linked_out(root: Path, outside: Path) -> None:
    link(root / "pics", outside / "pics")
    with pytest.raises(PathError):
        ConfinedFiles(root).iterdir(root / "pics")


def test_opener_refuses_fifos(root: Path) -> None:
    """Reading a FIFO would block the server: only regular files are opened."""
    fifo = root / "pipe"
    os.mkfifo(fifo)
    with pytest.raises(ParseError, match="not a regular file"):
        ConfinedFiles(root).read_bytes(fifo)


def test_opener_npz_owns_and_closes_its_file(root: Path) -> None:
    np.savez(root / "z.npz", a=np.arange(3))
    z = ConfinedFiles(root).load_npy(root / "z.npz")
    with z:
        assert z["a"].tolist() == [0, 1, 2]
    assert z.fid is None or z.fid.closed
    with pytest.raises(ParseError, match="not a readable"):
        ConfinedFiles(root).load_npy(write(root / "bad.npz", f"{SECRET}\n"))


def test_named_file_may_lead_anywhere(tmp_path: Path, outside: Path) -> None:
    named = link(tmp_path / "ds" / "file.txt", outside / "passwd")
    files = ConfinedFiles.beside(named, tmp_path / "ds")
    assert files.read_text(named).startswith("root:x")
    other = link(tmp_path / "ds" / "other.txt", write(outside / "other.txt", f"{SECRET}\n"))
    with pytest.raises(PathError, match="outside ds/"):
        files.read_text(other)


def test_a_path_that_cannot_be_resolved_is_named_relative_to_the_root(tmp_path: Path) -> None:
    """The error text is made only on failure (ConfinedFiles.resolve), and still names the path
    as the root sees it, never where the server keeps its data."""
    files = ConfinedFiles(tmp_path)
    with pytest.raises(PathError, match=r"'sub/a\\x00b': cannot resolve \(ValueError\)") as caught:
        files.resolve(tmp_path / "sub" / "a\x00b")
    assert str(tmp_path) not in caught.value.message
