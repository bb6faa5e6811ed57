"""What the HTMap overlay plugin's API and viewer panel share: data-root paths in, an overlay of a
result on a sampled trajectory out, with its statistics and (given a ground truth) its evaluation.

Parsed inputs are memoised by file stamps (real path, size, mtime), so a result or a ground truth is
read once until its file changes. Every user path goes through :func:`resolve_in_root`. HTMap runs
on the sampled frames in sampling order (docs/htmap_reference.md §2), so image i of a result is sampled pose
i and its count must equal the sampled pose count; the mismatch error names both numbers.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from odoviz_server.errors import ConfError, NotFoundError, OdovizError, ParseError
from odoviz_server.htmap.evaluate import (
    DEFAULT_MARGIN,
    DEFAULT_T_CI,
    evaluate_loops,
    location_stats,
    recall_at_100_precision,
)
from odoviz_server.htmap.groundtruth import read_ground_truth
from odoviz_server.htmap.loops import Loops
from odoviz_server.htmap.overlay import LOOP_RGB, Overlay, build_overlay
from odoviz_server.htmap.results import (
    FILE_RE,
    HTMapResult,
    ResultSet,
    find_result_sets,
    folder_files,
    load_result,
)
from odoviz_server.io.confined import ConfinedFiles
from odoviz_server.io.folders import find_folders
from odoviz_server.model.memo import Memo
from odoviz_server.model.trajectory_store import stamp
from odoviz_server.paths import relative_to_root, resolve_in_root

#: Bounds of the search for result folders: folders visited, depth below the start, folders listed.
DISCOVER_MAX_DIRS = 2000
DISCOVER_MAX_DEPTH = 6
DISCOVER_MAX_FOUND = 100


def resolve_folder(data_root: Path, relative: str) -> Path:
    """The data-root folder ``relative``; PathError (403) for hostile paths, NotFoundError if absent
    or not a folder."""
    path = resolve_in_root(data_root, relative)
    if not path.is_dir():
        raise NotFoundError(f"{relative!r} is not a folder")
    return path


def discover_folders(data_root: Path, under: str = "", *, max_dirs: int = DISCOVER_MAX_DIRS,
                     max_depth: int = DISCOVER_MAX_DEPTH,
                     max_found: int = DISCOVER_MAX_FOUND) -> tuple[list[str], bool]:
    """Folders holding an ``htmap_img2loc_<N>.txt`` below the data-root folder ``under``
    (:func:`~odoviz_server.io.folders.find_folders`).

    Returns:
        (paths relative to the data root, truncated): truncated is True when a bound stopped the search.
    """
    files = ConfinedFiles(data_root)
    found, truncated = find_folders(resolve_folder(data_root, under),
                                    lambda entries: any(_is_img2loc(e, files) for e in entries),
                                    max_depth=max_depth, max_dirs=max_dirs, max_found=max_found)
    return [relative_to_root(data_root, f.path) for f in found], truncated


def _is_img2loc(entry: os.DirEntry[str], files: ConfinedFiles) -> bool:
    """An ``htmap_img2loc_N.txt`` that is a file inside the data root (a link out is not offered)."""
    match = FILE_RE.match(entry.name)
    return match is not None and match.group(1) == "img2loc" and files.inside(entry.path) and entry.is_file()


def count_lines(path: Path, files: ConfinedFiles) -> int:
    """Lines of a text file read through ``files`` (a last line without newline counts), in 1 MB blocks."""
    lines, last = 0, b"\n"
    with files.open_bytes(path) as f:
        while block := f.read(1 << 20):
            lines += block.count(b"\n")
            last = block[-1:]
    return lines + (last != b"\n")


def list_sets(folder: Path, files: ConfinedFiles | None = None) -> list[dict[str, Any]]:
    """The result sets of ``folder``: inliers N, kinds present, whether loadable, and the image count
    (lines of ``htmap_img2loc_N.txt``; None without one), ascending N.

    Args:
        files: the opener (default: confined to ``folder``; pass the data root's to accept result
            files linked from elsewhere in it).
    Raises:
        PathError: a result file leads outside ``files`` (nothing of it is read, not even its lines).
    """
    files = folder_files(folder, files)
    out = []
    for n, s in find_result_sets(folder, files).items():
        img2loc = s.files.get("img2loc")
        loops = s.loops_file
        out.append({"inliers": n, "kinds": sorted(s.files), "loadable": s.loadable,
                    "n_images": None if img2loc is None else count_lines(img2loc, files),
                    "loops_file": None if loops is None else loops.name})
    return out


def choose_set(folder: Path, inliers: int | None, files: ConfinedFiles | None = None) -> ResultSet:
    """The loadable set of ``folder`` with ``inliers`` (None: the only one); ``files`` as in :func:`list_sets`.

    Raises:
        NotFoundError: no loadable set, or none with that N; ConfError: several and none chosen.
    """
    sets = {n: s for n, s in find_result_sets(folder, files).items() if s.loadable}
    if not sets:
        raise NotFoundError(f"{folder}: no htmap_img2loc_N.txt with an htmap_loops[_processed]_N.txt")
    if inliers is None:
        if len(sets) > 1:
            raise ConfError(f"{folder} holds several runs (inliers {sorted(sets)}): choose one")
        return next(iter(sets.values()))
    if inliers not in sets:
        raise NotFoundError(f"{folder}: no loadable run with inliers {inliers} (found {sorted(sets)})")
    return sets[inliers]


def cached_result(memo: Memo, folder: Path, inliers: int | None, files: ConfinedFiles | None = None) -> HTMapResult:
    """:func:`load_result` of one set, memoised by the stamps of the two files it reads (each
    confined by ``files`` first, as in :func:`list_sets`)."""
    files = folder_files(folder, files)
    chosen = choose_set(folder, inliers, files)
    read = (chosen.files["img2loc"], chosen.loops_file)
    key = ("htmap_result", chosen.inliers, *(stamp(files.resolve(p)) for p in read if p is not None))
    return memo.get(key, lambda: load_result(folder, chosen.inliers, files=files))


def cached_ground_truth(memo: Memo, path: Path, files: ConfinedFiles | None = None) -> Loops:
    """:func:`read_ground_truth` through ``files`` (default: confined to the file's folder),
    memoised by the file's stamp."""
    files = folder_files(path.parent, files)
    return memo.get(("htmap_gt", stamp(files.resolve(path))), lambda: read_ground_truth(path, files))


@dataclass(frozen=True, eq=False)
class OverlayAnswer:
    """One result on one sampling.

    Attributes:
        result: the run (img2loc, loops, inliers, files read).
        overlay: colours (K, 3) uint8, locations (K,), segments (M, 2) sampled-pose pairs and
            segment_poses (M, 2) trajectory pose positions (query pose, match pose).
        sample_index: (K,) int64 trajectory pose position of each sampled pose (= result image).
        stats: :func:`location_stats`.
        evaluation: :func:`evaluation` when a ground truth was given, else None.
    """

    result: HTMapResult
    overlay: Overlay
    sample_index: np.ndarray
    stats: dict[str, Any]
    evaluation: dict[str, Any] | None


def compute_overlay(memo: Memo, data_root: Path, folder: str, inliers: int | None, sample_index: np.ndarray, *,
                    t_ci: int = DEFAULT_T_CI, ground_truth: str | None = None,
                    margin: int = DEFAULT_MARGIN) -> OverlayAnswer:
    """The overlay of run ``inliers`` of data-root folder ``folder`` on sampled poses ``sample_index``.

    Args:
        sample_index: (K,) pose positions of the trajectory's sampled poses, in sampling order.
        t_ci: continuity threshold (images per location).
        ground_truth: optional data-root path of a ``loops_*.csv`` / ``groundtruth_*.mat``.
        margin: HTMap's evaluation margin m (docs/htmap_reference.md §4.2).
    Raises:
        PathError (hostile path), NotFoundError, ConfError, or ParseError naming the file: bad tokens,
        empty files, an image count other than K (both numbers named), a ground truth of another length.
    """
    gt = None if not ground_truth else (ground_truth, resolve_in_root(data_root, ground_truth))
    return overlay_at(memo, resolve_folder(data_root, folder), inliers, sample_index, t_ci=t_ci,
                      ground_truth=gt, margin=margin, files=ConfinedFiles(data_root))


def overlay_at(memo: Memo, folder: Path, inliers: int | None, sample_index: np.ndarray, *,
               t_ci: int = DEFAULT_T_CI, ground_truth: tuple[str, Path] | None = None,
               margin: int = DEFAULT_MARGIN, files: ConfinedFiles | None = None) -> OverlayAnswer:
    """:func:`compute_overlay` of a folder already resolved (e.g. a finished job's result folder);
    ``ground_truth`` is (its name as shown, its resolved path); ``files`` confines every file read
    (default: the folder; a ground truth elsewhere then needs the data root's opener)."""
    result = cached_result(memo, folder, inliers, files)
    index = np.asarray(sample_index, np.int64)
    overlay = build_overlay(result.img2loc, result.loops, sample_index=index, source=result.files[0])
    stats = location_stats(result.img2loc, result.loops, t_ci)
    evaluated = None
    if ground_truth is not None:
        evaluated = evaluation(memo, folder, result, *ground_truth, margin, files)
    return OverlayAnswer(result, overlay, index, stats, evaluated)


def evaluation(memo: Memo, folder: Path, result: HTMapResult, ground_truth: str, gt_path: Path,
               margin: int, files: ConfinedFiles | None = None) -> dict[str, Any]:
    """Precision and recall of ``result`` (docs/htmap_reference.md §4.2) and recall at 100 % precision over
    every loadable run of ``folder`` of the same length (the t_inliers sweep); runs that cannot be read or
    cover another image count are listed in ``sweep_skipped`` with the reason."""
    gt = cached_ground_truth(memo, gt_path, files)
    if gt.n_images != result.n_images:
        raise ParseError(gt_path, f"the ground truth covers {gt.n_images} images but the HTMap result "
                         f"{result.files[0].name} has {result.n_images}")
    runs: dict[int, Loops] = {}
    skipped: list[dict[str, Any]] = []
    for n in (s.inliers for s in find_result_sets(folder, files).values() if s.loadable):
        try:
            run = result if n == result.inliers else cached_result(memo, folder, n, files)
        except OdovizError as e:
            skipped.append({"inliers": n, "reason": e.message})
            continue
        if run.n_images != gt.n_images:
            skipped.append({"inliers": n, "reason": f"{run.n_images} images, the ground truth {gt.n_images}"})
            continue
        runs[n] = run.loops
    sweep = recall_at_100_precision(runs, gt, margin)
    return {"ground_truth": ground_truth, **evaluate_loops(result.loops, gt, margin),
            "recall_at_100_precision": sweep["recall_at_100_precision"], "sweep": sweep,
            "sweep_skipped": skipped}


def answer_json(answer: OverlayAnswer, data_root: Path, **extra: Any) -> dict[str, Any]:
    """The JSON-ready answer (numpy arrays stay arrays for orjson); ``extra`` keys go first."""
    ov, result = answer.overlay, answer.result
    return {**extra, "inliers": result.inliers, "files": [relative_to_root(data_root, p) for p in result.files],
            "loops_form": result.loops_form, "n_poses": len(answer.sample_index),
            "sample_index": answer.sample_index, "locations": ov.locations, "colours_rgb": ov.colours_rgb,
            "loop_pairs": ov.segment_poses, "loop_images": ov.segments, "loop_rgb": list(LOOP_RGB),
            "stats": answer.stats, "evaluation": answer.evaluation}
