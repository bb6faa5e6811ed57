"""The ``htmap`` job kind: hierarchical topological mapping (docs/htmap_mapper.md) of a trajectory's sampled
images, run by the job runner in a worker process.

Inputs (data-root paths): the trajectory, optionally a descriptor file (``.npy``/``.npz`` keyed by
image, for ``descriptor="precomputed"``; or, instead, the parameter ``descriptors_job``: a succeeded
``embed`` job whose ``descriptors.npz`` to use) and a ground truth (``loops_*.csv`` / ``groundtruth_*.mat``
over the sampled images). The trajectory is sampled as the viewer samples it (the parser's defaults
unless ``every_m``/``every_deg`` are given), because HTMap's image i is sampled pose i and the
overlay puts the result back on those poses. The result folder holds HTMap's files for every
t_inliers of the sweep (byte-compatible with the reference), the per-image traces and
``summary.json``; the summary names the trajectory and sampling so the viewer can show it.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from odoviz_server.errors import ConfError
from odoviz_server.jobs.job_refs import JobRef, job_result_file
from odoviz_server.jobs.kinds import InputSpec, JobKind, Reporter, Resources
from odoviz_server.model.thresholds import threshold_text, threshold_to_json

#: Share of the progress bar for loading and sampling the trajectory; the pipeline has the rest.
LOADING = 0.02
#: The sampled poses the images belong to, as the sampled-poses export (docs/exports.md).
SAMPLED = "sampled_poses.json"
#: The job kinds whose result ``descriptors_job`` may name, with the descriptor file read from it.
DESCRIPTOR_JOBS = {"embed": "descriptors.npz"}


class HTMapJobParams(BaseModel):
    """Parameters of an ``htmap`` job (``htmap`` holds HTMapParams overrides by field or ROS name)."""

    model_config = ConfigDict(extra="forbid")

    parser: str | None = Field(default=None, description="parser name (default: detect)")
    every_m: float | None = Field(default=None, gt=0, description="sampling τ_d, metres (default: the parser's)")
    every_deg: float | None = Field(default=None, gt=0, description="sampling τ_θ, degrees ('inf': distance only)")
    camera: str | None = Field(default=None, description="whose images are mapped (default: the trajectory's)")
    descriptor: Literal["phog", "precomputed"] = Field(default="phog", description="global descriptor")
    descriptors_job: str | None = Field(
        default=None, description="id of a succeeded embed job whose descriptors.npz to use (descriptor "
                                  "'precomputed'), instead of the input 'descriptors'")
    verification: bool = Field(default=True, description="geometric verification with FAST+ORB and RANSAC")
    preset: Literal["launch", "code"] = Field(default="launch", description="HTMap defaults to start from")
    htmap: dict[str, Any] = Field(default_factory=dict, description="HTMapParams overrides")
    sweep: list[float] | None = Field(default=None, description="values of sweep_param to run (default: one run)")
    sweep_param: Literal["t_inliers", "t_loop"] = Field(
        default="t_inliers", description="what the sweep varies (t_loop only with verification off)")
    margin: int = Field(default=10, ge=0, description="evaluation margin m (docs/htmap.md, Evaluation)")
    t_ci: int = Field(default=5, ge=1, description="continuity threshold, images per location")
    workers: int = Field(default=1, ge=1, le=16, description="processes describing the images")


class HTMapKind(JobKind):
    """HTMap on the sampled images of one trajectory."""

    name = "htmap"
    description = "hierarchical topological mapping of a trajectory's sampled images (docs/htmap_mapper.md)"
    params_model = HTMapJobParams
    inputs = (
        InputSpec("trajectory", "the trajectory file, relative to the data root", type="file"),
        InputSpec("descriptors", "precomputed descriptors (.npy/.npz keyed by image)", required=False,
                  type="file"),
        InputSpec("ground_truth", "loops_*.csv or groundtruth_*.mat over the sampled images", required=False,
                  type="file"),
    )
    job_refs = (JobRef("descriptors_job", DESCRIPTOR_JOBS),)
    #: One CPU for the mapping (sequential); on a Ray cluster the describe step spreads over its
    #: nodes (env.map_chunks). Rerunning from an empty work folder gives the same files: retried
    #: once when its node is lost (docs/cluster.md).
    resources = Resources(cpus=1)
    idempotent = True

    def parse_params(self, raw: Any) -> HTMapJobParams:
        """Also checks the HTMap overrides now, so a bad one fails the submission, not the job."""
        params: HTMapJobParams = super().parse_params(raw)
        if params.descriptors_job is not None and params.descriptor != "precomputed":
            raise ConfError("job kind 'htmap': params.descriptors_job needs descriptor 'precomputed'")
        try:
            base = mapping_params(params)
        except ConfError as e:
            raise ConfError(f"job kind 'htmap': params.htmap: {e.message}") from None
        from odoviz_server.htmap.pipeline import sweep_runs

        try:  # the sweep too (e.g. t_loop with verification on): refused at submission, not in the worker
            sweep_runs(base, job_sweep(params), params.sweep_param)
        except ConfError as e:
            raise ConfError(f"job kind 'htmap': params.{e.message}") from None
        return params

    def run(self, params: HTMapJobParams, inputs: dict[str, Path], workdir: Path,
            reporter: Reporter) -> dict[str, Any]:
        from odoviz_server.htmap.mapper import MappingCancelled
        from odoviz_server.htmap.pipeline import run_htmap
        from odoviz_server.jobs.kinds import JobCancelled

        descriptors = precomputed_file(params, inputs, reporter.env.state_dir)
        reporter.progress(0.0, "loading the trajectory")
        frames = sampled_frames(params, inputs["trajectory"], reporter, workdir / SAMPLED)
        deg = threshold_text(frames["every_deg"])
        reporter.log(f"{frames['trajectory']}: {len(frames['images'])} sampled images "
                     f"(every {frames['every_m']:g} m / {deg}°)")
        descriptor: dict[str, Any] = {"name": params.descriptor}
        if descriptors is not None:
            descriptor["path"] = str(descriptors)
        sweep = job_sweep(params)
        try:
            summary = run_htmap(frames["images"], names=frames["names"], bayer=frames["bayer"],
                                descriptor=descriptor, params=mapping_params(params), sweep=sweep,
                                sweep_param=params.sweep_param, verification=params.verification, workdir=workdir,
                                ground_truth=inputs.get("ground_truth"), margin=params.margin, t_ci=params.t_ci,
                                workers=params.workers, cancelled=reporter.cancelled, log=reporter.log,
                                map_chunks=reporter.env.map_chunks if reporter.env.distributed else None,
                                max_pixels=reporter.env.settings.max_image_pixels,
                                progress=lambda f, m: reporter.progress(LOADING + (1 - LOADING) * f, m))
        except MappingCancelled as e:
            raise JobCancelled(e.message) from None
        return {**summary, "trajectory": frames["trajectory"], "parser": frames["parser"],
                "camera": frames["camera"], "every_m": frames["every_m"], "every_deg": frames["every_deg"],
                "sampled_poses": SAMPLED, "descriptors_job": params.descriptors_job}


def job_sweep(params: HTMapJobParams) -> list[float] | None:
    """The sweep values as the pipeline takes them (t_inliers counts are integers)."""
    if params.sweep is None:
        return None
    return [int(v) if params.sweep_param == "t_inliers" else v for v in params.sweep]


def precomputed_file(params: HTMapJobParams, inputs: dict[str, Path], state_dir: Path) -> Path | None:
    """The descriptor file of a ``precomputed`` job: the input ``descriptors``, or the ``descriptors.npz``
    of embed job ``descriptors_job`` (confined to its result folder); None for other descriptors.

    Raises:
        ConfError: ``precomputed`` with neither or both. NotFoundError: that job's result has no file.
    """
    if params.descriptor != "precomputed":
        return None
    given = "descriptors" in inputs
    if given == (params.descriptors_job is not None):
        raise ConfError("htmap: descriptor 'precomputed' needs exactly one of the input 'descriptors' (a file) "
                        "and the parameter 'descriptors_job' (an embed job id)")
    if given:
        return Path(inputs["descriptors"])
    return job_result_file(state_dir, params.descriptors_job or "", DESCRIPTOR_JOBS["embed"])


def mapping_params(params: HTMapJobParams) -> Any:
    """The HTMapParams of a job: the preset with the overrides (and ``verification``) applied.
    Without verification there are no local features, so images are scored by their global
    descriptors (``image_likelihood='global'``, docs/htmap_mapper.md) unless the overrides say otherwise."""
    from odoviz_server.htmap.htmap_params import CODE_DEFAULTS, LAUNCH_DEFAULTS, HTMapParams

    base = LAUNCH_DEFAULTS if params.preset == "launch" else CODE_DEFAULTS
    implied: dict[str, Any] = {"verification": params.verification}
    if not params.verification:
        implied["image_likelihood"] = "global"
    return HTMapParams.from_dict({**implied, **params.htmap}, base)


def sampled_frames(params: HTMapJobParams, trajectory: Path, reporter: Reporter, export: Path) -> dict[str, Any]:
    """The trajectory's sampled poses and their images, as the viewer samples them; the sampled
    poses are also written to ``export`` as a sampled-poses export record.

    Returns:
        trajectory (data-root path), parser, camera, every_m, every_deg (None for ∞), images (K
        absolute paths), names (K file names), bayer (K patterns or None).
    Raises:
        ConfError: the trajectory has no images for the camera, or a sampled pose has none.
    """
    from odoviz_server.curation import pipelines as curation
    from odoviz_server.curation.exports import Traversal, write_export
    from odoviz_server.model.pose_images import pose_image_ref
    from odoviz_server.paths import relative_to_root

    env = reporter.env
    store = env.store()  # the server's settings: its parser input limits, memory bounds, cache
    loaded = store.open(trajectory, params.parser, None, lambda f, m: reporter.progress(LOADING * f, m))
    traversal = Traversal.of(loaded)
    kept = curation.sample(traversal, params.every_m, params.every_deg)
    write_export(export, curation.sampled_export(traversal, kept, env.data_root))
    refs = [pose_image_ref(loaded, int(i), params.camera, env.data_root) for i in kept.indices]
    missing = next((r for r in refs if r.path is None), None)
    if missing is not None:
        raise ConfError(f"htmap: {missing.name}; HTMap needs an image for every sampled pose")
    return {"trajectory": relative_to_root(env.data_root, trajectory), "parser": loaded.parser.name,
            "camera": refs[0].camera if refs else None, "every_m": kept.every_m,
            "every_deg": threshold_to_json(kept.every_deg),
            "images": [str(r.path) for r in refs],
            "names": [r.path.name for r in refs if r.path is not None], "bayer": [r.bayer for r in refs]}
