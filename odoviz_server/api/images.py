"""GET a pose's image as JPEG: demosaiced, fitted to a size, a placeholder where the file is missing."""

from __future__ import annotations

import hashlib
from typing import Annotated

from fastapi import APIRouter, Depends, Query, Request, Response

from odoviz_server.api.deps import SettingsDep, StoreDep
from odoviz_server.errors import NotFoundError
from odoviz_server.images import ImageCache, encode_jpeg, placeholder, pose_image_ref, pose_jpeg

router = APIRouter(prefix="/api/trajectories", tags=["images"])
PLACEHOLDER_HEADER = "X-Odoviz-Placeholder"


def get_image_cache(request: Request) -> ImageCache:
    """The app's JPEG cache, created on first use (kept on ``app.state``, never a module global)."""
    state = request.app.state
    cache: ImageCache | None = getattr(state, "image_cache", None)
    if cache is None:
        cache = state.image_cache = ImageCache()
    return cache


ImageCacheDep = Annotated[ImageCache, Depends(get_image_cache)]


@router.get("/{traj_id}/image/{index}", response_class=Response,
            responses={200: {"content": {"image/jpeg": {}},
                             "description": f"the image; a placeholder has the header {PLACEHOLDER_HEADER}: 1"},
                       304: {"description": "unchanged since the ETag sent in If-None-Match"},
                       404: {"description": "unknown trajectory, or no image file and placeholder=false"},
                       422: {"description": "index out of range, unknown camera, unreadable image"}})
def pose_image_jpeg(
    traj_id: str, index: int, request: Request, store: StoreDep, settings: SettingsDep, cache: ImageCacheDep,
    camera: str | None = Query(default=None, description="camera variant; the trajectory's default when omitted"),
    max_size: int | None = Query(default=None, ge=16, le=8192, description="longest side in pixels (never enlarged)"),
    placeholder_image: bool = Query(default=True, alias="placeholder",
                                    description="answer a generated image (200) instead of 404 when missing"),
) -> Response:
    """The image of pose ``index`` (0-based position) of a loaded trajectory as ``image/jpeg``."""
    ref = pose_image_ref(store.get(traj_id), index, camera, settings.data_root)
    if ref.path is None or not ref.exists:
        if not placeholder_image:
            raise NotFoundError(f"no image file for pose {index}" + (f" ({ref.camera})" if ref.camera else "")
                                + f": {ref.name}")
        return Response(encode_jpeg(placeholder(ref.name, max_size)), media_type="image/jpeg",
                        headers={PLACEHOLDER_HEADER: "1", "Cache-Control": "no-cache"})
    key = ImageCache.key(ref.path, ref.bayer, max_size)
    etag = '"' + hashlib.sha256(repr(key).encode()).hexdigest()[:20] + '"'
    headers = {"ETag": etag, "Cache-Control": "no-cache"}
    if request.headers.get("if-none-match") == etag:
        return Response(status_code=304, headers=headers)
    return Response(pose_jpeg(ref, max_size, cache), media_type="image/jpeg", headers=headers)
