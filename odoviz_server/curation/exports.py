"""Export records: JSON files a data loader reads directly, each carrying the provenance needed to
reproduce it (docs/exports.md).

Three kinds (docs/methods.md §2–§4): ``sampled_poses`` (adaptive sampling of one traversal),
``correspondences`` (matches of a reference's queries in other traversals, Eq. 3.1, with the original
tool's ``classes_and_imagePaths`` form) and ``location_classes`` (training classes, §4). Every record
is a plain JSON-able dict::

    {"kind": ..., "format_version": 1, "provenance": {...}, ...payload}

The builders take plain inputs (trajectories, parser classes, confs, paths, index arrays, Matches), no
web objects, so the API and the CLI share them. Paths are written relative to ``base`` (the data
root) when inside it and absolute otherwise; with ``base=None`` every path is absolute.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import orjson

from odoviz_server import __version__
from odoviz_server.curation.locations import ImagePathFn, Item, LocationClass, LocationClasses
from odoviz_server.curation.matching import Matches
from odoviz_server.errors import ConfError, NotFoundError, ParseError
from odoviz_server.io.atomic import write_atomic
from odoviz_server.model.parser_base import Parser
from odoviz_server.model.trajectory import Trajectory, check_positions

#: Bump when the layout of a record changes; :func:`read_export` refuses other versions.
FORMAT_VERSION = 1
KINDS = ("sampled_poses", "correspondences", "location_classes")


@dataclass(frozen=True)
class Traversal:
    """One loaded trajectory and how it was loaded (what provenance needs).

    Attributes:
        trajectory: the poses.
        parser: the Parser class that read it.
        conf: the resolved parser conf.
        path: the file it was read from.
    """

    trajectory: Trajectory
    parser: type[Parser]
    conf: Mapping[str, Any]
    path: Path

    @classmethod
    def of(cls, loaded: Any) -> Traversal:
        """From a ``store.LoadedTrajectory`` (or anything with the same four attributes)."""
        return cls(loaded.trajectory, loaded.parser, loaded.conf, Path(loaded.path))



# -- paths and provenance ------------------------------------------------------------------------
def export_path(path: Path | str | None, base: Path | None) -> str | None:
    """``path`` as written in exports: ``/``-separated relative to ``base`` when inside it, else absolute."""
    if path is None:
        return None
    path = Path(path)
    if base is not None:
        base = Path(base)
        for b in (base, base.resolve()):
            for p in (path, path.resolve()):
                if p.is_relative_to(b):
                    return p.relative_to(b).as_posix()
    return path.resolve().as_posix()


def default_camera(traversal: Traversal, camera: str | None = None) -> str | None:
    """``camera`` when given, else the trajectory's first camera (None when it has no images)."""
    if camera is not None:
        return camera
    return traversal.trajectory.cameras[0] if traversal.trajectory.cameras else None


def image_paths(traversals: Sequence[Traversal], cameras: Sequence[str | None], base: Path | None) -> ImagePathFn:
    """``(traversal index, pose position) -> export path or None`` through each parser's ``image_path``."""
    parsers = [t.parser() for t in traversals]

    def path_of(t: int, pose: int) -> str | None:
        camera = cameras[t]
        if camera is None:
            return None
        return export_path(parsers[t].image_path(traversals[t].trajectory, pose, camera), base)

    return path_of


def traversal_provenance(traversal: Traversal, base: Path | None, camera: str | None) -> dict[str, Any]:
    """Where one traversal came from: file, parser (name, version, conf), source files, camera."""
    meta = traversal.trajectory.meta
    return {
        "source": export_path(traversal.path, base),
        "source_files": [export_path(f, base) for f in meta.source_files],
        "parser": traversal.parser.name,
        "parser_version": traversal.parser.version,
        "conf": jsonable(dict(traversal.conf)),
        "dataset": meta.dataset,
        "frame": meta.frame,
        "poses": len(traversal.trajectory),
        "camera": camera,
    }


def provenance(traversals: Sequence[Traversal], cameras: Sequence[str | None], parameters: Mapping[str, Any],
               base: Path | None) -> dict[str, Any]:
    """The provenance block: traversals (0 = reference), every parameter, versions, UTC time."""
    return {
        "odoviz_server_version": __version__,
        "created_utc": datetime.now(UTC).isoformat(timespec="seconds").replace("+00:00", "Z"),
        "paths": "absolute" if base is None else "relative to the data root where inside it, else absolute",
        "traversals": [traversal_provenance(t, base, c) for t, c in zip(traversals, cameras, strict=True)],
        "parameters": jsonable(dict(parameters)),
    }


