"""The notebook API (odoviz_server/python_api.py, docs/python.md): a cheap package import, the same
results as the pipelines the CLI and API use, the cache and confinement decided in docs/decisions.md,
and docs/python.md's example run exactly as written."""

from __future__ import annotations

import re
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

import odoviz_server as ov
from odoviz_server.curation import pipelines as curation
from odoviz_server.curation.exports import Traversal
from odoviz_server.curation.matching import MatchParams
from odoviz_server.errors import ConfError, NotFoundError, PathError
from odoviz_server.model.trajectory_store import TrajectoryStore
from odoviz_server.registry import build_registry

ROOT = Path(__file__).resolve().parents[1]
DAY = "oxford_robotcar/2014-12-02-15-30-08/gps/ins.csv"
NIGHT = "oxford_robotcar/2014-12-10-18-10-50/gps/ins.csv"
TUM = "0.0 0 0 0 0 0 0 1\n1.0 5 0 0 0 0 0 1\n2.0 10 0 0 0 0 0 1\n3.0 15 1 0 0 0 0 1\n"


@pytest.fixture()
def state(tmp_path: Path) -> Path:
    return tmp_path / "state"


def test_importing_the_package_loads_no_heavy_modules(tmp_path: Path) -> None:
    """``import odoviz_server`` loads no numpy/FastAPI/viser/torch; the API arrives on first use, and
    opening a file still loads no PyTorch."""
    (tmp_path / "a.tum").write_text(TUM)
    probe = textwrap.dedent(f"""\
        import sys
        import odoviz_server as ov
        heavy = ("numpy", "fastapi", "starlette", "viser", "torch", "pydantic", "scipy", "pyproj")
        print("AFTER_IMPORT", sorted(m for m in heavy if m in sys.modules))
        assert "open" in dir(ov) and "odoviz_server.python_api" not in sys.modules
        t = ov.open({str(tmp_path / "a.tum")!r}, state_dir={str(tmp_path / "state")!r})
        print("POSES", len(t), "TORCH", "torch" in sys.modules)
        """)
    run = subprocess.run([sys.executable, "-c", probe], cwd=ROOT, capture_output=True, text=True)
    assert run.returncode == 0, run.stderr[-3000:]
    assert "AFTER_IMPORT []" in run.stdout and "POSES 4 TORCH False" in run.stdout, run.stdout


def test_unknown_names_are_attribute_errors() -> None:
    assert ov.__version__ and callable(ov.open) and ov.Sample.__name__ == "Sample"
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        ov.nope  # noqa: B018


def test_sample_and_match_equal_the_pipelines(shared_data: Path, state: Path) -> None:
    day = ov.open(shared_data / DAY, state_dir=state)
    night = ov.open(shared_data / NIGHT, state_dir=state)
    s = day.sample(12, 15)
    store = TrajectoryStore(build_registry(use_entry_points=False), state / "other", data_root=shared_data)
    ref, tgt = Traversal.of(store.open(shared_data / DAY)), Traversal.of(store.open(shared_data / NIGHT))
    kept = curation.sample(ref, 12, 15)
    assert s.indices.tolist() == kept.indices.tolist() and s.indices.dtype == np.int64
    np.testing.assert_array_equal(s.positions_xyz_m, day.positions_xyz_m[s.indices])
    (direct,) = curation.match(ref, kept.indices, [tgt], MatchParams(tau_loss=5.0))
    m = ov.match(s, night, tau_loss=5.0)
    assert m.matches.tolist() == direct.matches.tolist() and m.matches.shape == (len(s),)
    np.testing.assert_array_equal(m.delta_m, direct.delta_m)
    several = ov.match(s, [night, night], tau_loss=5.0)
    assert several.matches.shape == (2, len(s)) and several.matches[1].tolist() == direct.matches.tolist()
    # A trajectory as queries is sampled with its parser's defaults (12 m / 15° for RobotCar).
    assert ov.match(day, night, tau_loss=5.0).matches.tolist() == direct.matches.tolist()


def test_exports_round_trip_through_our_tum_parser(shared_data: Path, state: Path, tmp_path: Path) -> None:
    s = ov.open(shared_data / DAY, state_dir=state).sample()
    (out,) = s.export(tmp_path / "day.tum", "tum")
    back = ov.open(out, "tum", state_dir=state)
    np.testing.assert_allclose(back.positions_xyz_m, s.positions_xyz_m, rtol=0, atol=1e-6)
    np.testing.assert_allclose(back.timestamps_s, s.timestamps_s, rtol=0, atol=1e-6)
    assert s.record()["provenance"]["traversals"][0]["source"] == str(shared_data / DAY)  # absolute: no data root
    assert s.record()["provenance"]["parameters"] == {"every_m": 12.0, "every_deg": 15.0}
    dense = ov.open(shared_data / DAY, state_dir=state).all_poses()
    assert len(dense) == 5000 and dense.record()["provenance"]["parameters"] == {"all": True}


def test_cache_is_the_cli_s_and_confinement_follows_data_root(shared_data: Path, state: Path,
                                                              tmp_path: Path) -> None:
    day = ov.open(DAY, data_root=shared_data, state_dir=state)
    assert (state / "cache" / f"{day.id}.npz").is_file()
    again = TrajectoryStore(build_registry(use_entry_points=False), state / "cache").open(shared_data / DAY)
    assert again.from_cache and again.id == day.id  # what the CLI's store (same folder) finds
    assert day.sample().record()["provenance"]["traversals"][0]["source"] == DAY  # relative to data_root
    (tmp_path / "a.tum").write_text(TUM)
    with pytest.raises(PathError):
        ov.open(tmp_path / "a.tum", data_root=shared_data, state_dir=state)
    assert len(ov.open(tmp_path / "a.tum", state_dir=state)) == 4  # no data root: the file's own folder
    with pytest.raises(NotFoundError):
        ov.open(tmp_path / "missing.tum", state_dir=state)


def test_bad_arguments_are_typed_errors(shared_data: Path, state: Path) -> None:
    day = ov.open(shared_data / DAY, state_dir=state)
    with pytest.raises(ConfError, match="unknown parameter"):
        ov.match(day, day, gamma=1.0)
    with pytest.raises(ConfError, match="targets"):
        ov.match(day, [])
    with pytest.raises(ConfError, match="queries"):
        ov.match("day", day)  # type: ignore[arg-type]
    with pytest.raises(ConfError, match="does not apply"):
        ov.locations(day, day, g_plus=50).export("x.tum", "tum")


def test_the_worked_example_of_docs_python_md_runs(shared_data: Path, tmp_path: Path,
                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    """Every python block of docs/python.md, in order, in one namespace, from a folder whose data/
    holds the real sample files (its asserts check the figures the page states)."""
    blocks = re.findall(r"```python\n(.*?)```", (ROOT / "docs" / "python.md").read_text(), re.S)
    assert len(blocks) >= 8
    (tmp_path / "data").symlink_to(shared_data, target_is_directory=True)
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("ODOVIZ_STATE_DIR", str(tmp_path / "state"))
    namespace: dict[str, object] = {"__name__": "docs_python_md"}
    for k, block in enumerate(blocks):
        exec(compile(block, f"docs/python.md block {k + 1}", "exec"), namespace)  # noqa: S102
    assert (tmp_path / "pairs_t0_target.txt").is_file() and (tmp_path / "classes.csv").is_file()
