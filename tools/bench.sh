#!/usr/bin/env bash
# Engine and PyTorch side by side on this machine: the engine bench (kernels, stages, frames)
# once, then ROUNDS rounds that alternate the engine's frames and the PyTorch reference on the
# same model, weights and scenes, and the ratio table over those rounds.
#   tools/bench.sh [ROUNDS]     (default 3; tools/.venv must hold tools/requirements.txt)
#   TORCH_DEVICE=cuda tools/bench.sh   beside a GPU: PyTorch CUDA eager
set -euo pipefail
cd "$(dirname "$0")/.."
rounds="${1:-3}"
py=tools/.venv/bin/python
cargo bench --bench engine -- --json target/bench-engine.json
rm -f target/bench-round-*.json
for i in $(seq 1 "$rounds"); do
  cargo bench --bench engine -- --frames --json "target/bench-round-$i-engine.json" > /dev/null 2>&1
  "$py" tools/bench_torch.py --device "${TORCH_DEVICE:-cpu}" --json "target/bench-round-$i-torch.json" > /dev/null
done
echo
"$py" tools/bench_torch.py --compare 'target/bench-round-*-engine.json' 'target/bench-round-*-torch.json'
