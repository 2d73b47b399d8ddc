"""The compose stack (`docker/compose.yaml`) and its image (`docker/Dockerfile`), read as
data: which services there are, how each waits for the others, what they check, that the
scaled-out build and the replicas use the same PostgreSQL index and Dask scheduler, and that
the sharded mode's coordinator and build use the layout its init writes once.
`docker compose config` validates the file too where Docker Compose is installed."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
import yaml
from sqlalchemy import make_url

from viewfinder.service.api.app import create_app
from viewfinder.service.api.settings import ENV_PREFIX, Settings
from viewfinder.storage.shard_layout import read_layout

DOCKER = Path(__file__).resolve().parents[1] / "docker"
COMPOSE_FILE = DOCKER / "compose.yaml"
REPLICAS = ("viewfinder-1", "viewfinder-2")
CLUSTER = {"postgres", *REPLICAS, "dask-scheduler", "dask-worker"}
SHARDS = {"postgres", "dask-scheduler", "shards-init", "shard-worker", "viewfinder-shards"}
#: What `run --rm build-index-shards` enables: the build and what it waits for.
SHARDS_BUILD = SHARDS - {"viewfinder-shards"} | {"build-index-shards"}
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


def test_the_stack_has_a_single_container_mode_a_scaled_out_one_and_a_sharded_one(
    services: dict[str, dict[str, Any]],
) -> None:
    jobs = {"build-index-sqlite", "build-index", "build-index-shards"}
    assert set(services) == {"viewfinder", "demo"} | jobs | CLUSTER | SHARDS
    profiles = {name: set(s.get("profiles", [])) for name, s in services.items()}
    assert {name for name, p in profiles.items() if "cluster" in p} == CLUSTER
    assert {name for name, p in profiles.items() if "shards" in p} == SHARDS
    assert {name for name, p in profiles.items() if "shards-build" in p} == SHARDS_BUILD
    assert "sqlite" in profiles["viewfinder"] and not profiles["viewfinder"] & profiles["postgres"]
    # A job runs only when asked for (`run --rm`), never with `up` of any mode.
    for job in jobs:
        assert not profiles[job] & (profiles["viewfinder"] | {"cluster", "shards"}), job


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
    not_servers = ("dask-worker", "build-index", "build-index-sqlite")
    for name in (*not_servers, "shards-init", "build-index-shards"):  # no readiness
        assert services[name]["healthcheck"] == {"disable": True}, name


def _settings_given(service: dict[str, Any]) -> dict[str, str]:
    """The `Settings` fields a service's `VIEWFINDER_*` variables name, with their values."""
    return {
        key.removeprefix(ENV_PREFIX).lower(): value
        for key, value in service.get("environment", {}).items()
        if key.startswith(ENV_PREFIX)
    }


def test_the_servers_environment_names_settings_of_the_service(
    services: dict[str, dict[str, Any]],
) -> None:
    """Every `VIEWFINDER_*` variable a server is given is a field of `Settings` (which
    ignores unknown ones), and their defaults make settings the app accepts."""
    servers = {
        name: s
        for name, s in services.items()
        if s.get("command", [])[:2] == ["viewfinder", "serve"]
    }
    assert set(servers) == {"viewfinder", *REPLICAS, "viewfinder-shards"}
    for name, server in servers.items():
        given = _settings_given(server)
        unknown = set(given) - set(Settings.model_fields)
        assert "index" in given and not unknown, (name, unknown)
        settings = Settings(**given)
        assert settings.index == given["index"], name
        assert "/readyz" in create_app(settings).openapi()["paths"], name
    sharded = Settings(**_settings_given(servers["viewfinder-shards"]))
    assert sharded.cluster == "tcp://dask-scheduler:8786" and sharded.workers == 1
    assert (sharded.shard_deadline_seconds, sharded.partial_results) == (30.0, True)


def test_the_shards_coordinator_and_build_use_one_layout_and_one_scheduler(
    raw: dict[str, Any], services: dict[str, dict[str, Any]]
) -> None:
    server, build, init = (
        services["viewfinder-shards"],
        services["build-index-shards"],
        services["shards-init"],
    )
    postgres, scheduler = services["postgres"], services["dask-scheduler"]
    layout = server["environment"]["VIEWFINDER_INDEX"]
    assert layout.endswith(".toml")
    command = _command(build)
    assert command[:3] == ["viewfinder", "build", "/images"]
    assert _option(command, "--index") == layout
    address = f"tcp://dask-scheduler:{_option(_command(scheduler), '--port')}"
    assert _option(command, "--cluster") == address
    assert server["environment"]["VIEWFINDER_CLUSTER"] == address
    # The three see the layout's folder on one named volume; only the init writes it.
    folder = str(Path(layout).parent)
    volume = _volume_targets(init)[folder]
    assert volume in raw["volumes"]
    assert _volume_targets(server)[folder] == _volume_targets(build)[folder] == volume
    for reader in (server, build):
        assert f"{volume}:{folder}:ro" in reader["volumes"]
    # The build writes into the shards' databases, and a write through the server creates a
    # missing one: both connect to PostgreSQL themselves.
    for client in (server, build):
        assert client["environment"]["PGPASSWORD"] == postgres["environment"]["POSTGRES_PASSWORD"]

    serve = _command(server)
    assert serve[:2] == ["viewfinder", "serve"] and _option(serve, "--host") == "0.0.0.0"
    port = _option(serve, "--port")
    (mapping,) = server["ports"]
    assert mapping == f"8003:{port}"
    assert raw["services"]["viewfinder-shards"]["ports"] == [
        f"${{VIEWFINDER_SHARDS_PORT:-8003}}:{port}"
    ]
    readiness = re.search(r"http://127\.0\.0\.1:(\d+)(/\w+)", _healthcheck_text(server))
    assert readiness and readiness.groups() == (port, "/readyz")
    assert "build-index-shards" in server["environment"]["VIEWFINDER_BUILD_COMMAND"]

    for client in (server, build):
        needs = client["depends_on"]
        assert needs["postgres"]["condition"] == "service_healthy"
        assert needs["shards-init"]["condition"] == "service_completed_successfully"
        assert needs["dask-scheduler"]["condition"] == "service_healthy"
        assert needs["shard-worker"]["condition"] == "service_healthy"
    # The workers read the images at the paths the build names them by.
    assert _volume_targets(services["shard-worker"])["/images"] == _volume_targets(build)["/images"]


