"""The place-descriptor network (thesis §4, docs/training.md "Model").

    image (B, 3, H, W) uint8-range floats in [0, 1]
      → ImageNet normalisation (so torchvision-format pretrained weights apply)
      → backbone: headless ResNet-50 (thesis), ResNet-18 (CPU) or a tiny 4-stage CNN (tests)
      → k appended blocks: 3×3 'same' conv → ReLU → BatchNorm → 2×2 max-pool → Dropout(0.25)
      → global average (or max) pooling → linear to D → L2 normalisation
    descriptor (B, D), unit length

Backbones start from random weights or from a local weights file (a torchvision-format state dict,
e.g. a lab's copy of the ImageNet weights); nothing is downloaded.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from odoviz_server.errors import ConfError, NotFoundError
from odoviz_server.training.params import ModelParams
from odoviz_server.training.torch_support import require_torch

#: Output channels of each backbone's last stage (the tiny one: 8 × its width).
BACKBONE_CHANNELS = {"resnet50": 2048, "resnet18": 512}
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
MODEL_FORMAT = "odoviz-descriptor-model/1"


def backbone_channels(params: ModelParams) -> int:
    return BACKBONE_CHANNELS.get(params.backbone, 8 * params.tiny_width)


def build_backbone(params: ModelParams) -> Any:
    """The headless backbone: a module mapping (B, 3, H, W) to (B, C, H/32, W/32) feature maps."""
    torch = require_torch()
    nn = torch.nn
    if params.backbone in BACKBONE_CHANNELS:
        import torchvision

        net = getattr(torchvision.models, params.backbone)(weights=None)
        net.fc = nn.Identity()  # headless: the classifier and its pooling go
        net.avgpool = nn.Identity()
        return _ResNetTrunk(net)
    w = params.tiny_width
    layers: list[Any] = []
    for cin, cout in ((3, w), (w, 2 * w), (2 * w, 4 * w), (4 * w, 8 * w)):
        layers += [nn.Conv2d(cin, cout, 3, stride=2, padding=1, bias=False), nn.BatchNorm2d(cout),
                   nn.ReLU(inplace=True)]
    return nn.Sequential(*layers)


def _module_base() -> Any:
    return require_torch().nn.Module


class _ResNetTrunk(_module_base()):  # type: ignore[misc]
    """A torchvision ResNet without its pooling and classifier; keeps the torchvision parameter
    names (``conv1.weight``, ``layer1.0.bn1.bias``, ...) so its weight files load as they are."""

    def __init__(self, net: Any) -> None:
        super().__init__()
        self.net = net

    def forward(self, x: Any) -> Any:
        n = self.net
        x = n.maxpool(n.relu(n.bn1(n.conv1(x))))
        return n.layer4(n.layer3(n.layer2(n.layer1(x))))


class DescriptorNet(_module_base()):  # type: ignore[misc]
    """Backbone + appended conv blocks + global pooling + projection + L2 norm (module docstring)."""

    def __init__(self, params: ModelParams) -> None:
        super().__init__()
        torch = require_torch()
        nn = torch.nn
        self.params = params
        self.backbone = build_backbone(params)
        blocks: list[Any] = []
        channels = backbone_channels(params)
        for _ in range(params.conv_blocks):
            blocks += [nn.Conv2d(channels, params.block_channels, 3, padding=1), nn.ReLU(inplace=True),
                       nn.BatchNorm2d(params.block_channels), nn.MaxPool2d(2, ceil_mode=True),
                       nn.Dropout(params.dropout)]
            channels = params.block_channels
        self.blocks = nn.Sequential(*blocks)
        self.project = nn.Linear(channels, params.embedding_dim)
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    def forward(self, images: Any) -> Any:
        """(B, 3, H, W) floats in [0, 1] → (B, D) unit-length descriptors."""
        torch = require_torch()
        x = self.blocks(self.backbone((images - self.mean) / self.std))
        x = x.amax(dim=(2, 3)) if self.params.pooling == "max" else x.mean(dim=(2, 3))
        return torch.nn.functional.normalize(self.project(x), dim=1)


def load_backbone_weights(model: DescriptorNet, path: Path) -> dict[str, int]:
    """Load a local backbone weights file into ``model.backbone``.

    Accepts a torchvision-format state dict (``conv1.weight``, ...; a classifier ``fc.*`` is ignored),
    optionally nested under ``state_dict`` / ``model`` or prefixed ``backbone.`` / ``module.``.

    Returns:
        ``{"loaded": n, "missing": n, "ignored": n}`` tensor counts.
    Raises:
        NotFoundError: no such file. ConfError: unreadable, or no tensor fits the backbone.
    """
    torch = require_torch()
    path = Path(path)
    if not path.is_file():
        raise NotFoundError(f"weights {path.name}: no such file")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # any unpickling or zip error: the file is not a usable state dict
        raise ConfError(f"weights {path.name}: cannot be read as a state dict ({type(e).__name__}: {e})") from None
    for key in ("state_dict", "model"):
        if isinstance(state, dict) and isinstance(state.get(key), dict):
            state = state[key]
    if not isinstance(state, dict):
        raise ConfError(f"weights {path.name}: expected a state dict, found {type(state).__name__}")
    target = model.backbone.state_dict()
    prefix = "net." if any(k.startswith("net.") for k in target) else ""
    fitting: dict[str, Any] = {}
    for key, value in state.items():
        name = str(key)
        for strip in ("module.", "backbone."):
            name = name.removeprefix(strip)
        name = prefix + name.removeprefix(prefix)
        if name in target and hasattr(value, "shape") and tuple(value.shape) == tuple(target[name].shape):
            fitting[name] = value
    if not fitting:
        raise ConfError(f"weights {path.name}: none of its {len(state)} tensors fits the {model.params.backbone} "
                        f"backbone (expected names like {next(iter(target))!r})")
    model.backbone.load_state_dict(fitting, strict=False)
    return {"loaded": len(fitting), "missing": len(target) - len(fitting), "ignored": len(state) - len(fitting)}


def save_model(path: Path, model: DescriptorNet, image_size: tuple[int, int], info: dict[str, Any]) -> None:
    """Write the trained model as ``model.pt`` (atomic): its parameters, weights, input size (W, H)."""
    from odoviz_server.io.atomic import atomic_file

    torch = require_torch()
    payload = {"format": MODEL_FORMAT, "params": model.params.model_dump(),
               "state": {k: v.detach().cpu() for k, v in model.state_dict().items()},
               "image_size": [int(image_size[0]), int(image_size[1])], "info": dict(info)}
    with atomic_file(Path(path)) as f:
        torch.save(payload, f)


def load_model(path: Path, device: Any = "cpu") -> tuple[DescriptorNet, tuple[int, int], dict[str, Any]]:
    """(model in eval mode on ``device``, input size (W, H), info) from a ``model.pt``.

    Raises:
        NotFoundError: no such file. ConfError: not a descriptor model file.
    """
    torch = require_torch()
    path = Path(path)
    if not path.is_file():
        raise NotFoundError(f"model {path.name}: no such file")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # unreadable or foreign pickle
        raise ConfError(f"model {path.name}: cannot be read ({type(e).__name__}: {e})") from None
    if not isinstance(payload, dict) or payload.get("format") != MODEL_FORMAT:
        raise ConfError(f"model {path.name}: not a descriptor model ({MODEL_FORMAT}, the model.pt of a "
                        f"train_descriptor job)")
    model = DescriptorNet(ModelParams(**payload["params"]))
    model.load_state_dict(payload["state"])
    w, h = payload["image_size"]
    return model.to(device).eval(), (int(w), int(h)), dict(payload["info"])
