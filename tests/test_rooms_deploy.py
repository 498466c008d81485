"""Deployment files: docker-compose.yml validated by a compose implementation from the package registry
(compose-spec: Python bindings of the Rust ``compose_spec`` parser, plus its compose-spec pydantic models),
consistency checks the parser cannot do, and deploy/nginx.conf run by a real nginx in front of two real
server processes joined through Redis (the same topology as the compose file, without Docker)."""

from __future__ import annotations

import asyncio
import json
import re
import shutil
import subprocess
import uuid
from pathlib import Path

import numpy as np
import pytest
import yaml

from mouthpiece.wire import stream_pb2 as pb
from api_support import cached_bundle, speech_samples
from test_rooms_backend import redis_answers
from rooms_support import Participant, eventually, free_port

REPO = Path(__file__).resolve().parents[1]
COMPOSE = REPO / "docker-compose.yml"
DOCKERFILE = REPO / "deploy" / "Dockerfile"
NGINX_CONF = REPO / "deploy" / "nginx.conf"


def compose_dict() -> dict:
    return yaml.safe_load(COMPOSE.read_text())  # resolves the `<<: *server` merge keys, as compose does


def parse_compose(data: dict):
    compose_spec = pytest.importorskip("compose_spec", reason="compose-spec (pinned in server/requirements.lock) "
                                                              "is not installed: run `make setup`")
    return compose_spec.PyCompose.from_json(json.dumps(data))


def test_compose_file_is_valid_for_a_compose_implementation():
    compose = parse_compose(compose_dict())
    assert compose.service_names() == ["redis", "server-1", "server-2", "proxy"]
    spec = compose.to_spec()  # validates against the compose-spec schema models too
    assert set(spec.services) == {"redis", "server-1", "server-2", "proxy"}


@pytest.mark.parametrize("mutation, fragment", [
    (lambda d: d["services"]["proxy"].update(imagee="nginx"), "imagee"),
    (lambda d: d["services"]["redis"]["healthcheck"].update(interval="often"), "often"),
    (lambda d: d["services"]["proxy"]["depends_on"]["server-1"].update(condition="service_ready"), "service_ready"),
    (lambda d: d["services"]["proxy"].update(ports=["80:80:80:80"]), "host ip address"),
])
def test_the_validator_rejects_broken_variants(mutation, fragment):
    data = compose_dict()
    mutation(data)
    with pytest.raises(ValueError) as err:
        parse_compose(data)
    assert fragment in str(err.value)


def test_compose_topology_is_consistent():
    from mouthpiece.api.settings import Settings
    from mouthpiece.rooms.router import RoomOptions

    data = compose_dict()
    services = data["services"]
    servers = [name for name, s in services.items() if s.get("build")]
    assert servers == ["server-1", "server-2"]
    for name, service in services.items():
        for dep in service.get("depends_on", {}):
            assert dep in services, f"{name} depends on unknown service {dep}"
        for volume in service.get("volumes", []):
            source = volume.split(":")[0]
            if source.startswith("."):
                assert (REPO / source).exists(), f"{name} mounts missing {source}"
            else:
                assert source in data.get("volumes", {}), f"{name} uses undeclared volume {source}"
    known = {f"MOUTHPIECE_{f.upper()}" for f in Settings.model_fields} | {
        f"MOUTHPIECE_ROOM_{f.upper()}" for f in RoomOptions.model_fields}
    for name in servers:
        build = services[name]["build"]
        assert (REPO / build["context"] / build["dockerfile"]).resolve() == DOCKERFILE
        env = services[name]["environment"]
        assert set(env) <= known, set(env) - known
        assert env["MOUTHPIECE_REDIS_URL"].startswith("redis://redis:")
    # The proxy's upstreams are exactly the server replicas, on the port the image listens on.
    upstreams = re.findall(r"^\s*server\s+([\w.-]+):(\d+)", NGINX_CONF.read_text(), re.M)
    assert upstreams == [(name, "8000") for name in servers]
    assert any("8080" in p for p in services["proxy"]["ports"])
    assert "8080" in re.search(r"listen\s+(\d+)", NGINX_CONF.read_text()).group(1)


