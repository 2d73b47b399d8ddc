"""The compose stack (`docker/compose.yaml`) and its image (`docker/Dockerfile`), read as
data: which services there are, how each waits for the others, what they check, and that
the scaled-out build and the replicas use the same PostgreSQL index and Dask scheduler.
`docker compose config` validates the file too where Docker Compose is installed."""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path
from typing import Any

import pytest
import yaml
from sqlalchemy import make_url

from viewfinder.service.api.app import create_app
from viewfinder.service.api.settings import Settings

DOCKER = Path(__file__).resolve().parents[1] / "docker"
COMPOSE_FILE = DOCKER / "compose.yaml"
REPLICAS = ("viewfinder-1", "viewfinder-2")
CLUSTER = {"postgres", *REPLICAS, "dask-scheduler", "dask-worker"}
#: `${NAME:-default}`: compose's interpolation with a default.
_VARIABLE = re.compile(r"\$\{(\w+):-([^}]*)\}")


def _defaults(value: Any) -> Any:
    """`value` as compose interpolates it with no variable set: each `${NAME:-default}` →
    default."""
    if isinstance(value, str):
        return _VARIABLE.sub(lambda m: m.group(2), value)
    if isinstance(value, list):
        return [_defaults(v) for v in value]
    if isinstance(value, dict):
        return {k: _defaults(v) for k, v in value.items()}
    return value


@pytest.fixture(scope="module")
def raw() -> dict[str, Any]:
    return yaml.safe_load(COMPOSE_FILE.read_text(encoding="utf-8"))


