#!/usr/bin/env bash
# Cold starts of two builds of cobevmoe-infer alternating, each on the choices its own first
# start made, a fresh Mesa cache each run: tools/cold_ab.sh TAG OLD_BINARY NEW_BINARY
# (copy each build's target/release/cobevmoe-infer aside first). Output in target/cold_ab/TAG.
set -u
cd "$(dirname "$0")/.."
. tools/software_env.sh
T=$1
D=target/cold_ab/$T
rm -rf "$D"
mkdir -p "$D"
declare -A BIN=([old]=$2 [new]=$3)
SCENE=${SCENE:-samples/three_cars.scene.bin} # SCENE=samples/world_cameras.scene.bin for the camera sample
for s in old new; do
  MESA_SHADER_CACHE_DIR=$D/mc-first-$s COBEVMOE_TUNE_CACHE=$D/tune-$s "${BIN[$s]}" "$SCENE" --out "$D/o" >/dev/null 2>&1
done
for r in 1 2 3; do
  for s in old new; do
    echo -n "r$r $s: "
    MESA_SHADER_CACHE_DIR=$D/mc-$r-$s COBEVMOE_TUNE_CACHE=$D/tune-$s /usr/bin/time -f "process %e s" \
      "${BIN[$s]}" "$SCENE" --out "$D/o" 2>&1 | grep -E 'process|helper devices' |
      sed 's/.*compiled \([0-9]* of its [0-9]*\) kernels.*, \([0-9.]* s\) of their time.*/\1 kernels, \2 helper time;/' | tr '\n' ' '
    echo
  done
done
