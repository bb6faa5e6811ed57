"""The ``train_descriptor`` job: curation → online triplet batches → a trained descriptor model,
with an evaluation (review files + metrics) and a checkpoint after every epoch (docs/training.md).

Everything a job needs comes in as arguments (paths, the parser registry, callbacks), so this runs
the same in a worker process, a test or a notebook.
"""

from __future__ import annotations

import json
import shutil
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from odoviz_server.curation import pipelines as curation
from odoviz_server.curation.exports import Traversal
from odoviz_server.curation.locations import BatchSampler, LocationClasses
from odoviz_server.curation.matching import MatchParams
from odoviz_server.errors import ConfError
from odoviz_server.io.atomic import write_atomic
from odoviz_server.paths import relative_to_root
from odoviz_server.settings import DEFAULT_MAX_IMAGE_PIXELS
from odoviz_server.training import checkpoints as ck
from odoviz_server.training.augment import Augment, augment
from odoviz_server.training.cancelled import TrainingCancelled
from odoviz_server.training.data import (
    EvalSet,
    ImageLoader,
    Sources,
    bayer_patterns,
    evaluation_set,
    split_classes,
    subset,
    with_images,
)
from odoviz_server.training.evaluation import REPORTED, evaluate, write_image_index
from odoviz_server.training.params import TrainDescriptorParams
from odoviz_server.training.torch_support import (
    describe_device,
    pick_device,
    require_torch,
    seed_everything,
    set_threads,
)

if TYPE_CHECKING:
    from odoviz_server.model.trajectory_store import TrajectoryStore

Progress = Callable[[float, str], None]
CURVE = "curve.json"
MODEL = "model.pt"
#: Share of the progress bar for loading and curating; training has the rest.
PREPARING = 0.05


@dataclass
class Prepared:
    """The curated data of a job: classes (with images), splits, evaluation sets, image sources."""

    classes: LocationClasses
    splits: dict[str, Any]
    sampler: BatchSampler
    val: EvalSet | None
    test: EvalSet | None
    sources: Sources
    data: dict[str, Any]


def load_traversals(registry: Any, state_dir: Path, data_root: Path, paths: Sequence[Path], parser: str | None,
                    conf: dict[str, Any] | None, progress: Progress, *,
                    store: TrajectoryStore | None = None) -> list[Traversal]:
    """Each trajectory file through ``store`` (a job passes its env's, built from the server's
    settings and limits), else a store with default limits on the trajectory cache ``state_dir/cache``."""
    from odoviz_server.model.trajectory_store import TrajectoryStore

    if store is None:
        store = TrajectoryStore(registry, state_dir / "cache", data_root=data_root)
    out = []
    for k, path in enumerate(paths):
        out.append(Traversal.of(store.open(Path(path), parser, conf, _share_of(progress, k, len(paths), Path(path).name))))
    return out


def _share_of(progress: Progress, k: int, n: int, name: str) -> Progress:
    """Progress of loading file ``k`` of ``n`` as its share of the whole."""
    return lambda f, m: progress((k + f) / n, f"loading {name}: {m}")


def prepare(params: TrainDescriptorParams, traversals: Sequence[Traversal], data_root: Path,
            progress: Progress, max_pixels: int = DEFAULT_MAX_IMAGE_PIXELS) -> Prepared:
    """Location classes of the reference (``traversals[0]``) and the others, the splits, the training
    batch sampler and the evaluation sets (images over ``max_pixels`` are refused when read).

    Raises:
        ConfError: a traversal without images, too few classes for the splits, or a training split
            that cannot fill a batch of L classes pairwise more than g₋ apart with n_s images each.
    """
    reference, others = traversals[0], list(traversals[1:])
    for t in traversals:
        if not t.trajectory.cameras:
            raise ConfError(f"train_descriptor: {relative_to_root(data_root, t.path)} has no images")
    found = curation.locations(reference, others, d_loc_m=params.d_loc_m, theta_loc_deg=params.theta_loc_deg,
                               g_plus=params.g_plus, g_minus=params.g_minus,
                               params=MatchParams.from_dict(params.matching), camera=params.camera,
                               base=data_root, progress=progress)
    classes = with_images(found.classes)
    splits = split_classes(len(classes), params.test_fraction, params.val_fraction, params.g_minus)
    try:
        sampler = BatchSampler(subset(classes, splits["train"]), params.L, params.n_s, params.g_minus, params.seed)
    except ConfError as e:
        raise ConfError(f"train_descriptor: the training split (classes {splits['train'].lo}-"
                        f"{splits['train'].hi - 1}) cannot fill a batch: {e.message}") from None
    evals = {name: evaluation_set(name, classes, splits[name], params.g_minus, params.eval_classes,
                                  params.eval_per_class, params.seed) for name in ("val", "test")}
    sources = Sources(data_root, bayer_patterns(traversals, params.camera), max_pixels)
    data = {"traversals": [relative_to_root(data_root, t.path) for t in traversals],
            "classes": len(classes), "locations": classes.n_locations,
            "images": int(classes.sizes().sum()), "splits": {k: s.to_dict() for k, s in splits.items()},
            "train_classes_used": len(sampler.eligible), "train_classes_skipped": len(sampler.skipped),
            "eval_images": {k: 0 if v is None else len(v) for k, v in evals.items()}}
    return Prepared(classes, splits, sampler, evals["val"], evals["test"], sources, data)


