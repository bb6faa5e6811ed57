"""What the ``train_vae`` and ``train_scene_classifier`` jobs do (the plugin ``plugins/training/
scene_jobs.py`` is a thin shell over :func:`run_train_vae` and :func:`run_train_scene_classifier`).

Torch is imported inside the functions (through ``require_torch``), so this module imports without it.
"""

from __future__ import annotations

import csv
import io
import json
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any

from odoviz_server.errors import ConfError
from odoviz_server.io.atomic import write_atomic
from odoviz_server.paths import relative_to_root
from odoviz_server.settings import DEFAULT_MAX_IMAGE_PIXELS
from odoviz_server.training.cancelled import TrainingCancelled
from odoviz_server.training.scene_params import TrainSceneClassifierParams, TrainVAEParams

if TYPE_CHECKING:
    from odoviz_server.model.trajectory_store import TrajectoryStore

Progress = Callable[[float, str], None]
#: Shares of the progress bar: loading trajectories, decoding images; training has the rest.
LOADING, DECODING = 0.02, 0.10
IMAGES_FILE = "images.csv"
CLASSIFIER_FILE = "classifier.json"
PREDICTIONS_FILE = "predictions.csv"


def run_train_vae(params: TrainVAEParams, trajectories: Sequence[Path], workdir: Path, data_root: Path,
                  state_dir: Path, registry: Any, *, progress: Progress, log: Callable[[str], None],
                  cancelled: Callable[[], bool], store: TrajectoryStore | None = None,
                  max_pixels: int = DEFAULT_MAX_IMAGE_PIXELS) -> dict[str, Any]:
    """Train a (DIP-)VAE on the images of ``trajectories`` (absolute paths inside ``data_root``), loaded
    through ``store`` (a job passes its env's, with the server's limits; None: default limits); an image
    over ``max_pixels`` (``Settings.max_image_pixels``) is a LimitError, never decoded.

    Returns:
        The job summary (docs/scene_descriptors.md, "train_vae").
    Raises:
        MissingExtraError (no torch), ConfError (bad device, resume mismatch, no images),
        NotFoundError (resume_from without a checkpoint), TrainingCancelled, TrainingDiverged.
    """
    from odoviz_server.training.torch_support import require_torch

    require_torch("job kind 'train_vae'")
    with torch_threads(params.threads):
        return _train_vae(params, trajectories, workdir, data_root, state_dir, registry, progress, log, cancelled,
                          store, max_pixels)


@contextmanager
def torch_threads(threads: int | None) -> Iterator[None]:
    """Let torch use ``threads`` CPU threads inside the block (None: leave it), then put back the old
    count: a worker process runs many jobs, and one job's choice must not stay for the next."""
    import torch

    before = torch.get_num_threads()
    if threads is not None:
        torch.set_num_threads(threads)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def _train_vae(params: TrainVAEParams, trajectories: Sequence[Path], workdir: Path, data_root: Path,
               state_dir: Path, registry: Any, progress: Progress, log: Callable[[str], None],
               cancelled: Callable[[], bool], store: TrajectoryStore | None = None,
               max_pixels: int = DEFAULT_MAX_IMAGE_PIXELS) -> dict[str, Any]:
    from odoviz_server.training import checkpoints
    from odoviz_server.training.dip import LossConfig
    from odoviz_server.training.scene_data import split_indices
    from odoviz_server.training.torch_support import describe_device, pick_device
    from odoviz_server.training.vae import VAEConfig
    from odoviz_server.training.vae_training import (
        BEST_FILE,
        TrainConfig,
        TrainHooks,
        train_vae,
    )

    device = pick_device(params.device)
    resume = best = None
    if params.resume_from is not None:
        path = checkpoints.find_job_checkpoint(state_dir, params.resume_from)
        resume, best = checkpoints.load_checkpoint(path), path.parent / BEST_FILE
    sources, paths, bayers = _traversal_images(params, trajectories, data_root, state_dir, registry, progress, log,
                                               store=store)
    images = _decode(paths, params.image_size, bayers, params.workers, progress, cancelled, max_pixels)
    split = split_indices(len(images), params.validation_fraction, params.seed)
    _write_image_list(workdir / IMAGES_FILE, paths, split, data_root)
    model = VAEConfig(image_size=params.image_size, latent_dim=params.latent_dim, width=params.width)
    loss = LossConfig(params.variant, params.lambda_od, params.effective_lambda_d(), params.beta)
    config = TrainConfig(epochs=params.epochs, patience=params.patience, batch_size=params.batch_size, lr=params.lr,
                         seed=params.seed, samples=params.samples)
    hooks = TrainHooks(progress=lambda f, m: progress(DECODING + (1 - DECODING) * f, m), log=log, cancelled=cancelled)
    log(f"training a {params.variant} VAE ({params.image_size}x{params.image_size}, latent {params.latent_dim}) on "
        f"{len(split[0])} images, validating on {len(split[1])}, on {describe_device(device)['device']}")
    result = train_vae(images, split, model, loss, config, device=device, workdir=workdir,
                       checkpoint=checkpoints.job_checkpoint_path(workdir), hooks=hooks, resume=resume,
                       resume_best=best, image_info={"traversals": sources, "image_size": params.image_size})
    progress(1.0, "done")
    return {**result, "device": describe_device(device), "variant": params.variant, "lambda_od": params.lambda_od,
            "lambda_d": params.effective_lambda_d(), "beta": params.beta, "image_size": params.image_size,
            "latent_dim": params.latent_dim, "width": params.width, "images": len(images),
            "train_images": len(split[0]), "validation_images": len(split[1]), "traversals": sources,
            "resumed_from": params.resume_from, "image_list": IMAGES_FILE}


