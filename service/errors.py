"""The one exception the service raises for a request it will not serve, and its JSON form."""

from __future__ import annotations

from typing import Any


class ApiError(Exception):
    """An HTTP error answered as ``{"error": code, "message": message[, "detail": ...]}``."""

    def __init__(self, status: int, code: str, message: str, detail: list[dict[str, Any]] | None = None, headers: dict[str, str] | None = None) -> None:
        super().__init__(message)
        self.status = status
        self.code = code
        self.message = message
        self.detail = detail
        self.headers = headers

    def body(self) -> dict[str, Any]:
        out: dict[str, Any] = {"error": self.code, "message": self.message}
        if self.detail is not None:
            out["detail"] = self.detail
        return out


def validation(message: str, detail: list[dict[str, Any]] | None = None) -> ApiError:
    return ApiError(422, "validation", message, detail)


def not_found(message: str) -> ApiError:
    return ApiError(404, "not_found", message)
