"""Training back ends as job kinds (docs/training.md): ``train_descriptor`` (thesis ch. 4, learned
place descriptors) and ``embed`` (a trained model over a trajectory's images -> a descriptor file);
the scene-descriptor kinds (thesis ch. 5) live in ``scene_jobs``; ``training_panel`` is the viewer's
**Training** folder that submits and follows them.

Every kind here needs the optional extra ``odoviz-server[train]`` (PyTorch); without it they are
still registered and listed (``available: false``), and a submission fails with MissingExtraError.
"""

from __future__ import annotations

from typing import Any

from odoviz_server.plugins.training.descriptor_jobs import EmbedKind, TrainDescriptorKind
from odoviz_server.plugins.training.scene_jobs import register_scene_kinds
from odoviz_server.plugins.training.training_panel import TrainingPanel


def register(registry: Any) -> None:
    """Add the training job kinds and the viewer's Training folder."""
    registry.add_job_kind(TrainDescriptorKind)
    registry.add_job_kind(EmbedKind)
    register_scene_kinds(registry)
    registry.add_viewer_panel(TrainingPanel)
