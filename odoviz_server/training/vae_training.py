"""Training the scene VAE: epochs over in-memory images, validation, early stopping, a checkpoint every
epoch (and resume from one), the best model's weights and sample reconstructions as PNG images.

Files: the checkpoint folder (``checkpoints.job_checkpoint_path``) holds ``last.pt`` (the whole state
after the last finished epoch) and ``best.pt`` (the weights with the lowest validation loss so far,
:func:`vae.save_vae`); the result folder gets ``vae.pt`` (the best weights), ``curve.json`` and
``reconstructions_train.png`` / ``reconstructions_validation.png`` (top row the inputs, bottom row
the best model's reconstructions from μ).
"""

from __future__ import annotations

import hashlib
import json
import math
import shutil
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch

from odoviz_server.errors import ConfError, OdovizError
from odoviz_server.io.atomic import write_atomic
from odoviz_server.training.cancelled import TrainingCancelled
from odoviz_server.training.checkpoints import Checkpoint, resume_into, save_checkpoint
from odoviz_server.training.dip import LossConfig, vae_loss
from odoviz_server.training.torch_support import seed_everything
from odoviz_server.training.vae import ConvVAE, VAEConfig, load_vae, save_vae, to_input

BEST_FILE = "best.pt"
WEIGHTS_FILE = "vae.pt"
CURVE_FILE = "curve.json"
TERMS = ("loss", "reconstruction", "kl", "dip")


class TrainingDiverged(OdovizError):
    """The training loss became NaN or infinite (try a lower learning rate)."""

    http_status = 422


@dataclass(frozen=True)
class TrainConfig:
    """How to train.

    Attributes:
        epochs: at most this many epochs (counting those of a resumed run).
        patience: stop after this many epochs without a lower validation loss.
        batch_size: images per optimiser step.
        lr: Adam's learning rate, constant.
        seed: seeds the weights, the batch order and the sampled z.
        samples: images per reconstruction PNG (from the training and the validation set each).
    """

    epochs: int = 500
    patience: int = 100
    batch_size: int = 64
    lr: float = 0.005
    seed: int = 0
    samples: int = 8


@dataclass
class TrainHooks:
    """How the training talks back: progress (fraction, message), log lines, cancellation."""

    progress: Callable[[float, str], None] = lambda fraction, message: None
    log: Callable[[str], None] = lambda line: None
    cancelled: Callable[[], bool] = lambda: False


@dataclass
class EarlyStopping:
    """Stop after ``patience`` epochs in a row without a new lowest value (NaN never improves).

    Attributes:
        best: the lowest value so far; best_epoch: its epoch (1-based, 0 before the first);
        bad_epochs: epochs since then.
    """

    patience: int
    best: float = math.inf
    best_epoch: int = 0
    bad_epochs: int = 0

    def update(self, value: float, epoch: int) -> bool:
        """Record epoch ``epoch``'s value; True when it is a new best."""
        if value < self.best:
            self.best, self.best_epoch, self.bad_epochs = float(value), epoch, 0
            return True
        self.bad_epochs += 1
        return False

    @property
    def should_stop(self) -> bool:
        return self.bad_epochs >= self.patience

    def state(self) -> dict[str, Any]:
        return {"best": self.best, "best_epoch": self.best_epoch, "bad_epochs": self.bad_epochs}

    @classmethod
    def from_state(cls, patience: int, state: dict[str, Any]) -> EarlyStopping:
        return cls(patience, float(state["best"]), int(state["best_epoch"]), int(state["bad_epochs"]))


@dataclass
class _Run:
    """The mutable state of one training run."""

    model: ConvVAE
    optimizer: torch.optim.Optimizer
    generator: np.random.Generator
    stopper: EarlyStopping
    epoch: int = 0
    step: int = 0
    curve: list[dict[str, Any]] = field(default_factory=list)


