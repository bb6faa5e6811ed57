"""Parameters of the scene-descriptor jobs ``train_vae`` and ``train_scene_classifier`` (pydantic
models: validated at submission, their JSON schema listed by ``GET /api/jobs/kinds``). Defaults and
their reasons: docs/scene_descriptors.md (the thesis's values are marked there, our choices are in
docs/decisions.md). No torch here, so the kinds list without the ``train`` extra."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator

DeviceName = Literal["auto", "cpu", "cuda"]
#: Largest ``width`` (channels of the first encoder block): 64 makes a 2048-channel last block.
MAX_WIDTH = 64


class TrainVAEParams(BaseModel):
    """Parameters of a ``train_vae`` job."""

    model_config = ConfigDict(extra="forbid")

    # images
    parser: str | None = Field(default=None, description="parser of every traversal (default: detect)")
    conf: dict[str, Any] | None = Field(default=None, description="parser conf of every traversal")
    camera: str | None = Field(default=None, description="whose images (default: each trajectory's own)")
    sample: bool = Field(default=True, description="adaptive sampling first (false: every pose's image)")
    every_m: float | None = Field(default=None, gt=0, description="sampling τ_d, metres (default: the parser's)")
    every_deg: float | None = Field(default=None, gt=0, description="sampling τ_θ, degrees (default: the parser's)")
    workers: int = Field(default=4, ge=1, le=32, description="image decoding threads")
    # model
    image_size: Literal[64, 128] = Field(default=64, description="input side S, pixels (thesis: 64, later 128)")
    latent_dim: int = Field(default=128, ge=2, le=4096, description="latent size = descriptor size (thesis 128)")
    width: int = Field(default=32, ge=1, le=MAX_WIDTH,
                       description="channels of the first of the six encoder blocks (thesis 32: 32 → 1024)")
    # objective
    variant: Literal["dip_i", "dip_ii", "vae"] = Field(
        default="dip_i", description="dip_i / dip_ii (DIP-VAE regulariser) or vae (plain ELBO, the baseline)")
    lambda_od: float = Field(default=10.0, ge=0, description="weight λ_od of the off-diagonal penalty")
    lambda_d: float | None = Field(default=None, ge=0,
                                   description="weight λ_d of the diagonal penalty (default: 10·λ_od for "
                                               "dip_i, λ_od for dip_ii)")
    beta: float = Field(default=1.0, ge=0, description="weight of the KL term (1: the ELBO)")
    # optimisation
    epochs: int = Field(default=500, ge=1, description="at most this many epochs, counting a resumed job's (thesis 500)")
    patience: int = Field(default=100, ge=1, description="stop after this many epochs without a lower "
                                                        "validation loss (thesis 100)")
    batch_size: int = Field(default=64, ge=2, le=4096, description="images per step")
    lr: float = Field(default=0.005, gt=0, description="Adam learning rate, constant (thesis 0.005)")
    validation_fraction: float = Field(default=0.1, gt=0, lt=1, description="share of the images held out")
    seed: int = Field(default=0, description="seed of the weights, the split, the batch order and z")
    samples: int = Field(default=8, ge=1, le=64, description="images in each reconstruction PNG")
    device: DeviceName = Field(default="auto", description="auto: CUDA when present, else the CPU")
    threads: int | None = Field(default=None, ge=1, le=256, description="CPU threads torch may use "
                                                                       "(default: torch's, one per core)")
    resume_from: str | None = Field(default=None, description="id of an earlier train_vae job to continue")

    def effective_lambda_d(self) -> float:
        """λ_d as given, else the rule of Kumar et al. 2018 (10·λ_od for DIP-I, λ_od for DIP-II)."""
        if self.lambda_d is not None:
            return self.lambda_d
        return 10.0 * self.lambda_od if self.variant == "dip_i" else self.lambda_od


class TrainSceneClassifierParams(BaseModel):
    """Parameters of a ``train_scene_classifier`` job."""

    model_config = ConfigDict(extra="forbid")

    vae_job: str | None = Field(default=None, description="id of a train_vae job whose VAE to use "
                                                         "(or give the input vae_weights)")
    classes: list[str] = Field(default=["rural", "suburban", "urban"],  # pydantic copies it per instance
                               description="the class names the labels CSV may use, in output order")
    validation_fraction: float = Field(default=1 / 3, ge=0, lt=1,
                                       description="share of each class held out (thesis: 1/3)")
    epochs: int = Field(default=1000, ge=1, description="at most this many epochs")
    patience: int = Field(default=10, ge=1, description="stop after this many epochs without a lower "
                                                       "validation loss (thesis 10)")
    batch_size: int = Field(default=32, ge=1, le=4096, description="latents per step")
    lr: float = Field(default=0.01, gt=0, description="Adam learning rate")
    seed: int = Field(default=0, description="seed of the split, the head's weights and the batch order")
    device: DeviceName = Field(default="auto", description="where the VAE encodes the images")
    threads: int | None = Field(default=None, ge=1, le=256, description="CPU threads torch may use "
                                                                       "(default: torch's, one per core)")
    workers: int = Field(default=4, ge=1, le=32, description="image decoding threads")

    @field_validator("classes")
    @classmethod
    def _distinct(cls, value: list[str]) -> list[str]:
        names = [v.strip() for v in value]
        if len(names) < 2 or len(set(names)) != len(names) or not all(names):
            raise ValueError("give at least two distinct, non-empty class names")
        return names
