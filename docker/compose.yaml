# Viewfinder with its index in a named volume.
#
#   docker compose -f docker/compose.yaml run --rm build-index   # index ./images (IMAGES=... to change)
#   docker compose -f docker/compose.yaml up -d viewfinder        # serve it on http://localhost:8000
#   docker compose -f docker/compose.yaml --profile demo up demo  # or: a demo collection, indexed and served
#
# Writes need a key when VIEWFINDER_API_KEYS is set (comma-separated), e.g. in an .env file.
name: viewfinder

x-image: &image
  image: viewfinder:latest
  build:
    context: ..
    dockerfile: docker/Dockerfile

services:
  viewfinder:
    <<: *image
    command: ["viewfinder", "serve", "--host", "0.0.0.0", "--port", "8000"]
    ports:
      - "8000:8000"
    volumes:
      - index:/data
    environment:
      VIEWFINDER_INDEX: /data/index.sqlite
      VIEWFINDER_WORKERS: ${VIEWFINDER_WORKERS:-2}
      VIEWFINDER_API_KEYS: ${VIEWFINDER_API_KEYS:-}
      VIEWFINDER_PUBLIC_SEARCH: ${VIEWFINDER_PUBLIC_SEARCH:-true}
      VIEWFINDER_MAX_UPLOAD_BYTES: ${VIEWFINDER_MAX_UPLOAD_BYTES:-20971520}
    restart: unless-stopped

  build-index:
    <<: *image
    profiles: ["tools"]
    command: ["viewfinder", "build", "/images", "--index", "/data/index.sqlite"]
    volumes:
      - index:/data
      - ${IMAGES:-../images}:/images:ro

  demo:
    <<: *image
    profiles: ["demo"]
    command: ["viewfinder", "demo", "--workdir", "/data/demo", "--host", "0.0.0.0", "--port", "8000"]
    ports:
      - "8000:8000"
    volumes:
      - index:/data

volumes:
  index:
