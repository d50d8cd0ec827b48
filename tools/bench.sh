#!/usr/bin/env bash
# Engine and PyTorch side by side on this machine: the engine bench (kernels, stages, frames),
# then the PyTorch reference on the same model, weights and scenes, and the ratio table.
#   tools/bench.sh            (tools/.venv must hold tools/requirements.txt)
set -euo pipefail
cd "$(dirname "$0")/.."
cargo bench --bench engine -- --json target/bench-engine.json
tools/.venv/bin/python tools/bench_torch.py --engine target/bench-engine.json "$@"
