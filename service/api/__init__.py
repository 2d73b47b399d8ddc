"""HTTP only: the FastAPI app, routes, schemas, errors, access, uploads, settings, the web page."""