def run_training(params: TrainDescriptorParams, reference: Path, others: Sequence[Path], weights: Path | None,
                 workdir: Path, data_root: Path, state_dir: Path, registry: Any, *,
                 progress: Progress, log: Callable[[str], None],
                 cancelled: Callable[[], bool] = lambda: False,
                 store: TrajectoryStore | None = None,
                 max_pixels: int = DEFAULT_MAX_IMAGE_PIXELS) -> dict[str, Any]:
    """Train as ``params`` say (trajectories loaded through ``store``, see :func:`load_traversals`; no
    image over ``max_pixels``, ``Settings.max_image_pixels``, is decoded); write the review files, ``curve.json`` and ``model.pt`` into ``workdir``
    and the checkpoint beside it; return the job's summary.

    Raises:
        ConfError: bad data or a checkpoint that does not fit. TrainingCancelled: on ``cancelled()``.
        MissingExtraError: without PyTorch.
    """
    torch = require_torch("job kind 'train_descriptor'")
    device = pick_device(params.device)
    set_threads(params.threads)
    resume = None if params.resume_from is None else ck.load_checkpoint(
        ck.find_job_checkpoint(state_dir, params.resume_from))
    progress(0.0, "loading the traversals")
    traversals = load_traversals(registry, state_dir, data_root, [reference, *others], params.parser, params.conf,
                                 lambda f, m: progress(PREPARING * 0.5 * f, m), store=store)
    progress(PREPARING * 0.5, "matching the traversals and building location classes")
    prep = prepare(params, traversals, data_root, lambda f, m: progress(PREPARING * (0.5 + 0.5 * f), m),
                   max_pixels)
    log(f"{prep.data['classes']} location classes ({prep.data['locations']} locations, {prep.data['images']} images) "
        f"from {len(traversals)} traversals; splits "
        + ", ".join(f"{k} {s.lo}-{s.hi - 1}" for k, s in prep.splits.items() if len(s)))
    rng = seed_everything(params.seed)
    from odoviz_server.training.model import DescriptorNet, load_backbone_weights

    model = DescriptorNet(params.model_params())
    if weights is not None and resume is None:
        counts = load_backbone_weights(model, weights)
        log(f"backbone weights {Path(weights).name}: {counts['loaded']} tensors loaded, "
            f"{counts['missing']} kept random, {counts['ignored']} ignored")
    model.to(device)
    optimizer = torch.optim.Adam(model.parameters(), lr=params.lr, weight_decay=params.weight_decay)
    scheduler = torch.optim.lr_scheduler.ExponentialLR(optimizer, gamma=params.lr_decay)
    config = {"model": params.model_params().model_dump(), "data": _data_signature(prep),
              "image_size": [params.image_width, params.image_height]}
    state = _State(epoch=0, step=0, curve=[])
    if resume is not None:
        _check_resumable(resume, config, params)
        ck.resume_into(resume, model=model, optimizer=optimizer, scheduler=scheduler, generator=rng)
        state = _State(resume.epoch, resume.step, list(resume.curve))
        _copy_review_files(state_dir, params.resume_from or "", workdir)
        log(f"resumed job {params.resume_from} after epoch {resume.epoch} (step {resume.step})")
    loop = _Loop(params, prep, model, optimizer, scheduler, rng, device, workdir, data_root, progress, log,
                 cancelled, config)
    try:
        if resume is None:
            loop.write_indexes()
            state.curve.append(loop.record(state, None, 0.0, 0))  # the untrained model, step 0
            loop.save(state)
        while state.epoch < params.epochs:
            loop.epoch(state)
        test = loop.final_test(state)
    finally:
        loop.loader.close()
    from odoviz_server.training.model import save_model

    save_model(workdir / MODEL, model, (params.image_width, params.image_height),
               {"epochs": state.epoch, "step": state.step, "data": prep.data["traversals"]})
    last = state.curve[-1]
    return {"epochs": state.epoch, "steps": state.step, "device": describe_device(device),
            "model": MODEL, "curve": CURVE, "final": last.get("val"), "untrained": state.curve[0].get("val"),
            "test": test, "data": prep.data, "resumed_from": params.resume_from,
            "seconds": round(sum(r.get("seconds", 0.0) for r in state.curve), 3)}


