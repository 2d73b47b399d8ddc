# Viewfinder under Docker Compose, in three modes (run from the repository root).
#
# One container, the index in an SQLite file on a named volume (the default mode, profile `sqlite`):
#
#   docker compose -f docker/compose.yaml up -d viewfinder                # serve http://localhost:8000
#   docker compose -f docker/compose.yaml run --rm build-index-sqlite     # index ./images (IMAGES=... to change)
#   docker compose -f docker/compose.yaml --profile demo up demo          # or: a demo collection, indexed and served
#
# Scaled out (profile `cluster`): PostgreSQL holds the index, two service replicas serve it
# (http://localhost:8001 and :8002), a Dask cluster extracts the features of bulk builds:
#
#   docker compose -f docker/compose.yaml --profile cluster up -d [--scale dask-worker=4]
#   docker compose -f docker/compose.yaml run --rm build-index            # index ./images on the cluster
#
# Sharded (profile `shards`): the index split over VIEWFINDER_SHARDS (2) PostgreSQL databases,
# each served by a Dask actor on the shard workers (one worker per shard), and an HTTP
# coordinator (http://localhost:8003) that asks every shard and merges their answers:
#
#   docker compose -f docker/compose.yaml --profile shards up -d [--scale shard-worker=4]
#   docker compose -f docker/compose.yaml run --rm build-index-shards     # index ./images into the shards
#
# A server whose index does not exist yet stays up and answers 503 on /readyz and on searches
# until a build gives it one, then serves it without a restart. Writes need a key when
# VIEWFINDER_API_KEYS is set (comma-separated); the PostgreSQL credentials come from
# POSTGRES_USER, POSTGRES_PASSWORD and POSTGRES_DB (e.g. in an .env file beside this one).
name: viewfinder

x-image: &image
  image: viewfinder:latest
  build:
    context: ..
    dockerfile: docker/Dockerfile

# What every server shares, whatever the index.
x-server-environment: &server-environment
  VIEWFINDER_API_KEYS: ${VIEWFINDER_API_KEYS:-}
  VIEWFINDER_PUBLIC_SEARCH: ${VIEWFINDER_PUBLIC_SEARCH:-true}
  VIEWFINDER_MAX_UPLOAD_BYTES: ${VIEWFINDER_MAX_UPLOAD_BYTES:-20971520}

# Ready (200) once the index is open and holds a vocabulary; 503 until then.
x-readiness: &readiness
  test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/readyz', timeout=4)"]
  interval: 10s
  timeout: 5s
  start_period: 30s
  retries: 3

# The PostgreSQL index, for the replicas and the build. The URL carries no password: libpq
# reads PGPASSWORD, so that it shows in no command line.
x-postgres-client: &postgres-client
  VIEWFINDER_INDEX: postgresql+psycopg://${POSTGRES_USER:-viewfinder}@postgres:5432/${POSTGRES_DB:-viewfinder}
  PGPASSWORD: ${POSTGRES_PASSWORD:-viewfinder}

# A replica of the service on the PostgreSQL index.
x-replica: &replica
  <<: *image
  profiles: ["cluster"]
  command: ["viewfinder", "serve", "--host", "0.0.0.0", "--port", "8000"]
  environment:
    <<: [*server-environment, *postgres-client]
    VIEWFINDER_WORKERS: ${VIEWFINDER_WORKERS:-1}
    VIEWFINDER_BUILD_COMMAND: docker compose -f docker/compose.yaml run --rm build-index
  depends_on:
    postgres:
      condition: service_healthy
  healthcheck: *readiness
  restart: unless-stopped

