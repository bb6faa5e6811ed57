"""Memory bounds of loading trajectories (docs/limits.md): how large a file a parser is given, and
how many bytes of arrays a loaded trajectory holds (what the store's in-memory LRU counts).

Parsers hold several times their input in memory while they read it (text lines, then float
columns), so the input limit is checked on the file and its companions before a parser runs.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from odoviz_server.errors import LimitError, NotFoundError, PathError
from odoviz_server.io.confined import ConfinedFiles
from odoviz_server.model.parser_base import Parser
from odoviz_server.model.trajectory import Trajectory
from odoviz_server.settings import DEFAULT_MAX_PARSER_INPUT_BYTES, LIMIT_ENV_NAMES, Settings


@dataclass(frozen=True)
class InputLimits:
    """The largest file (bytes) a parser may be given: ``per_parser[name]`` for a parser named there,
    else ``default``. Set from :class:`Settings` by :meth:`from_settings`."""

    default: int = DEFAULT_MAX_PARSER_INPUT_BYTES
    per_parser: Mapping[str, int] = field(default_factory=dict)

    @classmethod
    def from_settings(cls, settings: Settings) -> InputLimits:
        """``max_parser_input_bytes`` and ``parser_input_bytes`` of ``settings``."""
        return cls(settings.max_parser_input_bytes, dict(settings.parser_input_bytes))

    def of(self, parser: type[Parser]) -> tuple[int, str]:
        """(limit in bytes, the setting that gives it) for ``parser``."""
        if parser.name in self.per_parser:
            return self.per_parser[parser.name], f"parser_input_bytes[{parser.name}]"
        return self.default, "max_parser_input_bytes"

    def check(self, path: Path, parser: type[Parser], conf: Mapping[str, Any], files: ConfinedFiles) -> None:
        """Raise :class:`LimitError` (413) when ``path`` or one of ``parser``'s companion files for it
        is larger than the parser's limit. Companions that are missing, folders or refused by
        ``files`` are left to the parser (which reports them as it always did).

        Raises:
            LimitError: naming the file, its size, the limit and its setting.
        """
        limit, setting = self.of(parser)
        variable = LIMIT_ENV_NAMES[setting.split("[")[0]]
        for candidate in (Path(path), *parser.companions(path, conf)):
            try:
                st = files.stat(candidate)
            except (PathError, NotFoundError, OSError):
                continue
            if (st.st_mode & 0o170000) == 0o100000 and st.st_size > limit:  # regular files only
                raise LimitError(f"{files.shown(candidate)!r} ({st.st_size} bytes, for parser {parser.name!r})",
                                 limit, setting, variable)


def trajectory_nbytes(trajectory: Trajectory) -> int:
    """Bytes of the numpy arrays ``trajectory`` holds (poses, times, image names, point cloud)."""
    arrays: list[np.ndarray | None] = [trajectory.timestamps_s, trajectory.positions_xyz_m, trajectory.timestamps_us,
                                       trajectory.orientations_wxyz, trajectory.headings_deg, trajectory.gps_lla,
                                       trajectory.valid, trajectory.indices, *trajectory.images.values()]
    if trajectory.point_cloud is not None:
        arrays += [trajectory.point_cloud.xyz_m, trajectory.point_cloud.rgb]
    unique = {id(a): a for a in arrays if a is not None}  # cameras may share one array of names (KITTI)
    return sum(int(a.nbytes) for a in unique.values())
