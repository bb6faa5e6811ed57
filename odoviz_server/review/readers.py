"""Readers for top-k retrieval review inputs (docs/methods.md §6).

(a) The original OdoViz format: one ``distances_<epoch>.npz`` per training epoch with

* ``labels`` (B, 2) int: one row per batch slot, ``(location label, image index within that label)``;
  the image is ``data.json[str(label)][index]``. A batch draws B = 100 slots from a few labels
  (real files: 5 labels × 20 slots) and may draw the same image twice (real files: 65 distinct
  images in 100 slots); such twins are separate samples with different embeddings (their distance is
  not 0, augmentation), so they are kept as separate items.
* ``distances`` (B, B) float: pairwise embedding distances of the slots (symmetric, 0 on the diagonal).
* ``top_k`` (B, B, 2) int: row i is ``labels`` reordered by ascending ``distances[i]``: the
  (label, index) pairs of all slots, nearest first (the anchor itself first, at distance 0).

and a ``data.json`` object ``{"<label>": [image path, ...], ..., "info": {...}}``.

(b) Descriptors as today's VPR tools write them are read by ``descriptors.py``. See docs/retrieval.md.
"""

from __future__ import annotations

import json
import re
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from odoviz_server.errors import NotFoundError, ParseError
from odoviz_server.io.confined import UNCONFINED, ConfinedFiles
from odoviz_server.io.npyfiles import read_member

EPOCH_FILE = re.compile(r"^distances_(\d+)\.npz$")
#: Keys of data.json that hold metadata, not a location label.
METADATA_KEYS = frozenset({"info"})


# -- (a) the original format ---------------------------------------------------------------------
@dataclass(frozen=True)
class Epoch:
    """One ``distances_<epoch>.npz`` (arrays are read-only).

    Attributes:
        epoch: the number in the file name (``distances_0050.npz`` → 50).
        path: the file.
        labels: (B, 2) int64 ``(location label, image index within the label)`` per batch slot.
        distances: (B, B) float32 pairwise embedding distances (embedding units).
        top_k: (B, B, 2) int64: per anchor slot, the (label, index) of every slot, nearest first.
    """

    epoch: int
    path: Path
    labels: np.ndarray
    distances: np.ndarray
    top_k: np.ndarray

    @property
    def size(self) -> int:
        """B, the number of batch slots."""
        return len(self.labels)


def epoch_number(path: Path) -> int:
    """The epoch of a ``distances_<epoch>.npz`` file name; ParseError for any other name."""
    m = EPOCH_FILE.match(Path(path).name)
    if m is None:
        raise ParseError(path, "file name must be distances_<epoch>.npz")
    return int(m.group(1))


def find_epochs(folder: Path, files: ConfinedFiles | None = None) -> list[Path]:
    """The ``distances_<epoch>.npz`` files of ``folder``, sorted by epoch number.

    Args:
        files: the opener (default: confined to ``folder``; pass the data root's to accept epoch
            files linked from elsewhere in it).
    Raises:
        NotFoundError: ``folder`` is not a directory.
        ParseError: two files name the same epoch (e.g. ``distances_50.npz`` and ``distances_0050.npz``).
        PathError: an epoch file is a symlink leading outside ``files``.
    """
    folder = Path(folder)
    files = folder_files(folder, files)
    if not files.is_dir(folder):
        raise NotFoundError(f"not a directory: {folder}")
    found: dict[int, Path] = {}
    for p in files.iterdir(folder):
        if EPOCH_FILE.match(p.name) and files.is_file(p):
            e = epoch_number(p)
            if e in found:
                raise ParseError(p, f"epoch {e} is also in {found[e].name}")
            found[e] = p
    return [found[e] for e in sorted(found)]


def folder_files(folder: Path, files: ConfinedFiles | None) -> ConfinedFiles:
    """``files``, or when None an opener confined to ``folder`` (the strictest that still reads it)."""
    return files if files is not None else ConfinedFiles(folder, label=f"the folder {Path(folder).name}/")


