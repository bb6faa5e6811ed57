"""Curation as compute jobs: the ``sample`` job kind, adaptive sampling of one trajectory in a worker
process (docs/jobs.md, docs/curation.md). A built-in plugin, registered as a lab's own job kind is:
the job framework (``odoviz_server.jobs``) knows no kind of its own.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, Field

from odoviz_server.curation import pipelines as curation
from odoviz_server.curation.exports import Traversal, write_export
from odoviz_server.jobs.kinds import InputSpec, JobKind, Reporter
from odoviz_server.model.thresholds import threshold_to_json
from odoviz_server.paths import relative_to_root
from odoviz_server.registry import Registry


class SampleParams(BaseModel):
    """Parameters of the ``sample`` kind; an omitted threshold takes the parser's default."""

    model_config = ConfigDict(extra="forbid")

    every_m: float | None = Field(default=None, ge=0, description="τ_d in metres")
    every_deg: float | None = Field(default=None, ge=0, description="τ_θ in degrees ('inf' = uniform in distance)")
    parser: str | None = Field(default=None, description="parser name (default: detect)")
    conf: dict[str, Any] | None = Field(default=None, description="parser conf")


class SampleKind(JobKind):
    """Adaptive sampling (docs/curation.md) of one trajectory; the result is the sampled-poses export
    record (docs/exports.md)."""

    name = "sample"
    description = "adaptively sample a trajectory; writes sampled_poses.json (docs/exports.md)"
    params_model = SampleParams
    inputs = (InputSpec("trajectory", "the trajectory file, relative to the data root", type="file"),)
    output = "sampled_poses.json"
    #: Reads one file, writes only its work folder: safe to run again where a node died.
    idempotent = True

    def run(self, params: SampleParams, inputs: dict[str, Path], workdir: Path,
            reporter: Reporter) -> dict[str, Any]:
        """Load (80 % of the bar), sample, write ``sampled_poses.json``; the summary names the counts."""
        env = reporter.env
        reporter.progress(0.0, "loading")
        store = env.store()  # the server's settings: its parser input limits, memory bounds, cache
        loaded = store.open(inputs["trajectory"], params.parser, params.conf,
                            lambda f, m: reporter.progress(0.8 * f, m))
        reporter.check_cancelled()
        traversal = Traversal.of(loaded)
        reporter.progress(0.85, "sampling")
        kept = curation.sample(traversal, params.every_m, params.every_deg)
        write_export(workdir / self.output, curation.sampled_export(traversal, kept, env.data_root))
        shown = relative_to_root(env.data_root, inputs["trajectory"])
        reporter.log(f"{shown}: kept {len(kept.indices)} of {len(loaded.trajectory)} poses")
        reporter.progress(1.0, "done")
        return {"file": self.output, "trajectory": shown, "parser": loaded.parser.name,
                "count": len(kept.indices), "total_poses": len(loaded.trajectory),
                "every_m": kept.every_m, "every_deg": threshold_to_json(kept.every_deg)}


def register(registry: Registry) -> None:
    """The ``sample`` job kind."""
    registry.add_job_kind(SampleKind)
