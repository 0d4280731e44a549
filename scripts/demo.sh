#!/usr/bin/env bash
# `make demo`: generate the embedded synthetic rooms (once), train the small
# model in the local mode, evaluate it on the held-out split, print P/R/F1.
set -euo pipefail
cd "$(dirname "$0")/.."
OMNIPQ=${OMNIPQ:-.venv/bin/omnipq}
DATA=data/demo

if [ ! -d "$DATA/train" ]; then
  "$OMNIPQ" data synth --domain scannet --num-scans 160 --seed 0 --out "$DATA/train"
  "$OMNIPQ" data synth --domain scannet --num-scans 40 --seed 1 --out "$DATA/val"
fi
"$OMNIPQ" data stats "$DATA/train"
"$OMNIPQ" train --config jobs/demo.toml --overwrite  # a new demo each time
echo "== held-out evaluation (standard protocol, plus strict one-to-one F1) =="
"$OMNIPQ" eval --checkpoint runs/demo/checkpoint.pt --data "$DATA/val"
echo "== the same, each kept wall refitted 5 times to the scan's own points (--refine-steps) =="
"$OMNIPQ" eval --checkpoint runs/demo/checkpoint.pt --data "$DATA/val" --refine-steps 5