def _traversal_images(params: TrainVAEParams, trajectories: Sequence[Path], data_root: Path, state_dir: Path,
                      registry: Any, progress: Progress,
                      log: Callable[[str], None], *,
                      store: TrajectoryStore | None = None) -> tuple[list[dict[str, Any]], list[Path], list[str | None]]:
    """(per-traversal summaries, image paths, their Bayer patterns) of every trajectory, in order, loaded
    through ``store`` (None: one with default limits on ``state_dir/cache``)."""
    from odoviz_server.model.trajectory_store import TrajectoryStore
    from odoviz_server.training.scene_data import bayer_of, traversal_images

    if store is None:
        store = TrajectoryStore(registry, Path(state_dir) / "cache", data_root=data_root)
    sources, paths, bayers = [], [], []
    share = LOADING / len(trajectories)
    for k, trajectory in enumerate(trajectories):
        loaded = store.open(trajectory, params.parser, params.conf, _scaled(progress, share * k, share))
        found = traversal_images(loaded, data_root, camera=params.camera, sample=params.sample,
                                 every_m=params.every_m, every_deg=params.every_deg)
        log(f"{found.trajectory}: {len(found.paths)} images of {found.poses}{' sampled' if params.sample else ''} "
            f"poses ({found.camera}); {found.missing} missing")
        sources.append(found.to_dict())
        paths += found.paths
        bayers += [bayer_of(loaded, found.camera)] * len(found.paths)
    if not paths:
        raise ConfError("train_vae: the traversals have no images (check the camera and that the image files exist)")
    return sources, paths, bayers


def _scaled(progress: Progress, start: float, share: float) -> Progress:
    """``progress`` mapping [0, 1] onto [start, start + share]."""
    return lambda fraction, message: progress(start + share * fraction, message)


def _decode(paths: Sequence[Path], size: int, bayers: Sequence[str | None] | None, workers: int,
            progress: Progress, cancelled: Callable[[], bool], max_pixels: int = DEFAULT_MAX_IMAGE_PIXELS) -> Any:
    from odoviz_server.training.scene_data import load_images

    try:
        return load_images(paths, size, bayers, workers=workers, cancelled=cancelled, max_pixels=max_pixels,
                           progress=lambda f, m: progress(LOADING + (DECODING - LOADING) * f, m))
    except InterruptedError as e:
        raise TrainingCancelled(str(e)) from None


def _write_image_list(path: Path, paths: Sequence[Path], split: tuple[Any, Any], data_root: Path) -> None:
    """``image,split`` rows (data-root paths; split train or validation), in the order of the images."""
    role = {int(i): "validation" for i in split[1]}
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow(["image", "split"])
    for i, p in enumerate(paths):
        writer.writerow([relative_to_root(data_root, p), role.get(i, "train")])
    write_atomic(path, out.getvalue().encode())


