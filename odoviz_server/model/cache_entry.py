"""The disk cache entry of a loaded trajectory (``<key>.npz``), written once and memory-mapped on reopen.

An entry is an uncompressed zip of ``.npy`` members, as ``np.savez`` writes (``np.load`` reads it),
with two differences that make a reopen cost a few milliseconds at full size:

* every member's data starts on a 64-byte boundary of the file (the local header's extra field is
  padded), so the arrays, image names included, are aligned read-only views into one ``mmap`` of
  the file: nothing is copied, and the pages are the kernel's page cache, shared by every process
  that opens the entry. Image names are stored as they are (numpy UTF-32 strings), not rebuilt from
  their timestamps: rebuilding RobotCar's three cameras of ``<dir>/<µs>.png`` names (14 MB) took
  twice as long as mapping them and checking their bytes (docs/benchmarks.md, docs/decisions.md);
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
from pathlib import Path
from typing import Any

import numpy as np

from odoviz_server.errors import OdovizError
from odoviz_server.io.atomic import atomic_file
from odoviz_server.model.trajectory import PointCloud, Trajectory, TrajectoryMeta

#: Bump when the layout of cache entries changes; older entries are then rebuilt.
CACHE_FORMAT = 4  # 2: summaries carry 3D and ground-plane path lengths; 3: aligned members, one checksum; 4: meta up_axis, ground_axes, orientation_frame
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
        # Unpadded: the meta's bytes are read once, and its local header cannot be summed (it is
        # rewritten with the meta's CRC and size after the meta, which holds the sum, is written).
        _write_member(archive, f, META_ENTRY, np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8), align=False)


def _write_member(archive: zipfile.ZipFile, f: Any, name: str, a: np.ndarray, align: bool = True) -> None:
    """``a`` as the stored member ``<name>.npy``, its data starting on an :data:`ALIGN` boundary."""
    info = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
    info.compress_type = zipfile.ZIP_STORED
    if align:  # pad the local header so that the member (whose .npy header numpy pads to 64) starts aligned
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
    # Camera names may hold any character; entries are numbered and the names kept in the meta.
    arrays.update({f"image_{i}": t.images[cam] for i, cam in enumerate(cameras)})
    if t.point_cloud is not None:
        arrays["point_cloud_xyz_m"] = t.point_cloud.xyz_m
        arrays["point_cloud_rgb"] = t.point_cloud.rgb
    return arrays, {"meta": t.meta.to_dict(), "cameras": cameras, "n": len(t)}


# -- read ------------------------------------------------------------------------------------------
#: Entry path -> ((st_dev, st_ino, size, mtime_ns, ctime_ns), checksum) of the entries whose
#: checksum this process has verified; bounded (cleared when full).
_VERIFIED: dict[str, tuple[tuple[int, int, int, int, int], int]] = {}
_VERIFIED_MAX = 4096


def read_entry(source: Path, key: str) -> tuple[Trajectory, dict[str, Any]]:
    """The trajectory and summary stored in ``source``, its arrays read-only views into a memory
    map of the file; raises on anything unexpected (wrong format or key, damage)."""
    with open(source, "rb") as f:
        mapped = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)  # ValueError for an empty file
        with zipfile.ZipFile(f) as archive:
            infos = archive.infolist()
        st = os.fstat(f.fileno())
    # The file's identity and stamp (ctime too: any write changes it, and no call sets it back).
    stamp = (st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns, st.st_ctime_ns)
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
    if checked != meta_header:
        raise OdovizError("cache entry: checksum mismatch")
    if _VERIFIED.get(str(source)) != (stamp, meta["checksum"]):
        # Summed once per file stamp in this process: a file rewritten or damaged since has another.
        if checksum(np.frombuffer(mapped, np.uint8, count=checked)) != meta["checksum"]:
            raise OdovizError("cache entry: checksum mismatch")
        if len(_VERIFIED) >= _VERIFIED_MAX:
            _VERIFIED.clear()
        _VERIFIED[str(source)] = (stamp, meta["checksum"])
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


def read_npz(blob: bytes) -> dict[str, np.ndarray]:
    """The arrays of an uncompressed ``.npz`` held in ``blob``, as read-only views into it (no copies).

    ``np.load`` copies every member through zipfile in small chunks; this reads the same format
    (never object arrays: the equivalent of ``allow_pickle=False``) about 3x faster. Truncation and
    garbage fail: the zip directory, the ``.npy`` headers and the array sizes must all fit the blob,
    and each member's CRC-32 must match.
    """
    arrays: dict[str, np.ndarray] = {}
    with zipfile.ZipFile(io.BytesIO(blob)) as archive:
        for info in archive.infolist():
            start, size, crc = _member_span(blob, info)
            if zlib.crc32(memoryview(blob)[start:start + size]) != crc:
                raise OdovizError(f"member {info.filename!r}: CRC mismatch")
            arrays[info.filename[:-4]] = _npy_view(blob, start, size)
    return arrays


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
    images = {cam: arrays[f"image_{i}"] for i, cam in enumerate(meta["cameras"])}
    fields = {name: arrays.get(name) for name in ARRAY_FIELDS}
    trajectory = Trajectory(meta=traj_meta, images=images, point_cloud=cloud, **fields)  # type: ignore[arg-type]
    if len(trajectory) != meta["n"]:
        raise OdovizError(f"cache entry holds {len(trajectory)} poses, its meta says {meta['n']}")
    return trajectory
