"""Typed errors. Each carries what a user needs to fix the problem; the HTTP status and the CLI
exit code of every error are decided in one place each (``api/error_responses.py`` and ``cli/main.py``)."""

from __future__ import annotations

from pathlib import Path


class OdovizError(Exception):
    """Base of every error this project raises on purpose (never a bug)."""

    #: HTTP status the API answers with; the CLI maps every OdovizError to exit code 2.
    http_status = 400

    def __init__(self, message: str) -> None:
        super().__init__(message)
        self.message = message

    def to_dict(self) -> dict[str, object]:
        """A JSON-able description: ``{"error": <class name>, "message": ...}`` plus subclass fields."""
        return {"error": type(self).__name__, "message": self.message}


class ParseError(OdovizError):
    """A file could not be read as the format its parser expects.

    Args:
        file: the file that is wrong.
        reason: what is wrong, e.g. ``"expected 15 columns, found 14"``.
        line: 1-based line number where the problem is, when it is on one line.
        field: the column or key that is wrong, when known.
    """

    http_status = 422

    def __init__(self, file: Path | str, reason: str, line: int | None = None, field: str | None = None):
        self.file = str(file)
        self.reason = reason
        self.line = line
        self.field = field
        where = self.file if line is None else f"{self.file}:{line}"
        what = reason if field is None else f"{field}: {reason}"
        super().__init__(f"{where}: {what}")

    def to_dict(self) -> dict[str, object]:
        return {**super().to_dict(), "file": self.file, "line": self.line, "field": self.field,
                "reason": self.reason}


class ConfError(OdovizError):
    """Invalid parameters: an unknown conf key, a wrong type, a value out of range."""

    http_status = 422


class UnknownParserError(OdovizError):
    """No parser of that name is registered, or none recognises the file."""

    http_status = 422


class PathError(OdovizError):
    """A path that is not allowed: outside the data root, absolute, with ``..`` or NUL bytes."""

    http_status = 403


class NotFoundError(OdovizError):
    """A file, directory or loaded trajectory that does not exist."""

    http_status = 404


class PluginError(OdovizError):
    """A plugin failed to load, or registered a name that is already taken."""

    http_status = 500


class MissingExtraError(OdovizError):
    """A feature needs an optional extra (e.g. PyTorch for training) that is not installed here.

    Args:
        extra: the extra's name, e.g. ``"train"`` (installed with ``pip install 'odoviz-server[train]'``).
        what: what needed it, e.g. ``"job kind 'train_descriptor'"``.
        missing: the module that failed to import, e.g. ``"torch"``.
    """

    http_status = 501

    def __init__(self, extra: str, what: str, missing: str) -> None:
        self.extra, self.what, self.missing = extra, what, missing
        super().__init__(f"{what} needs the optional extra 'odoviz-server[{extra}]' ({missing} is not installed): "
                         f"pip install 'odoviz-server[{extra}]'")

    def to_dict(self) -> dict[str, object]:
        return {**super().to_dict(), "extra": self.extra, "missing": self.missing}


class LimitError(OdovizError):
    """An input over one of the server's resource limits (docs/limits.md): a request body, an image's
    pixels, a parser's input file, a job's parameters.

    Args:
        what: what was too large, e.g. ``"image 'a.png' (20000x20000 = 400000000 pixels)"``.
        limit: the limit's value, in ``unit``.
        setting: the Settings field that sets it, e.g. ``"max_image_pixels"``.
        variable: its environment variable, e.g. ``"ODOVIZ_MAX_IMAGE_PIXELS"``.
        unit: ``"bytes"``, ``"pixels"``, ``"jobs"``.
    """

    http_status = 413

    def __init__(self, what: str, limit: int, setting: str, variable: str, unit: str = "bytes") -> None:
        self.limit, self.setting, self.variable, self.unit = limit, setting, variable, unit
        super().__init__(f"{what} is over the limit of {limit} {unit} (setting {setting}, {variable})")

    def to_dict(self) -> dict[str, object]:
        return {**super().to_dict(), "limit": self.limit, "unit": self.unit, "setting": self.setting,
                "variable": self.variable}


class QueueFullError(LimitError):
    """A user has as many queued jobs as ``Settings.max_queued_jobs`` allows: wait for some to start."""

    http_status = 429
