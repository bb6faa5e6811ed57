"""The ``train_descriptor`` and ``embed`` job kinds: thin shells over ``odoviz_server.training``."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from odoviz_server.jobs.job_refs import JobRef, first_result_file
from odoviz_server.jobs.kinds import InputSpec, JobCancelled, JobKind, Reporter, numbered_file_inputs
from odoviz_server.training import TRAIN_EXTRA
from odoviz_server.training.embedders import MODEL_FILES
from odoviz_server.training.params import EmbedParams, TrainDescriptorParams

#: Most traversals besides the reference a train_descriptor job takes (inputs other, other_2, ...).
MAX_OTHERS = 5


class TrainDescriptorKind(JobKind):
    """Triplet training of a place descriptor on location classes of a reference and other traversals."""

    name = "train_descriptor"
    description = ("train a place descriptor (thesis ch. 4: ResNet + conv blocks, online triplet batches) "
                   "on location classes; writes the review's distances_<step>.npz + data.json")
    params_model = TrainDescriptorParams
    requires_extra = TRAIN_EXTRA
    inputs = (
        InputSpec("reference", "the reference traversal (trajectory file)", type="file"),
        *numbered_file_inputs("other", "another traversal of the same route (trajectory file)",
                              "one more traversal (trajectory file)", MAX_OTHERS),
        InputSpec("weights", "backbone weights (.pt/.pth state dict) to start from", required=False, type="file"),
    )

    def run(self, params: TrainDescriptorParams, inputs: dict[str, Path], workdir: Path,
            reporter: Reporter) -> dict[str, Any]:
        from odoviz_server.training.cancelled import TrainingCancelled
        from odoviz_server.training.descriptor_job import run_training

        others = [inputs[s.name] for s in self.inputs if s.name.startswith("other") and s.name in inputs]
        try:
            return run_training(params, inputs["reference"], others, inputs.get("weights"), workdir,
                                reporter.env.data_root, reporter.env.state_dir, reporter.env.registry(),
                                progress=reporter.progress, log=reporter.log, cancelled=reporter.cancelled,
                                store=reporter.env.store(), max_pixels=reporter.env.settings.max_image_pixels)
        except TrainingCancelled as e:
            raise JobCancelled(e.message) from None


class EmbedKind(JobKind):
    """A trained descriptor model (or a trained VAE's encoder) over a trajectory's (sampled) images ->
    a descriptor file."""

    name = "embed"
    description = ("descriptors of a trajectory's sampled images with a trained model (train_descriptor, or "
                   "train_vae's encoder); writes descriptors.npz (descriptors, paths, positions) for htmap "
                   "'precomputed' and the descriptor review")
    params_model = EmbedParams
    requires_extra = TRAIN_EXTRA
    inputs = (
        InputSpec("trajectory", "the trajectory file, relative to the data root", type="file"),
        InputSpec("model", "a model file (model.pt of a train_descriptor result, or vae.pt of a train_vae "
                  "result), instead of model_job", required=False, type="file"),
    )
    job_refs = (JobRef("model_job", MODEL_FILES),)
    idempotent = True  # a rerun from an empty work folder writes the same descriptors.npz (docs/cluster.md)

    def run(self, params: EmbedParams, inputs: dict[str, Path], workdir: Path,
            reporter: Reporter) -> dict[str, Any]:
        from odoviz_server.training.cancelled import TrainingCancelled
        from odoviz_server.training.embed_job import check_model_source, run_embed

        check_model_source(params, "model" in inputs)
        # model_job was checked at submission; the file is looked up again (the job may be gone since).
        model = inputs["model"] if "model" in inputs else \
            first_result_file(reporter.env.state_dir, params.model_job or "", tuple(MODEL_FILES.values()))
        try:
            return run_embed(params, inputs["trajectory"], model, workdir, reporter.env.data_root,
                             reporter.env.state_dir, reporter.env.registry(), progress=reporter.progress,
                             log=reporter.log, cancelled=reporter.cancelled,
                             map_chunks=reporter.env.map_chunks if reporter.env.distributed else None,
                             store=reporter.env.store(), max_pixels=reporter.env.settings.max_image_pixels)
        except TrainingCancelled as e:
            raise JobCancelled(e.message) from None
