# CPU image of the dfvo service: one process per container, behind a gateway.
# Build from the repository root:  docker build -f docker/Dockerfile -t dfvo .
FROM python:3.11-slim

RUN useradd --create-home --uid 10001 dfvo
WORKDIR /app
COPY pyproject.toml README.md ./
COPY dfvo_core ./dfvo_core
COPY service ./service
COPY models ./models
# the steps docker/smoke.sh runs on a development machine (tests/test_docker_recipe.py): a fresh virtual
# environment, then the package with the `fast` extra: OpenVINO runs the exact path at FP32 as in a
# development install, so a container gives the same trajectories (ONNX Runtime's depth differs by ~1e-7,
# which RANSAC amplifies), and the BF16 fast path where the CPU has it
RUN python -m venv /opt/venv && /opt/venv/bin/pip install --no-cache-dir '.[fast]'
ENV PATH=/opt/venv/bin:$PATH \
    DFVO_SESSION_TTL_S=3600 \
    DFVO_WORKERS=auto

USER dfvo
WORKDIR /home/dfvo
EXPOSE 8000
HEALTHCHECK --interval=15s --timeout=3s --start-period=20s --retries=3 \
    CMD python -c "import urllib.request,sys; sys.exit(0 if urllib.request.urlopen('http://127.0.0.1:8000/readyz').status == 200 else 1)"
CMD ["dfvo", "serve", "--host", "0.0.0.0", "--port", "8000"]
