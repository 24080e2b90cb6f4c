#!/usr/bin/env bash
# Schema-driven tests of the HTTP API: schemathesis (the dev extra) generates requests from the service's own
# /openapi.json, valid and invalid, and runs every check it has (no 5xx, status codes and response bodies as
# documented, invalid data refused, valid data accepted, unsupported methods answered 405 with Allow, auth
# not ignored, a deleted query gone). It runs against the service on the fake engine (service.testing:fake_app),
# served by uvicorn on loopback, three ways: no API key, an API key (the schema then declares it), and a
# text-mode model.
#
#   scripts/schemathesis_check.sh                 # 100 examples per operation and mode
#   EXAMPLES=400 scripts/schemathesis_check.sh    # more
#
# Exit status 0 when every run passes; the number of generated test cases is printed at the end.
#
# One exception is configured: for POST /v1/queries and POST /v1/track, requests that match the schema may
# still be refused with 413 / 415 / 422, because the schema cannot say what the service checks in the files
# themselves (audio that decodes, a video with frames, a query the model was trained on, one query not two).
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=$(realpath -s "${PYTHON:-.venv/bin/python}")
SCHEMATHESIS=$(realpath -s "${SCHEMATHESIS:-.venv/bin/schemathesis}")
EXAMPLES=${EXAMPLES:-100}
work=$(mktemp -d)
server=""
cleanup() {
    if [ -n "$server" ]; then kill "$server" 2>/dev/null || true; wait "$server" 2>/dev/null || true; fi
    rm -rf "$work"
}
trap cleanup EXIT

cat > "$work/schemathesis.toml" <<'EOF'
[checks]
enabled = true

[[operations]]
include-path-regex = "^/v1/(queries|track)$"
checks.positive_data_acceptance.expected-statuses = ["2xx", "401", "403", "404", "409", "413", "415", "422", "429"]
EOF

total=0
run() {  # run NAME [ENV=VALUE ...] -- [schemathesis options]
    local name=$1
    shift
    local env=()
    while [ "$1" != "--" ]; do env+=("$1"); shift; done
    shift
    local port
    port=$("$PYTHON" -c "from service.testing import free_port; print(free_port())")
    env ${env[@]+"${env[@]}"} "$PYTHON" -m uvicorn --factory service.testing:fake_app --host 127.0.0.1 --port "$port" \
        --log-level warning > "$work/$name.server.log" 2>&1 &
    server=$!
    "$PYTHON" - "http://127.0.0.1:$port/healthz" <<'EOF'
import sys, time, urllib.request
for _ in range(150):
    try:
        urllib.request.urlopen(sys.argv[1], timeout=1)
        break
    except OSError:
        time.sleep(0.2)
EOF
    local status=0
    (cd "$work" && "$SCHEMATHESIS" --config-file "$work/schemathesis.toml" run \
        "http://127.0.0.1:$port/openapi.json" --checks all --max-examples "$EXAMPLES" --no-color "$@") \
        > "$work/$name.log" 2>&1 || status=$?
    kill "$server"; wait "$server" 2>/dev/null || true; server=""
    local cases
    cases=$(sed -n 's/^ *\([0-9][0-9]*\) generated.*/\1/p' "$work/$name.log" | tail -1)
    total=$((total + ${cases:-0}))
    echo "$name: ${cases:-0} test cases, exit status $status"
    if [ "$status" -ne 0 ]; then
        cat "$work/$name.log"
        exit "$status"
    fi
}

run keyless --
run keyed ECHOTRACK_API_KEY=schemathesis-key -- --header "X-API-Key: schemathesis-key"
run text-model ECHOTRACK_FAKE_QUERY_KIND=text -- --include-path-regex "^/v1/(queries|track)"
echo "schemathesis: $total generated test cases, all checks passed"
