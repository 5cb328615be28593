"""API robustness (issue 9, part 3): schemathesis against the service's own OpenAPI document, in
process, with a valid admin token so every route is exercised past authentication: no server error
(5xx), every response conforming to the schema it declares (status, content type, headers, body).
Beside it, every protected route answers a missing and a wrong token with 401, and a body over the
limit gets 413.

The service runs over a small virtual booth (the quick one at 64 x 48 pixels, with enough captures
per height that schemathesis never uses them all) with a published calibration (two versions, so
history, diff, reports and activation have something to answer) and no job worker: a calibrate
request queues a job that never runs. Its lifespan runs once for the module (a TestClient); the
ASGI app schemathesis calls is the same app seen without a lifespan, so no second service opens
the same data folder.
"""

from __future__ import annotations

import uuid
import warnings
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import schemathesis
from hypothesis import given, settings
from hypothesis import strategies as st
from schemathesis import Case, GenerationMode
from schemathesis.checks import not_a_server_error
from starlette.types import Receive, Scope, Send

from calibration.transforms import random_transform
from cameras.virtual_backend import VirtualBackend
from service.app import create_app
from service.auth import create_token
from service.extrinsics_document import CameraExtrinsics, ExtrinsicsDocument
from service.publishing import GateVerdict, Publisher
from service.settings import load_settings
from service.store import Role, open_store
from tests.reliability.fuzzing import fuzz_profile

with warnings.catch_warnings():  # starlette prefers httpx2; httpx is what this project installs
    warnings.filterwarnings("ignore", message="Using `httpx` with `starlette.testclient`")
    from fastapi.testclient import TestClient

HOST = "testserver"  # the Host header of both the TestClient and schemathesis' ASGI client
QUICK_SEED = 11
DEFAULT_EXAMPLES, RELIABILITY_EXAMPLES = 15, 400  # per operation (the reliability run explores new cases)
EXAMPLES_PER_OPERATION = [
    pytest.param(DEFAULT_EXAMPLES, id=str(DEFAULT_EXAMPLES)),
    pytest.param(RELIABILITY_EXAMPLES, id=str(RELIABILITY_EXAMPLES), marks=pytest.mark.reliability),
]
STREAM_TIMEOUT_S = 0.5  # GET /api/events follows the stream: read what comes within this long
# fast captures (tiny images), never exhausted (99 per height, the most a scenario has): a simulated
# booth that ran out of captures answers 409, and the other operations would then meet only that
SCENARIO = """base = "quick"
name = "api-schema"
[depth]
width = 64
height = 48
[color]
width = 64
height = 48
[cube]
captures_per_height = 99
"""
PUBLIC = {("GET", "/api/health"), ("GET", "/api/ready"), ("GET", "/problems"), ("GET", "/problems/{slug}")}
# GET /api/ready answers 503 by design while a check fails (here: no worker runs), as its schema declares
READINESS = ("GET", "/api/ready")
WRONG_TOKEN = "booth_000000000000_forged"


class WithoutLifespan:
    """The app for schemathesis' ASGI client: HTTP goes to the running service; the lifespan
    (store, booth, worker) is the TestClient's, started once."""

    def __init__(self, app: Any) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] == "lifespan":
            raise RuntimeError("the lifespan runs in the module's TestClient")  # refused before any message
        await self.app(scope, receive, send)


def _publish_two_versions(data: Path, backend: VirtualBackend) -> None:
    rng = np.random.default_rng(5)
    store = open_store(data / "booth.db")
    publisher = Publisher(store, data / "versions")
    for version in (1, 2):
        cameras = [CameraExtrinsics(serial=serial, row=row, col=col, observations=8, residual_mm=0.5 * version,
                                    residual_deg=0.05, T_reference_from_camera=(
                                        np.eye(4) if (row, col) == (1, 1) else random_transform(rng)).tolist())
                   for row, serials in enumerate(backend.booth.rows, start=1)
                   for col, serial in enumerate(serials, start=1)]
        document = ExtrinsicsDocument(created_at=f"2026-12-1{version}T03:00:00Z", reference_camera=cameras[0].serial,
                                      method="global", cameras=cameras, metrics={"total": {}})
        publisher.publish(document, origin="calibrate", verdict=GateVerdict(True, ()), make_current=True,
                          reason=f"version {version} for the API tests")
    store.close()


@dataclass(frozen=True)
class Service:
    client: TestClient
    tokens: dict[str, str]
    known: dict[str, Any]  # path parameters that name something that exists (a session, job, version, ...)


@pytest.fixture(scope="module")
def service(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Service]:
    data = tmp_path_factory.mktemp("api-schema")
    (data / "scenario.toml").write_text(SCENARIO, encoding="utf-8")
    backend = VirtualBackend(data / "scenario.toml", seed=QUICK_SEED)
    _publish_two_versions(data, backend)
    store = open_store(data / "booth.db")
    tokens = {role: create_token(store, Role(role), f"{role} for schemathesis")[1]
              for role in ("reader", "operator", "admin")}
    store.close()
    settings_ = load_settings(data_dir=data, nightly_cron="", allowed_hosts=[HOST])
    app = create_app(settings_, backend=backend, start_worker=False, start_scheduler=False)
    operator = {"Authorization": f"Bearer {tokens['operator']}"}
    with TestClient(app) as client:
        session = client.post("/api/sessions", json={"name": "schemathesis"}, headers=operator).json()["id"]
        captured = client.post(f"/api/sessions/{session}/captures", json={"height": 1}, headers=operator)
        assert captured.status_code == 201, captured.text
        job = client.post(f"/api/sessions/{session}/calibrate", headers=operator).json()["job_id"]
        spare = client.post("/api/tokens", json={"role": "reader", "name": "to revoke"},
                            headers={"Authorization": f"Bearer {tokens['admin']}"}).json()["id"]
        serial = backend.booth.serials[0]
        yield Service(client, tokens, {"session_id": session, "job_id": job, "version": 2, "serial": serial,
                                       "token_id": spare})