def load_epoch(path: Path, files: ConfinedFiles = UNCONFINED) -> Epoch:
    """Read and validate one ``distances_<epoch>.npz`` (through ``files``).

    Raises:
        PathError: from ``files``.
        ParseError: naming the file and the key: not an npz, truncated, a missing key, a wrong
            shape or dtype, non-finite or negative distances, inconsistent B, negative labels, or a
            ``top_k`` row that is not a reordering of ``labels``.
    """
    path = Path(path)
    epoch = epoch_number(path)
    arrays = _read_npz(path, ("labels", "distances", "top_k"), files)
    labels = _int_array(path, "labels", arrays["labels"], 2)
    b = len(labels)
    if labels.shape[1] != 2 or b == 0:
        raise ParseError(path, f"expected shape (B, 2) with B >= 1, found {labels.shape}", field="labels")
    distances = _distances(path, arrays["distances"], b)
    top_k = _int_array(path, "top_k", arrays["top_k"], 3)
    if top_k.shape != (b, b, 2):
        raise ParseError(path, f"expected shape ({b}, {b}, 2) (B = {b} from labels), found {top_k.shape}",
                         field="top_k")
    if labels.min() < 0:
        raise ParseError(path, f"negative value in row {int(np.argwhere(labels < 0)[0, 0])}", field="labels")
    _check_rankings(path, labels, top_k)
    for a in (labels, distances, top_k):
        a.flags.writeable = False
    return Epoch(epoch, path, labels, distances, top_k)


def _read_npz(path: Path, keys: tuple[str, ...], files: ConfinedFiles) -> dict[str, np.ndarray]:
    """The named arrays of an npz; ParseError if unreadable, not an npz, or a key is missing."""
    z = files.load_npy(path)
    if not isinstance(z, np.lib.npyio.NpzFile):
        raise ParseError(path, "not an .npz archive (a single .npy array)")
    with z:
        for key in keys:
            if key not in z.files:
                raise ParseError(path, f"missing array (found: {', '.join(z.files) or 'none'})", field=key)
        return {key: read_member(path, z, key) for key in keys}


def _int_array(path: Path, key: str, a: np.ndarray, ndim: int) -> np.ndarray:
    if not np.issubdtype(a.dtype, np.integer) or a.ndim != ndim:
        raise ParseError(path, f"expected a {ndim}-D integer array, found {a.dtype} with shape {a.shape}",
                         field=key)
    return a.astype(np.int64)


def _distances(path: Path, a: np.ndarray, b: int) -> np.ndarray:
    if not np.issubdtype(a.dtype, np.floating):
        raise ParseError(path, f"expected a float array, found {a.dtype}", field="distances")
    if a.shape != (b, b):
        raise ParseError(path, f"expected shape ({b}, {b}) (B = {b} from labels), found {a.shape}",
                         field="distances")
    a = a.astype(np.float32)
    bad = ~np.isfinite(a) | (a < 0)
    if bad.any():
        i, j = (int(v) for v in np.argwhere(bad)[0])
        raise ParseError(path, f"distance [{i}, {j}] = {a[i, j]} is not a finite value >= 0", field="distances")
    return a


def _pair_keys(pairs: np.ndarray, base: int) -> np.ndarray:
    """One int64 per (label, index) pair, ``label * base + index``."""
    return pairs[..., 0] * base + pairs[..., 1]


def _check_rankings(path: Path, labels: np.ndarray, top_k: np.ndarray) -> None:
    """Every ``top_k`` row must hold exactly the (label, index) pairs of ``labels`` (as a multiset)."""
    if top_k.min() < 0:
        raise ParseError(path, "negative label or index", field="top_k")
    base = int(max(labels[:, 1].max(), top_k[..., 1].max())) + 1
    want = np.sort(_pair_keys(labels, base))
    got = np.sort(_pair_keys(top_k, base), axis=1)
    bad = np.flatnonzero((got != want[None, :]).any(axis=1))
    if len(bad):
        raise ParseError(path, f"row {int(bad[0])} is not a reordering of the (label, index) pairs in labels",
                         field="top_k")


# -- data.json ------------------------------------------------------------------------------------
ImageIndex = Mapping[int, tuple[str, ...]]


def load_image_index(path: Path, files: ConfinedFiles = UNCONFINED) -> dict[int, tuple[str, ...]]:
    """``data.json``: location label → its image paths (relative to the data root, as stored).

    Keys are decimal labels; ``info`` (metadata) is skipped.

    Raises:
        NotFoundError: no such file. PathError: from ``files`` (read through it).
        ParseError: not UTF-8 JSON, not an object, a key that is neither a label nor ``info``, or
            a value that is not a list of strings (the field names the key).
    """
    path = Path(path)
    raw = files.read_bytes(path)
    try:
        doc = json.loads(raw.decode("utf-8-sig"))
    except UnicodeDecodeError:
        raise ParseError(path, "not UTF-8 text") from None
    except json.JSONDecodeError as e:
        raise ParseError(path, f"invalid JSON: {e.msg} (column {e.colno})", line=e.lineno) from None
    if not isinstance(doc, dict):
        raise ParseError(path, f"expected a JSON object of label -> image paths, found {type(doc).__name__}")
    index: dict[int, tuple[str, ...]] = {}
    for key, value in doc.items():
        if key in METADATA_KEYS:
            continue
        if not key.isdecimal():
            raise ParseError(path, "key is not a location label (a decimal integer) nor 'info'", field=key)
        if not isinstance(value, list) or not all(isinstance(p, str) for p in value):
            raise ParseError(path, "expected a list of image path strings", field=key)
        index[int(key)] = tuple(value)
    if not index:
        raise ParseError(path, "no location labels")
    return index


