"""Training data from traversals: location classes by the existing curation, splits along the
route, evaluation sets, and an image loader with a decode cache (docs/training.md "Data").

* Classes: :func:`odoviz_server.curation.pipelines.locations` (dense Eq. 3.1 matching of every
  reference pose in each other traversal, locations of d_acc / θ_acc, classes of g₊ locations).
* Splits: the classes are cut along the reference route into contiguous blocks, train | validation |
  test, and the g₋ classes at each cut are dropped, so no place of one split is within g₋ classes
  (the negative exclusion zone) of a place of another.
* Evaluation set: classes of a split pairwise more than g₋ apart (so every other-label image is a
  proper negative, as inside a training batch), ``per_class`` images each, fixed by the seed; the
  same set at every evaluation, so the epochs compare.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from odoviz_server.curation.exports import Traversal, default_camera
from odoviz_server.curation.locations import Item, LocationClasses
from odoviz_server.errors import ConfError
from odoviz_server.model.pose_images import load_image
from odoviz_server.settings import DEFAULT_MAX_IMAGE_PIXELS
from odoviz_server.training.augment import resize


@dataclass(frozen=True)
class Split:
    """A contiguous block of classes ``[lo, hi)`` of the reference route."""

    name: str
    lo: int
    hi: int

    def __len__(self) -> int:
        return max(self.hi - self.lo, 0)

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "classes": [self.lo, self.hi], "count": len(self)}


def split_classes(n_classes: int, test_fraction: float, val_fraction: float, gap: int) -> dict[str, Split]:
    """Train, validation and test blocks of ``n_classes`` classes along the route.

    Order along the route: train first, then validation, then test (the thesis does not say which third
    is the test set). ``test = round(n·test_fraction)``, ``val = round((n − test)·val_fraction)`` (each
    at least 1 when its fraction is > 0), and ``gap`` (g₋) classes are dropped before each held-out block.

    Raises:
        ConfError: too few classes for the blocks and gaps.
    """
    n_test = _share(n_classes, test_fraction)
    n_val = _share(n_classes - n_test, val_fraction)
    gaps = gap * ((n_test > 0) + (n_val > 0))
    n_train = n_classes - n_test - n_val - gaps
    if n_train < 1:
        raise ConfError(f"splits: {n_classes} classes cannot hold {n_val} validation and {n_test} test classes "
                        f"with {gap} (g_minus) classes between blocks; use a longer route or smaller fractions")
    val_lo = n_train + (gap if n_val else 0)
    test_lo = val_lo + n_val + (gap if n_test else 0)
    return {"train": Split("train", 0, n_train), "val": Split("val", val_lo, val_lo + n_val),
            "test": Split("test", test_lo, test_lo + n_test)}


def _share(n: int, fraction: float) -> int:
    return 0 if fraction <= 0 else max(1, int(round(n * fraction)))


def subset(classes: LocationClasses, split: Split) -> LocationClasses:
    """The classes of ``split`` as their own LocationClasses (position ``k`` = class ``split.lo + k``), so
    the batch sampler's separation rule (|cᵢ − cⱼ| > g₋, by position) still holds."""
    return LocationClasses(classes.classes[split.lo:split.hi], classes.g_plus, classes.n_locations,
                           classes.n_traversals)


def with_images(classes: LocationClasses) -> LocationClasses:
    """``classes`` keeping only items that have an image path (poses without one cannot be trained on)."""
    kept = tuple(type(c)(c.index, c.locations, tuple(i for i in c.items if i.image is not None))
                 for c in classes.classes)
    return LocationClasses(kept, classes.g_plus, classes.n_locations, classes.n_traversals)


@dataclass(frozen=True)
class EvalSet:
    """A fixed evaluation set: ``items`` with their class ``labels`` (absolute class indices)."""

    name: str
    labels: np.ndarray
    items: tuple[Item, ...]

    def __len__(self) -> int:
        return len(self.items)


