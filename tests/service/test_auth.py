"""Auth: the matrix (every route, every role, no token), hashed tokens, unsafe settings refused,
Host and Origin checks, CORS off, the body limit."""

from __future__ import annotations

import warnings
from collections.abc import Iterator
from pathlib import Path

import pytest

from cameras.virtual_backend import VirtualBackend
from service.app import create_app
from service.auth import authenticate, create_token
from service.cli import main
from service.settings import SettingsError, load_settings
from service.store import Role, open_store

with warnings.catch_warnings():  # starlette prefers httpx2; httpx is what this project installs
    warnings.filterwarnings("ignore", message="Using `httpx` with `starlette.testclient`")
    from fastapi.testclient import TestClient

HOST = "testserver"  # the TestClient's Host header
SESSION, JOB, VERSION, SERIAL = 991, 992, 993, "213622070101"  # none exist
ROLES = ("reader", "operator", "admin")
RANK = {None: -1, "reader": 0, "operator": 1, "admin": 2}
UNAUTHENTICATED, FORBIDDEN = 401, 403
# every route: method, path, the lowest role that may call it, JSON body
ROUTES: list[tuple[str, str, str, dict | None]] = [
    ("GET", "/api/whoami", "reader", None),
    ("GET", "/metrics", "reader", None),
    ("GET", "/api/booth", "reader", None),
    ("GET", "/api/extrinsics", "reader", None),
    ("GET", "/api/extrinsics/history", "reader", None),
    ("GET", "/api/extrinsics/diff?a=1&b=2", "reader", None),
    ("GET", f"/api/extrinsics/{VERSION}", "reader", None),
    ("GET", f"/api/calibrations/{VERSION}/report", "reader", None),
    ("GET", f"/api/calibrations/{VERSION}/residuals", "reader", None),
    ("GET", f"/api/calibrations/{VERSION}/cloud", "reader", None),
    ("GET", f"/api/extrinsics/{VERSION}/open3d", "reader", None),
    ("GET", f"/api/calibrations/{VERSION}/scan.ply", "operator", None),
    ("POST", f"/api/extrinsics/{VERSION}/activate", "operator", None),
    ("GET", "/api/cameras", "operator", None),
    ("GET", "/api/doctor?window_s=1", "operator", None),
    ("GET", f"/api/cameras/{SERIAL}/preview", "operator", None),
    ("GET", "/api/sessions", "operator", None),
    ("POST", "/api/sessions", "operator", {"name": "matrix"}),
    ("GET", f"/api/sessions/{SESSION}", "operator", None),
    ("POST", f"/api/sessions/{SESSION}/captures", "operator", {"height": 1}),
    ("POST", f"/api/sessions/{SESSION}/calibrate", "operator", None),
    ("GET", "/api/jobs", "operator", None),
    ("GET", f"/api/jobs/{JOB}", "operator", None),
    ("POST", f"/api/jobs/{JOB}/cancel", "operator", None),
    ("GET", "/api/events?follow=false", "operator", None),
    ("GET", "/api/nightly", "operator", None),
    ("POST", "/api/nightly/run", "operator", None),
    ("GET", "/api/tokens", "admin", None),
    ("POST", "/api/tokens", "admin", {"role": "reader"}),
    ("DELETE", "/api/tokens/nosuchtoken0", "admin", None),
]


@pytest.fixture(scope="module")
def service(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[TestClient, dict[str, str], Path]]:
    data = tmp_path_factory.mktemp("auth")
    store = open_store(data / "booth.db")
    tokens = {role: create_token(store, Role(role), f"{role} for tests")[1] for role in ROLES}
    store.close()
    settings = load_settings(data_dir=data, nightly_cron="", allowed_hosts=[HOST])
    app = create_app(settings, backend=VirtualBackend("quick", seed=11), start_worker=False)
    with TestClient(app) as client:
        yield client, tokens, data