@pytest.fixture(scope="module")
def services(raw: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """The services with the YAML merges applied and the variables at their defaults."""
    return _defaults(raw["services"])


def _command(service: dict[str, Any]) -> list[str]:
    command = service["command"]
    assert isinstance(command, list), "exec form: no shell between compose and the program"
    return command


def _option(command: list[str], flag: str) -> str:
    assert command.count(flag) == 1, (flag, command)
    return command[command.index(flag) + 1]


def _healthcheck_text(service: dict[str, Any]) -> str:
    check = service["healthcheck"]
    assert not check.get("disable", False)
    return " ".join(check["test"])


def _volume_targets(service: dict[str, Any]) -> dict[str, str]:
    """Mount point → source (a named volume or a host path) of a service's volumes."""
    mounts = {}
    for entry in service.get("volumes", []):
        source, target = entry.split(":")[:2]
        mounts[target] = source
    return mounts


def test_the_stack_has_a_single_container_mode_and_a_scaled_out_one(
    services: dict[str, dict[str, Any]],
) -> None:
    assert set(services) == {"viewfinder", "build-index-sqlite", "demo", "build-index"} | CLUSTER
    profiles = {name: set(s.get("profiles", [])) for name, s in services.items()}
    assert {name for name, p in profiles.items() if "cluster" in p} == CLUSTER
    assert "sqlite" in profiles["viewfinder"] and not profiles["viewfinder"] & profiles["postgres"]
    # A job runs only when asked for (`run --rm`), never with `up` of either mode.
    for job in ("build-index", "build-index-sqlite"):
        assert not profiles[job] & (profiles["viewfinder"] | {"cluster"}), job


def test_every_dependency_is_enabled_whenever_its_dependent_is(
    services: dict[str, dict[str, Any]],
) -> None:
    """Compose refuses a service whose dependency's profiles are all inactive."""
    for name, service in services.items():
        for dependency in service.get("depends_on", {}):
            theirs = set(services[dependency].get("profiles", []))
            assert not theirs or set(service.get("profiles", [])) <= theirs, (name, dependency)


def test_postgres_keeps_its_data_in_a_named_volume_and_reports_health(
    raw: dict[str, Any], services: dict[str, dict[str, Any]]
) -> None:
    postgres = services["postgres"]
    assert postgres["image"].startswith("postgres:")
    data = _volume_targets(postgres)["/var/lib/postgresql/data"]
    assert data in raw["volumes"]
    check = _healthcheck_text(postgres)
    assert "pg_isready" in check
    environment = raw["services"]["postgres"]["environment"]
    for variable in ("POSTGRES_USER", "POSTGRES_PASSWORD", "POSTGRES_DB"):
        assert (
            _VARIABLE.fullmatch(environment[variable]).group(1) == variable
        )  # from the environment…
        assert postgres["environment"][variable]  # … with a default
    assert (
        postgres["environment"]["POSTGRES_USER"] in check
        and postgres["environment"]["POSTGRES_DB"] in check
    )


def _replica_index(service: dict[str, Any], postgres: dict[str, Any]) -> None:
    url = make_url(service["environment"]["VIEWFINDER_INDEX"])
    assert (
        url.drivername == "postgresql+psycopg" and url.host == "postgres" and url.password is None
    )
    assert (url.username, url.database) == (
        postgres["environment"]["POSTGRES_USER"],
        postgres["environment"]["POSTGRES_DB"],
    )
    assert service["environment"]["PGPASSWORD"] == postgres["environment"]["POSTGRES_PASSWORD"]


def test_two_replicas_serve_the_postgresql_index_once_it_is_healthy(
    services: dict[str, dict[str, Any]],
) -> None:
    published = set()
    app_paths = set(create_app(Settings(index="")).openapi()["paths"])
    for name in REPLICAS:
        replica = services[name]
        command = _command(replica)
        assert command[:2] == ["viewfinder", "serve"]
        port = _option(command, "--port")
        assert replica["depends_on"]["postgres"]["condition"] == "service_healthy"
        _replica_index(replica, services["postgres"])
        (mapping,) = replica["ports"]
        host_port, container_port = mapping.split(":")
        assert container_port == port
        published.add(host_port)
        check = _healthcheck_text(replica)
        readiness = re.search(r"http://127\.0\.0\.1:(\d+)(/\w+)", check)
        assert readiness and readiness.group(1) == port and readiness.group(2) == "/readyz"
        assert "/readyz" in app_paths
        assert "build-index" in replica["environment"]["VIEWFINDER_BUILD_COMMAND"]
    assert len(published) == len(REPLICAS)


def test_dask_workers_scale_and_the_build_runs_on_their_scheduler(
    services: dict[str, dict[str, Any]],
) -> None:
    scheduler, worker, build = (
        services["dask-scheduler"],
        services["dask-worker"],
        services["build-index"],
    )
    scheduler_port = _option(_command(scheduler), "--port")
    assert _command(scheduler)[:2] == ["dask", "scheduler"] and scheduler_port in _healthcheck_text(
        scheduler
    )
    address = f"tcp://dask-scheduler:{scheduler_port}"
    assert _command(worker)[:2] == ["dask", "worker"] and address in _command(worker)
    assert worker["depends_on"]["dask-scheduler"]["condition"] == "service_healthy"
    # `--scale dask-worker=N` needs no fixed name and no published host port.
    assert "container_name" not in worker and "ports" not in worker

    command = _command(build)
    assert command[:3] == ["viewfinder", "build", "/images"]
    assert _option(command, "--cluster") == address
    index = make_url(_option(command, "--index"))
    assert index == make_url(services["viewfinder-1"]["environment"]["VIEWFINDER_INDEX"])
    assert (
        build["environment"]["PGPASSWORD"]
        == services["postgres"]["environment"]["POSTGRES_PASSWORD"]
    )
    assert build["depends_on"]["postgres"]["condition"] == "service_healthy"
    assert build["depends_on"]["dask-scheduler"]["condition"] == "service_healthy"
    assert "dask-worker" in build["depends_on"]
    # The workers read the images at the paths the build names them by.
    assert _volume_targets(worker)["/images"] == _volume_targets(build)["/images"]


def test_the_single_container_mode_serves_the_sqlite_file_its_build_writes(
    raw: dict[str, Any], services: dict[str, dict[str, Any]]
) -> None:
    server, build = services["viewfinder"], services["build-index-sqlite"]
    index = server["environment"]["VIEWFINDER_INDEX"]
    assert _option(_command(build), "--index") == index
    folder = str(Path(index).parent)
    volume = _volume_targets(server)[folder]
    assert volume in raw["volumes"] and _volume_targets(build)[folder] == volume
    assert "/readyz" in _healthcheck_text(server)
    assert "build-index-sqlite" in server["environment"]["VIEWFINDER_BUILD_COMMAND"]


def test_every_service_of_the_image_is_built_from_it_with_the_extras_it_needs(
    services: dict[str, dict[str, Any]],
) -> None:
    ours = {name for name, s in services.items() if name != "postgres"}
    assert {services[name]["image"] for name in ours} == {"viewfinder:latest"}
    for name in ours:
        build = services[name]["build"]
        assert (
            COMPOSE_FILE.parent / build["context"] / build["dockerfile"]
        ).resolve() == DOCKER / "Dockerfile"
    dockerfile = (DOCKER / "Dockerfile").read_text(encoding="utf-8")
    assert re.search(r"pip install \"?/src\[postgres,cluster\]", dockerfile)
    assert "/readyz" in dockerfile.split("HEALTHCHECK", 1)[1]
    for name in ("dask-worker", "build-index", "build-index-sqlite"):  # not servers: no readiness
        assert services[name]["healthcheck"] == {"disable": True}, name


def _compose() -> list[str] | None:
    docker = shutil.which("docker")
    if docker is None:
        return None
    found = subprocess.run([docker, "compose", "version"], capture_output=True, text=True)
    return [docker, "compose", "-f", str(COMPOSE_FILE)] if found.returncode == 0 else None


def test_docker_compose_accepts_the_file_and_resolves_the_profiles() -> None:
    compose = _compose()
    if compose is None:
        pytest.skip("Docker Compose is not installed (docker compose version fails)")
    checked = subprocess.run([*compose, "config", "-q"], capture_output=True, text=True)
    assert checked.returncode == 0, checked.stderr

    def enabled(*profiles: str) -> set[str]:
        flags = [f for p in profiles for f in ("--profile", p)]
        listed = subprocess.run(
            [*compose, *flags, "config", "--services"], capture_output=True, text=True
        )
        assert listed.returncode == 0, listed.stderr
        return set(listed.stdout.split())

    assert enabled("cluster") == CLUSTER
    assert enabled("sqlite") == {"viewfinder"}
    assert enabled("build") == {"postgres", "dask-scheduler", "dask-worker", "build-index"}