def evaluation_set(name: str, classes: LocationClasses, split: Split, g_minus: int, max_classes: int,
                   per_class: int, seed: int) -> EvalSet | None:
    """Classes of ``split`` pairwise more than ``g_minus`` apart (evenly spread along the split, at
    most ``max_classes``) with ``per_class`` images each, drawn with a Generator seeded by ``seed``.
    None when fewer than 2 such classes have ``per_class`` images."""
    rng = np.random.default_rng([seed, 7919])
    eligible = [c for c in range(split.lo, split.hi) if len(classes[c]) >= per_class]
    chosen: list[int] = []
    for c in eligible:
        if not chosen or c - chosen[-1] > g_minus:
            chosen.append(c)
    if len(chosen) > max_classes:
        chosen = [chosen[int(k)] for k in np.linspace(0, len(chosen) - 1, max_classes).round().astype(int)]
    if len(chosen) < 2:
        return None
    items: list[Item] = []
    labels: list[int] = []
    for c in chosen:
        picks = sorted(rng.choice(len(classes[c]), per_class, replace=False).tolist())
        items += [classes[c].items[k] for k in picks]
        labels += [c] * per_class
    return EvalSet(name, np.array(labels, np.int64), tuple(items))


@dataclass(frozen=True)
class Sources:
    """How to read each traversal's images: absolute path of an item's image, Bayer pattern, and the
    most pixels an image may have to be decoded (``Settings.max_image_pixels``; more: LimitError)."""

    data_root: Path
    bayer: tuple[str | None, ...]  # per traversal index
    max_pixels: int = DEFAULT_MAX_IMAGE_PIXELS

    def path(self, item: Item) -> Path:
        if item.image is None:
            raise ConfError(f"pose {item.pose} of traversal {item.traversal} has no image")
        p = Path(item.image)
        return p if p.is_absolute() else self.data_root / p

    def pattern(self, item: Item) -> str | None:
        return self.bayer[item.traversal]


def bayer_patterns(traversals: Sequence[Traversal], camera: str | None) -> tuple[str | None, ...]:
    """The Bayer pattern of each traversal's camera (None for colour or grey images)."""
    out = []
    for t in traversals:
        cam = default_camera(t, camera)
        out.append(getattr(t.parser, "bayer_patterns", {}).get(cam) if cam else None)
    return tuple(out)


class ImageLoader:
    """Decodes images and resizes them to a working size, remembering up to ``max_bytes`` of them.

    The working size is the network input times ``scale`` (augmentation crops from it, so the crop
    keeps detail); the thesis resized to 960×540 for a 240×135 input (scale 4), we default to 2
    (docs/decisions.md). Decoding runs on ``workers`` threads (OpenCV releases the GIL).

    Args:
        sources: where the images are. size: network input (W, H). scale: working size factor ≥ 1.
    """

    def __init__(self, sources: Sources, size: tuple[int, int], scale: float = 2.0, workers: int = 0,
                 max_bytes: int = 512 << 20) -> None:
        self.sources, self.size = sources, size
        self.work_size = (max(1, int(round(size[0] * scale))), max(1, int(round(size[1] * scale))))
        self.max_bytes, self.bytes = max_bytes, 0
        self._cache: OrderedDict[str, np.ndarray] = OrderedDict()
        self._lock = threading.Lock()
        self._pool = ThreadPoolExecutor(workers) if workers > 0 else None
        self.decode_s = 0.0

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True)

    def working(self, item: Item) -> np.ndarray:
        """(h, w, 3) uint8 RGB image of ``item`` at the working size (cached)."""
        import time

        key = str(self.sources.path(item))
        with self._lock:
            hit = self._cache.get(key)
            if hit is not None:
                self._cache.move_to_end(key)
                return hit
        start = time.perf_counter()
        image = resize(load_image(Path(key), self.sources.pattern(item), self.sources.max_pixels), self.work_size)
        with self._lock:
            self.decode_s += time.perf_counter() - start
            if key not in self._cache:
                self._cache[key] = image
                self.bytes += image.nbytes
                while self.bytes > self.max_bytes and self._cache:
                    self.bytes -= self._cache.popitem(last=False)[1].nbytes
        return image

    def many(self, items: Sequence[Item]) -> list[np.ndarray]:
        """Working images of ``items`` in order (in parallel when there are workers)."""
        if self._pool is None:
            return [self.working(i) for i in items]
        return list(self._pool.map(self.working, items))

    def batch(self, items: Sequence[Item], transform: Callable[[np.ndarray], np.ndarray] | None = None) -> np.ndarray:
        """(b, 3, H, W) float32 in [0, 1] of ``items`` at the input size, each through ``transform``
        (e.g. augmentation; default: resize)."""
        images = self.many(items)
        shaped = [transform(im) if transform else resize(im, self.size) for im in images]
        return np.ascontiguousarray(np.stack(shaped).transpose(0, 3, 1, 2), np.float32) / np.float32(255.0)