def image_path(index: ImageIndex, label: int, image: int) -> str:
    """The image path of ``(label, image index within the label)``; NotFoundError if absent."""
    paths = index.get(int(label))
    if paths is None:
        raise NotFoundError(f"location label {label} is not in data.json")
    if not 0 <= image < len(paths):
        raise NotFoundError(f"location label {label} has {len(paths)} images, no index {image}")
    return paths[image]


def check_epoch_images(epoch: Epoch, index: ImageIndex) -> None:
    """ParseError (naming the npz) if a slot's (label, index) has no image in ``index``."""
    for slot, (label, image) in enumerate(epoch.labels.tolist()):
        n = len(index.get(label, ()))
        if image >= n:
            raise ParseError(epoch.path, f"slot {slot}: label {label} image {image} is not in data.json "
                                         f"({n} images for that label)", field="labels")


# -- ranked items ---------------------------------------------------------------------------------
def ranked(epoch: Epoch, keep_twins: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Every anchor's ranking without the anchor itself.

    The anchor is the first entry of its row that carries its own (label, index) pair: its own slot
    is at distance 0, the row minimum, so any entry before it is a zero-distance twin showing the
    same image, which is indistinguishable. The k-th entry's distance is the k-th smallest of the
    row (``top_k`` is sorted by distance), so no tie order has to be guessed.

    Args:
        keep_twins: keep other slots that show the anchor's image (a batch may draw an image twice;
            in the real files some twins are at distance 0). False drops them too; the rows are
            then padded at the end with pair (−1, −1) and distance +inf.

    Returns:
        (B, B − 1, 2) int64 (label, index) pairs nearest first, and (B, B − 1) float32 distances.
    """
    b = epoch.size
    own = (epoch.top_k == epoch.labels[:, None, :]).all(axis=2)
    keep = ~own if not keep_twins else np.ones((b, b), bool)
    keep[np.arange(b), own.argmax(axis=1)] = False  # every row has its pair: checked on load
    order = np.argsort(~keep, axis=1, kind="stable")[:, : b - 1]  # kept entries first, in rank order
    pairs = np.take_along_axis(epoch.top_k, order[:, :, None], axis=1).copy()
    dist = np.take_along_axis(np.sort(epoch.distances, axis=1), order, axis=1)
    pad = ~np.take_along_axis(keep, order, axis=1)
    pairs[pad], dist[pad] = -1, np.inf
    return pairs, dist


@dataclass(frozen=True)
class RankedItem:
    """One retrieved item of an anchor's ranking.

    Attributes:
        rank: 1-based rank (the anchor itself excluded).
        label: location label; image: index within the label; path: its image path from data.json.
        distance: embedding distance to the anchor.
        is_match: shares the anchor's location label (a true positive).
    """

    rank: int
    label: int
    image: int
    path: str
    distance: float
    is_match: bool


def anchor_top_k(epoch: Epoch, index: ImageIndex, anchor: int, k: int,
                 keep_twins: bool = True) -> list[RankedItem]:
    """The first ``k`` items of slot ``anchor``'s ranking (fewer if the batch is smaller).

    ``keep_twins``: as in :func:`ranked`.

    Raises:
        NotFoundError: ``anchor`` is not a slot, or an item has no image in ``index``.
    """
    if not 0 <= anchor < epoch.size:
        raise NotFoundError(f"anchor {anchor} is not a slot of {epoch.path.name} (B = {epoch.size})")
    pairs, dist = ranked(epoch, keep_twins)
    own = int(epoch.labels[anchor, 0])
    return [RankedItem(r + 1, lab, img, image_path(index, lab, img), float(dist[anchor, r]), lab == own)
            for r, (lab, img) in enumerate(pairs[anchor, :max(k, 0)].tolist()) if lab >= 0]