services:
  # -- one container, SQLite ----------------------------------------------------------------
  viewfinder:
    <<: *image
    profiles: ["sqlite"]
    command: ["viewfinder", "serve", "--host", "0.0.0.0", "--port", "8000"]
    ports:
      - "${VIEWFINDER_PORT:-8000}:8000"
    volumes:
      - index:/data
    environment:
      <<: *server-environment
      VIEWFINDER_INDEX: /data/index.sqlite
      VIEWFINDER_WORKERS: ${VIEWFINDER_WORKERS:-2}
      VIEWFINDER_BUILD_COMMAND: docker compose -f docker/compose.yaml run --rm build-index-sqlite
    healthcheck: *readiness
    restart: unless-stopped

  build-index-sqlite:
    <<: *image
    profiles: ["tools"]
    command: ["viewfinder", "build", "/images", "--index", "/data/index.sqlite"]
    volumes:
      - index:/data
      - ${IMAGES:-../images}:/images:ro
    healthcheck:
      disable: true

  demo:
    <<: *image
    profiles: ["demo"]
    command: ["viewfinder", "demo", "--workdir", "/data/demo", "--host", "0.0.0.0", "--port", "8000"]
    ports:
      - "${VIEWFINDER_PORT:-8000}:8000"
    volumes:
      - index:/data
    healthcheck:
      <<: *readiness
      start_period: 300s  # the demo builds its index before it serves

  # -- scaled out: PostgreSQL, two replicas, Dask ------------------------------------------
  postgres:
    image: postgres:16
    profiles: ["cluster", "build", "shards", "shards-build"]
    environment:
      POSTGRES_USER: ${POSTGRES_USER:-viewfinder}
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:-viewfinder}
      POSTGRES_DB: ${POSTGRES_DB:-viewfinder}
    volumes:
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD", "pg_isready", "-U", "${POSTGRES_USER:-viewfinder}", "-d", "${POSTGRES_DB:-viewfinder}"]
      interval: 5s
      timeout: 5s
      start_period: 10s
      retries: 10
    restart: unless-stopped

  # Two named replicas on two ports: plain `docker compose up` publishes each on its own
  # port (a load balancer in front of both gives one address); both serve the same index.
  viewfinder-1:
    <<: *replica
    ports:
      - "${VIEWFINDER_1_PORT:-8001}:8000"

  viewfinder-2:
    <<: *replica
    ports:
      - "${VIEWFINDER_2_PORT:-8002}:8000"

  dask-scheduler:
    <<: *image
    profiles: ["cluster", "build", "shards", "shards-build"]
    command: ["dask", "scheduler", "--host", "0.0.0.0", "--port", "8786"]
    healthcheck:
      test: ["CMD", "python", "-c", "import socket; socket.create_connection(('127.0.0.1', 8786), 4).close()"]
      interval: 5s
      timeout: 5s
      start_period: 10s
      retries: 10
    restart: unless-stopped

  # No published port and no name of its own: `--scale dask-worker=N` runs N of them.
  dask-worker:
    <<: *image
    profiles: ["cluster", "build"]
    command: ["dask", "worker", "tcp://dask-scheduler:8786", "--nworkers", "${DASK_WORKER_PROCESSES:-1}",
              "--nthreads", "1", "--local-directory", "/tmp/dask-worker"]
    environment:
      # With the `shards` profile up too, a shard's actor may be placed on this worker.
      PGPASSWORD: ${POSTGRES_PASSWORD:-viewfinder}
    volumes:
      - ${IMAGES:-../images}:/images:ro  # the workers read the images at the build's paths
    depends_on:
      dask-scheduler:
        condition: service_healthy
    healthcheck:
      disable: true
    restart: unless-stopped

  # The bulk build on the cluster: `docker compose -f docker/compose.yaml run --rm build-index`.
  build-index:
    <<: *image
    profiles: ["build"]
    command: ["viewfinder", "build", "/images",
              "--index", "postgresql+psycopg://${POSTGRES_USER:-viewfinder}@postgres:5432/${POSTGRES_DB:-viewfinder}",
              "--cluster", "tcp://dask-scheduler:8786"]
    environment:
      PGPASSWORD: ${POSTGRES_PASSWORD:-viewfinder}
    volumes:
      - ${IMAGES:-../images}:/images:ro
    depends_on:
      postgres:
        condition: service_healthy
      dask-scheduler:
        condition: service_healthy
      dask-worker:
        condition: service_started
    healthcheck:
      disable: true

  # -- sharded: N shard databases on PostgreSQL, one Dask worker per shard, a coordinator --
  # Writes the layout once (`viewfinder shards init` never rewrites one): shard i is the
  # database <POSTGRES_DB>_shard<i> of the `postgres` service, created by the first write.
  # The layout's volume is mounted at /data, which belongs to the image's user. Changing
  # VIEWFINDER_SHARDS later changes nothing: resharding is not supported.
  shards-init:
    <<: *image
    profiles: ["shards", "shards-build"]
    command: ["sh", "-c", "if [ -e /data/shards.toml ]; then echo '/data/shards.toml exists already: kept';
              else exec viewfinder shards init /data/shards.toml --shards ${VIEWFINDER_SHARDS:-2}
              --base postgresql+psycopg://${POSTGRES_USER:-viewfinder}@postgres:5432/${POSTGRES_DB:-viewfinder}; fi"]
    volumes:
      - shards:/data
    healthcheck:
      disable: true

  # One worker per shard by default (each shard's actor opens its database, reading the
  # password from PGPASSWORD); they also extract the features of `build-index-shards`.
  shard-worker:
    <<: *image
    profiles: ["shards", "shards-build"]
    command: ["dask", "worker", "tcp://dask-scheduler:8786", "--nworkers", "1", "--nthreads", "1",
              "--dashboard-address", ":8789", "--local-directory", "/tmp/dask-worker"]
    deploy:
      replicas: ${VIEWFINDER_SHARDS:-2}
    environment:
      PGPASSWORD: ${POSTGRES_PASSWORD:-viewfinder}
    volumes:
      - ${IMAGES:-../images}:/images:ro  # the workers read the images at the build's paths
    depends_on:
      dask-scheduler:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8789/health', timeout=4)"]
      interval: 10s
      timeout: 5s
      start_period: 20s
      retries: 3
    restart: unless-stopped

  # The HTTP coordinator: extracts and quantises each query, asks every shard's actor on
  # the workers, merges their answers. Ready once every shard answers (or, with partial
  # results, one does) and the shards hold a vocabulary.
  viewfinder-shards:
    <<: *image
    profiles: ["shards"]
    command: ["viewfinder", "serve", "--host", "0.0.0.0", "--port", "8000"]
    ports:
      - "${VIEWFINDER_SHARDS_PORT:-8003}:8000"
    volumes:
      - shards:/data:ro
    environment:
      <<: *server-environment
      VIEWFINDER_INDEX: /data/shards.toml
      VIEWFINDER_CLUSTER: tcp://dask-scheduler:8786
      VIEWFINDER_SHARD_DEADLINE_SECONDS: ${VIEWFINDER_SHARD_DEADLINE_SECONDS:-30}
      VIEWFINDER_PARTIAL_RESULTS: ${VIEWFINDER_PARTIAL_RESULTS:-true}
      VIEWFINDER_WORKERS: ${VIEWFINDER_WORKERS:-1}
      VIEWFINDER_BUILD_COMMAND: docker compose -f docker/compose.yaml run --rm build-index-shards
      PGPASSWORD: ${POSTGRES_PASSWORD:-viewfinder}  # a write creates a missing shard database
    depends_on:
      postgres:
        condition: service_healthy
      shards-init:
        condition: service_completed_successfully
      dask-scheduler:
        condition: service_healthy
      shard-worker:
        condition: service_healthy
    healthcheck: *readiness
    restart: unless-stopped

  # The bulk build into the shards, extracting on the cluster:
  # `docker compose -f docker/compose.yaml run --rm build-index-shards`.
  build-index-shards:
    <<: *image
    profiles: ["shards-build"]
    command: ["viewfinder", "build", "/images", "--index", "/data/shards.toml",
              "--cluster", "tcp://dask-scheduler:8786"]
    environment:
      PGPASSWORD: ${POSTGRES_PASSWORD:-viewfinder}
    volumes:
      - shards:/data:ro
      - ${IMAGES:-../images}:/images:ro
    depends_on:
      postgres:
        condition: service_healthy
      shards-init:
        condition: service_completed_successfully
      dask-scheduler:
        condition: service_healthy
      shard-worker:
        condition: service_healthy
    healthcheck:
      disable: true

volumes:
  index:
  pgdata:
  shards:
