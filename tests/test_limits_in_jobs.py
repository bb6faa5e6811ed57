"""Jobs load and decode under the server's limits (docs/limits.md): a job's trajectory store is built
from the settings (``JobEnv.store``, ``TrajectoryStore.from_settings``), and every image a job decodes
has its pixels checked first against ``max_image_pixels`` (HTMap's describe step, training's loaders)."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace
from typing import Any

import cv2
import numpy as np
import pytest
from fastapi.testclient import TestClient
from test_api_jobs import wait_final
from test_limits import png_bomb

from odoviz_server.app import create_app
from odoviz_server.errors import LimitError
from odoviz_server.htmap.describe import DescribeConf, describe_image, read_bgr
from odoviz_server.htmap.global_descriptors import PHOGDescriptor
from odoviz_server.jobs.kinds import JobEnv
from odoviz_server.plugins.curation_jobs import SampleKind
from odoviz_server.plugins.htmap.job_kind import HTMapKind
from odoviz_server.registry import build_registry
from odoviz_server.settings import Settings
from odoviz_server.training.scene_data import load_images

POSES = "kitti/poses/00.txt"


@pytest.fixture()
def root(tmp_path: Path) -> Path:
    """A KITTI sequence of 3 poses 10 m apart, each with a 50x40 grey image (2000 pixels)."""
    folder = tmp_path / "data"
    (folder / "kitti" / "poses").mkdir(parents=True)
    (folder / "kitti" / "poses" / "00.txt").write_text(
        "".join(f"1.000000e+00 0.000000e+00 0.000000e+00 {10 * i:.6e} 0.000000e+00 1.000000e+00 0.000000e+00 "
                f"0.000000e+00 0.000000e+00 0.000000e+00 1.000000e+00 0.000000e+00\n" for i in range(3)))
    images = folder / "kitti" / "sequences" / "00" / "image_0"
    images.mkdir(parents=True)
    rng = np.random.default_rng(0)
    for i in range(3):
        cv2.imwrite(str(images / f"{i:06d}.png"), rng.integers(0, 255, (40, 50), np.uint8))
    return folder


def reporter(env: JobEnv) -> Any:
    return SimpleNamespace(env=env, progress=lambda *_: None, log=lambda *_: None, cancelled=lambda: False,
                           check_cancelled=lambda: None)


def env_for(root: Path, tmp_path: Path, **limits: Any) -> JobEnv:
    return JobEnv(Settings(data_root=root, state_dir=tmp_path / "state", tile_url=None, **limits), build_registry)


def test_the_job_store_takes_the_settings(root: Path, tmp_path: Path) -> None:
    env = env_for(root, tmp_path, max_parser_input_bytes=100, parser_input_bytes={"tum": 5},
                  memory_trajectories=3, memory_trajectory_bytes=12345)
    store = env.store()
    assert env.store() is store  # one per env
    assert store.cache_dir == env.settings.cache_dir and store.data_root == root
    assert (store.memory_items, store.memory_bytes) == (3, 12345)
    assert store.input_limits.default == 100 and dict(store.input_limits.per_parser) == {"tum": 5}
    job = env.sharing(env.registry_cache)  # what a worker hands the next job: same registry, its own store
    assert job.store() is not store and job.store().registry is store.registry


def test_a_sample_job_refuses_an_input_over_the_parser_limit(root: Path, tmp_path: Path) -> None:
    settings = Settings(data_root=root, state_dir=tmp_path / "state", tile_url=None, max_parser_input_bytes=20)
    with TestClient(create_app(settings, build_registry(use_entry_points=False))) as client:
        answer = client.post("/api/jobs", json={"kind": "sample", "inputs": {"trajectory": POSES},
                                                "params": {"every_m": 5}})
        assert answer.status_code == 202, answer.text
        record = wait_final(client, answer.json()["id"])
    assert record["status"] == "failed", record
    assert record["error"].startswith("LimitError") and "max_parser_input_bytes" in record["error"]
    assert "ODOVIZ_MAX_PARSER_INPUT_BYTES" in record["error"] and "kitti/poses/00.txt" in record["error"]


def test_an_htmap_job_refuses_an_input_over_the_parser_limit(root: Path, tmp_path: Path) -> None:
    kind = HTMapKind()
    env = env_for(root, tmp_path, parser_input_bytes={"kitti": 20})
    with pytest.raises(LimitError, match=r"parser_input_bytes\[kitti\]") as e:
        kind.run(kind.parse_params({"every_m": 5}), {"trajectory": root / POSES}, tmp_path / "work", reporter(env))
    assert e.value.limit == 20
    # the same job under the default limits loads the file (and fails later, or not, for other reasons)
    assert SampleKind().run(SampleKind().parse_params({"every_m": 5}), {"trajectory": root / POSES},
                            _workdir(tmp_path / "sample"), reporter(env_for(root, tmp_path / "b")))["count"] == 3


def _workdir(path: Path) -> Path:
    path.mkdir(parents=True)
    return path


def test_an_htmap_job_refuses_an_image_over_the_pixel_limit(root: Path, tmp_path: Path,
                                                           monkeypatch: pytest.MonkeyPatch) -> None:
    kind = HTMapKind()
    params = kind.parse_params({"every_m": 5, "verification": False})
    decoded: list[Any] = []
    real = cv2.imread
    monkeypatch.setattr(cv2, "imread", lambda *a, **k: decoded.append(a) or real(*a, **k))
    with pytest.raises(LimitError, match="max_image_pixels") as e:
        kind.run(params, {"trajectory": root / POSES}, _workdir(tmp_path / "w1"),
                 reporter(env_for(root, tmp_path / "a", max_image_pixels=1999)))
    assert "'000000.png' (50x40 = 2000 pixels)" in e.value.message and e.value.limit == 1999
    assert decoded == []
    summary = kind.run(params, {"trajectory": root / POSES}, _workdir(tmp_path / "w2"),
                       reporter(env_for(root, tmp_path / "b", max_image_pixels=2000)))
    assert summary["n_images"] == 3 and len(decoded) == 3


def test_describe_refuses_a_png_bomb_without_decoding_it(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    bomb = png_bomb(tmp_path / "bomb.png", 20000, 20000)
    monkeypatch.setattr(cv2, "imread", lambda *a, **k: pytest.fail("decoded"))
    with pytest.raises(LimitError, match=r"'bomb.png' \(20000x20000 = 400000000 pixels\).*max_image_pixels"):
        describe_image(bomb, 0, DescribeConf(PHOGDescriptor(), None))  # the default limit
    with pytest.raises(LimitError, match="ODOVIZ_MAX_IMAGE_PIXELS"):
        read_bgr(bomb, "RGGB")  # raw mosaics too


def test_training_image_loading_takes_the_pixel_limit(root: Path) -> None:
    image = root / "kitti" / "sequences" / "00" / "image_0" / "000000.png"
    with pytest.raises(LimitError, match="max_image_pixels"):
        load_images([image], 8, max_pixels=1999)
    assert load_images([image], 8, max_pixels=2000).shape == (1, 8, 8, 3)