def test_dockerfile_builds_the_client_in_a_node_stage_and_serves_with_mouthpiece_serve():
    text = DOCKERFILE.read_text()
    stages = re.findall(r"^FROM\s+(\S+)(?:\s+AS\s+(\w+))?", text, re.M)
    assert stages[0][0].startswith("node:") and stages[0][1] == "client"
    assert stages[-1][0] == "python:3.11-slim"
    assert "COPY --from=client /src/client/dist client/dist" in text
    assert re.search(r'^CMD \["mouthpiece", "serve"\]', text, re.M)
    for source in re.findall(r"^COPY\s+(?!--from)(\S+)", text, re.M):  # every COPY source exists
        assert (REPO / source).exists(), source
    ignored = (REPO / "deploy" / "Dockerfile.dockerignore").read_text().split()
    assert "client/node_modules" in ignored and ".venv" in ignored
    assert "mouthpiece = " in (REPO / "server" / "pyproject.toml").read_text()  # the console script


# ── the proxy config, for real ──

def render_nginx(tmp: Path, listen: int, upstreams: list[int]) -> Path:
    """deploy/nginx.conf with the replicas' addresses, the listen port and writable paths of this test."""
    text = NGINX_CONF.read_text()
    text = re.sub(r"^\s*server\s+server-\d+:8000[^;]*;\n", "", text, flags=re.M)
    text = text.replace("# MOUTHPIECE_UPSTREAMS", "\n".join(f"server 127.0.0.1:{p};" for p in upstreams))
    text = re.sub(r"listen\s+8080;", f"listen 127.0.0.1:{listen};", text)
    text = text.replace("/tmp/", f"{tmp}/")
    conf = tmp / "nginx.conf"
    conf.write_text(text)
    return conf


@pytest.mark.slow
@pytest.mark.skipif(shutil.which("nginx") is None, reason="nginx is not installed (apt-get install nginx-light)")
@pytest.mark.skipif(not redis_answers(), reason="no Redis answers at 127.0.0.1:6379 (.ci/run starts one)")
def test_nginx_config_proxies_websockets_to_two_replicas_through_redis(tmp_path):
    from test_rooms_server import _cleanup_redis, _start_pair

    prefix = f"mptest:{uuid.uuid4().hex[:8]}:"
    url = "redis://127.0.0.1:6379/0"
    a, b = _start_pair(tmp_path, cached_bundle("room-model"), url, prefix)
    listen = free_port()
    conf = render_nginx(tmp_path, listen, [a.port, b.port])
    check = subprocess.run(["nginx", "-t", "-c", str(conf), "-p", str(tmp_path)], capture_output=True, text=True)
    assert check.returncode == 0, check.stderr
    proxy = subprocess.Popen(["nginx", "-c", str(conf), "-p", str(tmp_path), "-g", "daemon off;"],
                             stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    pcm = np.clip(np.rint(speech_samples("arctic_a0007.wav") * 32767), -32768, 32767).astype(np.int16)

    async def main():
        import httpx

        front = f"ws://127.0.0.1:{listen}"
        await eventually(lambda: _ok(f"http://127.0.0.1:{listen}/healthz"), what="proxy up")
        people = [await Participant(front, "via-proxy", f"p{i}").connect() for i in range(4)]
        speaker, listeners = people[0], people[1:]
        hosts = {a.port: len(a.rooms("via-proxy")["participants"]), b.port: len(b.rooms("via-proxy")["participants"])}
        local_counts = [sum(1 for p in srv.rooms("via-proxy")["participants"] if p["local"]) for srv in (a, b)]
        assert local_counts == [2, 2], (local_counts, hosts)  # round robin: both replicas host the room
        await eventually(lambda: len(speaker.presence(pb.Presence.EVENT_JOINED)) == 3, what="joins seen")
        n = await speaker.stream(pcm, speed=3.0)
        for listener in listeners:
            await eventually(lambda: len(listener.audio_from(speaker.id)) == n, what=f"audio at {listener.name}")
            await eventually(lambda: len(listener.fap_values(speaker.id)) > 50, what=f"FAPs at {listener.name}")
            assert listener.fap_values(speaker.id)[:, 0].std() > 1.0
        for p in people:
            await p.close()
        assert httpx.get(f"http://127.0.0.1:{listen}/api/rooms").status_code == 200

    try:
        asyncio.run(asyncio.wait_for(main(), 60))
    finally:
        proxy.terminate()
        proxy.wait(timeout=10)
        a.stop()
        b.stop()
        _cleanup_redis(url, prefix)


def _ok(url: str) -> bool:
    import httpx

    try:
        return httpx.get(url, timeout=1).status_code == 200
    except httpx.HTTPError:
        return False
