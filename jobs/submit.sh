#!/usr/bin/env bash
# Submit a job file to a Ray cluster, follow its logs, exit 0 only if it SUCCEEDED.
#   jobs/submit.sh jobs/smoke.toml [--set train.num_steps=4 ...]
# RAY_ADDRESS: the dashboard/job server (default http://127.0.0.1:8265); the ray CLI
# reads the auth token itself (~/.ray/auth_token). PYTHON: the cluster's interpreter.
set -euo pipefail
if [ $# -lt 1 ]; then
  echo "usage: $0 JOB.toml [omnipq.job args...]" >&2
  exit 2
fi
JOB=$1; shift
export RAY_ADDRESS=${RAY_ADDRESS:-http://127.0.0.1:8265}
PYTHON=${PYTHON:-python}
RAY=${RAY:-ray}
cd "$(dirname "$0")/.."
ID="omnipq-$(basename "$JOB" .toml)-$(date +%s)-$$"
# The job needs the package and the job files, not the committed benchmark results (111 MB
# with their pretrained weights, past Ray's 100 MB upload limit) or local datasets and runs.
EXCLUDES='{"excludes": ["/benchmarks/results/", "/data/", "/runs/", "/.git/"]}'
"$RAY" job submit --address "$RAY_ADDRESS" --submission-id "$ID" --no-wait \
  --working-dir . --runtime-env-json "$EXCLUDES" -- "$PYTHON" -m omnipq.job --config "$JOB" "$@"
"$RAY" job logs --address "$RAY_ADDRESS" --follow "$ID" || true
STATUS=$("$RAY" job status --address "$RAY_ADDRESS" "$ID" 2>&1 | tail -n 5)
echo "$STATUS"
if echo "$STATUS" | grep -qiE "SUCCEEDED|succeeded"; then
  exit 0
fi
echo "job $ID did not succeed" >&2
exit 1
