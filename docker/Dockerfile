# Viewfinder HTTP service.
#
#   docker compose -f docker/compose.yaml up            (see compose.yaml)
#   docker build -f docker/Dockerfile -t viewfinder .   (from the repository root)
#
# The index lives in the /data volume; build it with `viewfinder build` (the compose file's
# `build-index` service) or try the service with `viewfinder demo` (its `demo` service).

FROM python:3.11-slim AS build
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
RUN python -m venv /opt/viewfinder
COPY . /src
RUN /opt/viewfinder/bin/pip install /src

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
    VIEWFINDER_PORT=8000
USER viewfinder
WORKDIR /data
VOLUME ["/data"]
EXPOSE 8000
HEALTHCHECK --interval=30s --timeout=5s --start-period=30s --retries=3 \
    CMD ["python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=4)"]
CMD ["viewfinder", "serve", "--host", "0.0.0.0", "--port", "8000"]
