"""Dockerfile and docker-compose.yml checks that need no Docker daemon.

Docker cannot run on the development machine, so these parse both files and check what a
build would trip over: every stage and target exists, the API image installs no torch, every
service, volume and dependency the compose file names is defined, Redis is set up not to
lose jobs, and the worker reserves a GPU.
"""

from __future__ import annotations

import re
import shutil
import subprocess
import tomllib
from pathlib import Path
from typing import Any

import pytest
import yaml

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def compose() -> dict[str, Any]:
    """The parsed docker-compose.yml."""
    return yaml.safe_load((REPO / "docker-compose.yml").read_text())


@pytest.fixture(scope="module")
def stages() -> dict[str, dict[str, Any]]:
    """Dockerfile stages by name: their parent (`FROM`) and their instructions."""
    text = (REPO / "Dockerfile").read_text()
    text = re.sub(r"\\\n", " ", text)  # join continuation lines
    result: dict[str, dict[str, Any]] = {}
    current: dict[str, Any] | None = None
    for line in text.splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        match = re.match(r"FROM\s+(\S+)(?:\s+AS\s+(\S+))?$", line, re.IGNORECASE)
        if match:
            current = {"from": match.group(1), "lines": []}
            result[match.group(2) or f"stage{len(result)}"] = current
        elif current is not None:
            current["lines"].append(line)
    return result


def _lineage(stages: dict[str, dict[str, Any]], name: str) -> list[str]:
    """Return every instruction a target builds on, from its base stage to itself."""
    lines: list[str] = []
    while name in stages:
        lines = stages[name]["lines"] + lines
        name = stages[name]["from"]
    return lines


def test_dockerfile_has_api_and_worker_targets(stages: dict[str, dict[str, Any]]) -> None:
    assert {"api", "worker"} <= set(stages)
    for target in ("api", "worker"):
        commands = [line for line in _lineage(stages, target) if line.startswith("CMD")]
        assert commands, f"target {target} has no CMD"


def test_api_image_installs_no_torch(stages: dict[str, dict[str, Any]]) -> None:
    installs = [line for line in _lineage(stages, "api") if line.startswith("RUN")]
    assert installs and not any("torch" in line for line in installs)
    assert not any("[model" in line for line in installs)  # the extra that pulls torch
    core = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["dependencies"]
    assert not any(dep.lower().startswith("torch") for dep in core)


def test_worker_image_installs_the_pinned_torch(stages: dict[str, dict[str, Any]]) -> None:
    installs = " ".join(line for line in _lineage(stages, "worker") if line.startswith("RUN"))
    extra = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    pinned = next(d for d in extra["optional-dependencies"]["model"] if d.startswith("torch"))
    assert pinned.replace(" ", "") in installs.replace(" ", "")
    assert '".[model]"' in installs


def test_dockerfile_copies_only_what_exists(stages: dict[str, dict[str, Any]]) -> None:
    for stage in stages.values():
        for line in stage["lines"]:
            if line.startswith("COPY") and "--from" not in line:
                for source in line.split()[1:-1]:
                    assert (REPO / source).exists(), f"COPY source {source} is missing"


def test_compose_names_every_service_and_volume_it_uses(compose: dict[str, Any]) -> None:
    services = compose["services"]
    assert {"redis", "api", "worker", "webhooks", "flower"} <= set(services)
    hooks = services["webhooks"]["command"]
    assert hooks[hooks.index("--queues") + 1] == "webhooks"  # never a segmentation worker
    declared_volumes = set(compose.get("volumes") or {})
    used_volumes: set[str] = set()
    for name, service in services.items():
        assert "image" in service or "build" in service, name
        for dependency in service.get("depends_on") or {}:
            assert dependency in services, f"{name} depends on unknown service {dependency}"
        for mount in service.get("volumes") or []:
            source = mount.split(":", 1)[0]
            if not source.startswith((".", "/")):
                used_volumes.add(source)
    assert used_volumes == declared_volumes


def test_compose_builds_existing_dockerfile_targets(
    compose: dict[str, Any], stages: dict[str, dict[str, Any]]
) -> None:
    for name, service in compose["services"].items():
        build = service.get("build")
        if build:
            assert build["target"] in stages, f"{name} builds unknown target {build['target']}"
    assert compose["services"]["api"]["build"]["target"] == "api"
    assert compose["services"]["worker"]["build"]["target"] == "worker"


def test_compose_redis_keeps_jobs(compose: dict[str, Any]) -> None:
    redis = compose["services"]["redis"]
    command = " ".join(redis["command"])
    assert "--appendonly yes" in command and "--maxmemory-policy noeviction" in command
    assert "redis-cli" in " ".join(redis["healthcheck"]["test"])
    for name in ("api", "worker"):
        depends = compose["services"][name]["depends_on"]
        assert depends["redis"]["condition"] == "service_healthy"


def test_compose_worker_reserves_a_gpu_and_shares_data(compose: dict[str, Any]) -> None:
    worker = compose["services"]["worker"]
    devices = worker["deploy"]["resources"]["reservations"]["devices"]
    assert any(d["driver"] == "nvidia" and "gpu" in d["capabilities"] for d in devices)
    # docker stop must requeue a running job, not wait for it and get SIGKILLed.
    assert worker["environment"]["REMAP_SIGTERM"] == "SIGQUIT"
    api = compose["services"]["api"]
    assert set(worker["volumes"]) & set(api["volumes"]), "api and worker share no data volume"
    for name in ("api", "worker"):
        env = compose["services"][name]["environment"]
        assert env["REDIS_URL"].startswith("redis://redis:")
        assert env["REGIONTX_DATA_DIR"] == "/data"


def test_compose_flower_is_optional(compose: dict[str, Any]) -> None:
    assert compose["services"]["flower"]["profiles"] == ["flower"]
    assert all("profiles" not in s for n, s in compose["services"].items() if n != "flower")


def _has_docker_compose() -> bool:
    if shutil.which("docker") is None:
        return False
    probe = subprocess.run(["docker", "compose", "version"], capture_output=True, timeout=30)
    return probe.returncode == 0


@pytest.mark.skipif(not _has_docker_compose(), reason="docker compose is not installed here")
def test_docker_compose_config_accepts_the_file() -> None:
    result = subprocess.run(
        ["docker", "compose", "-f", str(REPO / "docker-compose.yml"), "config", "-q"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert result.returncode == 0, result.stderr