def _call(client: TestClient, method: str, path: str, body: dict | None, token: str | None) -> int:
    headers = {"Authorization": f"Bearer {token}"} if token else {}
    return client.request(method, path, json=body, headers=headers).status_code


def test_the_matrix_covers_every_route(service: tuple[TestClient, dict[str, str], Path]) -> None:
    client = service[0]
    documented = {(method.upper(), path) for path, ops in client.app.openapi()["paths"].items() for method in ops}
    covered = {(method, path.split("?")[0]) for method, path, _, _ in ROUTES}
    templated = {
        (m, p.replace(str(SESSION), "{session_id}").replace(str(JOB), "{job_id}")
         .replace(str(VERSION), "{version}").replace(SERIAL, "{serial}").replace("nosuchtoken0", "{token_id}"))
        for m, p in covered
    }
    public = {("GET", "/api/health"), ("GET", "/api/ready"), ("GET", "/problems"), ("GET", "/problems/{slug}")}
    assert documented - public == templated


@pytest.mark.parametrize(("method", "path", "needs", "body"), ROUTES, ids=[f"{m} {p}" for m, p, _, _ in ROUTES])
def test_every_route_checks_the_token_and_the_role(service: tuple[TestClient, dict[str, str], Path], method: str,
                                                   path: str, needs: str, body: dict | None) -> None:
    client, tokens, _ = service

    assert _call(client, method, path, body, None) == UNAUTHENTICATED
    assert _call(client, method, path, body, "booth_000000000000_forged") == UNAUTHENTICATED
    for role in ROLES:
        status = _call(client, method, path, body, tokens[role])
        if RANK[role] < RANK[needs]:
            assert status == FORBIDDEN, (role, status)
        else:
            assert status not in (UNAUTHENTICATED, FORBIDDEN) and status < 500, (role, status)


def test_health_needs_no_token_and_401_says_bearer(service: tuple[TestClient, dict[str, str], Path]) -> None:
    client = service[0]

    assert client.get("/api/health").json()["status"] == "ok"
    response = client.get("/api/extrinsics")
    assert response.headers["www-authenticate"] == "Bearer"
    assert response.headers["content-type"] == "application/problem+json"
    assert response.json()["status"] == UNAUTHENTICATED


def test_tokens_are_stored_only_as_hashes_and_revoked_tokens_stop_working(
    service: tuple[TestClient, dict[str, str], Path],
) -> None:
    client, tokens, data = service
    created = client.post("/api/tokens", json={"role": "reader", "name": "x"},
                          headers={"Authorization": f"Bearer {tokens['admin']}"}).json()
    secret = created["token"]
    reader = {"Authorization": f"Bearer {secret}"}
    assert client.get("/api/whoami", headers=reader).json()["role"] == "reader"

    raw = b"".join(path.read_bytes() for path in data.glob("booth.db*"))
    assert all(token.encode() not in raw for token in [*tokens.values(), secret])
    assert client.delete(f"/api/tokens/{created['id']}",
                         headers={"Authorization": f"Bearer {tokens['admin']}"}).status_code == 204
    assert client.get("/api/whoami", headers=reader).status_code == UNAUTHENTICATED


def test_state_changing_requests_need_our_host_and_origin(service: tuple[TestClient, dict[str, str], Path]) -> None:
    client, tokens, _ = service
    operator = {"Authorization": f"Bearer {tokens['operator']}"}

    assert client.post("/api/sessions", headers={**operator, "Host": "evil.example"}).status_code == 400
    assert client.post("/api/sessions", headers={**operator, "Origin": "http://evil.example"}).status_code == 403
    assert client.post("/api/sessions", headers={**operator, "Origin": f"http://{HOST}"}).status_code == 201
    assert client.get("/api/sessions", headers={**operator, "Host": "evil.example"}).status_code == 200


def test_cors_is_off_by_default(service: tuple[TestClient, dict[str, str], Path]) -> None:
    client = service[0]
    response = client.options("/api/extrinsics", headers={"Origin": "http://other.example",
                                                          "Access-Control-Request-Method": "GET"})

    assert "access-control-allow-origin" not in response.headers