def _operations_of(openapi: dict[str, Any]) -> list[tuple[str, str]]:
    return sorted((method.upper(), path) for path, operations in openapi["paths"].items() for method in operations)


# the operations, read from an app that is never started (create_app builds nothing until its lifespan)
OPERATIONS = _operations_of(create_app(load_settings(data_dir=Path("never-opened"), nightly_cron="")).openapi())


@pytest.fixture(scope="module")
def api(service: Service) -> Any:
    schema = schemathesis.openapi.from_asgi("/openapi.json", WithoutLifespan(service.client.app))
    # an unknown query parameter is ignored, as HTTP APIs do (a page may add a cache-buster): not a violation
    schema.config.generation.update(allow_extra_parameters=False)
    return schema


@pytest.mark.parametrize(("method", "path"), OPERATIONS, ids=[f"{method} {path}" for method, path in OPERATIONS])
@pytest.mark.parametrize("examples", EXAMPLES_PER_OPERATION)
def test_every_operation_conforms_and_never_fails_on_the_server(api: Any, service: Service, method: str, path: str,
                                                                examples: int) -> None:
    """Cases of three kinds: schema-valid ones, schema-valid ones whose path names something that
    exists (random ids almost never do), and schema-violating ones (which must get a 4xx)."""
    auth = {"Authorization": f"Bearer {service.tokens['admin']}"}
    stream = {"timeout": STREAM_TIMEOUT_S} if path == "/api/events" else {}
    operation = api[path][method]
    existing = {name: value for name, value in service.known.items() if f"{{{name}}}" in path}
    cases = st.one_of(
        operation.as_strategy(),
        operation.as_strategy(path_parameters=existing, query={"a": 1, "b": 2} if path.endswith("/diff") else None),
        operation.as_strategy(GenerationMode.NEGATIVE),
    )

    @settings(fuzz_profile(explore=examples >= RELIABILITY_EXAMPLES), max_examples=examples)
    @given(case=cases)
    def call(case: Case) -> None:
        for header in [name for name in case.headers or {} if name.lower() == "idempotency-key"]:
            # a fresh key: reusing one for a different request is answered 422, as the IETF
            # Idempotency-Key draft says, which schemathesis would take for valid data refused
            case.headers[header] = uuid.uuid4().hex
        excluded = [not_a_server_error] if (method, path) == READINESS else []
        statuses[case.call_and_validate(headers=auth, excluded_checks=excluded, **stream).status_code] += 1

    statuses: Counter[int] = Counter()
    call()
    print(f"\n{method} {path}: {sum(statuses.values())} calls, by status {dict(sorted(statuses.items()))}")


def _operations(client: TestClient) -> list[tuple[str, str]]:
    return _operations_of(client.app.openapi())


def _concrete(path: str) -> str:
    return (path.replace("{session_id}", "1").replace("{job_id}", "1").replace("{version}", "1")
            .replace("{serial}", "213622070101").replace("{token_id}", "nosuchtoken0"))


def test_every_protected_route_refuses_a_missing_or_wrong_token(service: Service) -> None:
    client = service.client
    operations = _operations(client)
    protected = [(method, path) for method, path in operations if (method, path) not in PUBLIC]

    assert len(protected) == len(operations) - len(PUBLIC)
    assert all(path.startswith("/api/") or path == "/metrics" for _, path in protected)
    for method, path in protected:
        url = _concrete(path) + ("?follow=false" if path == "/api/events" else "")
        for headers in ({}, {"Authorization": f"Bearer {WRONG_TOKEN}"}, {"Authorization": "Basic YTpi"}):
            response = client.request(method, url, headers=headers)
            assert response.status_code == 401, (method, path, headers, response.status_code)
            assert response.headers["content-type"] == "application/problem+json"


def test_every_body_over_the_limit_gets_413(service: Service) -> None:
    """A declared length over the limit is refused on every write route; a streamed (chunked) body is
    refused as it passes the limit on every route that reads a body (the others never read it)."""
    client, tokens = service.client, service.tokens
    limit = client.app.state.settings.max_body_bytes
    body = b'{"name": "' + b"x" * limit + b'"}'
    headers = {"Authorization": f"Bearer {tokens['admin']}", "Content-Type": "application/json"}
    paths = client.app.openapi()["paths"]
    writes = [(method, path) for method, path in _operations(client) if method in ("POST", "PUT", "PATCH", "DELETE")]
    with_body = [(method, path) for method, path in writes if "requestBody" in paths[path][method.lower()]]

    assert len(with_body) >= 4
    for method, path in writes:
        declared = client.request(method, _concrete(path), content=body, headers=headers)
        assert declared.status_code == 413, (method, path)
        assert declared.headers["content-type"] == "application/problem+json"
    for method, path in with_body:
        streamed = client.request(method, _concrete(path), content=iter([body[: limit // 2], body[limit // 2 :]]),
                                  headers=headers)
        assert streamed.status_code == 413, (method, path)