def run_config(model: VAEConfig, loss: LossConfig, n_images: int, validation: np.ndarray,
               image_info: dict[str, Any]) -> dict[str, Any]:
    """What a checkpoint records about the run; a resume must match its ``model``, ``loss``,
    ``n_images`` and ``split`` (a digest of the validation indices: same seed and fraction)."""
    digest = hashlib.sha1(np.asarray(validation, np.int64).tobytes()).hexdigest()[:16]
    return {"model": model.to_dict(), "loss": asdict(loss), "n_images": int(n_images), "split": digest,
            "data": dict(image_info)}


#: The entries of :func:`run_config` a resumed run must share with the checkpoint's.
RESUME_KEYS = ("model", "loss", "n_images", "split")


def train_vae(images: np.ndarray, split: tuple[np.ndarray, np.ndarray], model_config: VAEConfig,
              loss_config: LossConfig, config: TrainConfig, *, device: Any, workdir: Path, checkpoint: Path,
              hooks: TrainHooks | None = None, resume: Checkpoint | None = None, resume_best: Path | None = None,
              image_info: dict[str, Any] | None = None) -> dict[str, Any]:
    """Train a :class:`ConvVAE` on ``images`` and write the result files into ``workdir``.

    Args:
        images: (N, S, S, 3) RGB uint8 with S = ``model_config.image_size``.
        split: (train indices, validation indices) into ``images``; validation must not be empty.
        checkpoint: this run's ``last.pt`` (``best.pt`` goes beside it).
        resume: a checkpoint of an earlier run on the same images to continue from;
            ``resume_best`` that run's ``best.pt``.
        image_info: plain values about the images, kept in checkpoints and the weights file.
    Returns:
        epochs, best_epoch, best_validation_loss, stopped_early, steps, last (the last curve record),
        files (weights, curve, reconstructions).
    Raises:
        ConfError: bad sizes, or a resume whose checkpoint does not match this run.
        TrainingCancelled, TrainingDiverged.
    """
    hooks = hooks or TrainHooks()
    train_idx, val_idx = (np.asarray(s, np.int64) for s in split)
    _check_inputs(images, train_idx, val_idx, model_config)
    info = run_config(model_config, loss_config, len(images), val_idx, image_info or {})
    run = _new_run(model_config, config, device)
    best_path = Path(checkpoint).parent / BEST_FILE
    if resume is not None:
        _resume(run, resume, resume_best, info, best_path, config.patience)
        hooks.log(f"resumed after epoch {run.epoch} (best validation loss {run.stopper.best:.4g} "
                  f"at epoch {run.stopper.best_epoch})")
    data = torch.from_numpy(np.ascontiguousarray(images)).to(device)
    stopped_early = run.stopper.should_stop
    while run.epoch < config.epochs and not stopped_early:
        started = time.perf_counter()
        train_terms = _train_epoch(run, data, train_idx, loss_config, config, hooks)
        val_terms = _evaluate(run.model, data, val_idx, loss_config, config.batch_size)
        run.epoch += 1
        improved = run.stopper.update(val_terms["loss"], run.epoch)
        if improved:
            save_vae(best_path, run.model, {**info["data"], "epoch": run.epoch})
        record = {"epoch": run.epoch, "step": run.step, "lr": config.lr, "seconds": time.perf_counter() - started,
                  **{f"train_{k}": v for k, v in train_terms.items()},
                  **{f"validation_{k}": v for k, v in val_terms.items()}}
        run.curve.append(record)
        save_checkpoint(checkpoint, model=run.model, epoch=run.epoch, step=run.step, curve=run.curve,
                        config=info, optimizer=run.optimizer, generator=run.generator,
                        extra={"early_stopping": run.stopper.state()})
        stopped_early = run.stopper.should_stop
        hooks.log(_epoch_line(record, config.epochs, improved))
        hooks.progress(run.epoch / config.epochs, f"epoch {run.epoch}: validation loss {val_terms['loss']:.4g}")
    return _finish(run, data, (train_idx, val_idx), config, best_path, workdir, stopped_early, device)


