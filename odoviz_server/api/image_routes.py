"""GET a pose's image, or any image of the data root, as JPEG: demosaiced, fitted to a size, a
placeholder where the file is missing."""

from __future__ import annotations

import hashlib
from collections.abc import Callable
from pathlib import PurePosixPath
from typing import Annotated

from fastapi import APIRouter, Depends, Query, Request, Response
from fastapi.concurrency import run_in_threadpool

from odoviz_server.api.deps import RegistryDep, SettingsDep, StoreDep
from odoviz_server.errors import NotFoundError
from odoviz_server.io import pending
from odoviz_server.model.pose_images import (
    ImageCache,
    PoseImageRef,
    encode_jpeg,
    placeholder,
    pose_image_ref,
    pose_jpeg,
)
from odoviz_server.paths import resolve_in_root
from odoviz_server.registry import Registry

router = APIRouter(tags=["images"])
PLACEHOLDER_HEADER = "X-Odoviz-Placeholder"


async def get_image_cache(request: Request) -> ImageCache:
    """The app's JPEG cache (``app.state.image_cache``, made by ``create_app``)."""
    cache: ImageCache = request.app.state.image_cache
    return cache


ImageCacheDep = Annotated[ImageCache, Depends(get_image_cache)]


@router.get("/api/trajectories/{traj_id}/image/{index}", response_class=Response,
            responses={200: {"content": {"image/jpeg": {}},
                             "description": f"the image; a placeholder has the header {PLACEHOLDER_HEADER}: 1"},
                       304: {"description": "unchanged since the ETag sent in If-None-Match"},
                       404: {"description": "unknown trajectory, or no image file and placeholder=false"},
                       413: {"description": "an image over Settings.max_image_pixels (LimitError)"},
                       422: {"description": "index out of range, unknown camera, unreadable image"}})
async def pose_image_jpeg(
    traj_id: str, index: int, request: Request, store: StoreDep, settings: SettingsDep, cache: ImageCacheDep,
    camera: str | None = Query(default=None, description="camera variant; the trajectory's default when omitted"),
    max_size: int | None = Query(default=None, ge=16, le=8192, description="longest side in pixels (never enlarged)"),
    placeholder_image: bool = Query(default=True, alias="placeholder",
                                    description="answer a generated image (200) instead of 404 when missing"),
) -> Response:
    """The image of pose ``index`` (0-based position) of a loaded trajectory as ``image/jpeg``."""
    loaded = store.in_memory(traj_id)
    if loaded is not None:  # an image already encoded: a few stats on the event loop, no thread hand-off
        ref = pose_image_ref(loaded, index, camera, settings.data_root)
        key = None if ref.path is None else ImageCache.key(ref.path, ref.bayer, max_size)
        if key is not None and (data := cache.get(key)) is not None:
            return _encoded(key, request, lambda: data)

    def answer() -> Response:
        ref = pose_image_ref(store.get(traj_id), index, camera, settings.data_root)
        if ref.path is None or not ref.exists:
            if not placeholder_image:
                raise NotFoundError(f"no image file for pose {index}" + (f" ({ref.camera})" if ref.camera else "")
                                    + f": {ref.name}")
            return _placeholder(ref.name, max_size)
        return _jpeg(ref, max_size, request, cache)

    return await run_in_threadpool(answer)


def _placeholder(name: str, max_size: int | None) -> Response:
    return Response(encode_jpeg(placeholder(name, max_size)), media_type="image/jpeg",
                    headers={PLACEHOLDER_HEADER: "1", "Cache-Control": "no-cache"})


def _jpeg(ref: PoseImageRef, max_size: int | None, request: Request, cache: ImageCache) -> Response:
    """The existing image ``ref`` as JPEG through ``cache``, with an ETag (304 when it matches)."""
    if ref.path is None:
        raise NotFoundError(ref.name)
    key = ImageCache.key(ref.path, ref.bayer, max_size)
    max_pixels = request.app.state.settings.max_image_pixels  # checked on the header, before decoding
    return _encoded(key, request, lambda: pose_jpeg(ref, max_size, cache, max_pixels, key))


def _encoded(key: tuple[object, ...] | None, request: Request, data: Callable[[], bytes]) -> Response:
    """The JPEG ``data()`` of cache key ``key`` with its ETag; 304, without calling ``data``
    (no decoding), when the client has that one."""
    etag = '"' + hashlib.sha256(repr(key).encode()).hexdigest()[:20] + '"'
    headers = {"ETag": etag, "Cache-Control": "no-cache"}
    if request.headers.get("if-none-match") == etag:
        return Response(status_code=304, headers=headers)
    return Response(data(), media_type="image/jpeg", headers=headers)


def raw_bayer_pattern(registry: Registry, relative: str) -> str | None:
    """The Bayer pattern of a raw mosaic image named by its data-root path, else None.

    Every registered parser is asked (:meth:`Parser.raw_image_bayer`, e.g. RobotCar's PNGs under its
    camera folders); the first that knows the file answers. Anything no parser claims is read as it is.
    """
    parts = PurePosixPath(relative).parts
    for parser in registry.parsers.values():
        pattern = parser.raw_image_bayer(parts)
        if pattern is not None:
            return pattern
    return None


@router.get("/api/images/{path:path}", response_class=Response,
            responses={200: {"content": {"image/jpeg": {}},
                             "description": f"the image; a placeholder has the header {PLACEHOLDER_HEADER}: 1"},
                       304: {"description": "unchanged since the ETag sent in If-None-Match"},
                       403: {"description": "a path leaving the data root"},
                       404: {"description": "no such file and placeholder=false"},
                       413: {"description": "an image over Settings.max_image_pixels (LimitError)"},
                       422: {"description": "unreadable image, max_size out of range"}})
def data_image_jpeg(
    path: str, request: Request, settings: SettingsDep, registry: RegistryDep, cache: ImageCacheDep,
    max_size: int | None = Query(default=None, ge=16, le=8192, description="longest side in pixels (never enlarged)"),
    placeholder_image: bool = Query(default=True, alias="placeholder",
                                    description="answer a generated image (200) instead of 404 when missing"),
) -> Response:
    """The image at data-root path ``path`` as ``image/jpeg`` (thumbnails with ``max_size``; raw
    mosaics, e.g. RobotCar's PNGs, demosaiced, see :func:`raw_bayer_pattern`)."""
    target = resolve_in_root(settings.data_root, path, must_exist=False)
    if not pending.ensure(target):  # a demo image not rendered yet is made now (io/pending.py)
        if not placeholder_image:
            raise NotFoundError(f"no image file {path}")
        return _placeholder(path, max_size)
    ref = PoseImageRef(None, target, target.name, raw_bayer_pattern(registry, path))
    return _jpeg(ref, max_size, request, cache)
