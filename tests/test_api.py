"""REST model registry, settings, health, docs and client pages — against a real uvicorn server on loopback."""

from __future__ import annotations

import concurrent.futures
import hashlib
import io
import json
import os
import shutil
import socket
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import httpx
import pytest
from pydantic import ValidationError

from mouthpiece.api.registry import STALE_UPLOAD_S
from mouthpiece.api.settings import Settings
from api_support import REPO, TOKEN, LiveServer, auth, cached_bundle, make_settings

pytestmark = pytest.mark.timeout(180)


@pytest.fixture(scope="module")
def default_bundle() -> Path:
    return cached_bundle("default-test", name="Default test model", seed=1)


@pytest.fixture(scope="module")
def bundle() -> Path:
    return cached_bundle("test-model", seed=0)


@pytest.fixture(scope="module")
def client_dist(tmp_path_factory) -> Path:
    dist = tmp_path_factory.mktemp("dist")
    (dist / "index.html").write_text("<!doctype html><title>mirror page</title>")
    (dist / "classroom.html").write_text("<!doctype html><title>classroom page</title>")
    (dist / "assets").mkdir()
    (dist / "assets" / "app.js").write_text("console.log('hi')")
    return dist


@pytest.fixture(scope="module")
def server(tmp_path_factory, default_bundle, client_dist):
    data = tmp_path_factory.mktemp("data")
    settings = make_settings(data, default_model_dir=default_bundle, client_dist_dir=client_dist,
                             max_upload_bytes=2 << 20)
    with LiveServer(settings) as srv:
        yield srv


@pytest.fixture
def http(server):
    with httpx.Client(base_url=server.http, timeout=60) as client:
        yield client


def upload(http, path: Path | bytes, *, token: str | None = TOKEN, **params):
    data = path if isinstance(path, bytes) else path.read_bytes()
    headers = {"Content-Type": "application/octet-stream", **(auth(token) if token else {})}
    return http.post("/api/models", content=data, headers=headers, params=params)


def expect_error(response, status: int, code: str, *fragments: str) -> dict:
    assert response.status_code == status, response.text
    body = response.json()
    assert set(body) == {"error"} and body["error"]["code"] == code, body
    for fragment in fragments:
        assert fragment in body["error"]["message"], body["error"]["message"]
    return body["error"]


def stored_dirs(server) -> list[str]:
    models = server.settings.models_dir
    return sorted(p.name for p in models.iterdir() if not p.name.startswith("."))


def incoming(server) -> list[str]:
    return sorted(p.name for p in (server.settings.models_dir / ".incoming").iterdir())


# ───────────────────────────── settings ─────────────────────────────


@pytest.mark.parametrize("token, fragment", [("", "is empty"), ("changeme", "well-known value 'changeme'"),
                                             ("short-secret", "has 12 characters")])
def test_settings_refuse_unsafe_token_outside_dev_mode(token, fragment, tmp_path):
    with pytest.raises(ValidationError) as info:
        Settings(data_dir=tmp_path, api_token=token, dev_mode=False)
    assert fragment in str(info.value) and "MOUTHPIECE_API_TOKEN" in str(info.value)
    assert Settings(data_dir=tmp_path, api_token=token, dev_mode=True).dev_mode  # fine in dev mode


def test_settings_from_environment(monkeypatch, tmp_path):
    monkeypatch.setenv("MOUTHPIECE_API_TOKEN", TOKEN)
    monkeypatch.setenv("MOUTHPIECE_DATA_DIR", str(tmp_path))
    monkeypatch.setenv("MOUTHPIECE_MAX_SESSIONS", "7")
    monkeypatch.setenv("MOUTHPIECE_IDLE_TIMEOUT_S", "2.5")
    s = Settings()
    assert (s.data_dir, s.max_sessions, s.idle_timeout_s, s.api_token.get_secret_value()) == (tmp_path, 7, 2.5, TOKEN)
    assert TOKEN not in repr(s)  # the secret is not printed


