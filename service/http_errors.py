"""Domain errors as HTTP answers: the one place that knows each error's status and code.

Every error answer is JSON ``{"error": code, "message": text[, "detail": [...]]}``, with
``Retry-After`` when the error says when to retry and ``WWW-Authenticate`` on 401. The
routes, the middlewares (``service.auth``, ``service.app.BodyLimit``) and the exception
handlers ``install`` registers all answer through ``answer``.
"""

from __future__ import annotations

from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from planner.cell import UNION_TAGS
from service import errors as e

#: kind -> (HTTP status, the body's "error" code); a subclass not listed takes its base's
STATUS: dict[type[e.DomainError], tuple[int, str]] = {
    e.InvalidInput: (422, "validation"),
    e.Unauthorized: (401, "unauthorized"),
    e.LoopbackOnly: (403, "loopback_only"),
    e.NotFound: (404, "not_found"),
    e.SessionBusy: (409, "busy"),
    e.RoadmapMismatch: (409, "roadmap_mismatch"),
    e.SessionLost: (410, "session_lost"),
    e.TooManySessions: (429, "too_many_sessions"),
    e.InternalError: (500, "internal_error"),
    e.Unavailable: (503, "unavailable"),
    e.DomainError: (500, "internal_error"),
}

_CHALLENGE = {"WWW-Authenticate": 'Bearer realm="servoplan"'}


def status_of(exc: e.DomainError) -> tuple[int, str]:
    for cls in type(exc).__mro__:
        if cls in STATUS:
            return STATUS[cls]  # type: ignore[index]
    return 500, "internal_error"  # pragma: no cover - DomainError is in the table


def answer(exc: e.DomainError) -> tuple[int, dict[str, Any], dict[str, str]]:
    """(status, JSON body, headers) of ``exc``."""
    status, code = status_of(exc)
    body: dict[str, Any] = {"error": code, "message": exc.message}
    if exc.detail is not None:
        body["detail"] = exc.detail
    headers: dict[str, str] = {}
    if exc.retry_after is not None:
        headers["Retry-After"] = f"{exc.retry_after:g}"
    if status == 401:
        headers.update(_CHALLENGE)
    return status, body, headers


def _loc(loc: Any) -> str:
    parts = [str(x) for x in loc if x not in UNION_TAGS]
    if parts and parts[0] in ("body", "path", "query", "header"):
        parts = parts[1:]
    return ".".join(parts) or "(body)"


def validation_body(errors: list[dict[str, Any]], hint: str = "") -> dict[str, Any]:
    """The 422 body of pydantic's errors (REST and the stream's error frames): ``message``
    for a person (each field and what is wrong, in our words; ``hint`` first when given),
    ``detail`` as pydantic gave it."""
    detail = [{"loc": _loc(x.get("loc", ())), "msg": str(x.get("msg", "")), "type": x.get("type", "")} for x in errors[:50]]
    message = _validation_message(errors)
    return {"error": "validation", "message": f"{hint}; {message}" if hint else message, "detail": detail}


def _not_json(request: Request, errors: list[dict[str, Any]]) -> str:
    """Why the body as a whole failed, when that is its emptiness or its Content-Type (FastAPI
    reads a body as JSON when its type is application/json or application/*+json)."""
    whole = {x.get("type") for x in errors if tuple(x.get("loc", ())) == ("body",)}
    if "missing" in whole:
        return "the request body is empty: send a JSON object with Content-Type: application/json"
    ctype = request.headers.get("content-type", "")
    main, _, sub = ctype.split(";")[0].strip().lower().partition("/")
    if whole & {"model_attributes_type", "dict_type"} and not (main == "application" and (sub == "json" or sub.endswith("+json"))):
        got = f"Content-Type {ctype!r}" if ctype else "no Content-Type"
        return f"the body was not read as JSON ({got}): send it with Content-Type: application/json"
    return ""


def _validation_message(errors: list[dict[str, Any]]) -> str:
    lines = []
    for err in errors[:10]:
        kind = err.get("type", "")
        msg = str(err.get("msg", "")).removeprefix("Value error, ")
        if kind == "json_invalid":
            ctx = err.get("ctx", {}) or {}
            return f"the request body is not valid JSON ({ctx.get('error', msg)}); send Content-Type: application/json"
        if kind == "extra_forbidden":
            msg = "unknown field (misspelt?)"
        elif kind == "finite_number":
            msg = "must be a finite number (JSON has no NaN or infinity; send null for an untracked feature)"
        elif kind == "missing":
            msg = "required field missing"
        lines.append(f"{_loc(err.get('loc', ()))}: {msg}")
    if len(errors) > 10:
        lines.append(f"... and {len(errors) - 10} more")
    return "; ".join(lines)


def install(app: FastAPI, on_reject: Any) -> None:
    """Register the handlers: domain errors, request validation, Starlette's own HTTP errors.
    ``on_reject(status)`` counts each refusal (the metrics)."""

    @app.exception_handler(e.DomainError)
    async def _domain(request: Request, exc: e.DomainError) -> JSONResponse:
        status, body, headers = answer(exc)
        on_reject(status)
        return JSONResponse(body, status_code=status, headers=headers or None)

    @app.exception_handler(RequestValidationError)
    async def _invalid(request: Request, exc: RequestValidationError) -> JSONResponse:
        on_reject(422)
        errs = list(exc.errors())
        return JSONResponse(validation_body(errs, _not_json(request, errs)), status_code=422)

    @app.exception_handler(Exception)
    async def _internal(request: Request, exc: Exception) -> JSONResponse:
        """Anything no other handler answers: a JSON 500 that names no server detail (the
        log has the traceback), instead of Starlette's plain-text one."""
        on_reject(500)
        return JSONResponse({"error": "internal_error", "message": f"internal error ({type(exc).__name__}) on {request.method} {request.url.path}; "
                             "the service logged it: please report it with the time of the request"}, status_code=500)

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        if exc.status_code == 400 and exc.detail == "There was an error parsing the body":
            # FastAPI's answer to a body it cannot even decode (not UTF-8): the same 422 as malformed JSON
            cause = exc.__cause__
            why = f"{type(cause).__name__}: {cause}" if cause is not None else "unreadable"
            on_reject(422)
            return JSONResponse({"error": "validation", "message": f"the request body is not valid JSON ({why}); send UTF-8 JSON with Content-Type: application/json"}, status_code=422)
        on_reject(exc.status_code)
        code = {404: "not_found", 405: "method_not_allowed"}.get(exc.status_code, "http_error")
        message = f"no route {request.method} {request.url.path}; see /docs" if exc.status_code in (404, 405) else str(exc.detail)
        return JSONResponse({"error": code, "message": message}, status_code=exc.status_code, headers=getattr(exc, "headers", None))
