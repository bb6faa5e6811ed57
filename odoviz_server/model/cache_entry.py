"""The disk cache entry of a loaded trajectory (``<key>.npz``), written once and memory-mapped on reopen.

An entry is an uncompressed zip of ``.npy`` members, as ``np.savez`` writes (``np.load`` reads it),
with three differences that make a reopen cost well under a millisecond per array:

* every member's data starts on a 64-byte boundary of the file (the local header's extra field is
  padded), so the arrays are aligned views into one read-only ``mmap`` of the file: nothing is
  read or copied until it is used;
* image names that are ``<prefix><µs timestamp><suffix>`` for every pose (RobotCar's
  ``stereo/centre/<µs>.png``) are not stored: the meta keeps the prefix and suffix, and the names
  are rebuilt from ``timestamps_us`` arithmetically (:func:`pattern_names`). The writer rebuilds
  them and stores the pattern only when the rebuild equals the names exactly (same dtype too);
* integrity is checked by a 64-bit wrapping sum of every byte before the meta member (all array
  members with their headers and padding), kept in the meta, instead of zlib's CRC-32 of each
  member: one pass of numpy's ``add.reduce`` at memory speed (about 10x faster than
  ``zlib.crc32`` here). It catches any change confined to one 64-bit word (every single flipped
  bit), which is what bit rot on disk does; the meta member itself (a few KB of JSON, written
  last) keeps its CRC-32, and each array's dtype and shape are checked against the meta too.

``allow_pickle`` is never used: object arrays are refused on read. An entry is never changed in
place (``atomic_file`` renames a new one over it), so a mapping always sees whole, unchanging data.
"""

from __future__ import annotations

import io
import json
import mmap
import os
import struct
import zipfile
import zlib
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np

from odoviz_server.errors import OdovizError
from odoviz_server.io.atomic import atomic_file
from odoviz_server.model.trajectory import PointCloud, Trajectory, TrajectoryMeta

#: Bump when the layout of cache entries changes; older entries are then rebuilt.
CACHE_FORMAT = 4  # 2: summaries carry 3D and ground-plane path lengths; 3: aligned, sums, name patterns; 4: meta up_axis, ground_axes, orientation_frame
META_ENTRY = "__meta__"
#: Trajectory arrays stored under their own names; None-able ones are simply absent when None.
ARRAY_FIELDS = ("timestamps_s", "positions_xyz_m", "timestamps_us", "orientations_wxyz", "headings_deg",
                "gps_lla", "valid", "indices")
ALIGN = 64
_PAD_ID = 0x6F64  # extra-field header id of the alignment padding ("do"); readers skip unknown ids
_MASK64 = (1 << 64) - 1


# -- write -----------------------------------------------------------------------------------------
def write_entry(target: Path, key: str, trajectory: Trajectory, summary: dict[str, Any]) -> None:
    """Write ``trajectory`` (every field) and its ``summary`` to ``target`` atomically."""
    arrays, meta = _to_arrays(trajectory)
    arrays = {name: np.ascontiguousarray(a) for name, a in arrays.items()}
    meta.update(format=CACHE_FORMAT, key=key, summary=summary,
                arrays={name: [a.dtype.str, list(a.shape)] for name, a in arrays.items()})
    with atomic_file(target, fsync=True) as f, zipfile.ZipFile(f, "w", zipfile.ZIP_STORED) as archive:
        for name, a in arrays.items():
            _write_member(archive, f, name, a)
        f.flush()
        checked = f.tell()
        # mkstemp's descriptor is open for reading too: sum what was written, as a reader will.
        meta.update(checked_bytes=checked, checksum=checksum(np.frombuffer(os.pread(f.fileno(), checked, 0), np.uint8)))
        _write_member(archive, f, META_ENTRY, np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8))


