#!/usr/bin/env bash
# The whole training recipe of tools/README.md ("Training"), every stage resumable: run it again
# after an interruption and it goes on where it stopped (a finished stage returns at once; the
# cache skips the maps it holds). Runs in the foreground; start it with nohup for a long run,
# and stop it with SIGTERM (each stage checkpoints on it).
#   tools/train_all.sh DATA VAL RUN [ENCODER_STEPS FUSION_STEPS BACKBONE_STEPS]
# DATA, VAL: world scenes in the training format (train and eval seeds); RUN: the run folder.
# Stage 0 renders its own labelled scenes (the first 600 training seeds) into RUN/pixels.
# Writes RUN/export-cobevmoe/model.safetensors and RUN/export-cobevt/model.safetensors.
set -euo pipefail
cd "$(dirname "$0")/.."
data="$1" val="$2" run="$3"
enc_steps="${4:-5000}" fusion_steps="${5:-3000}" backbone_steps="${6:-1500}"
py=tools/.venv/bin/python
stop() { kill -TERM "$child" 2>/dev/null; wait "$child"; exit 143; }
trap stop TERM INT
run() { "$py" "$@" & child=$!; wait "$child"; }
step() { run tools/train.py "$@"; }
run -m tools.world --kind train --first 0 --count 600 --size 128 --labels --out "$run/pixels" --jobs 2 \
  --skip-existing
step backbone --data "$run/pixels" --run "$run" --steps "$backbone_steps" --warmup 100 --lr 1e-3 --val-every 250
# The ResNet34 stays as stage 0 left it, FAX starts aligned with the cameras' geometry
# (tools/README.md, Training: both runs before this stayed at the prior).
step encoder --data "$data" --val "$val" --val-every 250 --run "$run" --steps "$enc_steps" \
  --warmup 300 --lr 3e-4 --freeze-backbone --geometric-init
step cache --data "$data" --val "$val" --run "$run"
step fusion --data "$data" --val "$val" --val-every 500 --run "$run" --steps "$fusion_steps"
step fusion --cobevt --data "$data" --val "$val" --val-every 500 --run "$run" --steps "$fusion_steps"
step export --run "$run" --out "$run/export-cobevmoe/model.safetensors"
step export --cobevt --run "$run" --out "$run/export-cobevt/model.safetensors"
echo "trained: $run/export-cobevmoe/model.safetensors, $run/export-cobevt/model.safetensors"
