"""Discretising a reference trajectory into locations and location classes, and the online batch
sampler that draws training batches from them (docs/methods.md §4, thesis ch. 4).

* **Locations**: walk the reference's valid poses accumulating distance ``d_acc`` and absolute heading
  change ``θ_acc``; start a new location when ``d_acc > d_loc`` **or** ``θ_acc > θ_loc`` (strict for
  both, as §4 states; Algorithm 1 keeps a pose at ``d_acc ≥ τ_d``), resetting both. The pose that
  crosses a threshold is the first pose of the new location.
* **Location classes**: ``g₊`` consecutive locations form a class (class ``c`` holds locations
  ``c·g₊ … c·g₊ + g₊ − 1``). A class holds the reference images of its poses plus their matches in
  the other traversals (dense correspondences, Eq. 3.1).
* **Separation**: two classes may share a batch (be negatives for each other) iff ``|cᵢ − cⱼ| > g₋``.
  That is our reading of "at least g₋ apart": the ``g₋`` neighbouring classes on either side are
  forbidden. With the thesis's 1 m locations, ``g₊ = 10`` and ``g₋ = 5``, classes 6 apart have at least
  5 whole classes (50 locations, about 50 m along the route) between their nearest poses, which is the
  "negatives at least 50 m away" of §4. Separation is along the reference route: a journey that
  revisits a place puts it in two far-apart classes (the thesis's scheme shares this limitation).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass

import numpy as np

from odoviz_server.curation.matching import Matches
from odoviz_server.curation.sampling import Steps, steps_of
from odoviz_server.errors import ConfError
from odoviz_server.model.trajectory import Trajectory

#: (traversal index, pose position) -> image path (str) or None; traversal 0 is the reference.
ImagePathFn = Callable[[int, int], str | None]


# -- locations (docs/methods.md §4) --------------------------------------------------------------
def discretise(reference: Trajectory, d_loc_m: float = 1.0, theta_loc_deg: float = 15.0,
               ground_axes: tuple[int, int] | None = None) -> np.ndarray:
    """Location id of every pose of ``reference``.

    Args:
        reference: the reference traversal.
        d_loc_m: distance threshold d_loc, metres (≥ 0; ∞ = never by distance).
        theta_loc_deg: heading-change threshold θ_loc, degrees (≥ 0; ∞ = never by angle).
        ground_axes: ground-plane axes when the trajectory has no GPS (KITTI: ``(0, 2)``); None (the
            default): the trajectory's ``meta.ground_axes``.
    Returns:
        (N,) int64: 0, 1, … along the valid poses (non-decreasing), −1 for invalid poses.
    """
    check_location_thresholds(d_loc_m, theta_loc_deg)
    steps = steps_of(reference, reference.meta.ground_axes if ground_axes is None else ground_axes)
    ids = np.full(len(reference), -1, np.int64)
    ids[steps.poses] = location_steps(steps, d_loc_m, theta_loc_deg)
    return ids


def location_steps(steps: Steps, d_loc_m: float, theta_loc_deg: float) -> np.ndarray:
    """(M,) int64 location id of each of ``steps``' poses (see :func:`discretise`).

    As in ``sampling.sample_steps``: both accumulators reset together, so the start of the location
    after the one starting at ``i`` is the first ``j`` whose prefix sums exceed those at ``i`` by a
    threshold — one ``searchsorted`` per accumulator for every ``i``, then a walk over the K starts.
    """
    m = len(steps)
    if m == 0:
        return np.zeros(0, np.int64)
    # side="right": first j with cum[j] > cum[i] + threshold (strict, docs/methods.md §4). With a threshold
    # ≥ 0 that j is always > i, so the walk advances.
    by_distance = np.searchsorted(steps.cum_m, steps.cum_m + d_loc_m, side="right")
    by_angle = np.searchsorted(steps.cum_deg, steps.cum_deg + theta_loc_deg, side="right")
    following = np.maximum(np.minimum(by_distance, by_angle), np.arange(1, m + 1)).tolist()
    starts = np.zeros(m, np.int64)
    i = 0
    while (i := following[i]) < m:
        starts[i] = 1
    return np.cumsum(starts)


def check_location_thresholds(d_loc_m: float, theta_loc_deg: float) -> None:
    """Raise ConfError unless both thresholds are numbers ≥ 0 (∞ allowed, NaN not)."""
    for name, value in (("d_loc_m", d_loc_m), ("theta_loc_deg", theta_loc_deg)):
        if not _is_number(value) or math.isnan(value) or value < 0:
            raise ConfError(f"locations: {name} must be a number >= 0 (or infinity), got {value!r}")


# -- location classes -------------------------------------------------------------------------------
@dataclass(frozen=True)
class Item:
    """One image of a location class.

    Attributes:
        traversal: 0 for the reference, ``t + 1`` for the ``t``-th target traversal.
        pose: 0-based position of the pose in that traversal's trajectory.
        location: the reference location it belongs to (its own, or its matched query's).
        image: image path, or None when the pose has no image for the chosen camera.
    """

    traversal: int
    pose: int
    location: int
    image: str | None


@dataclass(frozen=True)
class LocationClass:
    """Class ``index``: locations ``locations`` (consecutive) and their ``items`` (reference items
    first, sorted by location, traversal and pose)."""

    index: int
    locations: tuple[int, ...]
    items: tuple[Item, ...]

    def __len__(self) -> int:
        return len(self.items)


@dataclass(frozen=True)
class LocationClasses:
    """All classes of one reference traversal.

    Attributes:
        classes: class ``c`` at position ``c`` (classes are along the reference route).
        g_plus: locations per class.
        n_locations: number of locations.
        n_traversals: 1 + number of target traversals.
    """

    classes: tuple[LocationClass, ...]
    g_plus: int
    n_locations: int
    n_traversals: int

    def __len__(self) -> int:
        return len(self.classes)

    def __getitem__(self, c: int) -> LocationClass:
        return self.classes[c]

    def __iter__(self) -> Iterator[LocationClass]:
        return iter(self.classes)

    def sizes(self) -> np.ndarray:
        """(C,) int64 number of items per class."""
        return np.array([len(c) for c in self.classes], np.int64)


def build_location_classes(location_ids: np.ndarray, matches_per_target: Sequence[Matches],
                           image_path: ImagePathFn | None = None, g_plus: int = 10) -> LocationClasses:
    """Group locations into classes of ``g_plus`` and fill them with reference poses and their matches.

    Args:
        location_ids: (N,) int64 from :func:`discretise` (−1 = invalid pose, left out).
        matches_per_target: one ``Matches`` per target traversal whose ``queries`` are positions in the
            reference (usually all its valid poses: dense matching) and ``matches`` positions in that
            target or −1.
        image_path: ``(traversal, pose) -> path or None``; None gives items without image paths.
        g_plus: g₊, consecutive locations per class (int ≥ 1).
    """
    check_count("g_plus", g_plus, 1)
    ids = np.asarray(location_ids, np.int64)
    traversal, pose, location = _item_columns(ids, matches_per_target)
    klass = location // g_plus
    order = np.lexsort((pose, traversal, location))
    traversal, pose, location, klass = traversal[order], pose[order], location[order], klass[order]
    n_locations = int(ids.max()) + 1 if ids.size and ids.max() >= 0 else 0
    n_classes = -(-n_locations // g_plus)
    bounds = np.searchsorted(klass, np.arange(n_classes + 1))
    images = [image_path(int(t), int(p)) if image_path else None for t, p in zip(traversal, pose, strict=True)]
    classes = []
    for c in range(n_classes):
        lo, hi = int(bounds[c]), int(bounds[c + 1])
        items = tuple(Item(int(traversal[k]), int(pose[k]), int(location[k]), images[k]) for k in range(lo, hi))
        locs = tuple(range(c * g_plus, min((c + 1) * g_plus, n_locations)))
        classes.append(LocationClass(c, locs, items))
    return LocationClasses(tuple(classes), g_plus, n_locations, 1 + len(matches_per_target))


def _item_columns(ids: np.ndarray, matches_per_target: Sequence[Matches]
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(traversal, pose, location) int64 columns of every item, unsorted."""
    ref = np.flatnonzero(ids >= 0)
    columns = [(np.zeros(len(ref), np.int64), ref, ids[ref])]
    for t, m in enumerate(matches_per_target):
        queries, matched = np.asarray(m.queries, np.int64), np.asarray(m.matches, np.int64)
        if queries.shape != matched.shape or (queries.size and (queries.min() < 0 or queries.max() >= len(ids))):
            raise ConfError(f"locations: matches of target {t} do not refer to the reference's poses")
        keep = (matched >= 0) & (ids[queries] >= 0)
        columns.append((np.full(int(keep.sum()), t + 1, np.int64), matched[keep], ids[queries[keep]]))
    return tuple(np.concatenate(col) for col in zip(*columns, strict=True))  # type: ignore[return-value]


# -- online batches -------------------------------------------------------------------------------
@dataclass(frozen=True)
class Batch:
    """One training batch of L classes × n_s items (b = L·n_s images).

    Attributes:
        classes: (L,) int64 class indices, pairwise more than g₋ apart.
        scheduled: (L,) bool: True where this batch is the class's one appearance of the epoch; False
            for a *filler*, a class already scheduled this epoch that tops up a late batch to L classes.
        labels: (b,) int64 class index of each image (n_s consecutive entries per class).
        item_indices: (b,) int64 position of each image in its class's ``items``.
        items: the b items themselves.
    """

    classes: np.ndarray
    scheduled: np.ndarray
    labels: np.ndarray
    item_indices: np.ndarray
    items: tuple[Item, ...]

    def __len__(self) -> int:
        return len(self.items)


class BatchSampler:
    """Online batches of L location classes pairwise more than g₋ apart, n_s items from each.

    Eligible classes are those with at least ``n_s`` items; smaller ones are skipped (listed in
    ``skipped``): drawing with replacement would repeat an image, a positive at distance 0 that
    teaches nothing. Items are drawn without replacement.

    One epoch schedules every eligible class exactly once ("one anchor drawn from every class"):
    the classes are shuffled, and each batch takes, in that order, the unscheduled classes that keep
    the separation with those already in the batch, until it has L. Classes that conflict wait for a
    later batch. When the classes left cannot fill a batch (late in the epoch, where they tend to be
    neighbours), the batch is topped up with random *fillers*: already scheduled classes that keep the
    separation, so every batch has exactly L classes and b = L·n_s images (``Batch.scheduled`` tells
    them apart). Only when no separated filler exists at all does a batch stay smaller.

    Deterministic: epoch ``k`` with seed ``s`` always gives the same batches (numpy Generator seeded
    with ``[s, k]``). Iterating yields the batches of the current epoch (:meth:`set_epoch`);
    ``len()`` is the number of batches of that epoch.

    Args:
        classes: from :func:`build_location_classes`.
        L: classes per batch (int ≥ 2: an anchor needs negatives).
        n_s: items per class (int ≥ 2: an anchor needs a positive).
        g_minus: g₋; classes may share a batch iff ``|cᵢ − cⱼ| > g_minus`` (int ≥ 0).
        seed: int.
    Raises:
        ConfError: bad values, or fewer than L eligible classes pairwise more than g₋ apart.
    """

    def __init__(self, classes: LocationClasses, L: int = 10, n_s: int = 3, g_minus: int = 5,  # noqa: N803
                 seed: int = 0) -> None:
        check_count("L", L, 2)
        check_count("n_s", n_s, 2)
        check_count("g_minus", g_minus, 0)
        if not _is_int(seed):
            raise ConfError(f"batches: seed must be an integer, got {seed!r}")
        self.classes, self.L, self.n_s, self.g_minus, self.seed = classes, L, n_s, g_minus, seed
        sizes = classes.sizes()
        self.eligible = np.flatnonzero(sizes >= n_s).astype(np.int64)
        self.skipped = np.flatnonzero(sizes < n_s).astype(np.int64)
        most = max_separated(self.eligible, g_minus)
        if most < L:
            raise ConfError(f"batches: only {most} of {len(self.eligible)} classes with >= {n_s} items are "
                            f"pairwise more than g_minus={g_minus} apart; L={L} cannot be met")
        self.epoch = 0
        self._plans: dict[int, list[Batch]] = {}

    @property
    def batch_size(self) -> int:
        """b = L·n_s."""
        return self.L * self.n_s

    def set_epoch(self, epoch: int) -> None:
        """Make iteration and ``len()`` refer to epoch ``epoch`` (int ≥ 0)."""
        check_count("epoch", epoch, 0)
        self.epoch = epoch

    def __len__(self) -> int:
        return len(self.batches(self.epoch))

    def __iter__(self) -> Iterator[Batch]:
        return iter(self.batches(self.epoch))

    def batches(self, epoch: int) -> list[Batch]:
        """The batches of ``epoch`` (computed once, then remembered)."""
        if epoch not in self._plans:
            self._plans = {epoch: self._plan(epoch)}  # keep only the latest epoch
        return self._plans[epoch]

    def _plan(self, epoch: int) -> list[Batch]:
        rng = np.random.default_rng([self.seed, epoch])
        pending = rng.permutation(self.eligible).tolist()
        out = []
        while pending:
            chosen, pending = self._take(pending)
            fillers = self._fillers(chosen, rng)
            members = np.array(chosen + fillers, np.int64)
            scheduled = np.arange(len(members)) < len(chosen)
            out.append(self._draw(members, scheduled, rng))
        return out

    def _take(self, pending: list[int]) -> tuple[list[int], list[int]]:
        """Up to L classes of ``pending`` (in order) pairwise separated; and the rest, in order."""
        chosen: list[int] = []
        rest: list[int] = []
        for k, c in enumerate(pending):
            if all(abs(c - x) > self.g_minus for x in chosen):
                chosen.append(c)
                if len(chosen) == self.L:
                    return chosen, rest + pending[k + 1:]
            else:
                rest.append(c)
        return chosen, rest

    def _fillers(self, chosen: list[int], rng: np.random.Generator) -> list[int]:
        """Random eligible classes keeping the separation with ``chosen`` until there are L."""
        fillers: list[int] = []
        members = list(chosen)
        while len(members) < self.L:
            gaps = np.abs(self.eligible[:, None] - np.array(members)[None, :])
            free = self.eligible[(gaps > self.g_minus).all(axis=1)]
            if not len(free):
                break
            pick = int(rng.choice(free))
            fillers.append(pick)
            members.append(pick)
        return fillers

    def _draw(self, members: np.ndarray, scheduled: np.ndarray, rng: np.random.Generator) -> Batch:
        """n_s items without replacement from each class of ``members``."""
        picks = [rng.choice(len(self.classes[int(c)]), self.n_s, replace=False) for c in members]
        item_indices = np.concatenate(picks).astype(np.int64)
        labels = np.repeat(members, self.n_s)
        items = tuple(self.classes[int(c)].items[int(i)] for c, i in zip(labels, item_indices, strict=True))
        return Batch(members, scheduled, labels, item_indices, items)


def max_separated(classes: np.ndarray, g_minus: int) -> int:
    """Size of the largest subset of ``classes`` (int indices) pairwise more than ``g_minus`` apart:
    greedy from the smallest is optimal (interval scheduling)."""
    count, last = 0, -math.inf
    for c in np.sort(np.asarray(classes)).tolist():
        if c - last > g_minus:
            count, last = count + 1, c
    return count


def triplet_counts(labels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(b,) positives and (b,) negatives per anchor of a batch with class ``labels`` (b,)."""
    same = np.asarray(labels)[:, None] == np.asarray(labels)[None, :]
    return same.sum(axis=1) - 1, (~same).sum(axis=1)


def check_count(name: str, value: object, minimum: int) -> None:
    """Raise ConfError unless ``value`` is an int (not bool) ≥ ``minimum``."""
    if not _is_int(value) or value < minimum:  # type: ignore[operator]
        raise ConfError(f"locations: {name} must be an integer >= {minimum}, got {value!r}")


def _is_int(value: object) -> bool:
    return isinstance(value, int | np.integer) and not isinstance(value, bool)


def _is_number(value: object) -> bool:
    return isinstance(value, int | float | np.integer | np.floating) and not isinstance(value, bool)
