"""What the ``embed`` job runs over images (docs/training.md "Embedding"): a trained place-descriptor
model (``model.pt`` of a ``train_descriptor`` job) or the encoder of a trained VAE (``vae.pt`` of a
``train_vae`` job: its μ is the scene descriptor of thesis ch. 5, used here as a place descriptor).

Both map (B, 3, H, W) float images in [0, 1] to (B, D) descriptors; each decodes an image the way
its training decoded them (the descriptor model: resized to its (W, H); the VAE: squashed to S×S),
so embedding sees what training saw. The VAE's μ is scaled to unit length, as the descriptor model's
output already is, so both suit the L2 distances of the review and of HTMap's ``t_nn``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from odoviz_server.errors import ConfError, NotFoundError
from odoviz_server.model.pose_images import PoseImageRef, load_image
from odoviz_server.settings import DEFAULT_MAX_IMAGE_PIXELS
from odoviz_server.training.augment import resize
from odoviz_server.training.torch_support import require_torch

#: Result files of the kinds an ``embed`` job's ``model_job`` may name, in the order they are looked for.
MODEL_FILES = {"train_descriptor": "model.pt", "train_vae": "vae.pt"}


@dataclass(frozen=True)
class Embedder:
    """A model ready to embed images.

    Attributes:
        net: (B, 3, H, W) float tensor in [0, 1] -> (B, D) unit-length descriptors, in eval mode.
        decode: (an image reference, the most pixels it may have) -> (H, W, 3) RGB uint8 at the model's
            input size; LimitError over the limit (read from the header, nothing decoded).
        source: ``"descriptor_model"`` or ``"vae_encoder"``.
        info: what the model file records (its training's summary).
    """

    net: Any
    decode: Callable[[PoseImageRef, int], np.ndarray]
    source: str
    info: dict[str, Any]


def file_format(path: Path) -> str | None:
    """The ``format`` a model or VAE weights file declares (None: none).

    Raises:
        NotFoundError: no such file. ConfError: not a torch file.
    """
    torch = require_torch()
    if not Path(path).is_file():
        raise NotFoundError(f"model {Path(path).name}: no such file")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True, mmap=True)
    except Exception as e:  # zip, pickle and torch errors all mean "not a model file"
        raise ConfError(f"model {Path(path).name}: cannot be read ({type(e).__name__}: {e})") from None
    return payload.get("format") if isinstance(payload, dict) else None


def load_embedder(path: Path, device: Any) -> Embedder:
    """The embedder of a ``model.pt`` or a ``vae.pt``, on ``device``.

    Raises:
        NotFoundError: no such file. ConfError: neither kind of file, or weights that do not fit.
    """
    from odoviz_server.training.model import MODEL_FORMAT, load_model

    found = file_format(path)
    if found == MODEL_FORMAT:
        net, size, info = load_model(path, device)

        def decode_resized(ref: PoseImageRef, max_pixels: int = DEFAULT_MAX_IMAGE_PIXELS) -> np.ndarray:
            return resize(load_image(ref.path, ref.bayer, max_pixels), size)  # type: ignore[arg-type]

        return Embedder(net, decode_resized, "descriptor_model", info)
    from odoviz_server.training.vae import WEIGHTS_FORMAT, VAEEncoder, load_vae

    if found != WEIGHTS_FORMAT:
        raise ConfError(f"model {Path(path).name}: neither a descriptor model ({MODEL_FORMAT}) nor VAE weights "
                        f"({WEIGHTS_FORMAT}), found format {found!r}")
    from odoviz_server.training.scene_data import load_square

    vae, info = load_vae(path, device)
    side = vae.config.image_size
    encoder = VAEEncoder(vae).to(device)
    torch = require_torch()

    def unit_mu(x: Any) -> Any:
        return torch.nn.functional.normalize(encoder(x), dim=1)

    def decode_square(ref: PoseImageRef, max_pixels: int = DEFAULT_MAX_IMAGE_PIXELS) -> np.ndarray:
        return load_square(ref.path, side, ref.bayer, max_pixels)  # type: ignore[arg-type]

    return Embedder(unit_mu, decode_square, "vae_encoder", {**info, "image_size": side,
                                                            "latent_dim": vae.config.latent_dim})
