# CPU image of the dfvo command line (the HTTP service arrives with its own issue).
# Build from the repository root: docker build -f docker/Dockerfile -t dfvo .
FROM python:3.11-slim

RUN useradd --create-home --uid 10001 dfvo
WORKDIR /app
COPY pyproject.toml README.md ./
COPY dfvo_core ./dfvo_core
COPY service ./service
COPY models ./models
# the same steps .ci/run takes: a fresh virtual environment, then an editable-free install
RUN python -m venv /opt/venv && /opt/venv/bin/pip install --no-cache-dir .
ENV PATH=/opt/venv/bin:$PATH

USER dfvo
WORKDIR /home/dfvo
ENTRYPOINT ["dfvo"]
CMD ["demo", "--out", "/home/dfvo/runs/demo"]