def test_bodies_over_the_limit_get_413(service: tuple[TestClient, dict[str, str], Path]) -> None:
    client, tokens, _ = service
    operator = {"Authorization": f"Bearer {tokens['operator']}", "Content-Type": "application/json"}
    limit = client.app.state.settings.max_body_bytes
    big = b'{"name": "' + b"x" * limit + b'"}'

    declared = client.post("/api/sessions", content=big, headers=operator)
    streamed = client.post("/api/sessions", content=iter([big[:limit // 2], big[limit // 2:]]), headers=operator)

    assert declared.status_code == streamed.status_code == 413
    assert streamed.headers["content-type"] == "application/problem+json"


@pytest.mark.parametrize("token", ["", "changethis", "short-but-not-empty"])
def test_settings_refuse_empty_placeholder_or_short_tokens_outside_demo(tmp_path: Path, token: str) -> None:
    with pytest.raises(SettingsError, match="admin_token"):
        load_settings(data_dir=tmp_path, admin_token=token)
    assert load_settings(data_dir=tmp_path, admin_token=token, demo=True).demo


def test_token_create_prints_the_token_once_on_its_last_line_and_stores_its_hash(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["token", "create", "--role", "operator", "--data", str(tmp_path)]) == 0
    token = capsys.readouterr().out.strip().splitlines()[-1]

    store = open_store(tmp_path / "booth.db")
    assert authenticate(store, token).role == Role.OPERATOR
    store.close()
    assert all(token.encode() not in path.read_bytes() for path in tmp_path.glob("booth.db*"))


def test_booth_serve_refuses_to_start_without_a_token(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["serve", "--data", str(tmp_path), "--port", "1"]) == 1
    assert "booth token create --role admin" in capsys.readouterr().err


def test_settings_come_from_the_file_then_the_environment_then_the_command_line(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    file = tmp_path / "service.toml"
    file.write_text('port = 9000\nauto_publish = false\nnightly_cron = "30 2 * * *"\n', encoding="utf-8")
    monkeypatch.setenv("BOOTH_SETTINGS_FILE", str(file))
    monkeypatch.setenv("BOOTH_PORT", "9100")

    from_env = load_settings()
    from_cli = load_settings(port=9200, data_dir=tmp_path)

    assert (from_env.port, from_env.auto_publish, from_env.nightly_cron) == (9100, False, "30 2 * * *")
    assert from_cli.port == 9200 and from_cli.database_path == tmp_path / "booth.db"
    file.write_text("colour = 'green'\n", encoding="utf-8")
    with pytest.raises(SettingsError, match="colour"):
        load_settings()
    for missing in (tmp_path / "servce.toml", tmp_path):
        monkeypatch.setenv("BOOTH_SETTINGS_FILE", str(missing))
        with pytest.raises(SettingsError, match=f"BOOTH_SETTINGS_FILE={missing}: no such settings file"):
            load_settings()


def test_the_service_refuses_to_start_without_any_token_outside_demo(tmp_path: Path) -> None:
    settings = load_settings(data_dir=tmp_path, nightly_cron="")
    app = create_app(settings, backend=VirtualBackend("quick", seed=11), start_worker=False)

    with pytest.raises(SettingsError, match="booth token create"), TestClient(app):
        pass


def test_preview_requests_are_kept_out_of_the_access_log() -> None:
    import logging  # noqa: PLC0415

    from service.logs import PreviewAccessFilter  # noqa: PLC0415

    def access(path: str) -> logging.LogRecord:
        return logging.LogRecord("uvicorn.access", logging.INFO, "h11_impl.py", 1, '%s - "%s %s HTTP/%s" %d',
                                 ("127.0.0.1:5000", "GET", path, "1.1", 200), None)

    keep = PreviewAccessFilter()
    assert not keep.filter(access("/api/cameras/213622070102/preview"))
    assert keep.filter(access("/api/extrinsics"))