def test_serve_refuses_to_start_without_token_and_says_why(tmp_path):
    env = {k: v for k, v in os.environ.items() if not k.startswith("MOUTHPIECE_")}
    env["MOUTHPIECE_DATA_DIR"] = str(tmp_path)
    proc = subprocess.run([sys.executable, "-c", "from mouthpiece.api import main; raise SystemExit(main())",
                           "--port", "0"], env=env, capture_output=True, text=True, timeout=60, cwd=REPO)
    assert proc.returncode == 2
    assert "refusing to start" in proc.stderr and "MOUTHPIECE_API_TOKEN is empty" in proc.stderr
    assert "MOUTHPIECE_DEV_MODE" in proc.stderr


# ───────────────────────────── health, docs, pages ─────────────────────────────


def test_healthz_docs_and_default_model(http):
    health = http.get("/healthz").json()
    assert health["status"] == "ok" and health["default_model"] == "default-test"
    assert http.get("/docs").status_code == 200
    paths = http.get("/openapi.json").json()["paths"]
    assert {"/api/models", "/api/models/{model_id}", "/api/models/{model_id}/bundle", "/healthz"} <= set(paths)
    info = http.get("/api/models/default-test").json()
    assert info["default"] is True and info["fap_ids"] == [51, 52, 59, 60] and info["sample_rate"] == 16000
    assert info["feature_rate"] == 100.0 and info["name"] == "Default test model"


def test_client_pages_are_served(http):
    assert "mirror page" in http.get("/").text
    page = http.get("/classroom/room-1")
    assert page.status_code == 200 and "classroom page" in page.text
    assert http.get("/assets/app.js").text == "console.log('hi')"
    expect_error(http.get("/classroom/bad%20room!"), 404, "not_found", "room name")


# ───────────────────────────── the registry round trip ─────────────────────────────


def test_upload_list_get_download_delete(http, server, bundle):
    r = upload(http, bundle)
    assert r.status_code == 201, r.text
    info = r.json()
    data = bundle.read_bytes()
    assert info["id"] == "test-model" and info["default"] is False
    assert info["size_bytes"] == len(data) and info["sha256"] == hashlib.sha256(data).hexdigest()
    assert info["manifest"]["hmm"]["n_states"] == 4
    listed = http.get("/api/models").json()["models"]
    assert [m["id"] for m in listed] == ["default-test", "test-model"]  # the default first
    assert http.get("/api/models/test-model").json() == info
    dl = http.get("/api/models/test-model/bundle")
    assert dl.status_code == 200 and dl.content == data
    assert dl.headers["content-type"] == "application/octet-stream"
    assert stored_dirs(server) == ["test-model"]
    assert sorted(p.name for p in (server.settings.models_dir / "test-model").iterdir()) == ["bundle", "meta.json"]
    r = http.delete("/api/models/test-model", headers=auth())
    assert r.status_code == 200 and r.json()["id"] == "test-model"
    expect_error(http.get("/api/models/test-model"), 404, "unknown_model", "'test-model'")
    assert stored_dirs(server) == [] and incoming(server) == []


def test_duplicate_upload_is_409_unless_replace(http, server, bundle):
    assert upload(http, bundle).status_code == 201
    try:
        expect_error(upload(http, bundle), 409, "model_exists", "'test-model' already exists", "replace=true")
        r = upload(http, bundle, replace="true")
        assert r.status_code == 201
        assert stored_dirs(server) == ["test-model"] and incoming(server) == []
        assert not list((server.settings.models_dir / ".trash").iterdir())
    finally:
        http.delete("/api/models/test-model", headers=auth())


def test_concurrent_uploads_same_and_different_ids(server, bundle):
    other = cached_bundle("other-model", seed=2)
    data_same, data_other = bundle.read_bytes(), other.read_bytes()

    def post(data, replace=False):
        with httpx.Client(base_url=server.http, timeout=120) as c:
            return upload(c, data, replace="true" if replace else "false").status_code

    try:
        with concurrent.futures.ThreadPoolExecutor(6) as pool:
            same = [pool.submit(post, data_same) for _ in range(4)]
            diff = [pool.submit(post, data_other)]
            codes = sorted(f.result() for f in same)
            assert codes == [201, 409, 409, 409]
            assert diff[0].result() == 201
            # concurrent replacements all succeed, one after the other; the result is one complete model
            assert sorted(f.result() for f in [pool.submit(post, data_same, True) for _ in range(3)]) == [201] * 3
        assert stored_dirs(server) == ["other-model", "test-model"] and incoming(server) == []
        with httpx.Client(base_url=server.http) as c:
            assert c.get("/api/models/test-model/bundle").content == data_same
    finally:
        with httpx.Client(base_url=server.http) as c:
            for mid in ("test-model", "other-model"):
                c.delete(f"/api/models/{mid}", headers=auth())


