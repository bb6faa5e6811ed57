"""Parameters of the descriptor training and embedding jobs (pydantic models: validation at
submission, JSON schema in ``GET /api/jobs/kinds``). Defaults and the reasons for them are in
docs/training.md; the thesis's values are marked there, our choices are in docs/decisions.md."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

Backbone = Literal["resnet50", "resnet18", "tiny"]
LossName = Literal["batch_all", "batch_hard", "custom"]
DeviceName = Literal["auto", "cpu", "cuda"]


class ModelParams(BaseModel):
    """The descriptor network (``model.py``); stored in checkpoints to rebuild the model."""

    model_config = ConfigDict(extra="forbid")

    backbone: Backbone = Field(default="resnet18", description="resnet50 (thesis), resnet18 (CPU), tiny (tests)")
    conv_blocks: int = Field(default=1, ge=0, le=4, description="appended 3x3 conv blocks")
    block_channels: int = Field(default=256, ge=1, le=4096, description="filters of each appended block")
    dropout: float = Field(default=0.25, ge=0, lt=1, description="dropout of each appended block (thesis 0.25)")
    pooling: Literal["avg", "max"] = Field(default="avg", description="global pooling before the projection")
    embedding_dim: int = Field(default=128, ge=2, le=8192, description="descriptor size D")
    tiny_width: int = Field(default=16, ge=4, le=256, description="channels of the tiny backbone's first stage")


class TrainDescriptorParams(ModelParams):
    """Parameters of a ``train_descriptor`` job."""

    # traversals and curation (docs/methods.md §4)
    parser: str | None = Field(default=None, description="parser of every traversal (default: detect)")
    conf: dict[str, Any] | None = Field(default=None, description="parser conf of every traversal")
    camera: str | None = Field(default=None, description="whose images (default: each trajectory's first)")
    matching: dict[str, Any] | None = Field(default=None, description="Eq. 3.1 matching overrides (alpha, beta, ...)")
    d_loc_m: float = Field(default=1.0, gt=0, description="location length d_acc, metres (thesis 1)")
    theta_loc_deg: float = Field(default=15.0, gt=0, description="location heading change θ_acc, degrees (thesis 15)")
    g_plus: int = Field(default=10, ge=1, description="locations per class g+ (thesis 10)")
    g_minus: int = Field(default=5, ge=0, description="classes within g- of each other are never negatives (thesis 5)")
    # batches (Eq. 4.3)
    L: int = Field(default=10, ge=2, description="classes per batch L (Eq. 4.3)")
    n_s: int = Field(default=3, ge=2, description="images per class n_s(L) (Eq. 4.3)")
    # loss (Eq. 4.7-4.9)
    loss: LossName = Field(default="custom", description="batch_all (4.7), batch_hard (4.8), custom (4.9)")
    margin: float | Literal["soft"] = Field(default="soft", description="triplet margin m, or 'soft' (softplus)")
    alpha: float = Field(default=0.75, ge=0, description="weight of the positive-distance sum (Eq. 4.9)")
    beta: float = Field(default=0.75, ge=0, description="weight of 1 / negative-distance sum (Eq. 4.9)")
    # images and augmentation (docs/training.md, "Images and augmentation")
    image_width: int = Field(default=240, ge=16, le=4096, description="network input width, pixels")
    image_height: int = Field(default=135, ge=16, le=4096, description="network input height, pixels")
    augment: bool = Field(default=True, description="random rotation / translation / zoom of training images")
    p_aug: float = Field(default=0.5, ge=0, le=1, description="probability of augmenting an image (thesis 0.5)")
    rotation_deg: float = Field(default=5.0, ge=0, le=45, description="rotation drawn in U[-r, r], degrees")
    translate: float = Field(default=0.1, ge=0, lt=0.5, description="crop window shift, fraction of the size")
    zoom: float = Field(default=0.15, ge=0, lt=0.9, description="zoom in by up to this fraction")
    # optimisation
    epochs: int = Field(default=10, ge=1, description="epochs to train (in total, counting a resumed job's)")
    batches_per_epoch: int | None = Field(default=None, ge=1, description="cap on batches per epoch")
    lr: float = Field(default=1e-4, gt=0, description="initial learning rate (Adam)")
    lr_decay: float = Field(default=0.95, gt=0, le=1, description="learning rate factor per epoch (exponential)")
    weight_decay: float = Field(default=0.0, ge=0, description="Adam weight decay")
    # splits and evaluation (docs/training.md, "Evaluations")
    test_fraction: float = Field(default=1 / 3, ge=0, lt=1, description="share of the classes held out for test")
    val_fraction: float = Field(default=0.33, ge=0, lt=1, description="share of the rest held out for validation")
    eval_classes: int = Field(default=30, ge=2, description="most classes in an evaluation set")
    eval_per_class: int = Field(default=3, ge=2, description="images per class in an evaluation set")
    eval_every: int = Field(default=1, ge=1, description="evaluate every this many epochs (and after the last)")
    # run
    seed: int = Field(default=0, description="seed of every random draw")
    device: DeviceName = Field(default="auto", description="auto: CUDA when present, else the CPU")
    workers: int = Field(default=0, ge=0, le=32, description="image decoding threads (0: in the training loop)")
    threads: int | None = Field(default=None, ge=1, le=256, description="torch CPU threads (default: half the CPUs)")
    resume_from: str | None = Field(default=None, description="id of an earlier train_descriptor job to continue")

    def model_params(self) -> ModelParams:
        """The model's own parameters (what a checkpoint stores to rebuild it)."""
        return ModelParams(**{k: getattr(self, k) for k in ModelParams.model_fields})


class EmbedParams(BaseModel):
    """Parameters of an ``embed`` job."""

    model_config = ConfigDict(extra="forbid")

    model_job: str | None = Field(default=None, description="id of a succeeded train_descriptor job (its "
                                  "model.pt) or train_vae job (its VAE's encoder, μ scaled to unit length)")
    parser: str | None = Field(default=None, description="parser name (default: detect)")
    conf: dict[str, Any] | None = Field(default=None, description="parser conf")
    camera: str | None = Field(default=None, description="whose images (default: the trajectory's first)")
    every_m: float | None = Field(default=None, gt=0, description="sampling τ_d, metres (default: the parser's)")
    every_deg: float | None = Field(default=None, gt=0, description="sampling τ_θ, degrees (default: the parser's)")
    all_poses: bool = Field(default=False, description="embed every pose's image instead of the sampled ones")
    batch_size: int = Field(default=64, ge=1, le=4096, description="images per forward pass")
    workers: int = Field(default=2, ge=0, le=32, description="image decoding threads")
    threads: int | None = Field(default=None, ge=1, le=256, description="torch CPU threads (default: half the CPUs)")
    device: DeviceName = Field(default="auto", description="auto: CUDA when present, else the CPU")