def _record(kind: str, prov: dict[str, Any], payload: dict[str, Any]) -> dict[str, Any]:
    # jsonable: NaN (e.g. positions of invalid poses) become null now, so the record equals its file.
    return jsonable({"kind": kind, "format_version": FORMAT_VERSION, "provenance": prov, **payload})


# -- sampled poses (docs/methods.md §2) ----------------------------------------------------------
def sampled_poses_record(traversal: Traversal, indices: np.ndarray, parameters: Mapping[str, Any],
                         base: Path | None = None) -> dict[str, Any]:
    """The kept poses ``indices`` ((K,) positions in the trajectory) with their images per camera.

    Args:
        parameters: the sampling settings used, e.g. ``{"every_m": 12.0, "every_deg": 15.0}``.
    """
    traj = traversal.trajectory
    indices = check_positions(indices, len(traj), "exports: indices")
    cameras = traj.cameras
    parser = traversal.parser()
    poses = [_pose(traj, i) | {"images": {cam: export_path(parser.image_path(traj, i, cam), base)
                                          for cam in cameras}}
             for i in indices.tolist()]
    prov = provenance([traversal], [default_camera(traversal)], parameters, base)
    return _record("sampled_poses", prov, {"cameras": cameras, "count": len(poses), "total_poses": len(traj),
                                           "poses": poses})


def _pose(traj: Trajectory, i: int) -> dict[str, Any]:
    """One pose's fields (position ``i`` in ``traj``): JSON-ready, None where absent."""
    gps = traj.gps_lla[i].tolist() if traj.gps_lla is not None else None
    return {
        "index": i,
        "source_index": int(traj.indices[i]),
        "timestamp_s": float(traj.timestamps_s[i]),
        "timestamp_us": int(traj.timestamps_us[i]) if traj.timestamps_us is not None else None,
        "position_m": traj.positions_xyz_m[i].tolist(),
        "gps": None if gps is None else {"lat": gps[0], "lon": gps[1], "alt": gps[2]},
        "heading_deg": float(traj.headings_deg[i]) if traj.headings_deg is not None else None,
        "valid": bool(traj.valid[i]),
    }


# -- correspondences (docs/methods.md §3) --------------------------------------------------------
def correspondences_record(reference: Traversal, targets: Sequence[Traversal], matches: Sequence[Matches],
                           parameters: Mapping[str, Any], base: Path | None = None,
                           camera: str | None = None) -> dict[str, Any]:
    """Matches of the reference's queries in each target traversal.

    Two forms of the same result:
        * ``classes_and_imagePaths``: ``{str(query position): [query image, match image, …]}``, one
          match image per target that matched, in target order; only queries with at least one match.
          This is the original tool's file. An entry is null where a pose has no image.
        * ``queries``: every query with its matches (target, match position, Δd, Δθ, β*, loss, image).

    Args:
        matches: one ``Matches`` per target, all over the same queries.
        parameters: sampling and matching settings used.
        camera: images of this camera for every traversal; default each trajectory's first camera.
    """
    if len(matches) != len(targets):
        raise ConfError(f"exports: {len(matches)} Matches for {len(targets)} target traversals")
    queries = check_positions(matches[0].queries if matches else np.zeros(0, np.int64),
                              len(reference.trajectory), "exports: queries")
    if any(not np.array_equal(m.queries, queries) for m in matches):
        raise ConfError("exports: every target's Matches must have the same queries")
    traversals = [reference, *targets]
    cameras = [default_camera(t, camera) for t in traversals]
    path_of = image_paths(traversals, cameras, base)
    entries = [_query_entry(reference.trajectory, targets, matches, k, q, path_of)
               for k, q in enumerate(queries.tolist())]
    classes = {str(e["query"]): [e["image"], *(m["image"] for m in e["matches"])] for e in entries if e["matches"]}
    matched = [int(np.count_nonzero(np.asarray(m.matches) >= 0)) for m in matches]
    prov = provenance(traversals, cameras, parameters, base)
    return _record("correspondences", prov, {"query_count": len(entries), "matched_per_target": matched,
                                             "classes_and_imagePaths": classes, "queries": entries})


