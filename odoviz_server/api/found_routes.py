"""GET the trajectories under a data-root folder: the files a parser recognises (``model/found.py``).

The data-root page (``/``) shows a "load" button and a 3D-viewer link only for these; the viewer's
deep links (``/viewer/?load=<path>``) open them directly.
"""

from __future__ import annotations

from dataclasses import asdict
from typing import Any

from fastapi import APIRouter, Query

from odoviz_server.api.deps import RegistryDep, SettingsDep, StoreDep
from odoviz_server.model.found import find_trajectories, poses_by_path

router = APIRouter(tags=["files"])


@router.get("/api/found", include_in_schema=False)
@router.get("/api/found/{path:path}",
            responses={403: {"description": "a path leaving the data root"},
                       404: {"description": "no such folder"}})
def found_trajectories(
    settings: SettingsDep, registry: RegistryDep, store: StoreDep, path: str = "",
    recursive: bool = Query(default=True, description="walk sub-folders too (at most 6 levels)"),
) -> dict[str, Any]:
    """``{"folder", "trajectories": [{"path", "parser", "dataset", "poses"}], "truncated"}``: the
    files under folder ``path`` that a registered parser recognises, by path; ``poses`` is known
    (else null) for those this server has loaded; ``truncated`` when the walk hit its bounds."""
    found = find_trajectories(settings.data_root, path, registry, recursive=recursive,
                              known_poses=poses_by_path(store.summaries()))
    return {"folder": found.folder, "trajectories": [asdict(t) for t in found.trajectories],
            "truncated": found.truncated}