def _check_inputs(images: np.ndarray, train_idx: np.ndarray, val_idx: np.ndarray, model: VAEConfig) -> None:
    size = model.image_size
    if images.ndim != 4 or images.shape[1:] != (size, size, 3) or images.dtype != np.uint8:
        raise ConfError(f"images must be (N, {size}, {size}, 3) uint8, got {images.shape} {images.dtype}")
    if len(train_idx) < 2 or len(val_idx) < 1:
        raise ConfError(f"need at least 2 training and 1 validation image, got {len(train_idx)} and {len(val_idx)}")


def _new_run(model_config: VAEConfig, config: TrainConfig, device: Any) -> _Run:
    generator = seed_everything(config.seed)  # before the model: the seed decides its initial weights
    # channels-last weights: the input batches are NHWC already (to_input's permuted view), and
    # oneDNN / cuDNN convolve faster that way.
    model = ConvVAE(model_config).to(device).to(memory_format=torch.channels_last)
    optimizer = torch.optim.Adam(model.parameters(), lr=config.lr)
    return _Run(model, optimizer, generator, EarlyStopping(config.patience))


def _resume(run: _Run, checkpoint: Checkpoint, best: Path | None, info: dict[str, Any], best_path: Path,
            patience: int) -> None:
    """Load ``checkpoint`` into ``run`` after checking it was made on the same model, loss and images."""
    for key in RESUME_KEYS:
        if checkpoint.config.get(key) != info[key]:
            raise ConfError(f"resume_from: the earlier job's {key} was {checkpoint.config.get(key)!r}, this job's is "
                            f"{info[key]!r}; resume with the same parameters (seed and validation_fraction too) "
                            f"and traversals")
    resume_into(checkpoint, model=run.model, optimizer=run.optimizer, generator=run.generator)
    run.epoch, run.step, run.curve = checkpoint.epoch, checkpoint.step, list(checkpoint.curve)
    run.stopper = EarlyStopping.from_state(patience, checkpoint.extra["early_stopping"])
    if best is not None and Path(best).is_file():
        best_path.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(best, best_path)


def _train_epoch(run: _Run, data: torch.Tensor, train_idx: np.ndarray, loss_config: LossConfig,
                 config: TrainConfig, hooks: TrainHooks) -> dict[str, float]:
    """One pass over the training images in a fresh random order; the batch means of the terms."""
    run.model.train()
    order = run.generator.permutation(train_idx)
    batches = [order[i:i + config.batch_size] for i in range(0, len(order), config.batch_size)]
    if len(batches) > 1 and len(batches[-1]) < 2:  # BatchNorm cannot train on a batch of one
        batches.pop()
    sums = dict.fromkeys(TERMS, 0.0)
    for b, batch in enumerate(batches):
        if hooks.cancelled():
            raise TrainingCancelled(f"cancelled during epoch {run.epoch + 1}")
        x = to_input(data[torch.from_numpy(batch).to(data.device)])
        recon, mu, logvar = run.model(x)
        terms = vae_loss(recon, x, mu, logvar, loss_config)
        if not torch.isfinite(terms["loss"]):
            raise TrainingDiverged(f"the training loss became {terms['loss'].item()} in epoch {run.epoch + 1}, "
                                   f"batch {b + 1}; try a lower lr")
        run.optimizer.zero_grad(set_to_none=True)
        terms["loss"].backward()
        run.optimizer.step()
        run.step += 1
        for k in TERMS:
            sums[k] += float(terms[k].detach()) * len(batch)
        hooks.progress((run.epoch + (b + 1) / len(batches)) / config.epochs,
                       f"epoch {run.epoch + 1}, batch {b + 1}/{len(batches)}: loss {float(terms['loss'].detach()):.4g}")
    count = sum(len(b) for b in batches)
    return {k: v / count for k, v in sums.items()}


