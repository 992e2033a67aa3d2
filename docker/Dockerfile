# CPU image of the dfvo service: one process per container, behind a gateway.
# Build from the repository root:  docker build -f docker/Dockerfile -t dfvo .
FROM python:3.11-slim

RUN useradd --create-home --uid 10001 dfvo
WORKDIR /app
COPY pyproject.toml README.md ./
COPY dfvo_core ./dfvo_core
COPY service ./service
COPY models ./models
# the same steps as docker/start.sh on a development machine: a fresh virtual environment, then install
RUN python -m venv /opt/venv && /opt/venv/bin/pip install --no-cache-dir .
ENV PATH=/opt/venv/bin:$PATH \
    DFVO_SESSION_TTL_S=3600

USER dfvo
WORKDIR /home/dfvo
EXPOSE 8000
HEALTHCHECK --interval=15s --timeout=3s --start-period=20s --retries=3 \
    CMD python -c "import urllib.request,sys; sys.exit(0 if urllib.request.urlopen('http://127.0.0.1:8000/readyz').status == 200 else 1)"
CMD ["dfvo", "serve", "--host", "0.0.0.0", "--port", "8000"]