def test_models_survive_restart(tmp_path, bundle, default_bundle):
    settings = make_settings(tmp_path, default_model_dir=default_bundle)
    with LiveServer(settings) as srv, httpx.Client(base_url=srv.http, timeout=60) as c:
        assert upload(c, bundle).status_code == 201
        before = c.get("/api/models/test-model").json()
    # an upload a crashed process left long ago, and one another live process is receiving right now
    incoming_dir = tmp_path / "models" / ".incoming"
    (incoming_dir / "dead.upload").write_bytes(b"half a bundle")
    stale = time.time() - STALE_UPLOAD_S - 60
    os.utime(incoming_dir / "dead.upload", (stale, stale))
    (incoming_dir / "live.upload").write_bytes(b"a bundle still arriving")
    with LiveServer(settings) as srv, httpx.Client(base_url=srv.http, timeout=60) as c:
        assert [m["id"] for m in c.get("/api/models").json()["models"]] == ["default-test", "test-model"]
        assert c.get("/api/models/test-model").json() == before
        assert c.get("/api/models/test-model/bundle").content == bundle.read_bytes()
    assert [p.name for p in incoming_dir.iterdir()] == ["live.upload"]


def test_two_servers_sharing_a_data_dir_see_each_others_changes(tmp_path, bundle, default_bundle):
    """The replicas of docker-compose.yml share one models volume: what one stores or deletes, the other sees."""
    settings = make_settings(tmp_path, default_model_dir=default_bundle)
    other = cached_bundle("test-model", name="Same id, other weights", seed=5)
    assert other.read_bytes() != bundle.read_bytes()
    with (LiveServer(settings) as a, LiveServer(settings) as b,
          httpx.Client(base_url=a.http, timeout=60) as ca, httpx.Client(base_url=b.http, timeout=60) as cb):
        assert cb.get("/api/models/test-model").status_code == 404  # and B has looked: its index is warm
        assert upload(ca, bundle).status_code == 201
        assert [m["id"] for m in cb.get("/api/models").json()["models"]] == ["default-test", "test-model"]
        assert cb.get("/api/models/test-model/bundle").content == bundle.read_bytes()
        expect_error(upload(cb, bundle), 409, "model_exists", "test-model")
        assert upload(cb, other, replace="true").status_code == 201  # B replaces what A stored
        assert ca.get("/api/models/test-model").json()["sha256"] == hashlib.sha256(other.read_bytes()).hexdigest()
        assert ca.get("/api/models/test-model/bundle").content == other.read_bytes()
        assert ca.delete("/api/models/test-model", headers=auth()).status_code == 200
        expect_error(cb.get("/api/models/test-model"), 404, "unknown_model", "test-model")
        expect_error(cb.delete("/api/models/test-model", headers=auth()), 404, "unknown_model")
        assert cb.get("/healthz").json()["models"] == 1


def test_start_does_not_undo_another_processs_swap(tmp_path, bundle):
    """A trashed directory is restored only under its model's file lock, which a live swap holds."""
    import asyncio
    import fcntl
    import threading

    from mouthpiece.api.registry import Registry

    settings = make_settings(tmp_path)
    with LiveServer(settings) as srv, httpx.Client(base_url=srv.http, timeout=60) as c:
        assert upload(c, bundle).status_code == 201
    models = tmp_path / "models"
    staged = models / ".incoming" / "test-model.staged"
    shutil.copytree(models / "test-model", staged)
    lock = open(models / ".locks" / "test-model.lock", "a+b")
    fcntl.flock(lock.fileno(), fcntl.LOCK_EX)  # "another process" is between its two renames
    os.rename(models / "test-model", models / ".trash" / "test-model.0123abcd")
    registry = Registry(models, max_bytes=1 << 24, max_uncompressed=1 << 26)
    started = threading.Thread(target=lambda: asyncio.run(registry.start()))
    started.start()
    started.join(timeout=1.0)
    assert started.is_alive()  # waiting for the lock, not restoring under the other process's feet
    os.rename(staged, models / "test-model")  # the other process finishes its swap...
    fcntl.flock(lock.fileno(), fcntl.LOCK_UN)  # ...and releases the lock; its trash is still there
    lock.close()
    started.join(timeout=30)
    assert not started.is_alive()
    assert (models / "test-model" / "bundle").read_bytes() == bundle.read_bytes()
    assert not list((models / ".trash").iterdir())  # the old copy went to the bin, not back into place
    assert [i.id for i in registry.list()] == ["test-model"]


