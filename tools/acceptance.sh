#!/usr/bin/env bash
# The acceptance lines of issue 23 in one script, on the software adapter:
#   a first start into an empty choice folder and an empty Mesa cache (it measures the kernels);
#   three cold starts (the first start's choices remembered, a fresh Mesa cache each) alternating
#   with three without the compile-ahead helpers; four warm starts; three interleaved rounds of
#   the 1/3/5-agent frames against the PyTorch reference; three interleaved rounds of the camera
#   encoder against it. Usage: tools/acceptance.sh [TAG]; everything lands in target/acceptance/TAG.
# Needs: a release build (cargo build --release), the bench binary (cargo bench --bench engine
# --no-run, rebuilt after every code change) and tools/.venv with torch. Pause other CPU work
# first: lavapipe slows 10-20x beside a busy process.
set -u
cd "$(dirname "$0")/.."
. tools/software_env.sh
T=${1:-run}
D=target/acceptance/$T
rm -rf "$D"
mkdir -p "$D"
B=$(ls -t target/release/deps/engine-* | grep -v '\.d$' | head -1)
PY=tools/.venv/bin/python
INFER=target/release/cobevmoe-infer
SCENE=samples/three_cars.scene.bin
WEIGHTS=weights/cobevmoe-world.safetensors
echo "== $(date -u +%H:%M:%S) $T on $(git rev-parse --short HEAD), bench $B"
lscpu | grep 'Model name'
"$INFER" --info 2>&1 | sed -n 1,3p
TUNE=$D/tune # the sample's own choice file, as a user running one model has
run() { /usr/bin/time -f "process %e s" "$INFER" "$SCENE" --out "$D/o" 2>&1 | grep -E 'built in|time:|process|helper devices'; }
echo "== first start (empty choice file, empty Mesa cache)"
MESA_SHADER_CACHE_DIR=$D/mc-first COBEVMOE_TUNE_CACHE=$TUNE run
for r in 1 2 3; do
  for h in 0 default; do
    echo "== cold r$r helpers=$h (choices remembered, fresh Mesa cache)"
    if [ $h = 0 ]; then export COBEVMOE_COMPILE_AHEAD=0; else unset COBEVMOE_COMPILE_AHEAD; fi
    MESA_SHADER_CACHE_DIR=$D/mc-$r-$h COBEVMOE_TUNE_CACHE=$TUNE run
  done
done
unset COBEVMOE_COMPILE_AHEAD
echo "== warm (a Mesa cache warmed by one run)"
MESA_SHADER_CACHE_DIR=$D/mc-warm COBEVMOE_TUNE_CACHE=$TUNE run >/dev/null
for r in 1 2 3 4; do MESA_SHADER_CACHE_DIR=$D/mc-warm COBEVMOE_TUNE_CACHE=$TUNE run; done
echo "== frames"
for r in 1 2 3; do
  "$B" --frames --json "$D/f$r-engine.json" >"$D/f$r-engine.log" 2>&1
  "$PY" tools/bench_torch.py --device cpu --json "$D/f$r-torch.json" >"$D/f$r-torch.log" 2>&1
done
"$PY" tools/bench_torch.py --compare "$D/f*-engine.json" "$D/f*-torch.json" 2>&1 | tail -25
echo "== encoder"
for r in 1 2 3; do
  "$B" --encoder --weights "$WEIGHTS" >"$D/e$r-engine.log" 2>&1
  "$PY" tools/bench_torch.py --device cpu --encoder --weights "$WEIGHTS" >"$D/e$r-torch.log" 2>&1
  echo "round $r: engine $(grep -E '^total' "$D/e$r-engine.log" | tail -1) | torch $(grep -E '^total' "$D/e$r-torch.log" | tail -1)"
  echo "round $r: $(grep -E '^end to end' "$D/e$r-engine.log") | $(grep -E '^end to end' "$D/e$r-torch.log")"
done
echo "== $(date -u +%H:%M:%S) done"
