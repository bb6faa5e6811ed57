"""Atomic writes: all or nothing under the final name, readable permissions, no temp files left."""

from __future__ import annotations

import stat

import pytest

from odoviz_server.io.atomic import atomic_file, write_atomic


def test_writes_whole_files_with_normal_permissions(tmp_path):
    target = tmp_path / "sub" / "out.json"
    write_atomic(target, b"{}")
    assert target.read_bytes() == b"{}"
    assert stat.S_IMODE(target.stat().st_mode) == 0o644


def test_a_failure_keeps_the_old_file_and_leaves_no_temp(tmp_path):
    target = tmp_path / "out.json"
    target.write_bytes(b"old")
    with pytest.raises(RuntimeError), atomic_file(target) as f:
        f.write(b"half of the new")
        raise RuntimeError("crash")
    assert target.read_bytes() == b"old"
    assert [p.name for p in tmp_path.iterdir()] == ["out.json"]
