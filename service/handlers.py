"""How errors become HTTP answers: the domain errors of service/errors.py (404, 409, 422),
validation errors in FastAPI's shape without the echoed input, and a body nested too deep for
the JSON parser (422, not FastAPI's 400). Bad input is a 4xx naming the field and the rule,
never a 500."""

from __future__ import annotations

from fastapi import FastAPI, Request
from fastapi.exception_handlers import http_exception_handler
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from starlette.exceptions import HTTPException as StarletteHTTPException

from service.errors import Conflict, InvalidTransition, NotFound, RequestInvalid
from service.schemas import MAX_NESTING


def install(app: FastAPI) -> None:
    async def not_found(request: Request, exc: Exception) -> JSONResponse:
        return JSONResponse({"detail": str(exc)}, status_code=404)

    async def conflict(request: Request, exc: Exception) -> JSONResponse:
        return JSONResponse({"detail": str(exc)}, status_code=409)

    async def invalid(request: Request, exc: Exception) -> JSONResponse:
        assert isinstance(exc, RequestInvalid)
        return JSONResponse({"detail": exc.errors}, status_code=422)

    async def unparsable(request: Request, exc: Exception) -> JSONResponse:
        # FastAPI's default echoes each offending input back: a lone surrogate cannot be
        # encoded, a deep object overflows the encoder. The field and the rule are enough.
        assert isinstance(exc, RequestValidationError)
        detail = [
            {
                "loc": [_printable(p) for p in e.get("loc", ())],
                "msg": _printable(e.get("msg", "")),
                "type": _printable(e.get("type", "")),
            }
            for e in exc.errors()
        ]
        return JSONResponse({"detail": detail}, status_code=422)

    async def http_error(request: Request, exc: Exception) -> Response:
        assert isinstance(exc, StarletteHTTPException)
        if exc.status_code == 400 and isinstance(exc.__cause__, RecursionError):
            # FastAPI's "error parsing the body": json.loads past the recursion limit
            return JSONResponse(
                {
                    "detail": [
                        {
                            "loc": ["body"],
                            "msg": "the JSON body nests too deep to parse "
                            f"(a sweep nests at most {MAX_NESTING} levels)",
                            "type": "json_too_deep",
                        }
                    ]
                },
                status_code=422,
            )
        return await http_exception_handler(request, exc)

    app.add_exception_handler(NotFound, not_found)
    app.add_exception_handler(InvalidTransition, conflict)
    app.add_exception_handler(Conflict, conflict)
    app.add_exception_handler(RequestInvalid, invalid)
    app.add_exception_handler(RequestValidationError, unparsable)
    app.add_exception_handler(StarletteHTTPException, http_error)


def _printable(value: object) -> str | int:
    """A location part or message as JSON can carry it: lone surrogates escaped."""
    if isinstance(value, int) and not isinstance(value, bool):
        return value
    return str(value).encode("utf-8", "backslashreplace").decode("utf-8")
