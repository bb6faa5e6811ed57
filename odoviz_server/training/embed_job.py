"""The ``embed`` job: a trained descriptor model (or a trained VAE's encoder, ``embedders.py``) over a
trajectory's sampled images → a descriptor file keyed by image (docs/training.md "Embedding").

The file, ``descriptors.npz``, is the descriptor form the review (``review/descriptors.py``) and the
``htmap`` job's ``precomputed`` descriptor read: ``descriptors`` (N, D) float32 (unit length),
``paths`` (N,) image paths relative to the data root, ``positions`` (N, 3) float64 metres (the poses'
``positions_xyz_m``), plus ``poses`` (N,) int64 pose positions in the trajectory. The trajectory is
sampled as the viewer and the ``htmap`` job sample it (the parser's defaults unless given), so image
``i`` of HTMap is row ``i`` here; ``sampled_poses.json`` records the sampling.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from functools import partial
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from odoviz_server.curation import pipelines as curation
from odoviz_server.curation.exports import Traversal, export_path, write_export
from odoviz_server.errors import ConfError
from odoviz_server.io.atomic import atomic_file
from odoviz_server.model.pose_images import PoseImageRef, pose_image_ref
from odoviz_server.model.thresholds import threshold_to_json
from odoviz_server.paths import relative_to_root
from odoviz_server.settings import DEFAULT_MAX_IMAGE_PIXELS
from odoviz_server.training.params import EmbedParams
from odoviz_server.training.torch_support import describe_device, pick_device, require_torch, set_threads

if TYPE_CHECKING:
    from odoviz_server.model.trajectory_store import TrajectoryStore

#: ``map(fn, items, chunk_size, cancelled) -> fn(chunk) per chunk, in order`` (a job's ``env.map_chunks``).
ChunkMap = Callable[..., Iterator[Any]]
OUTPUT = "descriptors.npz"
SAMPLED = "sampled_poses.json"
Progress = Callable[[float, str], None]


def check_model_source(params: EmbedParams, has_model_input: bool) -> None:
    """ConfError unless exactly one of the input ``model`` and the parameter ``model_job`` is given."""
    if has_model_input == (params.model_job is not None):
        raise ConfError("embed: give exactly one of the input 'model' (a model.pt or vae.pt file) and the "
                        "parameter 'model_job' (a train_descriptor or train_vae job id)")


def run_embed(params: EmbedParams, trajectory: Path, model: Path, workdir: Path, data_root: Path,
              state_dir: Path, registry: Any, *, progress: Progress, log: Callable[[str], None],
              cancelled: Callable[[], bool] = lambda: False, map_chunks: ChunkMap | None = None,
              store: TrajectoryStore | None = None, max_pixels: int = DEFAULT_MAX_IMAGE_PIXELS) -> dict[str, Any]:
    """Describe the trajectory's sampled images; write ``descriptors.npz`` and ``sampled_poses.json``.
    The trajectory is loaded through ``store`` (a job passes its env's, with the server's limits), else
    a store with default limits on ``state_dir/cache``; an image over ``max_pixels`` is a LimitError.

    Returns:
        the summary: file, count, dim, trajectory, parser, camera, sampling, device, and the time per
        image split into ``decode_resize_s`` and ``model_s``.
    """
    require_torch("job kind 'embed'")
    from odoviz_server.model.trajectory_store import TrajectoryStore
    from odoviz_server.training.cancelled import TrainingCancelled
    from odoviz_server.training.embedders import load_embedder

    device = pick_device(params.device)
    set_threads(params.threads)
    path = Path(model)
    embedder = load_embedder(path, device)
    progress(0.0, "loading the trajectory")
    if store is None:
        store = TrajectoryStore(registry, state_dir / "cache", data_root=data_root)
    loaded = store.open(trajectory, params.parser, params.conf, lambda f, m: progress(0.05 * f, m))
    traversal = Traversal.of(loaded)
    if params.all_poses:
        indices, every_m, every_deg = np.flatnonzero(loaded.trajectory.valid), None, None
    else:
        kept = curation.sample(traversal, params.every_m, params.every_deg)
        indices, every_m, every_deg = kept.indices, kept.every_m, kept.every_deg
        write_export(workdir / SAMPLED, curation.sampled_export(traversal, kept, data_root))
    refs = [pose_image_ref(loaded, int(i), params.camera, data_root) for i in indices]
    missing = next((r for r in refs if not r.exists), None)
    if missing is not None:
        raise ConfError(f"embed: {missing.name if missing.path is None else missing.path.name} is missing; "
                        f"every embedded pose needs its image")
    if not refs:
        raise ConfError("embed: no poses to embed")
    _remember(str(path), device, embedder)  # the batches run in this process reuse it
    out, decode_s, model_s = [], 0.0, 0.0
    # One batch per chunk: in this process one after the other, or as tasks across a Ray cluster
    # (map_chunks, docs/cluster.md); the batches are the same either way, so are the descriptors.
    batches = (map_chunks or _one_by_one)(partial(embed_batch, str(path), params, max_pixels=max_pixels), refs,
                                          params.batch_size, cancelled)
    for y, batch_decode_s, batch_model_s in batches:
        out.append(y)
        decode_s, model_s = decode_s + batch_decode_s, model_s + batch_model_s
        done = sum(len(o) for o in out)
        progress(0.05 + 0.95 * done / len(refs), f"embedded {done} of {len(refs)} images")
    if sum(len(o) for o in out) < len(refs):
        raise TrainingCancelled(f"embed cancelled after {sum(len(o) for o in out)} of {len(refs)} images")
    descriptors = np.concatenate(out).astype(np.float32)
    paths = np.array([export_path(r.path, data_root) for r in refs])
    with atomic_file(workdir / OUTPUT) as f:
        np.savez(f, descriptors=descriptors, paths=paths,
                 positions=loaded.trajectory.positions_xyz_m[indices].astype(np.float64),
                 poses=np.asarray(indices, np.int64))
    n = len(refs)
    log(f"{n} images embedded to {descriptors.shape[1]}-d: decode+resize {1e3 * decode_s / n:.2f} ms/image "
        f"(summed over {max(params.workers, 1)} threads), model {1e3 * model_s / n:.2f} ms/image")
    return {"file": OUTPUT, "count": n, "dim": int(descriptors.shape[1]),
            "trajectory": relative_to_root(data_root, trajectory), "parser": loaded.parser.name,
            "camera": refs[0].camera, "every_m": every_m,
            "every_deg": None if every_deg is None else threshold_to_json(every_deg),
            "sampled_poses": None if params.all_poses else SAMPLED, "model": relative_to_root(state_dir, path)
            if Path(path).is_relative_to(state_dir) else relative_to_root(data_root, path),
            "model_source": embedder.source, "model_info": embedder.info, "device": describe_device(device),
            "decode_resize_s_per_image": decode_s / n, "model_s_per_image": model_s / n}


#: (model path, size, mtime, device) -> the embedder loaded in this process (one at a time).
_EMBEDDERS: dict[tuple[str, int, int, str], Any] = {}


def _key(model_path: str, device: Any) -> tuple[str, int, int, str]:
    stat = Path(model_path).stat()
    return model_path, stat.st_size, stat.st_mtime_ns, str(device)


def _remember(model_path: str, device: Any, embedder: Any) -> None:
    _EMBEDDERS.clear()
    _EMBEDDERS[_key(model_path, device)] = embedder


def embed_batch(model_path: str, params: EmbedParams, refs: list[PoseImageRef],
                max_pixels: int = DEFAULT_MAX_IMAGE_PIXELS) -> tuple[np.ndarray, float, float]:
    """One batch: ((B, D) float32 descriptors, decode+resize seconds summed over images, model seconds);
    an image over ``max_pixels`` pixels is a LimitError (its header is read, nothing decoded).

    Runs wherever ``map_chunks`` sends it (a Ray task on another node too): the model is loaded once
    per process, with the job's device and thread settings.
    """
    from odoviz_server.training.embedders import load_embedder

    torch = require_torch("job kind 'embed'")
    device = pick_device(params.device)
    key = _key(model_path, device)
    embedder = _EMBEDDERS.get(key)
    if embedder is None:
        set_threads(params.threads)
        embedder = load_embedder(Path(model_path), device)
        _remember(model_path, device, embedder)

    def decode(ref: PoseImageRef) -> tuple[np.ndarray, float]:
        start = time.perf_counter()
        image = embedder.decode(ref, max_pixels)
        return image, time.perf_counter() - start

    with ThreadPoolExecutor(max(params.workers, 1)) as pool:
        decoded = list(pool.map(decode, refs))
    start = time.perf_counter()
    x = np.stack([im for im, _ in decoded]).transpose(0, 3, 1, 2).astype(np.float32) / 255.0
    with torch.inference_mode():
        y = embedder.net(torch.from_numpy(x).to(device)).float().cpu().numpy()
    return y, sum(t for _, t in decoded), time.perf_counter() - start


def _one_by_one(fn: Callable[[list[Any]], Any], items: Sequence[Any], chunk_size: int,
                cancelled: Callable[[], bool] | None = None) -> Iterator[Any]:
    for lo in range(0, len(items), chunk_size):
        if cancelled is not None and cancelled():
            return
        yield fn(list(items[lo:lo + chunk_size]))
