"""The web service: the FastAPI app (``app``), its routes, schemas, errors, the WebSocket protocol, the
session manager and the session store. It imports nothing from the CLI, the offline runner or the
benchmarks (a test enforces it)."""
