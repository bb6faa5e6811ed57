"""The convolutional VAE of the scene descriptor (thesis ch. 5; docs/scene_descriptors.md).

Encoder: ``blocks`` (6) strided blocks Conv2d(3×3, stride 2, padding 1) → BatchNorm → LeakyReLU with
``width·2^k`` channels (32, 64, …, 1024 by default), each halving the side, then two linear
"projection" heads to the latent mean μ and log-variance log σ² (``latent_dim``, 128). A 64×64 input
leaves 1024×1×1 before the heads, a 128×128 input 1024×2×2. Decoder: a linear layer back to that
feature map, ConvTranspose2d blocks mirroring the encoder (1024 → … → 32, each doubling the side),
one more doubling at 32 channels and a 3×3 conv to RGB with a sigmoid (images are in [0, 1]).

Images enter as float tensors (B, 3, S, S) in [0, 1]. The scene descriptor is μ (the decoder is not
needed for it). This module imports torch at import time: import it only from training code, after
:func:`odoviz_server.training.torch_support.require_torch`.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from odoviz_server.errors import ConfError, NotFoundError
from odoviz_server.io.atomic import atomic_file

#: ``format`` of a weights file written by :func:`save_vae` (what ``train_scene_classifier`` and
#: ``embed`` accept as a trained VAE).
WEIGHTS_FORMAT = "odoviz-vae-weights/1"


@dataclass(frozen=True)
class VAEConfig:
    """How to build a :class:`ConvVAE`.

    Attributes:
        image_size: side S of the square input, pixels; a multiple of ``2**blocks`` (64 or 128).
        latent_dim: size of μ, log σ² and z (the descriptor's dimension).
        width: channels of the first encoder block; block k has ``width·2**k``.
        blocks: strided encoder blocks (and mirrored decoder blocks).
        leaky_slope: negative slope of every LeakyReLU.
    """

    image_size: int = 64
    latent_dim: int = 128
    width: int = 32
    blocks: int = 6
    leaky_slope: float = 0.01

    def __post_init__(self) -> None:
        if self.blocks < 1 or self.width < 1 or self.latent_dim < 1:
            raise ConfError(f"VAE: blocks, width and latent_dim must be >= 1 (got {self.blocks}, "
                            f"{self.width}, {self.latent_dim})")
        if self.image_size < 2**self.blocks or self.image_size % 2**self.blocks:
            raise ConfError(f"VAE: image_size {self.image_size} must be a multiple of 2**blocks = {2**self.blocks}")

    @property
    def channels(self) -> tuple[int, ...]:
        """Output channels of the encoder blocks, e.g. (32, 64, 128, 256, 512, 1024)."""
        return tuple(self.width * 2**k for k in range(self.blocks))

    @property
    def bottleneck_side(self) -> int:
        """Side of the last encoder feature map: S / 2**blocks (1 for 64×64, 2 for 128×128)."""
        return self.image_size // 2**self.blocks

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, raw: dict[str, Any]) -> VAEConfig:
        """The config saved by :meth:`to_dict`; ConfError naming an unknown key."""
        unknown = sorted(set(raw) - set(cls.__dataclass_fields__))
        if unknown:
            raise ConfError(f"VAE config: unknown keys {unknown}")
        return cls(**raw)


def _down(cin: int, cout: int, slope: float) -> list[nn.Module]:
    return [nn.Conv2d(cin, cout, 3, stride=2, padding=1), nn.BatchNorm2d(cout), nn.LeakyReLU(slope)]


def _up(cin: int, cout: int, slope: float) -> list[nn.Module]:
    # output_padding=1 makes a 3×3, stride-2, padding-1 transposed conv exactly double the side.
    return [nn.ConvTranspose2d(cin, cout, 3, stride=2, padding=1, output_padding=1), nn.BatchNorm2d(cout),
            nn.LeakyReLU(slope)]


class ConvVAE(nn.Module):
    """The VAE; see the module docstring for the layers."""

    def __init__(self, config: VAEConfig | None = None) -> None:
        super().__init__()
        self.config = config = config or VAEConfig()
        chans, slope = config.channels, config.leaky_slope
        down: list[nn.Module] = []
        for cin, cout in zip((3, *chans[:-1]), chans, strict=True):
            down += _down(cin, cout, slope)
        self.encoder = nn.Sequential(*down)
        self.feature_shape = (chans[-1], config.bottleneck_side, config.bottleneck_side)
        flat = chans[-1] * config.bottleneck_side**2
        self.fc_mu = nn.Linear(flat, config.latent_dim)
        self.fc_logvar = nn.Linear(flat, config.latent_dim)
        self.decoder_input = nn.Linear(config.latent_dim, flat)
        rev = chans[::-1]
        up: list[nn.Module] = []
        for cin, cout in zip(rev[:-1], rev[1:], strict=True):
            up += _up(cin, cout, slope)
        up += [*_up(rev[-1], rev[-1], slope), nn.Conv2d(rev[-1], 3, 3, padding=1), nn.Sigmoid()]
        self.decoder = nn.Sequential(*up)

    def encode(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """(μ, log σ²), each (B, latent_dim), of images ``x`` (B, 3, S, S) in [0, 1]."""
        h = torch.flatten(self.encoder(x), 1)
        return self.fc_mu(h), self.fc_logvar(h)

    def decode(self, z: Tensor) -> Tensor:
        """Images (B, 3, S, S) in [0, 1] from latents ``z`` (B, latent_dim)."""
        return self.decoder(self.decoder_input(z).view(-1, *self.feature_shape))

    @staticmethod
    def reparameterise(mu: Tensor, logvar: Tensor) -> Tensor:
        """z = μ + σ·ε with ε ~ N(0, I): a sample of q(z|x) that gradients flow through."""
        return mu + torch.exp(0.5 * logvar) * torch.randn_like(mu)

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """(reconstruction (B, 3, S, S), μ (B, D), log σ² (B, D)) of ``x``; z is sampled in training
        mode and is μ in eval mode (deterministic reconstructions for the saved samples)."""
        mu, logvar = self.encode(x)
        z = self.reparameterise(mu, logvar) if self.training else mu
        return self.decode(z), mu, logvar


class Im2colConv(nn.Module):
    """A Conv2d computed as one matrix product over unfolded patches (im2col): the same numbers as
    the convolution it is made from. Used for the last encoder blocks (2×2 and 1×1 outputs of 512
    and 1024 channels), where direct convolution kernels, tuned for large maps, gain nothing: in A/B
    runs on a shared 2-core CPU it was on par with them or up to a third faster."""

    def __init__(self, conv: nn.Conv2d) -> None:
        super().__init__()
        if isinstance(conv.padding, str):
            raise ConfError(f"Im2colConv needs numeric padding, got {conv.padding!r}")
        self.kernel: tuple[int, int] = (int(conv.kernel_size[0]), int(conv.kernel_size[1]))
        self.stride: tuple[int, int] = (int(conv.stride[0]), int(conv.stride[1]))
        self.padding: tuple[int, int] = (int(conv.padding[0]), int(conv.padding[1]))
        # (C_in·k·k, C_out), in the order F.unfold lays out a patch.
        self.weight = nn.Parameter(conv.weight.detach().reshape(conv.out_channels, -1).t().contiguous(),
                                   requires_grad=False)
        bias = conv.bias.detach().clone() if conv.bias is not None else torch.zeros(conv.out_channels)
        self.bias = nn.Parameter(bias, requires_grad=False)

    def forward(self, x: Tensor) -> Tensor:
        """(B, C_out, H', W') (a channels-last view) of ``x`` (B, C_in, H, W)."""
        b, _, h, w = x.shape
        ho = (h + 2 * self.padding[0] - self.kernel[0]) // self.stride[0] + 1
        wo = (w + 2 * self.padding[1] - self.kernel[1]) // self.stride[1] + 1
        cols = nn.functional.unfold(x, self.kernel, padding=self.padding, stride=self.stride)  # (B, C·k·k, H'·W')
        out = torch.addmm(self.bias, cols.transpose(1, 2).reshape(b * ho * wo, -1), self.weight)
        return out.view(b, ho, wo, -1).permute(0, 3, 1, 2)


#: The deployed encoder computes blocks whose output side is at most this many pixels with :class:`Im2colConv`.
IM2COL_MAX_SIDE = 2


class VAEEncoder(nn.Module):
    """The deployed descriptor: the encoder and the μ head only, in eval mode, with each
    Conv2d + BatchNorm pair folded into one Conv2d (the thesis fuses them at deployment), the
    convolutions run channels-last, and the blocks with tiny outputs as :class:`Im2colConv`. It
    gives μ of the training network in eval mode, to float precision."""

    def __init__(self, vae: ConvVAE) -> None:
        super().__init__()
        layers = list(vae.encoder)
        fused: list[nn.Module] = []
        was_training = vae.training
        vae.eval()
        side = vae.config.image_size
        for i, layer in enumerate(layers):
            if isinstance(layer, nn.BatchNorm2d):
                continue
            if isinstance(layer, nn.Conv2d) and i + 1 < len(layers) and isinstance(layers[i + 1], nn.BatchNorm2d):
                conv = torch.nn.utils.fusion.fuse_conv_bn_eval(layer, layers[i + 1])  # type: ignore[arg-type]
                side //= 2
                fused.append(Im2colConv(conv) if side <= IM2COL_MAX_SIDE else conv)
            else:
                fused.append(layer)
        vae.train(was_training)
        # channels-last (NHWC): the layout the job's images arrive in (to_input's permuted view),
        # and the one oneDNN and cuDNN convolve the 3-channel first layer fastest in.
        self.encoder = nn.Sequential(*fused).to(memory_format=torch.channels_last)
        self.fc_mu = vae.fc_mu
        self.config = vae.config
        self.eval()

    def forward(self, x: Tensor) -> Tensor:
        """μ (B, latent_dim) of images ``x`` (B, 3, S, S) in [0, 1]."""
        h = self.encoder(x.contiguous(memory_format=torch.channels_last))
        return self.fc_mu(torch.flatten(h, 1))


def to_input(images: Any, device: Any = "cpu") -> Tensor:
    """(B, S, S, 3) RGB uint8 images (numpy or tensor) as a float (B, 3, S, S) tensor in [0, 1]."""
    t = torch.as_tensor(images).to(device)
    return t.permute(0, 3, 1, 2).float().div_(255.0)


def save_vae(path: Path, vae: ConvVAE, info: dict[str, Any] | None = None) -> None:
    """Write the VAE's weights and config to ``path`` atomically (:data:`WEIGHTS_FORMAT`).

    Args:
        info: plain values kept beside them (e.g. what it was trained on).
    """
    state = {k: v.detach().cpu() for k, v in vae.state_dict().items()}
    payload = {"format": WEIGHTS_FORMAT, "config": vae.config.to_dict(), "state_dict": state,
               "info": dict(info or {})}
    with atomic_file(Path(path)) as f:
        torch.save(payload, f)


def load_vae(path: Path, device: Any = "cpu") -> tuple[ConvVAE, dict[str, Any]]:
    """(the VAE in eval mode on ``device``, its info) from a file written by :func:`save_vae`.

    Raises:
        NotFoundError: no such file.
        ConfError: not such a weights file, or weights that do not fit the saved config.
    """
    path = Path(path)
    if not path.is_file():
        raise NotFoundError(f"VAE weights {path.name}: no such file")
    try:
        payload = torch.load(path, map_location=device, weights_only=True)
    except Exception as e:  # zip, pickle and torch errors all mean "not a usable weights file"
        raise ConfError(f"VAE weights {path.name}: cannot be read ({type(e).__name__}: {e})") from None
    if not isinstance(payload, dict) or payload.get("format") != WEIGHTS_FORMAT:
        raise ConfError(f"VAE weights {path.name}: not an odoviz VAE weights file ({WEIGHTS_FORMAT})")
    vae = ConvVAE(VAEConfig.from_dict(dict(payload["config"])))
    try:
        vae.load_state_dict(payload["state_dict"])
    except RuntimeError as e:
        raise ConfError(f"VAE weights {path.name}: do not fit the saved config ({str(e).splitlines()[0]})") from None
    return vae.to(device).eval(), dict(payload.get("info") or {})
