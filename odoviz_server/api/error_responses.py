"""The one place where exceptions become HTTP answers.

* :class:`OdovizError` -> its ``http_status`` with ``to_dict()`` as JSON (ParseError: 422 with file,
  line and reason);
* request validation -> 422 ``{"error": "ValidationError", "message", "detail"}``;
* Starlette's HTTPException (unknown route, wrong method) -> its status, ``{"error", "message"}``;
* an OSError a client's path can cause (ENAMETOOLONG, ELOOP, EACCES, ENOENT, ...) -> the PathError
  (403) or NotFoundError (404) it amounts to; a path with a lone surrogate -> PathError;
* anything else -> 500 ``{"error": "InternalError"}`` without a traceback (it goes to the log), and
  the server goes on serving.

Answers never reveal where the server keeps its data: absolute paths under the data root are made
relative to it, other absolute paths in a ParseError are cut to their file name.
"""

from __future__ import annotations

import errno
import logging
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from odoviz_server.errors import NotFoundError, OdovizError, PathError
from odoviz_server.paths import error_body, relative_to_root

log = logging.getLogger("odoviz_server.api")


def install_error_handlers(app: FastAPI) -> None:
    """Register the exception handlers on ``app``."""
    app.add_exception_handler(OdovizError, _odoviz_error)  # type: ignore[arg-type]
    app.add_exception_handler(RequestValidationError, _validation_error)  # type: ignore[arg-type]
    app.add_exception_handler(StarletteHTTPException, _http_error)  # type: ignore[arg-type]
    app.add_exception_handler(OSError, _os_error)  # type: ignore[arg-type]
    app.add_exception_handler(UnicodeEncodeError, _unencodable_path)  # type: ignore[arg-type]
    app.add_exception_handler(Exception, _unexpected_error)
    document_errors(app)


#: The typed-error answers any operation may give, documented on every one in the OpenAPI schema
#: (schemathesis checks that no answer has an undocumented status; docs/limits.md). 401 is the
#: accounts layer's to document (password mode only, api/auth_routes.py).
COMMON_ERRORS = {
    "400": "a malformed request (e.g. a Host header this server does not serve)",
    "403": "a path leaving the data root, another user's job, a refused Origin",
    "404": "no such file, folder, trajectory, job or route",
    "413": "over a limit: request body, image pixels, parser input, job params (docs/limits.md)",
    "422": "invalid parameters, body or file content (named in the message)",
    "429": "rate limit or job queue full (docs/limits.md)",
}
#: Statuses of a few route families only: job states and auth modes (409), a missing extra (501).
PREFIX_ERRORS = {"/api/jobs": {"409": "the job is not in a state that allows this",
                               "501": "the kind needs an optional extra that is not installed"},
                 "/api/auth": {"409": "not possible in this auth mode"}}
ERROR_SCHEMA = {"type": "object", "required": ["error", "message"],
                "properties": {"error": {"type": "string"}, "message": {"type": "string"}}}


def document_errors(app: FastAPI) -> None:
    """Add :data:`COMMON_ERRORS` (and :data:`PREFIX_ERRORS`) to every operation of ``app``'s
    OpenAPI schema, with the ``{"error", "message"}`` body; a route's own description wins."""
    build = app.openapi

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is not None:
            return app.openapi_schema
        schema = build()
        schema.setdefault("components", {}).setdefault("schemas", {})["Error"] = ERROR_SCHEMA
        body = {"application/json": {"schema": {"$ref": "#/components/schemas/Error"}}}
        for path, operations in schema.get("paths", {}).items():
            extra = {k: v for prefix, codes in PREFIX_ERRORS.items() if path.startswith(prefix) for k, v in codes.items()}
            for operation in operations.values():
                responses = operation.setdefault("responses", {})
                for code, text in {**COMMON_ERRORS, **extra}.items():
                    responses.setdefault(code, {"description": text, "content": body})
        return schema

    app.openapi = openapi  # type: ignore[method-assign]


async def _odoviz_error(request: Request, error: OdovizError) -> JSONResponse:
    return JSONResponse(error_body(error, request.app.state.settings.data_root), status_code=error.http_status)


async def _validation_error(request: Request, error: RequestValidationError) -> JSONResponse:
    detail = [{"loc": list(e.get("loc", ())), "msg": e.get("msg", ""), "type": e.get("type", "")}
              for e in error.errors()]
    message = "; ".join(f"{'.'.join(map(str, d['loc']))}: {d['msg']}" for d in detail)
    if any(d["type"] == "json_invalid" for d in detail):  # loc is ("body", <character offset>)
        where = next(d["loc"][1] for d in detail if d["type"] == "json_invalid" and len(d["loc"]) > 1)
        message = f"body: invalid JSON at character {where}"
    return JSONResponse({"error": "ValidationError", "message": message, "detail": detail}, status_code=422)


#: Starlette's own HTTP errors (unknown route, wrong method, ...) -> the ``error`` name we answer.
_HTTP_ERROR_NAMES = {400: "BadRequest", 401: "Unauthorized", 403: "Forbidden", 404: "NotFound",
                     405: "MethodNotAllowed", 406: "NotAcceptable", 413: "LimitError", 415: "UnsupportedMediaType"}
#: OSErrors a client's path can cause (a name over 255 bytes, a symlink loop, a file turned folder):
#: they are answered like the typed error they amount to, never 500.
_OS_ERRORS: dict[int, type[OdovizError]] = {errno.ENAMETOOLONG: PathError, errno.ELOOP: PathError,
                                           errno.EACCES: PathError, errno.EPERM: PathError,
                                           errno.ENOENT: NotFoundError, errno.ENOTDIR: NotFoundError}


async def _http_error(request: Request, error: StarletteHTTPException) -> JSONResponse:
    """Starlette's HTTPException (e.g. 404 for an unknown route, 405) in our ``{"error": ...}`` shape."""
    name = _HTTP_ERROR_NAMES.get(error.status_code, "HTTPError")
    return JSONResponse({"error": name, "message": str(error.detail)}, status_code=error.status_code,
                        headers=getattr(error, "headers", None))


async def _os_error(request: Request, error: OSError) -> JSONResponse:
    kind = _OS_ERRORS.get(error.errno or 0)
    if kind is None:
        return await _unexpected_error(request, error)
    data_root = request.app.state.settings.data_root
    name = relative_to_root(data_root, error.filename) if isinstance(error.filename, str) else "a path"
    if len(name) > 80:
        name = name[:40] + "..." + name[-20:]
    typed = kind(f"{name!r}: {error.strerror or 'cannot be opened'}")
    return JSONResponse(error_body(typed, data_root), status_code=typed.http_status)


async def _unencodable_path(request: Request, error: UnicodeEncodeError) -> JSONResponse:
    """A lone surrogate (JSON's ``"\\ud800"``) reaching the file system: only client text holds those."""
    if error.reason != "surrogates not allowed":
        return await _unexpected_error(request, error)
    typed = PathError("a path holds an unpaired UTF-16 surrogate, which no file name can hold")
    return JSONResponse(typed.to_dict(), status_code=typed.http_status)


async def _unexpected_error(request: Request, error: Exception) -> JSONResponse:
    log.error("unexpected error on %s %s", request.method, request.url.path, exc_info=error)
    return JSONResponse({"error": "InternalError", "message": "internal server error (see the server log)"},
                        status_code=500)
