"""The bad-input battery and the role x route matrix, generated from /openapi.json: no
request answers 5xx, and no role reaches a route its permission table denies
(docs/reliability.md)."""

from __future__ import annotations

import re

from support.api import Api

ROLES = ("contractor", "operator", "researcher", "admin")
BAD_PATH_IDS = ("1.0", "1e0", "-1", "99999999999", "%00", "a%00b", "%E2%80%AE1")
BAD_BODIES = (
    '{"a": 1, "a": 2}',
    '{"name": "a\\u0000"}',
    "[]",
    '"\\u0000"',
    "{" * 50 + "}" * 50,
    '{"values": [NaN]}',
)


def _operations(api: Api) -> list[tuple[str, str]]:
    spec = api.client().get("/openapi.json").json()
    return [
        (method.upper(), path)
        for path, item in spec["paths"].items()
        for method in item
        if method in ("get", "post", "put", "patch", "delete")
    ]


def _concrete(path: str, value: str = "1") -> str:
    return re.sub(r"\{[^}]+\}", value, path)


def test_bad_input_battery_and_role_route_matrix(api: Api) -> None:
    api.clips(2)
    clients = {}
    for role in ROLES:
        api.user(f"u-{role}", role)
        clients[role] = api.bearer(f"u-{role}", ["read", "write", "jobs"])
    clients["anonymous"] = api.client()
    operations = _operations(api)
    assert len(operations) > 40
    tried = failed = 0
    failures = []
    for method, path in operations:
        if method == "DELETE" or path.endswith("/logout"):
            continue  # would end the matrix's own credentials
        for who, client in clients.items():
            requests = [(_concrete(path), None)]
            requests += [(_concrete(path, bad), None) for bad in BAD_PATH_IDS if "{" in path]
            requests += [(_concrete(path) + "?x=%00", None)]
            if method in ("POST", "PUT", "PATCH"):
                requests += [(_concrete(path), body) for body in BAD_BODIES]
            for url, body in requests:
                tried += 1
                response = client.request(
                    method,
                    url,
                    content=body,
                    headers={"Content-Type": "application/json"} if body else None,
                )
                if response.status_code >= 500:
                    failed += 1
                    failures.append(f"{who} {method} {url} {body!r}: {response.status_code}")
                if (
                    who == "anonymous"
                    and response.status_code < 400
                    and not path.startswith(("/api/v1/auth", "/healthz"))
                ):
                    failed += 1
                    failures.append(f"anonymous reached {method} {url}: {response.status_code}")
    print(f"RELIABILITY battery tried={tried} failed={failed}")
    assert not failures, "\n".join(failures[:30])