@torch.no_grad()
def _evaluate(model: ConvVAE, data: torch.Tensor, indices: np.ndarray, loss_config: LossConfig,
              batch_size: int) -> dict[str, float]:
    """The objective on ``indices`` in eval mode (BatchNorm's running statistics, z sampled as in
    training), in batches of ``batch_size``; the image-weighted means of the terms."""
    model.eval()
    sums = dict.fromkeys(TERMS, 0.0)
    for i in range(0, len(indices), batch_size):
        batch = indices[i:i + batch_size]
        x = to_input(data[torch.from_numpy(batch).to(data.device)])
        mu, logvar = model.encode(x)
        recon = model.decode(model.reparameterise(mu, logvar))
        terms = vae_loss(recon, x, mu, logvar, loss_config)
        for k in TERMS:
            sums[k] += float(terms[k]) * len(batch)
    return {k: v / len(indices) for k, v in sums.items()}


def _epoch_line(record: dict[str, Any], epochs: int, improved: bool) -> str:
    return (f"epoch {record['epoch']}/{epochs}: train {record['train_loss']:.4g} "
            f"(reconstruction {record['train_reconstruction']:.4g}, KL {record['train_kl']:.4g}, "
            f"DIP {record['train_dip']:.4g}), validation {record['validation_loss']:.4g}"
            f"{' (best)' if improved else ''}, {record['seconds']:.1f} s")


def _finish(run: _Run, data: torch.Tensor, split: tuple[np.ndarray, np.ndarray], config: TrainConfig,
            best_path: Path, workdir: Path, stopped_early: bool, device: Any) -> dict[str, Any]:
    """Write the result files from the best weights (the last ones if no epoch ran) and summarise."""
    workdir = Path(workdir)
    if best_path.is_file():
        model, _ = load_vae(best_path, device)
        shutil.copyfile(best_path, workdir / WEIGHTS_FILE)
    else:
        model = run.model
        save_vae(workdir / WEIGHTS_FILE, model)
    write_atomic(workdir / CURVE_FILE, json.dumps(run.curve, indent=1).encode())
    pictures = {}
    for name, indices in (("train", split[0]), ("validation", split[1])):
        file = f"reconstructions_{name}.png"
        write_atomic(workdir / file, reconstruction_png(model, data, indices[:config.samples]))
        pictures[name] = file
    last = run.curve[-1] if run.curve else {}
    return {"epochs": run.epoch, "steps": run.step, "best_epoch": run.stopper.best_epoch,
            "best_validation_loss": None if math.isinf(run.stopper.best) else run.stopper.best,
            "stopped_early": stopped_early, "last": last,
            "files": {"weights": WEIGHTS_FILE, "curve": CURVE_FILE, "reconstructions": pictures}}


@torch.no_grad()
def reconstruction_png(model: ConvVAE, data: torch.Tensor, indices: np.ndarray, min_tile: int = 128) -> bytes:
    """PNG bytes of a 2-row grid: the images ``indices`` of ``data`` (N, S, S, 3) uint8 on top, their
    reconstructions from μ (eval mode) below, tiles enlarged (nearest) to at least ``min_tile`` pixels."""
    model.eval()
    x = to_input(data[torch.from_numpy(np.asarray(indices, np.int64)).to(data.device)])
    recon = model.decode(model.encode(x)[0])
    top = data[torch.from_numpy(np.asarray(indices, np.int64)).to(data.device)].cpu().numpy()
    bottom = (recon.clamp(0, 1) * 255).round().byte().permute(0, 2, 3, 1).cpu().numpy()
    grid = np.concatenate([np.concatenate(list(top), 1), np.concatenate(list(bottom), 1)], 0)
    scale = max(1, math.ceil(min_tile / data.shape[1]))
    if scale > 1:
        grid = cv2.resize(grid, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)
    ok, buf = cv2.imencode(".png", cv2.cvtColor(grid, cv2.COLOR_RGB2BGR))
    if not ok:  # pragma: no cover - OpenCV encodes any uint8 3-channel image
        raise ConfError("PNG encoding of the reconstructions failed")
    return bytes(buf)