def _init_script(init: dict[str, Any]) -> str:
    command = _command(init)
    assert command[:2] == ["sh", "-c"] and len(command) == 3, command
    return command[2]


def test_the_shards_init_writes_the_layout_on_postgres_once(
    tmp_path: Path, raw: dict[str, Any], services: dict[str, dict[str, Any]]
) -> None:
    """The init's script, run here with the layout in a temporary folder: the first run
    writes N PostgreSQL shards of the `postgres` service, the next leaves the file alone
    (`viewfinder shards init` would refuse it, exit status 2) and succeeds."""
    sh = shutil.which("sh")
    viewfinder = Path(sys.executable).parent / "viewfinder"
    if sh is None or not viewfinder.exists():
        pytest.skip("no sh, or no viewfinder command beside this Python")
    layout = services["viewfinder-shards"]["environment"]["VIEWFINDER_INDEX"]
    script = _init_script(services["shards-init"])
    assert f"[ -e {layout} ]" in script
    assert "${VIEWFINDER_SHARDS:-2}" in _init_script(raw["services"]["shards-init"])
    here = tmp_path / "shards.toml"
    environment = {**os.environ, "PATH": f"{viewfinder.parent}{os.pathsep}{os.environ['PATH']}"}

    def run() -> subprocess.CompletedProcess[str]:
        done = subprocess.run(
            [sh, "-c", script.replace(layout, str(here))],
            capture_output=True,
            text=True,
            env=environment,
            timeout=120,
        )
        assert done.returncode == 0, done.stderr
        return done

    run()
    written = read_layout(here)
    postgres = services["postgres"]["environment"]
    assert len(written.shards) == 2  # VIEWFINDER_SHARDS's default
    for i, shard in enumerate(written.shards):
        url = make_url(shard.location)
        assert (url.drivername, url.host, url.port, url.password) == (
            "postgresql+psycopg",
            "postgres",
            5432,
            None,
        )
        assert (url.username, url.database) == (
            postgres["POSTGRES_USER"],
            f"{postgres['POSTGRES_DB']}_shard{i}",
        )
    text = here.read_text(encoding="utf-8")
    again = run()
    assert here.read_text(encoding="utf-8") == text and "exists already" in again.stdout


def test_the_shard_workers_reach_the_scheduler_and_postgres_one_per_shard(
    raw: dict[str, Any], services: dict[str, dict[str, Any]]
) -> None:
    worker, postgres = services["shard-worker"], services["postgres"]
    command = _command(worker)
    scheduler_port = _option(_command(services["dask-scheduler"]), "--port")
    assert command[:3] == ["dask", "worker", f"tcp://dask-scheduler:{scheduler_port}"]
    assert worker["depends_on"]["dask-scheduler"]["condition"] == "service_healthy"
    # The image's: the actors import viewfinder and open their shard's database.
    assert worker["image"] == services["viewfinder-shards"]["image"]
    assert worker["environment"]["PGPASSWORD"] == postgres["environment"]["POSTGRES_PASSWORD"]
    # A shard's actor may land on any worker of the scheduler, the `cluster` ones included.
    assert (
        services["dask-worker"]["environment"]["PGPASSWORD"] == worker["environment"]["PGPASSWORD"]
    )
    # As many as shards by default, and `--scale shard-worker=N` needs no fixed name or port.
    assert raw["services"]["shard-worker"]["deploy"]["replicas"] == "${VIEWFINDER_SHARDS:-2}"
    assert "container_name" not in worker and "ports" not in worker
    dashboard = _option(command, "--dashboard-address").rsplit(":", 1)[1]
    assert f"http://127.0.0.1:{dashboard}/health" in _healthcheck_text(worker)
    assert _option(command, "--nworkers") == "1"  # one dashboard port per container


def test_every_long_running_service_of_the_shards_profile_reports_health(
    services: dict[str, dict[str, Any]],
) -> None:
    """The ones that restart are the long-running ones; the one-shot init does not."""
    running = {name for name in SHARDS_BUILD | SHARDS if "restart" in services[name]}
    assert running == SHARDS - {"shards-init"}
    for name in running:
        assert services[name]["restart"] == "unless-stopped", name
        check = services[name]["healthcheck"]
        assert _healthcheck_text(services[name]), name
        assert {"interval", "timeout", "retries"} <= set(check), name
    for job in ("shards-init", "build-index-shards"):
        assert services[job]["healthcheck"] == {"disable": True}, job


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
    assert enabled("shards") == SHARDS
    assert enabled("shards-build") == SHARDS_BUILD