@dataclass
class _State:
    epoch: int
    step: int
    curve: list[dict[str, Any]]


class _Loop:
    """One job's training loop: epochs, evaluations, checkpoints (state lives in :class:`_State`)."""

    def __init__(self, params: TrainDescriptorParams, prep: Prepared, model: Any, optimizer: Any, scheduler: Any,
                 rng: np.random.Generator, device: Any, workdir: Path, data_root: Path, progress: Progress,
                 log: Callable[[str], None], cancelled: Callable[[], bool], config: dict[str, Any]) -> None:
        self.params, self.prep, self.model, self.optimizer, self.scheduler = params, prep, model, optimizer, scheduler
        self.rng, self.device, self.workdir, self.data_root = rng, device, workdir, data_root
        self.progress, self.log, self.cancelled, self.config = progress, log, cancelled, config
        self.size = (params.image_width, params.image_height)
        self.loader = ImageLoader(prep.sources, self.size, workers=params.workers)
        self.augment = Augment(params.p_aug, params.rotation_deg, params.translate, params.zoom)
        self.checkpoint = ck.job_checkpoint_path(workdir)

    def write_indexes(self) -> None:
        info = {"generator": "odoviz_server train_descriptor", "labels": "location class indices along the "
                "reference route", "step": "distances_<step>.npz: batches trained before the evaluation"}
        for name, folder in (("val", self.workdir), ("test", self.workdir / "test")):
            eval_set = getattr(self.prep, name)
            if eval_set is not None:
                folder.mkdir(parents=True, exist_ok=True)
                write_image_index(folder, eval_set, self.data_root, {**info, "set": name})

    def epoch(self, state: _State) -> None:
        """Train one epoch, then evaluate (every ``eval_every`` epochs and after the last) and checkpoint."""
        torch = require_torch()
        p = self.params
        self.prep.sampler.set_epoch(state.epoch)
        batches = list(self.prep.sampler)[:p.batches_per_epoch] if p.batches_per_epoch else list(self.prep.sampler)
        self.model.train()
        start, losses, images = time.perf_counter(), [], 0
        lr = self.optimizer.param_groups[0]["lr"]
        for k, batch in enumerate(batches):
            if self.cancelled():
                raise TrainingCancelled(f"cancelled in epoch {state.epoch + 1}; resume from the checkpoint "
                                        f"of epoch {state.epoch} with resume_from")
            transform = (lambda im: augment(im, self.size, self.augment, self.rng)) if p.augment else None
            x = torch.from_numpy(self.loader.batch(batch.items, transform)).to(self.device)
            labels = torch.from_numpy(batch.labels).to(self.device)
            from odoviz_server.training.losses import batch_loss

            loss = batch_loss(p.loss, self.model(x), labels, margin=p.margin, alpha=p.alpha, beta=p.beta)
            self.optimizer.zero_grad(set_to_none=True)
            loss.backward()
            self.optimizer.step()
            losses.append(float(loss.detach()))
            images += len(batch)
            state.step += 1
            done = (state.epoch + (k + 1) / len(batches)) / p.epochs
            self.progress(PREPARING + (1 - PREPARING) * 0.98 * done,
                          f"epoch {state.epoch + 1}/{p.epochs} batch {k + 1}/{len(batches)} loss {losses[-1]:.4g}")
        self.scheduler.step()
        state.epoch += 1
        seconds = time.perf_counter() - start
        evaluate_now = state.epoch % p.eval_every == 0 or state.epoch == p.epochs
        record = self.record(state, float(np.mean(losses)) if losses else None, seconds, images, lr,
                             evaluate_now)
        state.curve.append(record)
        self.save(state)
        shown = record.get("val") or {}
        self.log(f"epoch {state.epoch}: loss {record['loss']:.4g}, lr {lr:.3g}, {images / max(seconds, 1e-9):.1f} "
                 f"images/s" + "".join(f", {k} {shown[k]:.3f}" for k in REPORTED if shown.get(k) is not None))

    def record(self, state: _State, loss: float | None, seconds: float, images: int, lr: float | None = None,
               evaluate_now: bool = True) -> dict[str, Any]:
        """The curve entry of the epoch just finished (epoch 0: the untrained model)."""
        out: dict[str, Any] = {"epoch": state.epoch, "step": state.step, "loss": loss, "lr": lr,
                               "seconds": round(seconds, 3), "images": images,
                               "images_per_s": round(images / seconds, 2) if seconds > 0 else None}
        if evaluate_now and self.prep.val is not None:
            out["val"] = evaluate(self.model, self.loader, self.prep.val, self.device, self.workdir, state.step,
                                  self.params.seed)
        return out

    def save(self, state: _State) -> None:
        """``curve.json`` and the checkpoint (atomic each); the review files are mirrored beside the
        checkpoint, so a cancelled job (whose work folder goes) resumes with its whole curve."""
        write_atomic(self.workdir / CURVE, (json.dumps({"curve": state.curve, "config": self.config},
                                                       indent=1) + "\n").encode())
        mirror = self.checkpoint.parent / "review"
        mirror.mkdir(parents=True, exist_ok=True)
        for f in self.workdir.glob("distances_*.npz"):
            if not (mirror / f.name).exists():
                shutil.copy2(f, mirror / f.name)
        if (self.workdir / "data.json").exists():
            shutil.copy2(self.workdir / "data.json", mirror / "data.json")
        ck.save_checkpoint(self.checkpoint, model=self.model, epoch=state.epoch, step=state.step, curve=state.curve,
                           config=self.config, optimizer=self.optimizer, scheduler=self.scheduler,
                           generator=self.rng)

    def final_test(self, state: _State) -> dict[str, Any] | None:
        """The test split's evaluation after training (``test/distances_<step>.npz``), or None."""
        if self.prep.test is None:
            return None
        folder = self.workdir / "test"
        if not (folder / "data.json").exists():
            folder.mkdir(parents=True, exist_ok=True)
            write_image_index(folder, self.prep.test, self.data_root, {"set": "test"})
        return evaluate(self.model, self.loader, self.prep.test, self.device, folder, state.step, self.params.seed)


