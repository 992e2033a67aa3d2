#!/usr/bin/env bash
# The Dockerfile's recipe without a Docker engine: a fresh virtual environment, a non-editable install,
# the container's start command, and the health check's probe of /readyz. Used by the tests.
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
work="$(mktemp -d)"
trap 'kill "${pid:-0}" 2>/dev/null || true; rm -rf "$work"' EXIT
python3 -m venv "$work/venv"
"$work/venv/bin/pip" install -q --no-cache-dir "$root"
port="${DFVO_SMOKE_PORT:-18765}"
(cd "$work" && exec "$work/venv/bin/dfvo" serve --host 127.0.0.1 --port "$port") > "$work/serve.log" 2>&1 &
pid=$!
for _ in $(seq 1 120); do
  if "$work/venv/bin/python" -c "import urllib.request,sys; sys.exit(0 if urllib.request.urlopen('http://127.0.0.1:$port/readyz').status == 200 else 1)" 2>/dev/null; then
    echo "smoke: /readyz answered 200 from the installed service"
    exit 0
  fi
  sleep 0.5
done
echo "smoke: the service did not become ready" >&2
cat "$work/serve.log" >&2
exit 1
