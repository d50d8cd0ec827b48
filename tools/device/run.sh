#!/usr/bin/env bash
# The GPU table's measurements in one command, on a device machine (a GPU, PyTorch CUDA, no
# compiler): run from the repository root there, as tools/device/prepare.sh left it here.
#   1. nvidia-smi, the Vulkan loader unpacked, the path the binaries were built at linked
#   2. the kernel cases and every candidate against the CPU references (tests/kernels.rs,
#      tests/tuning.rs), on the GPU
#   3. a seeded model of the shipped default model's architecture (tools/export.py camera: the
#      speed does not depend on the values; the shipped weights do not fit the tool's 64 MiB),
#      written where the bench reads its model, the adapter the engine sees (--info: features,
#      limits, subgroup sizes) and its self-check on the model (--check: a
#      fusion frame against the CPU reference)
#   4. three interleaved rounds of the 1/3/5-agent frames, engine against PyTorch CUDA eager
#      (tools/bench_torch.py --device cuda), the ratio table, one engine run with --profile
#   5. two interleaved rounds of the camera encoder, the engine's with --profile
# Everything goes to $OUT (the tool's folder that comes back): run.log, the kernel choices
# (tune.json) and results.tar.gz (every log and JSON). Each step has a time limit, so a hang
# costs that step alone. Locally, for a dry run on the software adapter:
#   COBEVMOE_ADAPTER=software TORCH_DEVICE=cpu OUT=/tmp/out bash tools/device/run.sh
set -u
OUT=${OUT:-$PWD/.device/out}
mkdir -p "$OUT"
W=$(mktemp -d)
step() { echo "== $(date -u +%H:%M:%S) $*"; }
lim() { local s=$1; shift; timeout "$s" "$@"; echo "-- exit $?"; }

main() {
step "setup"
for f in .device/gl/*.deb; do dpkg -x "$f" /; done
ldconfig
icd=/usr/local/nvidia/share/vulkan/icd.d/nvidia_icd.json
if [ -f "$icd" ] && [ -z "${VK_DRIVER_FILES:-}" ]; then export VK_DRIVER_FILES=$icd; fi
# The binaries read samples/ (and the tests their files) under the path they were built at.
root=$(cat .device/manifest_dir)
if [ "$root" != "$PWD" ] && [ ! -e "$root" ]; then
  mkdir -p "$(dirname "$root")"
  ln -s "$PWD" "$root"
fi
export COBEVMOE_ADAPTER=${COBEVMOE_ADAPTER:-gpu}
export COBEVMOE_TUNE_CACHE=$W/tune
export PYTHONUNBUFFERED=1
PY=${PY:-python3}
DEV=${TORCH_DEVICE:-cuda}
B=.device/bin/engine
nvidia-smi 2>/dev/null | head -15

step "kernel cases and candidates against the CPU references"
lim 240 .device/bin/kernels --test-threads 1 2>&1 | grep -E '^test |test result|panicked|FAILED|ran ' | tail -40
lim 240 .device/bin/tuning --test-threads 1 2>&1 | grep -E '^test |test result|panicked|FAILED|ran ' | tail -40

step "a seeded model of the default model's architecture, the adapter, the self-check"
mkdir -p weights
M=weights/cobevmoe-opv2v.safetensors
lim 180 "$PY" tools/export.py camera 0 "$M" --f16
.device/bin/cobevmoe-infer --weights "$M" --info 2>&1 | head -12
lim 120 .device/bin/cobevmoe-infer --weights "$M" --check 2>&1 | tail -4

step "frames: engine, PyTorch $DEV"
for r in 1 2 3; do
  lim 120 "$B" --frames --json "$W/f$r-engine.json" >"$W/f$r-engine.log" 2>&1
  grep -A5 'frames (ms' "$W/f$r-engine.log"
  lim 120 "$PY" tools/bench_torch.py --device "$DEV" --json "$W/f$r-torch.json" >"$W/f$r-torch.log" 2>&1
  tail -5 "$W/f$r-torch.log"
done
"$PY" tools/bench_torch.py --compare "$W/f*-engine.json" "$W/f*-torch.json" 2>&1 | tail -25
lim 120 "$B" --frames --profile >"$W/profile.log" 2>&1
sed -n '/^peak/,$p' "$W/profile.log" | head -60

step "camera encoder: engine, PyTorch $DEV"
for r in 1 2; do
  lim 150 "$B" --encoder --profile >"$W/e$r-engine.log" 2>&1
  lim 120 "$PY" tools/bench_torch.py --device "$DEV" --encoder >"$W/e$r-torch.log" 2>&1
  echo "round $r: $(grep -E '^end to end' "$W/e$r-engine.log") | $(grep -E '^end to end' "$W/e$r-torch.log")"
done
cat "$W/e1-engine.log" | head -40

step "done"
cp "$W"/tune/kernels-*.json "$OUT/tune.json" 2>/dev/null
tar -czf "$OUT/results.tar.gz" -C "$W" .
}
main 2>&1 | tee "$OUT/run.log"
