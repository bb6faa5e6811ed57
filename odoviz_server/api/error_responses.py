"""The one place where exceptions become HTTP answers.

* :class:`OdovizError` -> its ``http_status`` with ``to_dict()`` as JSON (ParseError: 422 with file,
  line and reason);
* request validation -> 422 ``{"error": "ValidationError", "message", "detail"}``;
* anything else -> 500 ``{"error": "InternalError"}`` without a traceback (it goes to the log), and
  the server goes on serving.

Answers never reveal where the server keeps its data: absolute paths under the data root are made
relative to it, other absolute paths in a ParseError are cut to their file name.
"""

from __future__ import annotations

import logging

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse

from odoviz_server.errors import OdovizError
from odoviz_server.paths import error_body

log = logging.getLogger("odoviz_server.api")


def install_error_handlers(app: FastAPI) -> None:
    """Register the exception handlers on ``app``."""
    app.add_exception_handler(OdovizError, _odoviz_error)  # type: ignore[arg-type]
    app.add_exception_handler(RequestValidationError, _validation_error)  # type: ignore[arg-type]
    app.add_exception_handler(Exception, _unexpected_error)


async def _odoviz_error(request: Request, error: OdovizError) -> JSONResponse:
    return JSONResponse(error_body(error, request.app.state.settings.data_root), status_code=error.http_status)


async def _validation_error(request: Request, error: RequestValidationError) -> JSONResponse:
    detail = [{"loc": list(e.get("loc", ())), "msg": e.get("msg", ""), "type": e.get("type", "")}
              for e in error.errors()]
    message = "; ".join(f"{'.'.join(map(str, d['loc']))}: {d['msg']}" for d in detail)
    return JSONResponse({"error": "ValidationError", "message": message, "detail": detail}, status_code=422)


async def _unexpected_error(request: Request, error: Exception) -> JSONResponse:
    log.error("unexpected error on %s %s", request.method, request.url.path, exc_info=error)
    return JSONResponse({"error": "InternalError", "message": "internal server error (see the server log)"},
                        status_code=500)