def _data_signature(prep: Prepared) -> dict[str, Any]:
    return {"traversals": prep.data["traversals"], "classes": prep.data["classes"], "images": prep.data["images"]}


def _check_resumable(resume: ck.Checkpoint, config: dict[str, Any], params: TrainDescriptorParams) -> None:
    for key, what in (("model", "model parameters"), ("data", "traversals and curation"),
                      ("image_size", "image size")):
        if resume.config.get(key) != config[key]:
            raise ConfError(f"resume_from {params.resume_from}: the {what} differ from that job's "
                            f"({resume.config.get(key)} vs {config[key]}); resume with the same ones")
    if resume.epoch >= params.epochs:
        raise ConfError(f"resume_from {params.resume_from}: that job already trained {resume.epoch} epochs; "
                        f"ask for more (epochs > {resume.epoch})")


def _copy_review_files(state_dir: Path, job_id: str, workdir: Path) -> None:
    """The earlier job's review files (its checkpoint's mirror), so this job's review shows the whole curve."""
    mirror = Path(state_dir) / "jobs" / job_id / ck.CHECKPOINT_DIR / "review"
    for f in sorted(mirror.glob("*")):
        if f.is_file():
            shutil.copy2(f, workdir / f.name)
    test_index = next((folder / "test" / "data.json" for folder in ck.job_folders(state_dir, job_id)
                       if (folder / "test" / "data.json").exists()), None)
    if test_index is not None:
        (workdir / "test").mkdir(exist_ok=True)
        shutil.copy2(test_index, workdir / "test" / "data.json")
