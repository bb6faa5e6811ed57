"""Path confinement: every trick that could reach outside the data root is refused."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from odoviz_server.errors import NotFoundError, PathError
from odoviz_server.paths import relative_to_root, resolve_in_root


@pytest.fixture()
def root(tmp_path: Path) -> Path:
    """A data root with a file, a folder, a symlink inside and symlinks leading out."""
    data = tmp_path / "data"
    (data / "runs" / "a").mkdir(parents=True)
    (data / "runs" / "a" / "poses.txt").write_text("1 2 3\n")
    (tmp_path / "secret.txt").write_text("secret\n")
    os.symlink("runs/a/poses.txt", data / "inside_link.txt")
    os.symlink(tmp_path / "secret.txt", data / "outside_link.txt")
    os.symlink(tmp_path, data / "outside_dir")
    os.symlink("../../secret.txt", data / "runs" / "relative_out.txt")
    os.symlink(tmp_path / "gone.txt", data / "dangling_out.txt")
    os.symlink("loop_b", data / "loop_a")
    os.symlink("loop_a", data / "loop_b")
    return data


def test_plain_relative_paths_resolve_inside(root: Path) -> None:
    assert resolve_in_root(root, "runs/a/poses.txt") == root.resolve() / "runs/a/poses.txt"
    assert resolve_in_root(root, "./runs//a/") == root.resolve() / "runs/a"


def test_empty_and_dot_mean_the_root(root: Path) -> None:
    assert resolve_in_root(root, "") == root.resolve()
    assert resolve_in_root(root, ".") == root.resolve()


def test_symlink_inside_the_root_is_followed(root: Path) -> None:
    assert resolve_in_root(root, "inside_link.txt") == root.resolve() / "runs/a/poses.txt"


def test_root_reached_through_a_symlink_works(root: Path, tmp_path: Path) -> None:
    os.symlink(root, tmp_path / "root_link")
    assert resolve_in_root(tmp_path / "root_link", "runs/a/poses.txt").read_text() == "1 2 3\n"


@pytest.mark.parametrize("relative", ["..", "../secret.txt", "runs/../../secret.txt", "runs/a/../../.."])
def test_dotdot_components_are_refused(root: Path, relative: str) -> None:
    with pytest.raises(PathError, match=r"\.\."):
        resolve_in_root(root, relative)


def test_dotdot_is_refused_even_when_it_stays_inside(root: Path) -> None:
    # Lexical refusal keeps the rule simple to state: no '..' at all.
    with pytest.raises(PathError):
        resolve_in_root(root, "runs/a/../a/poses.txt")


@pytest.mark.parametrize("relative", ["/etc/passwd", "//etc/passwd", "/"])
def test_absolute_paths_are_refused(root: Path, relative: str) -> None:
    with pytest.raises(PathError, match="absolute"):
        resolve_in_root(root, relative)


@pytest.mark.parametrize("relative", ["runs\\a\\poses.txt", "..\\secret.txt", "\\\\server\\share"])
def test_backslashes_are_refused(root: Path, relative: str) -> None:
    with pytest.raises(PathError, match="backslash"):
        resolve_in_root(root, relative)


@pytest.mark.parametrize("relative", ["C:/Windows/win.ini", "c:secret.txt", "Z:"])
def test_drive_letters_are_refused(root: Path, relative: str) -> None:
    with pytest.raises(PathError, match="drive"):
        resolve_in_root(root, relative)


@pytest.mark.parametrize("relative", ["runs\x00.txt", "runs/a/poses.txt\x00.jpg"])
def test_nul_bytes_are_refused(root: Path, relative: str) -> None:
    with pytest.raises(PathError, match="NUL"):
        resolve_in_root(root, relative)


@pytest.mark.parametrize("relative", ["%2e%2e/secret.txt", "%2E%2E%2Fsecret.txt", "runs/%2e%2e/%2e%2e/secret.txt",
                                      "..%2fsecret.txt", "%2e./secret.txt"])
def test_url_encoded_dotdot_is_refused(root: Path, relative: str) -> None:
    with pytest.raises(PathError, match=r"\.\."):
        resolve_in_root(root, relative)


@pytest.mark.parametrize("relative", ["%252e%252e%252fsecret.txt", "%25252e%25252e%25252fsecret.txt",
                                      "runs/%252E%252E/%252e%252e/secret.txt"])
def test_double_encoded_dotdot_is_refused(root: Path, relative: str) -> None:
    with pytest.raises(PathError, match=r"\.\."):
        resolve_in_root(root, relative)


@pytest.mark.parametrize("relative, reason", [("%2fetc%2fpasswd", "absolute"), ("runs%5ca", "backslash"),
                                              ("%255c..%255csecret.txt", "backslash"), ("a%00b", "NUL"),
                                              ("a%2500b", "NUL"), ("C%3a/x", "drive")])
def test_encoded_separators_and_nul_are_refused(root: Path, relative: str, reason: str) -> None:
    with pytest.raises(PathError, match=reason):
        resolve_in_root(root, relative)


def test_encoded_dotdot_behind_invalid_utf8_is_refused(root: Path) -> None:
    with pytest.raises(PathError):
        resolve_in_root(root, "%ff/%2e%2e/secret.txt")


def test_endless_encoding_is_refused(root: Path) -> None:
    with pytest.raises(PathError, match="percent-encoding"):
        resolve_in_root(root, "%25252525252525252e")


def test_harmless_percent_is_a_literal_file_name(root: Path) -> None:
    (root / "100%.txt").write_text("x")
    (root / "a%20b.txt").write_text("x")
    assert resolve_in_root(root, "100%.txt").name == "100%.txt"
    assert resolve_in_root(root, "a%20b.txt").name == "a%20b.txt"


@pytest.mark.parametrize("relative", ["outside_link.txt", "outside_dir", "outside_dir/secret.txt",
                                      "runs/relative_out.txt", "dangling_out.txt"])
def test_symlinks_leading_outside_are_refused(root: Path, relative: str) -> None:
    with pytest.raises(PathError, match="outside"):
        resolve_in_root(root, relative)


def test_symlink_loop_is_a_path_error_or_missing(root: Path) -> None:
    with pytest.raises((PathError, NotFoundError)):
        resolve_in_root(root, "loop_a")


def test_missing_target_is_not_found(root: Path) -> None:
    with pytest.raises(NotFoundError):
        resolve_in_root(root, "runs/nope.txt")


def test_missing_target_allowed_when_asked(root: Path) -> None:
    assert resolve_in_root(root, "runs/new.txt", must_exist=False) == root.resolve() / "runs/new.txt"


def test_relative_to_root_never_shows_server_paths(root: Path, tmp_path: Path) -> None:
    assert relative_to_root(root, root / "runs/a/poses.txt") == "runs/a/poses.txt"
    assert relative_to_root(root, root.resolve() / "runs") == "runs"
    assert relative_to_root(root, tmp_path / "elsewhere" / "x.txt") == "x.txt"


@settings(max_examples=200, deadline=None)
@given(st.text(alphabet=st.sampled_from(list("./\\%2eEfF5c0aZ:\x00~ ")), max_size=24))
def test_any_path_either_stays_inside_or_is_refused(relative: str) -> None:
    root = Path(__file__).resolve().parent
    try:
        target = resolve_in_root(root, relative, must_exist=False)
    except PathError:
        return
    assert target == root or target.is_relative_to(root)
