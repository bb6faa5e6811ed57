"""The ``train_vae`` and ``train_scene_classifier`` job kinds (scene descriptors, thesis ch. 5;
docs/scene_descriptors.md): thin shells over ``odoviz_server.training.scene_job``."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from odoviz_server.jobs.kinds import InputSpec, JobCancelled, JobKind, Reporter, numbered_file_inputs
from odoviz_server.training import TRAIN_EXTRA
from odoviz_server.training.scene_params import TrainSceneClassifierParams, TrainVAEParams

#: Most traversals a train_vae job takes (inputs trajectory, trajectory_2, ...).
MAX_TRAVERSALS = 6


class TrainVAEKind(JobKind):
    """A convolutional (DIP-)VAE on the images of one or more traversals."""

    name = "train_vae"
    description = ("train a DIP-VAE scene descriptor (thesis ch. 5: six strided conv blocks, 128-d latent) on "
                   "traversals' images; writes vae.pt, curve.json and reconstruction PNGs")
    params_model = TrainVAEParams
    requires_extra = TRAIN_EXTRA
    inputs = numbered_file_inputs("trajectory", "a traversal whose images to train on (trajectory file)",
                                  "one more traversal (trajectory file)", MAX_TRAVERSALS)

    def run(self, params: TrainVAEParams, inputs: dict[str, Path], workdir: Path,
            reporter: Reporter) -> dict[str, Any]:
        from odoviz_server.training.cancelled import TrainingCancelled
        from odoviz_server.training.scene_job import run_train_vae

        trajectories = [inputs[s.name] for s in self.inputs if s.name in inputs]
        env = reporter.env
        try:
            return run_train_vae(params, trajectories, workdir, env.data_root, env.state_dir, env.registry(),
                                 progress=reporter.progress, log=reporter.log, cancelled=reporter.cancelled,
                                 store=env.store(), max_pixels=env.settings.max_image_pixels)
        except TrainingCancelled as e:
            raise JobCancelled(e.message) from None


class TrainSceneClassifierKind(JobKind):
    """A linear scene classifier on the frozen latents of a trained VAE."""

    name = "train_scene_classifier"
    description = ("train a linear scene classifier (rural/suburban/urban by default) on the frozen latents of "
                   "a train_vae result; accuracy and confusion matrix in classifier.json")
    params_model = TrainSceneClassifierParams
    requires_extra = TRAIN_EXTRA
    inputs = (
        InputSpec("labels", "CSV of image,class rows (image paths relative to the CSV's folder)", type="file"),
        InputSpec("vae_weights", "a VAE weights file (vae.pt of a train_vae result), instead of vae_job",
                  required=False, type="file"),
    )

    def run(self, params: TrainSceneClassifierParams, inputs: dict[str, Path], workdir: Path,
            reporter: Reporter) -> dict[str, Any]:
        from odoviz_server.training.cancelled import TrainingCancelled
        from odoviz_server.training.scene_job import run_train_scene_classifier

        env = reporter.env
        try:
            return run_train_scene_classifier(params, inputs["labels"], inputs.get("vae_weights"), workdir,
                                              env.data_root, env.state_dir, progress=reporter.progress,
                                              log=reporter.log, cancelled=reporter.cancelled)
        except TrainingCancelled as e:
            raise JobCancelled(e.message) from None


def register_scene_kinds(registry: Any) -> None:
    """Add ``train_vae`` and ``train_scene_classifier`` (called by the package's ``register``)."""
    registry.add_job_kind(TrainVAEKind)
    registry.add_job_kind(TrainSceneClassifierKind)
