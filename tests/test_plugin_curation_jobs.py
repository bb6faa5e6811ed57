"""The curation_jobs plugin: the ``sample`` job kind is a plugin's like any lab's, and the job
framework (``odoviz_server.jobs``) knows no kind of its own."""

from __future__ import annotations

import ast
import json
from pathlib import Path
from typing import Any

import pytest

from odoviz_server.curation import pipelines as curation
from odoviz_server.curation.exports import Traversal
from odoviz_server.errors import ConfError
from odoviz_server.jobs import kinds
from odoviz_server.jobs.kinds import JobCancelled, JobEnv
from odoviz_server.model.trajectory_store import TrajectoryStore
from odoviz_server.plugins.curation_jobs import SampleKind
from odoviz_server.registry import Registry, build_registry
from odoviz_server.settings import Settings

TRAJECTORY = "kitti/poses/00.txt"


class Recorder:
    """A Reporter that keeps what the job said."""

    def __init__(self, env: JobEnv) -> None:
        self.env = env
        self.lines: list[str] = []
        self.bar: list[float] = []

    def progress(self, fraction: float, message: str = "") -> None:
        self.bar.append(fraction)

    def log(self, line: str) -> None:
        self.lines.append(line)

    def cancelled(self) -> bool:
        return False

    def check_cancelled(self) -> None:
        if self.cancelled():
            raise JobCancelled("cancelled")


@pytest.fixture(scope="module")
def demo(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from odoviz_server.demo import generate

    return generate(tmp_path_factory.mktemp("demo") / "demo", images=False)


def test_the_plugin_registers_the_kind(registry: Registry) -> None:
    record = next(p for p in registry.plugins if p.name == "curation_jobs")
    assert record.source == "builtin" and record.provides == ("job kind:sample",)
    assert registry.job_kinds["sample"] is SampleKind


def test_a_sample_job_writes_the_sampled_poses_export(demo: Path, tmp_path: Path) -> None:
    settings = Settings(data_root=demo, state_dir=tmp_path / "state", tile_url=None)
    env = JobEnv(settings, build_registry)
    kind = SampleKind()
    params = kind.parse_params({"every_m": 20, "every_deg": "inf"})
    workdir = tmp_path / "work"
    workdir.mkdir()
    reporter = Recorder(env)
    summary: dict[str, Any] = kind.run(params, {"trajectory": demo / TRAJECTORY}, workdir, reporter)
    store = TrajectoryStore(build_registry(use_entry_points=False), tmp_path / "cache", data_root=demo)
    kept = curation.sample(Traversal.of(store.open(demo / TRAJECTORY)), 20.0, float("inf"))
    assert summary["count"] == len(kept.indices) and summary["every_deg"] is None
    assert summary["trajectory"] == TRAJECTORY and summary["parser"] == "kitti"
    export = json.loads((workdir / "sampled_poses.json").read_text())
    assert json.dumps(export).count(TRAJECTORY) >= 1
    assert reporter.bar[0] == 0.0 and reporter.bar[-1] == 1.0
    assert reporter.lines == [f"{TRAJECTORY}: kept {len(kept.indices)} of {summary['total_poses']} poses"]


def test_bad_parameters_name_the_kind_and_the_parameter() -> None:
    with pytest.raises(ConfError, match=r"job kind 'sample': params.every_m"):
        SampleKind().parse_params({"every_m": -1})
    with pytest.raises(ConfError, match=r"params.nope"):
        SampleKind().parse_params({"nope": 1})


def test_the_job_framework_has_no_kind_and_no_lazy_imports() -> None:
    """jobs/kinds.py is a framework: no built-in kind, and no imports inside functions (they made the
    registry -> jobs -> store import cycle)."""
    assert not hasattr(kinds, "SampleKind") and not hasattr(kinds, "BUILTIN_KINDS")
    tree = ast.parse(Path(kinds.__file__).read_text())
    functions = [n for n in ast.walk(tree) if isinstance(n, ast.FunctionDef | ast.AsyncFunctionDef)]
    lazy = [(f.name, i.lineno) for f in functions for i in ast.walk(f)
            if isinstance(i, ast.Import | ast.ImportFrom) and str(getattr(i, "module", "")).startswith("odoviz_server")]
    assert lazy == []
