"""A small REST client for the service, as researchers and the pipeline use it."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import httpx

TERMINAL = ("succeeded", "failed", "cancelled")
RETRY_STATUSES = (502, 503, 504)


class ServiceError(RuntimeError):
    """The service answered with an error (its one JSON error shape), or not at all."""

    def __init__(self, message: str, *, status: int | None = None, code: str | None = None):
        super().__init__(message)
        self.status = status
        self.code = code


class JobFailed(ServiceError):
    """A job ended in failed or cancelled."""


class ServiceClient:
    """JSON over HTTP with a bearer token; every error raises :class:`ServiceError`."""

    def __init__(self, base_url: str, token: str | None = None, *, timeout: float = 120.0):
        self.base_url = base_url.rstrip("/")
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        self.http = httpx.Client(base_url=self.base_url, headers=headers, timeout=timeout)

    def close(self) -> None:
        self.http.close()

    def __enter__(self) -> ServiceClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def request(
        self,
        method: str,
        path: str,
        *,
        retries: int = 5,
        expect_json: bool = True,
        **kwargs: Any,
    ) -> Any:
        """Send a request; retry connection failures and 502-504 (callers make POSTs safe to
        repeat with an Idempotency-Key where it matters)."""
        for attempt in range(retries + 1):
            try:
                response = self.http.request(method, path, **kwargs)
            except httpx.TransportError as exc:
                if attempt == retries:
                    raise ServiceError(
                        f"{method} {path}: no answer from the service ({exc})"
                    ) from exc
                time.sleep(min(0.5 * 2**attempt, 8.0))
                continue
            # A 500 is worth another try where repeating is safe: a read, or a write with an
            # idempotency key (a long-running pipeline should outlive a passing fault).
            safe = method == "GET" or "Idempotency-Key" in (kwargs.get("headers") or {})
            retry = response.status_code in RETRY_STATUSES or (safe and response.status_code == 500)
            if retry and attempt < retries:
                time.sleep(min(0.5 * 2**attempt, 8.0))
                continue
            break
        if response.status_code >= 400:
            try:
                error = response.json()["error"]
                message, code = error["message"], error["code"]
            except (ValueError, KeyError, TypeError):
                message, code = response.text[:500], None
            raise ServiceError(
                f"{method} {path}: {response.status_code} {message}",
                status=response.status_code,
                code=code,
            )
        if response.status_code == 204:
            return None
        return response.json() if expect_json else response.content

    def get(self, path: str, **kwargs: Any) -> Any:
        return self.request("GET", path, **kwargs)

    def post(self, path: str, json: Any = None, **kwargs: Any) -> Any:
        return self.request("POST", path, json=json, **kwargs)

    def download(self, path: str) -> bytes:
        """The raw body of a GET."""
        return self.request("GET", path, expect_json=False)

    def list_all(self, path: str, *, params: dict[str, Any] | None = None) -> list[dict]:
        """Every item of a paginated list."""
        items: list[dict] = []
        offset = 0
        while True:
            page = self.get(path, params={**(params or {}), "limit": 100, "offset": offset})
            items.extend(page["items"])
            offset += len(page["items"])
            if not page["items"] or offset >= page.get("total", offset):
                return items

    # Jobs -------------------------------------------------------------------------------

    def launch(self, kind: str, config: dict[str, Any], *, priority: int = 0) -> dict[str, Any]:
        """Queue a job (higher ``priority`` runs first); returns it as the API shows it."""
        return self.post("/api/v1/jobs", {"kind": kind, "config": config, "priority": priority})

    def wait(
        self,
        job_id: int,
        *,
        poll: float = 1.0,
        timeout: float | None = None,
        on_progress: Callable[[dict[str, Any]], None] | None = None,
    ) -> dict[str, Any]:
        """Wait until a job ends; return it when it succeeded, raise JobFailed otherwise."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            job = self.get(f"/api/v1/jobs/{job_id}")
            if on_progress is not None:
                on_progress(job)
            if job["status"] in TERMINAL:
                break
            if deadline is not None and time.monotonic() > deadline:
                raise ServiceError(f"job {job_id} ({job['kind']}) still {job['status']}")
            time.sleep(poll)
        if job["status"] != "succeeded":
            tail = "\n".join(job.get("logs_tail") or [])[-2000:]
            raise JobFailed(
                f"job {job_id} ({job['kind']}) {job['status']}: {job.get('error')}\n{tail}"
            )
        return job