def test_default_model_given_as_a_directory(tmp_path, default_bundle):
    """models/default/ holds the bundle members unzipped: it is registered, and downloads as its canonical zip."""
    members = tmp_path / "default"
    with zipfile.ZipFile(default_bundle) as zf:
        zf.extractall(members)
    settings = make_settings(tmp_path / "data", default_model_dir=members)
    with LiveServer(settings) as srv, httpx.Client(base_url=srv.http, timeout=60) as c:
        info = c.get("/api/models/default-test").json()
        data = c.get("/api/models/default-test/bundle").content
    assert info["default"] and info["sha256"] == hashlib.sha256(data).hexdigest()
    from mouthpiece.bundle import load_bundle

    assert load_bundle(data).id == "default-test"


def test_interrupted_replacement_is_restored_on_start(tmp_path, bundle):
    settings = make_settings(tmp_path)
    with LiveServer(settings) as srv, httpx.Client(base_url=srv.http, timeout=60) as c:
        assert upload(c, bundle).status_code == 201
    models = tmp_path / "models"
    os.rename(models / "test-model", models / ".trash" / "test-model.0123abcd")  # crash between the two renames
    with LiveServer(settings) as srv, httpx.Client(base_url=srv.http, timeout=60) as c:
        assert c.get("/api/models/test-model").status_code == 200
    assert (models / "test-model" / "bundle").read_bytes() == bundle.read_bytes()


# ───────────────────────────── bad REST inputs: status, code, message ─────────────────────────────


def _tampered(bundle: Path) -> bytes:
    """The bundle with one byte of its HMM member changed (checksum no longer matches)."""
    src = zipfile.ZipFile(bundle)
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w") as dst:
        for item in src.infolist():
            data = src.read(item)
            if item.filename == "hmm.npz":
                data = data[:-1] + bytes([data[-1] ^ 1])
            dst.writestr(item, data)
    return out.getvalue()


def _renamed(bundle: Path, new_id: str) -> bytes:
    """The bundle with another manifest id (checksums stay valid: they cover the other members)."""
    src = zipfile.ZipFile(bundle)
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w") as dst:
        for item in src.infolist():
            data = src.read(item)
            if item.filename == "manifest.json":
                m = json.loads(data)
                m["id"] = new_id
                data = json.dumps(m).encode()
            dst.writestr(item, data)
    return out.getvalue()


def test_upload_without_token(http):
    expect_error(upload(http, b"x", token=None), 401, "unauthorized", "missing 'Authorization: Bearer <token>'")


def test_upload_with_wrong_token(http, bundle):
    r = upload(http, bundle, token="not-the-token-at-all")
    expect_error(r, 401, "invalid_token", "not valid")
    assert r.headers["www-authenticate"] == "Bearer"


def test_upload_with_basic_auth(http):
    r = http.post("/api/models", content=b"x", headers={"Authorization": "Basic dXNlcjpwYXNz"})
    expect_error(r, 401, "unauthorized", "must be 'Bearer <token>'", "'Basic'")


def test_upload_empty_body(http):
    expect_error(upload(http, b""), 400, "empty_body", "body is empty")


def test_upload_garbage(http, server):
    expect_error(upload(http, os.urandom(5000)), 422, "invalid_bundle")
    assert stored_dirs(server) == [] and incoming(server) == []


def test_upload_tampered_checksum(http, server, bundle):
    expect_error(upload(http, _tampered(bundle)), 422, "invalid_bundle", "checksum mismatch for hmm.npz")
    assert stored_dirs(server) == [] and incoming(server) == []


def test_upload_too_large_by_content_length(http, server):
    limit = server.settings.max_upload_bytes
    expect_error(upload(http, b"\0" * (limit + 1)), 413, "too_large", f"{limit + 1} bytes", f"limit of {limit}")


