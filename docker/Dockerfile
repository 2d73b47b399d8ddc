# Viewfinder: the HTTP service, the bulk build and, from the same image, the Dask scheduler
# and workers of a scaled-out build (the `postgres` and `cluster` extras are installed).
#
#   docker compose -f docker/compose.yaml up -d viewfinder   (see compose.yaml)
#   docker build -f docker/Dockerfile -t viewfinder .        (from the repository root)
#
# By default the index is an SQLite file in the /data volume; build it with `viewfinder build`
# (the compose file's `build-index-sqlite` service) or try the service with `viewfinder demo`
# (its `demo` service). Until the index exists the server is up but not ready (`/readyz`,
# the health check, answers 503).

FROM python:3.11-slim AS build
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
RUN python -m venv /opt/viewfinder
COPY . /src
RUN /opt/viewfinder/bin/pip install "/src[postgres,cluster]"

FROM python:3.11-slim
# GLib for OpenCV (named libglib2.0-0t64 from Debian 13 on).
RUN apt-get update \
    && (apt-get install -y --no-install-recommends libglib2.0-0t64 \
        || apt-get install -y --no-install-recommends libglib2.0-0) \
    && rm -rf /var/lib/apt/lists/*
COPY --from=build /opt/viewfinder /opt/viewfinder
RUN useradd --create-home --uid 10001 viewfinder \
    && mkdir -p /data && chown viewfinder:viewfinder /data
ENV PATH=/opt/viewfinder/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    VIEWFINDER_INDEX=/data/index.sqlite \
    VIEWFINDER_HOST=0.0.0.0 \
    VIEWFINDER_PORT=8000 \
    NUMBA_CACHE_DIR=/data/.numba-cache
USER viewfinder
WORKDIR /data
VOLUME ["/data"]
EXPOSE 8000
HEALTHCHECK --interval=30s --timeout=5s --start-period=30s --retries=3 \
    CMD ["python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/readyz', timeout=4)"]
CMD ["viewfinder", "serve", "--host", "0.0.0.0", "--port", "8000"]
