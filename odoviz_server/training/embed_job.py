"""The ``embed`` job: a trained descriptor model over a trajectory's sampled images → a descriptor
file keyed by image (docs/training.md "Embedding").

The file, ``descriptors.npz``, is the descriptor form the review (``review/descriptors.py``) and the
``htmap`` job's ``precomputed`` descriptor read: ``descriptors`` (N, D) float32 (unit length),
``paths`` (N,) image paths relative to the data root, ``positions`` (N, 3) float64 metres (the poses'
``positions_xyz_m``), plus ``poses`` (N,) int64 pose positions in the trajectory. The trajectory is
sampled as the viewer and the ``htmap`` job sample it (the parser's defaults unless given), so image
``i`` of HTMap is row ``i`` here; ``sampled_poses.json`` records the sampling.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from odoviz_server.curation import pipelines as curation
from odoviz_server.curation.exports import Traversal, export_path, write_export
from odoviz_server.errors import ConfError, NotFoundError
from odoviz_server.io.atomic import atomic_file
from odoviz_server.model.pose_images import PoseImageRef, load_image, pose_image_ref
from odoviz_server.model.thresholds import threshold_to_json
from odoviz_server.paths import relative_to_root
from odoviz_server.training import checkpoints as ck
from odoviz_server.training.augment import resize
from odoviz_server.training.params import EmbedParams
from odoviz_server.training.torch_support import describe_device, pick_device, require_torch, set_threads

OUTPUT = "descriptors.npz"
SAMPLED = "sampled_poses.json"
Progress = Callable[[float, str], None]


def model_file(params: EmbedParams, model: Path | None, state_dir: Path) -> Path:
    """The model to use: the ``model`` input, or the ``model.pt`` of job ``model_job``'s result.

    Raises:
        ConfError: neither or both given, or ``model_job`` is not a job id.
        NotFoundError: that job has no ``result/model.pt`` (not a succeeded train_descriptor job).
    """
    if (model is None) == (params.model_job is None):
        raise ConfError("embed: give exactly one of the input 'model' (a model.pt file) and the parameter "
                        "'model_job' (a train_descriptor job id)")
    if model is not None:
        return Path(model)
    job = params.model_job or ""
    if not ck.JOB_ID.match(job):
        raise ConfError(f"embed: model_job {job!r} is not a job id (32 hex digits)")
    path = Path(state_dir) / "jobs" / job / "result" / "model.pt"
    if not path.is_file():
        raise NotFoundError(f"embed: job {job} has no result/model.pt (is it a succeeded train_descriptor job?)")
    return path


def run_embed(params: EmbedParams, trajectory: Path, model: Path | None, workdir: Path, data_root: Path,
              state_dir: Path, registry: Any, *, progress: Progress, log: Callable[[str], None],
              cancelled: Callable[[], bool] = lambda: False) -> dict[str, Any]:
    """Describe the trajectory's sampled images; write ``descriptors.npz`` and ``sampled_poses.json``.

    Returns:
        the summary: file, count, dim, trajectory, parser, camera, sampling, device, and the time per
        image split into ``decode_resize_s`` and ``model_s``.
    """
    torch = require_torch("job kind 'embed'")
    from odoviz_server.model.trajectory_store import TrajectoryStore
    from odoviz_server.training.cancelled import TrainingCancelled
    from odoviz_server.training.model import load_model

    device = pick_device(params.device)
    set_threads(params.threads)
    path = model_file(params, model, state_dir)
    net, size, info = load_model(path, device)
    progress(0.0, "loading the trajectory")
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
    out, decode_s, model_s = [], 0.0, 0.0
    with ThreadPoolExecutor(max(params.workers, 1)) as pool:
        def decode(ref: PoseImageRef) -> tuple[np.ndarray, float]:
            start = time.perf_counter()
            image = resize(load_image(ref.path, ref.bayer), size)  # type: ignore[arg-type]
            return image, time.perf_counter() - start

        for lo in range(0, len(refs), params.batch_size):
            if cancelled():
                raise TrainingCancelled(f"embed cancelled after {lo} of {len(refs)} images")
            decoded = list(pool.map(decode, refs[lo:lo + params.batch_size]))
            decode_s += sum(t for _, t in decoded)
            start = time.perf_counter()
            x = np.stack([im for im, _ in decoded]).transpose(0, 3, 1, 2).astype(np.float32) / 255.0
            with torch.inference_mode():
                out.append(net(torch.from_numpy(x).to(device)).float().cpu().numpy())
            model_s += time.perf_counter() - start
            progress(0.05 + 0.95 * min(lo + params.batch_size, len(refs)) / len(refs),
                     f"embedded {min(lo + params.batch_size, len(refs))} of {len(refs)} images")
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
            "model_info": info, "device": describe_device(device),
            "decode_resize_s_per_image": decode_s / n, "model_s_per_image": model_s / n}