def test_upload_too_large_is_refused_while_streaming(server):
    """Chunked body without Content-Length: the 413 arrives before the client has finished sending."""
    limit = server.settings.max_upload_bytes
    with socket.create_connection(("127.0.0.1", server.port), timeout=30) as s:
        s.sendall((f"POST /api/models HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer {TOKEN}\r\n"
                   "Content-Type: application/octet-stream\r\nTransfer-Encoding: chunked\r\n\r\n").encode())
        chunk = b"\0" * 65536
        sent = 0
        while sent <= limit:
            s.sendall(f"{len(chunk):x}\r\n".encode() + chunk + b"\r\n")
            sent += len(chunk)
        # no terminating chunk: the body is unfinished, yet the answer comes
        reply = b""
        while b"\r\n\r\n" not in reply or not reply.rstrip().endswith(b"}"):
            part = s.recv(65536)
            if not part:
                break
            reply += part
    head, _, body = reply.partition(b"\r\n\r\n")
    assert head.startswith(b"HTTP/1.1 413"), head
    assert b"exceeds the upload limit" in body and b"too_large" in body
    assert incoming(server) == []


def test_upload_replacing_the_default_model(http, server, bundle):
    r = upload(http, _renamed(bundle, "default-test"))
    expect_error(r, 403, "protected_model", "'default-test' is the server's default model")


def test_upload_bad_replace_flag(http, bundle):
    expect_error(upload(http, bundle, replace="perhaps"), 422, "invalid_request", "replace", "'perhaps'")


def test_get_unknown_model_and_bundle(http):
    expect_error(http.get("/api/models/nope"), 404, "unknown_model", "no model with id 'nope'", "default-test")
    expect_error(http.get("/api/models/nope/bundle"), 404, "unknown_model", "'nope'")


def test_delete_rules(http):
    expect_error(http.delete("/api/models/default-test"), 401, "unauthorized")
    expect_error(http.delete("/api/models/default-test", headers=auth()), 403, "protected_model", "cannot be deleted")
    expect_error(http.delete("/api/models/nope", headers=auth()), 404, "unknown_model", "'nope'")


def test_unknown_route_and_method(http):
    expect_error(http.put("/api/models"), 405, "method_not_allowed", "PUT")


def test_server_healthy_after_bad_requests(server, http, bundle):
    """A concurrent burst of the bad requests above leaves the server healthy, its models and disk untouched."""
    limit = server.settings.max_upload_bytes
    bad_requests = [  # (expected status, request) — each one of the refusals tested above
        (401, lambda c: upload(c, b"x", token=None)),
        (401, lambda c: upload(c, bundle, token="not-the-token-at-all")),
        (401, lambda c: c.post("/api/models", content=b"x", headers={"Authorization": "Basic dXNlcjpwYXNz"})),
        (400, lambda c: upload(c, b"")),
        (422, lambda c: upload(c, os.urandom(5000))),
        (422, lambda c: upload(c, _tampered(bundle))),
        (413, lambda c: upload(c, b"\0" * (limit + 1))),
        (403, lambda c: upload(c, _renamed(bundle, "default-test"))),
        (422, lambda c: upload(c, bundle, replace="perhaps")),
        (404, lambda c: c.get("/api/models/nope/bundle")),
        (403, lambda c: c.delete("/api/models/default-test", headers=auth())),
        (404, lambda c: c.delete("/api/models/nope", headers=auth())),
        (405, lambda c: c.put("/api/models")),
    ] * 3

    def send(request) -> int:
        with httpx.Client(base_url=server.http, timeout=60) as c:
            return request(c).status_code

    models_before = http.get("/api/models").json()
    with concurrent.futures.ThreadPoolExecutor(8) as pool:
        statuses = list(pool.map(send, [request for _, request in bad_requests]))
    assert statuses == [status for status, _ in bad_requests]
    assert http.get("/healthz").json()["status"] == "ok"
    assert http.get("/api/models").json() == models_before
    assert incoming(server) == []
    good = upload(http, _renamed(bundle, "after-the-burst"))
    assert good.status_code == 201, good.text
    assert http.delete("/api/models/after-the-burst", headers=auth()).status_code == 200
    assert http.get("/api/models").json() == models_before and incoming(server) == []
