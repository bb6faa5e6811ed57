"""Confining user-supplied paths to the data root.

Every path that arrives from a client (URL path, JSON body) goes through :func:`resolve_in_root`
before the server touches the file system. The checks are purely lexical first (cheap, and they
give a clear reason), then the path is resolved through symlinks and its containment checked, which
is what actually guarantees confinement.
"""

from __future__ import annotations

import os
import re
from pathlib import Path, PurePosixPath
from typing import Any
from urllib.parse import unquote

from odoviz_server.errors import NotFoundError, OdovizError, ParseError, PathError

#: How many layers of percent-encoding are peeled off looking for hidden ``..``, NUL or ``\``.
MAX_DECODE_LAYERS = 4
_DRIVE = re.compile(r"^[A-Za-z]:")
_PERCENT = re.compile(r"%[0-9A-Fa-f]{2}")


def resolve_in_root(root: Path, relative: str, *, must_exist: bool = True) -> Path:
    """The absolute, symlink-free path of ``relative`` inside ``root``.

    Args:
        root: the data root (may itself be reached through a symlink).
        relative: a ``/``-separated path relative to ``root``, as the client sent it after the web
            framework decoded the URL once. ``""`` and ``"."`` mean the root itself.
        must_exist: raise NotFoundError when the target does not exist.
    Raises:
        PathError: for ``..`` components, absolute paths, backslashes or drive letters, NUL bytes,
            percent-encoded forms of any of these (at any depth), or a symlink leading outside ``root``.
        NotFoundError: when ``must_exist`` and the target does not exist.
    """
    for layer in _decoded_layers(relative):
        _check_lexically(layer, relative)
    base = _resolve(root, root)
    target = _resolve(base / relative, root) if relative.strip("/") else base
    if target != base and not target.is_relative_to(base):
        raise PathError(f"{relative!r} leads outside the data root")
    if must_exist and not _exists(target):
        raise NotFoundError(f"{relative!r} does not exist in the data root")
    return target


def relative_to_root(root: Path, path: Path | str) -> str:
    """``path`` relative to ``root`` (``/``-separated) when inside it, else just its file name, so
    answers never reveal where the server keeps its data."""
    path = Path(path)
    for base in (Path(root), _resolve_quietly(Path(root))):
        for candidate in (path, _resolve_quietly(path)):
            if candidate.is_relative_to(base):
                return candidate.relative_to(base).as_posix() or "."
    return path.name


def _decoded_layers(text: str) -> list[str]:
    """``text`` and each successive percent-decoding of it, until nothing changes (a few at most).

    The framework already decoded the URL once; whatever is still encoded would be harmless to the
    file system (it is a literal ``%``), but a proxy or client that decodes again would see ``..``,
    so a path that hides one at any depth is refused.
    """
    layers = [text]
    while _PERCENT.search(layers[-1]):
        if len(layers) > MAX_DECODE_LAYERS:
            raise PathError(f"{text!r}: too many layers of percent-encoding")
        # errors="replace": invalid UTF-8 must not stop the decoding that would reveal a "..".
        layers.append(unquote(layers[-1], errors="replace"))
    return layers


def _check_lexically(layer: str, original: str) -> None:
    """Raise PathError when ``layer`` (one decoding of ``original``) is not a plain relative path."""
    if "\x00" in layer:
        raise PathError(f"{original!r}: NUL byte in path")
    if "\\" in layer:
        raise PathError(f"{original!r}: backslash in path (use '/')")
    if _DRIVE.match(layer):
        raise PathError(f"{original!r}: drive letters are not allowed")
    if layer.startswith("/"):
        raise PathError(f"{original!r}: absolute paths are not allowed; give a path relative to the data root")
    if ".." in PurePosixPath(layer).parts:
        raise PathError(f"{original!r}: '..' is not allowed in paths")


def _resolve(path: Path, root: Path) -> Path:
    """``path`` with every symlink followed; loops and over-long names become PathError."""
    try:
        return Path(os.path.realpath(path, strict=False))
    except (OSError, RuntimeError, ValueError) as e:
        raise PathError(f"{relative_to_root(root, path)!r}: cannot resolve ({type(e).__name__})") from None


def _resolve_quietly(path: Path) -> Path:
    try:
        return Path(os.path.realpath(path))
    except (OSError, RuntimeError, ValueError):
        return path


def _exists(path: Path) -> bool:
    try:
        return path.exists()
    except (OSError, ValueError):
        return False


def error_body(error: OdovizError, data_root: Path) -> dict[str, Any]:
    """``error.to_dict()`` with server paths replaced by paths relative to ``data_root``."""
    body = error.to_dict()
    roots = {str(data_root), str(data_root.resolve())}
    if isinstance(error, ParseError) and Path(error.file).is_absolute():
        shown = relative_to_root(data_root, error.file)
        body["message"] = str(body["message"]).replace(error.file, shown)
        body["file"] = shown
    for root in sorted(roots, key=len, reverse=True):
        body["message"] = str(body["message"]).replace(root.rstrip("/") + "/", "")
    return body
