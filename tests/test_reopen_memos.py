"""What a process remembers between reopens (issue 16) never outlives a change on disk.

The store remembers companions ``ConfinedFiles`` allowed (by the ``lstat`` identity of each folder
of their path) and the cache entries whose checksum it verified (by the entry's stamp). A link
planted after a reopen, a folder moved out of the data root and linked back, and an entry damaged
after a reopen must each be noticed as if nothing had been remembered. Also the fast reader of
``<µs> <chunk>`` timestamps files: the same values as numpy's tokenizer, and the same errors.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from odoviz_server.errors import ParseError, PathError
from odoviz_server.model import cache_entry, trajectory_store
from odoviz_server.model.trajectory_store import TrajectoryStore
from odoviz_server.parsers._robotcar import _fixed_width_stamps, read_table, read_timestamps_file
from odoviz_server.registry import build_registry

INS_HEADER = ("timestamp,ins_status,latitude,longitude,altitude,northing,easting,down,utm_zone,velocity_north,"
              "velocity_east,velocity_down,roll,pitch,yaw")


def ins_csv(n: int = 6) -> str:
    rows = [f"{1400000000000000 + i * 100000},INS_SOLUTION_GOOD,{51.76 + i * 1e-4},-1.25,100,0,0,0,30U,0,0,0,"
            f"0.01,0.02,{0.1 * i}" for i in range(n)]
    return "\n".join([INS_HEADER, *rows]) + "\n"


@pytest.fixture()
def run(tmp_path: Path) -> Path:
    """``<tmp>/data/run`` with ``gps/ins.csv`` and ``stereo.timestamps``; ``<tmp>/outside/passwd`` beside it."""
    folder = tmp_path / "data" / "run"
    (folder / "gps").mkdir(parents=True)
    (folder / "gps" / "ins.csv").write_text(ins_csv())
    (folder / "stereo.timestamps").write_text("1400000000100000 1\n1400000000250000 1\n")
    (tmp_path / "outside").mkdir()
    (tmp_path / "outside" / "passwd").write_text("root:x:0:0:secret\n")
    return folder


def reopen(tmp_path: Path, run: Path):
    """Open ``run``'s INS at the images with a fresh store on one cache (as after a restart)."""
    store = TrajectoryStore(build_registry(use_entry_points=False), tmp_path / "cache", data_root=tmp_path / "data")
    return store.open(run / "gps" / "ins.csv", "robotcar_ins", {"poses_at": "images"})


def test_reopen_remembers_the_companions_and_the_checksum(tmp_path: Path, run: Path) -> None:
    first = reopen(tmp_path, run)
    again = reopen(tmp_path, run)
    assert not first.from_cache and again.from_cache and again.id == first.id
    assert (str(tmp_path / "data"), str(run / "stereo.timestamps")) in trajectory_store._ALLOWED
    entry = TrajectoryStore(build_registry(use_entry_points=False), tmp_path / "cache").entry_path(first.id)
    assert str(entry) in cache_entry._VERIFIED


def test_a_companion_swapped_for_a_link_after_a_reopen_is_refused(tmp_path: Path, run: Path) -> None:
    reopen(tmp_path, run)
    assert reopen(tmp_path, run).from_cache
    (run / "stereo.timestamps").unlink()
    (run / "stereo.timestamps").symlink_to(tmp_path / "outside" / "passwd")
    with pytest.raises(PathError, match="stereo.timestamps"):
        reopen(tmp_path, run)


def test_a_folder_moved_out_and_linked_back_after_a_reopen_is_refused(tmp_path: Path, run: Path) -> None:
    """The moved folder keeps its inodes: only the link on the way tells (here the image folder,
    which is the companion when there is no timestamps file)."""
    (run / "stereo.timestamps").unlink()
    centre = run / "stereo" / "centre"
    centre.mkdir(parents=True)
    for us in (1400000000100000, 1400000000250000):
        (centre / f"{us}.png").write_bytes(b"")
    reopen(tmp_path, run)
    assert reopen(tmp_path, run).from_cache
    os.rename(run / "stereo", tmp_path / "outside" / "stereo")
    (run / "stereo").symlink_to(tmp_path / "outside" / "stereo")
    with pytest.raises(PathError, match="stereo"):
        reopen(tmp_path, run)


def test_an_entry_damaged_after_a_reopen_is_rebuilt(tmp_path: Path, run: Path) -> None:
    first = reopen(tmp_path, run)
    assert reopen(tmp_path, run).from_cache  # its checksum is now remembered
    entry = TrajectoryStore(build_registry(use_entry_points=False), tmp_path / "cache").entry_path(first.id)
    blob = bytearray(entry.read_bytes())
    blob[len(blob) // 3] ^= 0x01
    stat = entry.stat()
    entry.write_bytes(bytes(blob))  # in place: same inode and size
    os.utime(entry, ns=(stat.st_atime_ns, stat.st_mtime_ns + 1))  # a stamp that differs for sure
    rebuilt = reopen(tmp_path, run)
    assert not rebuilt.from_cache
    np.testing.assert_array_equal(rebuilt.trajectory.orientations_wxyz, first.trajectory.orientations_wxyz)


# -- the fast timestamps reader ---------------------------------------------------------------------
@pytest.mark.parametrize("text", [
    "1400000000100000 1\n1400000000250000 12\n1400000000300000 123\n",
    "0000000000000007 1\n0000000000000009 1\n",
    "999999999999999999 1\n",
])
def test_fixed_width_stamps_equal_numpys(tmp_path: Path, text: str) -> None:
    path = tmp_path / "stereo.timestamps"
    path.write_text(text)
    fast = _fixed_width_stamps(text.encode())
    assert fast is not None and fast.dtype == np.int64
    slow = read_table(path, (), int_cols=(0, 1), float_cols=(), delimiter=None).columns[0]
    np.testing.assert_array_equal(fast, slow)
    np.testing.assert_array_equal(read_timestamps_file(path), slow)


@pytest.mark.parametrize("text", [
    "1400000000100000 1\n140000000025000 1\n",  # widths differ
    "1400000000100000\t1\n",  # a tab
    "1400000000100000 1\r\n",  # CRLF
    "1400000000100000  1\n",  # two spaces
    "1400000000100000 1",  # no final newline
    "1400000000100000 1 2\n1400000000200000\n",  # as many spaces as lines, not one a line
    "1400000000100000 1\n\n",  # an empty line
    "1234567890123456789 1\n",  # 19 digits
    "",
])
def test_fixed_width_stamps_leave_other_files_to_numpy(tmp_path: Path, text: str) -> None:
    assert _fixed_width_stamps(text.encode()) is None


def test_timestamps_errors_still_name_the_line(tmp_path: Path) -> None:
    path = tmp_path / "stereo.timestamps"
    path.write_text("1400000000300000 1\n1400000000200000 1\n")
    with pytest.raises(ParseError) as e:
        read_timestamps_file(path)
    assert e.value.line == 2
    path.write_text("1400000000100000 1\n14000000002x0000 1\n")
    with pytest.raises(ParseError) as e:
        read_timestamps_file(path)
    assert e.value.line == 2
