#!/usr/bin/env bash
# The Dockerfile's recipe without a Docker engine: a fresh virtual environment, the same non-editable
# install (tests/test_docker_recipe.py checks both install the same thing), the container's start command,
# and the health check's probe of /readyz. Used by the tests.
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
work="$(mktemp -d)"
trap 'kill "${pid:-0}" 2>/dev/null || true; rm -rf "$work"' EXIT
python3 -m venv "$work/venv"
# pip's output (with this machine's index warnings) goes to a log, shown only when the install fails
if ! "$work/venv/bin/pip" install -q --no-cache-dir "${root}[fast]" > "$work/pip.log" 2>&1; then
  echo "smoke: pip install failed; its log without the 'Location ... is ignored' warnings:" >&2
  grep -v "^WARNING: Location '.*' is ignored" "$work/pip.log" | tail -n 60 >&2 || true
  exit 1
fi
engine="$("$work/venv/bin/python" -c "from models.runtime import exact_engine; print(exact_engine().value)")"
echo "smoke: exact engine $engine"
port="${DFVO_SMOKE_PORT:-18765}"
(cd "$work" && exec "$work/venv/bin/dfvo" serve --host 127.0.0.1 --port "$port") > "$work/serve.log" 2>&1 &
pid=$!
for _ in $(seq 1 120); do
  if "$work/venv/bin/python" -c "import urllib.request,sys; sys.exit(0 if urllib.request.urlopen('http://127.0.0.1:$port/readyz').status == 200 else 1)" 2>/dev/null; then
    echo "smoke: /readyz answered 200 from the installed service"
    exit 0
  fi
  if ! kill -0 "$pid" 2>/dev/null; then
    break  # it exited: no use waiting
  fi
  sleep 0.5
done
echo "smoke: the service did not become ready" >&2
cat "$work/serve.log" >&2
exit 1