def run_train_scene_classifier(params: TrainSceneClassifierParams, labels_csv: Path, weights: Path | None,
                               workdir: Path, data_root: Path, state_dir: Path, *, progress: Progress,
                               log: Callable[[str], None], cancelled: Callable[[], bool]) -> dict[str, Any]:
    """Train the linear scene classifier on the frozen μ of a trained VAE (``weights`` or ``vae_job``).

    Returns:
        The job summary (docs/scene_descriptors.md, "train_scene_classifier").
    Raises:
        MissingExtraError, ConfError (neither or both VAE sources), NotFoundError, ParseError (labels),
        TrainingCancelled.
    """
    from odoviz_server.training.torch_support import require_torch

    require_torch("job kind 'train_scene_classifier'")
    with torch_threads(params.threads):
        return _train_classifier(params, labels_csv, weights, workdir, data_root, state_dir, progress, log,
                                 cancelled)


def _train_classifier(params: TrainSceneClassifierParams, labels_csv: Path, weights: Path | None, workdir: Path,
                      data_root: Path, state_dir: Path, progress: Progress, log: Callable[[str], None],
                      cancelled: Callable[[], bool]) -> dict[str, Any]:
    from odoviz_server.training import scene_classifier as sc
    from odoviz_server.training.torch_support import describe_device, pick_device
    from odoviz_server.training.vae import load_vae

    if (weights is None) == (params.vae_job is None):
        raise ConfError("train_scene_classifier: give either the parameter vae_job or the input vae_weights")
    device = pick_device(params.device)
    source = weights if weights is not None else sc.vae_weights_of_job(state_dir, str(params.vae_job))
    vae, info = load_vae(source, device)
    labelled = sc.read_labels(labels_csv, data_root, params.classes)
    log(f"{len(labelled.paths)} labelled images; VAE {source.name} ({vae.config.image_size}x{vae.config.image_size}, "
        f"latent {vae.config.latent_dim})")
    images = _decode(labelled.paths, vae.config.image_size, None, params.workers, progress, cancelled)
    progress(0.5, "encoding")
    features = sc.embed(vae, images, device)
    split = sc.stratified_split(labelled.labels, params.validation_fraction, params.seed)
    head_config = sc.HeadConfig(epochs=params.epochs, patience=params.patience, batch_size=params.batch_size,
                                lr=params.lr, seed=params.seed)
    progress(0.6, "training the linear head")
    try:
        head = sc.train_linear_head(features, labelled.labels, len(labelled.classes), split, head_config, cancelled)
    except InterruptedError as e:
        raise TrainingCancelled(str(e)) from None
    train = sc.evaluate_head(head, features, labelled.labels, split[0], labelled.classes)
    validation = sc.evaluate_head(head, features, labelled.labels, split[1], labelled.classes)
    vae_ref = {"job": params.vae_job} if params.vae_job else {"file": relative_to_root(data_root, source)}
    record = {"classes": list(labelled.classes), "weight": head.weight.tolist(), "bias": head.bias.tolist(),
              "vae": {**vae_ref, "config": vae.config.to_dict()}, "train": train, "validation": validation,
              "epochs": head.epochs, "best_epoch": head.best_epoch, "curve": head.curve}
    write_atomic(workdir / CLASSIFIER_FILE, json.dumps(record, indent=1).encode())
    _write_predictions(workdir / PREDICTIONS_FILE, labelled, head.predict(features), split)
    log(f"validation accuracy {_percent(validation['accuracy'])}, training accuracy {_percent(train['accuracy'])} "
        f"after {head.epochs} epochs (best {head.best_epoch})")
    progress(1.0, "done")
    return {"accuracy": validation["accuracy"], "confusion_matrix": validation["confusion_matrix"],
            "train_accuracy": train["accuracy"], "train_confusion_matrix": train["confusion_matrix"],
            "classes": list(labelled.classes), "images": len(labelled.paths), "train_images": train["images"],
            "validation_images": validation["images"], "epochs": head.epochs, "best_epoch": head.best_epoch,
            "vae": vae_ref, "device": describe_device(device),
            "files": {"classifier": CLASSIFIER_FILE, "predictions": PREDICTIONS_FILE}, "vae_info": info}


def _percent(value: float | None) -> str:
    return "n/a" if value is None else f"{100 * value:.2f}%"


def _write_predictions(path: Path, labelled: Any, predicted: Any, split: tuple[Any, Any]) -> None:
    """``image,class,predicted,split`` rows in the CSV's order."""
    role = {int(i): "validation" for i in split[1]}
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow(["image", "class", "predicted", "split"])
    for i, name in enumerate(labelled.names):
        writer.writerow([name, labelled.classes[labelled.labels[i]], labelled.classes[int(predicted[i])],
                         role.get(i, "train")])
    write_atomic(path, out.getvalue().encode())
