"""Every registered parser, fed random bytes and mutated real files, raises only typed errors.

A parser may accept a mutated file (many mutations leave it valid); what it must never do is
let a bare ValueError, IndexError, KeyError, ... escape: those would be 500s in the server.
"""

from __future__ import annotations

from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from odoviz_server.errors import OdovizError
from odoviz_server.model.trajectory import Trajectory
from odoviz_server.registry import build_registry

REGISTRY = build_registry(use_entry_points=False)

#: parser name -> (real sample under shared/data, where it sits in a native layout, lines to keep)
SAMPLES = {
    "robotcar_ins": ("oxford_robotcar/2014-12-10-18-10-50/gps/ins.csv", "oxford_robotcar/run/gps/ins.csv", 300),
    "robotcar_gps": ("oxford_robotcar/2014-12-10-18-10-50/gps/gps.csv", "oxford_robotcar/run/gps/gps.csv", 300),
    "kitti": ("kitti_odometry/KITTI_00_gt.txt", "kitti/poses/00.txt", 300),
    "new_college": ("new_college/ImageCollectionCoordinates.txt", "new_college/ImageCollectionCoordinates.txt", 2146),
    "bdd100k": ("bdd100k/info/0000f77c-6257be58.json", "bdd100k/info/train/0000f77c-6257be58.json", 4000),
    "nvm": ("cmu_seasons_nvm_substitute/model.nvm", "cmu_seasons/model.nvm", 400),
}
FILE_NAMES = {"robotcar_ins": "gps/ins.csv", "robotcar_gps": "gps/gps.csv", "robotcar_vo": "vo/vo.csv",
              "kitti": "poses/00.txt", "new_college": "ImageCollectionCoordinates.txt",
              "bdd100k": "info.json", "nvm": "model.nvm", "st_lucia": "run_Ins0.log", "tum": "traj.txt"}

FUZZ = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])


def load_or_typed_error(name: str, path: Path) -> None:
    parser = REGISTRY.parser(name)
    try:
        result = parser().load(path, parser.resolve_conf(None))
    except OdovizError:
        return
    assert isinstance(result, Trajectory)


@pytest.mark.parametrize("name", sorted(REGISTRY.parsers))
@FUZZ
@given(content=st.binary(max_size=2000))
def test_random_bytes_give_typed_errors(name, content, tmp_path):
    path = tmp_path / "fuzz" / FILE_NAMES.get(name, "data.txt")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(content)
    load_or_typed_error(name, path)


@pytest.mark.parametrize("name", sorted(REGISTRY.parsers))
@FUZZ
@given(lines=st.lists(st.text(alphabet="0123456789.,-e \tnaNINF:#abc", max_size=120), max_size=30))
def test_random_numeric_text_gives_typed_errors(name, lines, tmp_path):
    path = tmp_path / "fuzz" / FILE_NAMES.get(name, "data.txt")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines))
    load_or_typed_error(name, path)


def mutate(data: bytes, op: str, at: float, size: int, junk: bytes) -> bytes:
    i = int(at * len(data))
    if op == "delete":
        return data[:i] + data[i + size:]
    if op == "insert":
        return data[:i] + junk + data[i:]
    if op == "truncate":
        return data[:i]
    if op == "nan":
        return data[:i] + b"nan" + data[i + size:]
    lines = data.split(b"\n")  # duplicate or drop a line, or swap two
    j = int(at * (len(lines) - 1))
    if op == "dup":
        return b"\n".join(lines[:j] + [lines[j]] + lines[j:])
    if op == "swap" and j + 1 < len(lines):
        lines[j], lines[j + 1] = lines[j + 1], lines[j]
        return b"\n".join(lines)
    return b"\n".join(lines[:j] + lines[j + 1:])


@pytest.mark.parametrize("name", sorted(SAMPLES))
@FUZZ
@given(ops=st.lists(st.tuples(st.sampled_from(["delete", "insert", "truncate", "nan", "dup", "swap", "drop"]),
                              st.floats(0, 1), st.integers(1, 40), st.binary(min_size=1, max_size=20)),
                    min_size=1, max_size=3))
def test_mutated_real_files_give_typed_errors(name, ops, tmp_path, shared_data):
    assert name in REGISTRY.parsers, f"parser {name} of SAMPLES is not registered (renamed?)"
    source, layout, keep = SAMPLES[name]
    data = b"\n".join((shared_data / source).read_bytes().split(b"\n")[:keep])
    for op in ops:
        data = mutate(data, *op)
    path = tmp_path / "mut" / layout
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(data)
    load_or_typed_error(name, path)