def _query_entry(ref: Trajectory, targets: Sequence[Traversal], matches: Sequence[Matches], k: int, q: int,
                 path_of: ImagePathFn) -> dict[str, Any]:
    """Query ``k`` (position ``q`` in the reference) with its matches in every target."""
    found = []
    for t, m in enumerate(matches):
        j = int(m.matches[k])
        if j < 0:
            continue
        found.append({"target": t, "match": j, "source_index": int(targets[t].trajectory.indices[j]),
                      "timestamp_s": float(targets[t].trajectory.timestamps_s[j]),
                      "delta_m": float(m.delta_m[k]), "delta_deg": float(m.delta_deg[k]),
                      "beta_star": float(m.beta_star[k]), "loss": float(m.loss[k]), "image": path_of(t + 1, j)})
    return {"query": q, "source_index": int(ref.indices[q]), "timestamp_s": float(ref.timestamps_s[q]),
            "image": path_of(0, q), "matches": found}


# -- location classes (docs/methods.md §4) -------------------------------------------------------
def location_classes_record(reference: Traversal, targets: Sequence[Traversal], location_ids: np.ndarray,
                            classes: LocationClasses, parameters: Mapping[str, Any],
                            base: Path | None = None, cameras: Sequence[str | None] | None = None) -> dict[str, Any]:
    """Location classes with their items (image paths already in ``classes``' items).

    Args:
        location_ids: (N,) int64 location of every reference pose (−1 = invalid).
        classes: from ``locations.build_location_classes`` (items' traversal 0 = reference).
        parameters: discretisation, class and matching settings used.
        cameras: the camera of each traversal the item images are of (for provenance).
    """
    traversals = [reference, *targets]
    cameras = list(cameras) if cameras is not None else [default_camera(t) for t in traversals]
    out = [{"class": c.index, "locations": list(c.locations),
            "items": [{"traversal": i.traversal, "pose": i.pose, "location": i.location, "image": i.image}
                      for i in c.items]} for c in classes]
    prov = provenance(traversals, cameras, parameters, base)
    return _record("location_classes", prov, {
        "g_plus": classes.g_plus, "n_locations": classes.n_locations, "n_classes": len(classes),
        "location_ids": np.asarray(location_ids, np.int64).tolist(), "classes": out})


def classes_from_record(record: Mapping[str, Any]) -> LocationClasses:
    """The :class:`LocationClasses` of a ``location_classes`` record (to build a BatchSampler from a file)."""
    if record.get("kind") != "location_classes":
        raise ConfError(f"exports: expected a location_classes record, got {record.get('kind')!r}")
    classes = tuple(LocationClass(c["class"], tuple(c["locations"]),
                                  tuple(Item(i["traversal"], i["pose"], i["location"], i["image"]) for i in c["items"]))
                    for c in record["classes"])
    n_traversals = len(record["provenance"]["traversals"])
    return LocationClasses(classes, record["g_plus"], record["n_locations"], n_traversals)


# -- files ------------------------------------------------------------------------------------------
def dumps(record: Mapping[str, Any]) -> bytes:
    """Record -> JSON bytes (numpy values serialised; NaN and infinity become null)."""
    return orjson.dumps(record, option=orjson.OPT_SERIALIZE_NUMPY | orjson.OPT_INDENT_2)


def write_export(path: Path, record: Mapping[str, Any]) -> None:
    """Write ``record`` to ``path`` atomically (temp file in the same folder, then rename)."""
    write_atomic(Path(path), dumps(record))


def read_export(path: Path) -> dict[str, Any]:
    """Read an export; ParseError unless it is a record of a known kind and this format version."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise NotFoundError(f"{path}: no such file") from None
    try:
        record = orjson.loads(data)
    except orjson.JSONDecodeError as e:
        raise ParseError(path, f"not JSON: {e}") from None
    if not isinstance(record, dict):
        raise ParseError(path, "an export must be a JSON object")
    if record.get("kind") not in KINDS:
        raise ParseError(path, f"unknown kind {record.get('kind')!r} (known: {', '.join(KINDS)})", field="kind")
    if record.get("format_version") != FORMAT_VERSION:
        raise ParseError(path, f"format_version {record.get('format_version')!r} is not {FORMAT_VERSION}",
                         field="format_version")
    if not isinstance(record.get("provenance"), dict):
        raise ParseError(path, "missing provenance", field="provenance")
    return record


# -- helpers ---------------------------------------------------------------------------------------
def jsonable(value: Any) -> Any:
    """``value`` with numpy scalars/arrays as Python values, tuples as lists, NaN and ±∞ as None, so
    a record equals what reading its file back gives."""
    if isinstance(value, Mapping):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple | np.ndarray):
        return [jsonable(v) for v in (value.tolist() if isinstance(value, np.ndarray) else value)]
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, Path):
        return value.as_posix()
    return value