def _write_member(archive: zipfile.ZipFile, f: Any, name: str, a: np.ndarray) -> None:
    """``a`` as the stored member ``<name>.npy``, its data starting on an :data:`ALIGN` boundary."""
    info = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
    info.compress_type = zipfile.ZIP_STORED
    # Pad the local header so that the member (whose .npy header numpy pads to 64) starts aligned.
    room = (-(f.tell() + 30 + len(info.filename) + 4)) % ALIGN
    info.extra = struct.pack("<HH", _PAD_ID, room) + bytes(room)
    with archive.open(info, "w", force_zip64=a.nbytes > 1 << 30) as member:
        np.lib.format.write_array(member, a, allow_pickle=False)


def checksum(data: np.ndarray) -> int:
    """64-bit wrapping sum of the (B,) uint8 ``data`` read as little-endian uint64 words (a last
    partial word zero-padded)."""
    whole = len(data) // 8 * 8
    total = int(np.add.reduce(data[:whole].view("<u8"), dtype=np.uint64)) if whole else 0
    return (total + int.from_bytes(data[whole:].tobytes(), "little")) & _MASK64


def _to_arrays(t: Trajectory) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Every array of ``t`` under a zip-safe name, and the JSON meta that rebuilds the rest."""
    arrays = {name: getattr(t, name) for name in ARRAY_FIELDS if getattr(t, name) is not None}
    cameras = list(t.images)
    patterns: dict[str, list[str]] = {}
    digits = stamp_digits(t.timestamps_us) if t.images and t.timestamps_us is not None else None
    # Camera names may hold any character; entries are numbered and the names kept in the meta.
    for i, cam in enumerate(cameras):
        found = find_pattern(t.images[cam], t.timestamps_us, digits)
        if found is None:
            arrays[f"image_{i}"] = t.images[cam]
        else:
            patterns[str(i)] = list(found)
    if t.point_cloud is not None:
        arrays["point_cloud_xyz_m"] = t.point_cloud.xyz_m
        arrays["point_cloud_rgb"] = t.point_cloud.rgb
    return arrays, {"meta": t.meta.to_dict(), "cameras": cameras, "n": len(t), "image_patterns": patterns}


def find_pattern(names: np.ndarray, stamps_us: np.ndarray | None,
                 digits: np.ndarray | None = None) -> tuple[str, str] | None:
    """(prefix, suffix) such that :func:`pattern_names` of ``stamps_us`` equals ``names`` exactly
    (values and dtype), or None. ``digits``: :func:`stamp_digits` of the stamps, if at hand."""
    if stamps_us is None or len(names) == 0:
        return None
    first, stamp = str(names[0]), str(int(stamps_us[0]))
    at = first.find(stamp)
    if at < 0:
        return None
    prefix, suffix = first[:at], first[at + len(stamp):]
    rebuilt = pattern_names(prefix, stamps_us, suffix, digits)
    if rebuilt.dtype != names.dtype or not np.array_equal(rebuilt, names):
        return None
    return prefix, suffix


# -- names from stamps -------------------------------------------------------------------------------
@lru_cache(maxsize=1)
def _four_digits() -> np.ndarray:
    """(10000, 4) uint32 code points of 0000..9999."""
    return (np.arange(10_000)[:, None] // np.array([1000, 100, 10, 1]) % 10 + ord("0")).astype(np.uint32)


def _codes(text: str) -> np.ndarray:
    return np.frombuffer(text.encode("utf-32-le"), dtype="<u4")


def stamp_digits(stamps_us: np.ndarray) -> np.ndarray | None:
    """(N, D) uint32 code points of the decimal digits of (N,) int64 stamps that all have D digits
    (1 <= D <= 16: RobotCar's µs have 16), or None when they differ in length or lie outside.

    One int64 split into 8-digit halves, then int32 divisions into 4-digit groups and one lookup
    in a table of "0000".."9999": several times faster than ``astype(str)`` (docs/benchmarks.md).
    """
    v = np.asarray(stamps_us, np.int64)
    if not len(v):
        return None
    width = len(str(int(v[0])))
    if v.min() < 10 ** (width - 1) or v.max() >= 10**width or width > 16 or v.min() < 0:
        return None
    # floor_divide by a constant is several times faster in numpy than divmod or remainder.
    hi = v // 10**8
    halves = (hi.astype(np.int32), (v - hi * 10**8).astype(np.int32))
    groups = np.empty((len(v), 4), np.int32)
    for k, half in enumerate(halves):
        upper = half // 10_000
        groups[:, 2 * k] = upper
        groups[:, 2 * k + 1] = half - upper * 10_000
    # np.take, not fancy indexing: the same gather, several times faster for (N*4,) rows.
    return np.take(_four_digits(), groups.reshape(-1), axis=0).reshape(len(v), 16)[:, 16 - width:]


def pattern_names(prefix: str, stamps_us: np.ndarray, suffix: str, digits: np.ndarray | None = None) -> np.ndarray:
    """(N,) str ``f"{prefix}{stamp}{suffix}"`` of the (N,) int64 ``stamps_us``, read-only.

    Args:
        digits: ``stamp_digits(stamps_us)`` when already at hand (several cameras share the stamps).
    When the stamps all have the same number of digits, the code points are written straight into
    the array's buffer; otherwise ``astype(str)`` and string concatenation build the same names.
    """
    v = np.asarray(stamps_us, np.int64)
    if digits is None:
        digits = stamp_digits(v)
    if digits is None:
        out = np.strings.add(prefix, np.strings.add(v.astype(np.str_), suffix))
    else:
        p, d = len(prefix), digits.shape[1]
        codes = np.empty((len(v), p + d + len(suffix)), np.uint32)
        codes[:] = _codes(prefix + "0" * d + suffix)  # one broadcast row: faster than three column blocks
        codes[:, p:p + d] = digits
        out = codes.view(f"<U{codes.shape[1]}").reshape(len(v))
    out.flags.writeable = False
    return out


# -- read ------------------------------------------------------------------------------------------
def read_entry(source: Path, key: str) -> tuple[Trajectory, dict[str, Any]]:
    """The trajectory and summary stored in ``source``, its arrays read-only views into a memory
    map of the file; raises on anything unexpected (wrong format or key, damage)."""
    with open(source, "rb") as f:
        mapped = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)  # ValueError for an empty file
        with zipfile.ZipFile(f) as archive:
            infos = archive.infolist()
    members = {info.filename: _member_span(mapped, info) for info in infos}
    meta_span = members.pop(f"{META_ENTRY}.npy", None)
    if meta_span is None:
        raise OdovizError("cache entry has no meta member")
    start, size, crc = meta_span
    if zlib.crc32(memoryview(mapped)[start:start + size]) != crc:
        raise OdovizError("cache entry meta: CRC mismatch")
    meta = json.loads(_npy_view(mapped, start, size).tobytes().decode())
    if meta.get("format") != CACHE_FORMAT or meta.get("key") != key:
        raise OdovizError(f"cache entry {source.name} has format {meta.get('format')} for key {meta.get('key')}")
    checked = meta["checked_bytes"]
    meta_header = next(i.header_offset for i in infos if i.filename == f"{META_ENTRY}.npy")
    if checked != meta_header or checksum(np.frombuffer(mapped, np.uint8, count=checked)) != meta["checksum"]:
        raise OdovizError("cache entry: checksum mismatch")
    expected = meta["arrays"]
    if set(members) != {f"{name}.npy" for name in expected}:
        raise OdovizError("cache entry members differ from its meta")
    # The checksum covered every array member, headers included, so the dtype and shape the meta
    # gives are those of the headers: no need to parse each header (ast.literal_eval) again.
    arrays = {}
    for name, (dtype, shape) in expected.items():
        start, size, _ = members[f"{name}.npy"]
        arrays[name] = _data_view(mapped, start, size, np.dtype(dtype), tuple(shape))
    return _from_arrays(arrays, meta), meta["summary"]


def _member_span(blob: Any, info: zipfile.ZipInfo) -> tuple[int, int, int]:
    """(data start, size, CRC-32) of a stored ``.npy`` member inside ``blob``."""
    if info.compress_type != zipfile.ZIP_STORED or not info.filename.endswith(".npy"):
        raise OdovizError(f"unexpected member {info.filename!r} in cache entry")
    if blob[info.header_offset:info.header_offset + 4] != b"PK\x03\x04":
        raise OdovizError(f"member {info.filename!r}: bad local header")
    name_len, extra_len = struct.unpack_from("<HH", blob, info.header_offset + 26)
    start = info.header_offset + 30 + name_len + extra_len
    if start + info.file_size > len(blob):
        raise OdovizError(f"member {info.filename!r} runs past the end of the entry")
    return start, info.file_size, info.CRC


def _header_end(blob: Any, start: int, size: int) -> int:
    """Length of the ``.npy`` header (magic, version, length, dict) at ``blob[start:]``."""
    magic = bytes(blob[start:start + 12])
    if len(magic) < 10 or magic[:6] != b"\x93NUMPY":
        raise OdovizError("not a .npy member")
    end = 10 + struct.unpack_from("<H", magic, 8)[0] if magic[6] == 1 else 12 + struct.unpack_from("<I", magic, 8)[0]
    if end > size:
        raise OdovizError(".npy header runs past its member")
    return int(end)


def _data_view(blob: Any, start: int, size: int, dtype: np.dtype, shape: tuple[int, ...]) -> np.ndarray:
    """Read-only C-order view of the data of the ``.npy`` member at ``blob[start:start + size]``."""
    if dtype.hasobject:
        raise OdovizError("object arrays are not allowed in cache entries")
    offset = _header_end(blob, start, size)
    count = int(np.prod(shape, dtype=np.int64))
    if offset + count * dtype.itemsize != size:
        raise OdovizError("array data does not fill its member")
    flat = np.frombuffer(blob, dtype=dtype, count=count, offset=start + offset)
    flat.flags.writeable = False  # a read-only mmap gives read-only views already; say so anyway
    return flat.reshape(shape)


def _npy_view(blob: Any, start: int, size: int) -> np.ndarray:
    """The ``.npy`` array stored in ``blob[start:start + size]``, as a read-only view (no copy)."""
    header_end = _header_end(blob, start, size)
    head = io.BytesIO(bytes(blob[start:start + header_end]))
    version = np.lib.format.read_magic(head)
    reader = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
    shape, fortran, dtype = reader(head)
    if dtype.hasobject:
        raise OdovizError("object arrays are not allowed in cache entries")
    count = int(np.prod(shape, dtype=np.int64))
    if header_end + count * dtype.itemsize > size:
        raise OdovizError("array data runs past the end of its member")
    flat = np.frombuffer(blob, dtype=dtype, count=count, offset=start + header_end)
    flat.flags.writeable = False
    return flat.reshape(shape, order="F" if fortran else "C")


def _from_arrays(arrays: dict[str, np.ndarray], meta: dict[str, Any]) -> Trajectory:
    """Inverse of :func:`_to_arrays`; the Trajectory constructor re-validates every shape."""
    m = meta["meta"]
    origin = m.get("origin_lla")
    traj_meta = TrajectoryMeta(**{**m, "source_files": tuple(m["source_files"]), "notes": tuple(m["notes"]),
                                  "origin_lla": tuple(origin) if origin is not None else None})
    cloud = None
    if "point_cloud_xyz_m" in arrays:
        cloud = PointCloud(xyz_m=arrays["point_cloud_xyz_m"], rgb=arrays["point_cloud_rgb"])
    patterns = meta.get("image_patterns", {})
    digits = stamp_digits(arrays["timestamps_us"]) if patterns else None
    images = {}
    for i, cam in enumerate(meta["cameras"]):
        if str(i) in patterns:
            prefix, suffix = patterns[str(i)]
            images[cam] = pattern_names(prefix, arrays["timestamps_us"], suffix, digits)
        else:
            images[cam] = arrays[f"image_{i}"]
    fields = {name: arrays.get(name) for name in ARRAY_FIELDS}
    trajectory = Trajectory(meta=traj_meta, images=images, point_cloud=cloud, **fields)  # type: ignore[arg-type]
    if len(trajectory) != meta["n"]:
        raise OdovizError(f"cache entry holds {len(trajectory)} poses, its meta says {meta['n']}")
    return trajectory
