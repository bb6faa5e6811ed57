"""The parser interface: one subclass per dataset format, one file each under ``parsers/``.

A parser declares what it reads (name, description, path keywords, a content sniffer), its
defaults (conf, view offsets, sampling), and turns a file into a :class:`Trajectory`. It is
registered through the plugin mechanism (see ``registry.py`` and ``docs/parsers.md``).

Every file a parser reads, the one it was given and each companion it finds beside it, is opened
through ``self.files`` (a :class:`~odoviz_server.io.confined.ConfinedFiles` the store hands it), so a
symlink planted as a companion cannot make it read outside the data root.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field, replace
from functools import wraps
from pathlib import Path
from typing import Any, ClassVar

from odoviz_server.errors import ConfError
from odoviz_server.io.confined import UNCONFINED, ConfinedFiles
from odoviz_server.model.thresholds import threshold_to_json
from odoviz_server.model.trajectory import Trajectory
from odoviz_server.model.up_axis import UP_AXES, UP_ROTATIONS_DEG, ground_axes_for

__all__ = ["UP_AXES", "Offsets", "Parser", "ParserInfo", "Progress", "SamplingDefaults", "ground_axes_for",
           "no_progress"]

#: Progress callback: fraction done in [0, 1] and a short message.
Progress = Callable[[float, str], None]


def no_progress(fraction: float, message: str) -> None:
    """A progress callback that ignores its arguments."""


@dataclass(frozen=True)
class Offsets:
    """How the viewer places a dataset's frame by default (docs/methods.md §5).

    Attributes:
        position_m: (x, y, z) translation added after rotation, metres.
        rotation_deg: (x, y, z) rotations about the axes, degrees (multiples of 45 in the GUI).
        invert_position / invert_rotation: per-axis sign flips of the position / rotation values.
        swap_position / swap_rotation: a pair of axes to exchange, e.g. ``("y", "z")``, or None.
        scale: uniform scale.
    """

    position_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rotation_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)
    invert_position: tuple[bool, bool, bool] = (False, False, False)
    invert_rotation: tuple[bool, bool, bool] = (False, False, False)
    swap_position: tuple[str, str] | None = None
    swap_rotation: tuple[str, str] | None = None
    scale: float = 1.0


@dataclass(frozen=True)
class SamplingDefaults:
    """Adaptive sampling thresholds (docs/methods.md §2): every ``every_m`` metres or ``every_deg`` degrees
    of accumulated heading change (``math.inf`` = uniform distance sampling)."""

    every_m: float
    every_deg: float = math.inf

    def to_dict(self) -> dict[str, float | None]:
        # JSON has no infinity: None stands for "never by heading".
        return {"every_m": self.every_m, "every_deg": threshold_to_json(self.every_deg)}


@dataclass(frozen=True)
class ParserInfo:
    """What the API and CLI show about a parser."""

    name: str
    version: str
    description: str
    dataset: str
    path_keywords: tuple[str, ...]
    file_patterns: tuple[str, ...]
    cameras: tuple[str, ...]
    default_conf: dict[str, Any] = field(default_factory=dict)
    default_offsets: dict[str, Any] = field(default_factory=dict)
    default_sampling: dict[str, float | None] = field(default_factory=dict)
    plugin: str = ""


class Parser(ABC):
    """Base class of dataset parsers. Subclasses set the class attributes and implement
    :meth:`sniff`, :meth:`load` and :meth:`image_path`. Parsers are stateless: one instance may
    serve many requests at once.

    Args:
        files: the opener every file must be read through (``self.files``). The store sets it on
            each instance it builds (confined to the data root, or for the CLI to the named file's
            :meth:`companion_folder`); a parser built without one reads anywhere, which is only
            for scripts and tests that call :meth:`load` directly.
    """

    #: The opener of this instance (see the class docstring and docs/parsers.md, "Opening files").
    files: ConfinedFiles = UNCONFINED

    #: Unique registry name, e.g. ``"kitti"``. Lower case, no spaces.
    name: ClassVar[str]
    #: Bump when the output of :meth:`load` changes: it is part of the cache key.
    version: ClassVar[str] = "1"
    #: One line for humans.
    description: ClassVar[str]
    #: Dataset name shown to users.
    dataset: ClassVar[str]
    #: Lower-case words in a path that suggest this parser, e.g. ``("kitti",)``.
    path_keywords: ClassVar[tuple[str, ...]] = ()
    #: Glob patterns of the file names this parser opens, e.g. ``("ins.csv",)``.
    file_patterns: ClassVar[tuple[str, ...]] = ()
    #: Camera variants a pose may have an image for, e.g. ``("stereo_centre",)``.
    cameras: ClassVar[tuple[str, ...]] = ()
    #: Recognised conf keys with their default values; the types of the defaults are enforced.
    default_conf: ClassVar[Mapping[str, Any]] = {}
    default_offsets: ClassVar[Offsets] = Offsets()
    default_sampling: ClassVar[SamplingDefaults] = SamplingDefaults(every_m=10.0)
    #: The frame's up axis, one of :data:`UP_AXES` (``"+z"`` for ENU, ``"-y"`` for a camera frame with
    #: y down such as KITTI's). A subclass that sets it gets the matching :attr:`ground_axes`.
    up_axis: ClassVar[str] = "+z"
    #: The two position axes spanning the ground plane (distances ignore the third): x-y for ENU
    #: frames, x-z for KITTI's camera frame. Derived from :attr:`up_axis` unless set as well.
    ground_axes: ClassVar[tuple[int, int]] = (0, 1)
    #: Allowed values of conf keys whose value is one of a few words, e.g.
    #: ``{"up_axis": UP_AXES}``; :meth:`resolve_conf` refuses anything else.
    conf_choices: ClassVar[Mapping[str, tuple[Any, ...]]] = {}

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        if "up_axis" in cls.__dict__:
            derived = ground_axes_for(cls.up_axis)
            if "ground_axes" not in cls.__dict__:
                cls.ground_axes = derived
            elif tuple(sorted(cls.ground_axes)) != derived:
                raise TypeError(f"parser {cls.__name__}: ground_axes {cls.ground_axes} contradict up_axis "
                                f"{cls.up_axis!r}")
        if "load" in cls.__dict__:
            # Every trajectory carries the up axis it was loaded with (the conf's for TUM), so that
            # sampling, matching, locations and headings read it from the trajectory, not the class;
            # wrapping here covers plugin parsers too, without each load() having to remember it.
            cls.load = _with_frame_axes(cls.load)  # type: ignore[method-assign]

    def __init__(self, files: ConfinedFiles | None = None) -> None:
        if files is not None:
            self.files = files

    @classmethod
    @abstractmethod
    def sniff(cls, path: Path, head: str) -> float:
        """How confident (0 = not mine, 1 = certainly mine) that ``path`` is this format.

        Args:
            path: the file.
            head: its first few kilobytes decoded as text (errors replaced); may be cut mid-line.
        """

    @abstractmethod
    def load(self, path: Path, conf: Mapping[str, Any], progress: Progress = no_progress) -> Trajectory:
        """Parse ``path`` (already confined to the data root) with a validated ``conf``.

        Read ``path`` and every companion through ``self.files`` (``read_text_bytes``, ``read_text``,
        ``open_bytes``, ``is_file`` ...), never with ``open()``.

        Raises:
            ParseError: naming the file, line and reason for anything malformed.
            PathError: from ``self.files``, for a companion that leads outside the data root.
        """

    @classmethod
    def companions(cls, path: Path, conf: Mapping[str, Any]) -> Sequence[Path]:
        """Other files or folders whose state changes what :meth:`load` returns for ``path``
        (e.g. RobotCar's ``stereo.timestamps`` or image folder, KITTI's ``times.txt``), listed
        whether they exist or not. The cache key covers their existence, size and mtime, so
        adding, changing or removing one of them is noticed."""
        return ()

    @classmethod
    def companion_folder(cls, path: Path) -> Path:
        """The folder holding every file :meth:`load` reads for ``path``: the confinement when no data
        root applies (the CLI on a file the user named). Default: the file's own folder; a format whose
        companions sit in a sibling folder (KITTI's ``sequences/`` beside ``poses/``) names their parent."""
        return Path(path).parent

    def image_path(self, trajectory: Trajectory, index: int, camera: str) -> Path | None:
        """Absolute path where the image of pose ``index`` (0-based position in ``trajectory``) for
        ``camera`` lives, or None when the pose has no image for it. The file may not exist."""
        names = trajectory.images.get(camera)
        if names is None or not names[index]:
            return None
        root = self.image_root(trajectory, camera)
        return None if root is None else root / str(names[index])

    def image_root(self, trajectory: Trajectory, camera: str) -> Path | None:
        """Folder that image names of ``camera`` are relative to; used by the default :meth:`image_path`."""
        return None

    @classmethod
    def raw_image_bayer(cls, parts: Sequence[str]) -> str | None:
        """The Bayer pattern (e.g. ``"GBRG"``) when the image at a data-root path (its ``parts``,
        e.g. ``("robotcar", "run", "stereo", "centre", "1.png")``) is a raw mosaic of this format,
        else None. ``GET /api/images/...`` asks every parser, so any image of the data root is
        demosaiced without the API knowing a format."""
        return None

    @classmethod
    def resolve_conf(cls, conf: Mapping[str, Any] | None) -> dict[str, Any]:
        """``default_conf`` updated with ``conf``; unknown keys and wrong types raise ConfError."""
        merged = dict(cls.default_conf)
        for key, value in (conf or {}).items():
            if key not in cls.default_conf:
                known = ", ".join(sorted(cls.default_conf)) or "none"
                raise ConfError(f"parser {cls.name!r}: unknown conf key {key!r} (known: {known})")
            merged[key] = _coerce(cls.name, key, cls.default_conf[key], value)
        for key, allowed in cls.conf_choices.items():
            if key in merged and merged[key] not in allowed:
                words = ", ".join(repr(a) for a in allowed)
                raise ConfError(f"parser {cls.name!r}: conf key {key!r} must be one of {words}, got {merged[key]!r}")
        return merged

    @classmethod
    def up_axis_for(cls, conf: Mapping[str, Any] | None) -> str:
        """The up axis of a file loaded with ``conf``: the conf's ``up_axis`` where the parser has that
        key (formats whose frame is unknown, e.g. TUM), else the declared :attr:`up_axis`."""
        if conf and "up_axis" in cls.default_conf and conf.get("up_axis"):
            return str(conf["up_axis"])
        return cls.up_axis

    @classmethod
    def default_offsets_of(cls, conf: Mapping[str, Any] | None) -> Offsets:
        """The viewer's default offsets for a file loaded with ``conf``: :attr:`default_offsets`, or,
        where the conf's up axis differs from the declared one (a TUM camera-frame estimate), those
        with the rotation that turns that up axis to the scene's +z."""
        up = cls.up_axis_for(conf)
        if up == cls.up_axis:
            return cls.default_offsets
        return replace(cls.default_offsets, rotation_deg=UP_ROTATIONS_DEG[up])

    @classmethod
    def frame_axes(cls, trajectory: Trajectory, conf: Mapping[str, Any] | None) -> Trajectory:
        """``trajectory`` with ``meta.up_axis`` and ``meta.ground_axes`` those of ``conf``
        (:meth:`up_axis_for`, :meth:`ground_axes_of`); the same object when they already are."""
        up, axes = cls.up_axis_for(conf), cls.ground_axes_of(conf)
        meta = trajectory.meta
        if meta.up_axis == up and meta.ground_axes == axes:
            return trajectory
        return trajectory.replace(meta=replace(meta, up_axis=up, ground_axes=axes))

    @classmethod
    def ground_axes_of(cls, conf: Mapping[str, Any] | None) -> tuple[int, int]:
        """The ground-plane axes of a file loaded with ``conf`` (see :meth:`up_axis_for`); a parser
        that set only :attr:`ground_axes` keeps them."""
        up = cls.up_axis_for(conf)
        return ground_axes_for(up) if up != cls.up_axis else (int(cls.ground_axes[0]), int(cls.ground_axes[1]))

    @classmethod
    def ground_plane_of(cls, conf: Mapping[str, Any] | None) -> str:
        """How summaries name that plane, e.g. ``"x-z (up -y)"`` (without the up axis when the
        parser declared only :attr:`ground_axes`)."""
        a, b = cls.ground_axes_of(conf)
        up = cls.up_axis_for(conf)
        return f"{'xyz'[a]}-{'xyz'[b]}" + (f" (up {up})" if ground_axes_for(up) == (a, b) else "")

    @classmethod
    def info(cls, plugin: str = "") -> ParserInfo:
        return ParserInfo(
            name=cls.name, version=cls.version, description=cls.description, dataset=cls.dataset,
            path_keywords=tuple(cls.path_keywords), file_patterns=tuple(cls.file_patterns),
            cameras=tuple(cls.cameras), default_conf=dict(cls.default_conf),
            default_offsets=asdict(cls.default_offsets), default_sampling=cls.default_sampling.to_dict(),
            plugin=plugin,
        )


def _with_frame_axes(load: Callable[..., Trajectory]) -> Callable[..., Trajectory]:
    """``load`` whose result gets the up axis and ground plane of its conf (:meth:`Parser.frame_axes`)."""
    if getattr(load, "_sets_frame_axes", False):  # a subclass's load already wrapped, inherited as is
        return load

    @wraps(load)
    def wrapper(self: Parser, path: Path, conf: Mapping[str, Any], progress: Progress = no_progress) -> Trajectory:
        return type(self).frame_axes(load(self, path, conf, progress), conf)

    wrapper._sets_frame_axes = True  # type: ignore[attr-defined]
    return wrapper


def _coerce(parser: str, key: str, default: Any, value: Any) -> Any:
    """``value`` checked against the type of ``default`` (ints are accepted for floats)."""
    if default is None or value is None and default is None:
        return value
    kind = type(default)
    if kind is bool:
        ok = isinstance(value, bool)
    elif kind is float:
        ok = isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)
        value = float(value) if ok else value
    elif kind is int:
        ok = isinstance(value, int) and not isinstance(value, bool)
    else:
        ok = isinstance(value, kind)
    if not ok:
        raise ConfError(f"parser {parser!r}: conf key {key!r} must be {kind.__name__}, got {value!r}")
    return value
