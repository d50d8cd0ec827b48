#!/usr/bin/env bash
# Makes the GPU table's device check fit the `device` tool (a machine with a GPU lent to a
# session, 15 minutes of it, a working tree of at most 64 MiB, no compiler and no network there).
# Run here, from a clean checkout:
#   tools/device/prepare.sh      builds and strips the engine, bench and kernel-test binaries into
#                                .device/bin, fetches the Vulkan loader into .device/gl, and takes
#                                weights/ and tests/golden/ (250 MB, tracked) out of the index so
#                                they stay here (the device run makes a model of the benchmark's
#                                shapes itself: speed does not depend on the values)
#   then the tool's run: command "bash tools/device/run.sh", carry [".device"], timeout_s 540
#   tools/device/restore.sh      puts weights/ and tests/golden/ back into the index: run it
#                                right after the device run, before any commit
set -euo pipefail
cd "$(dirname "$0")/../.."
if ! git diff --quiet HEAD -- weights tests/golden; then
  echo "prepare.sh: weights/ or tests/golden/ differ from HEAD: commit them first (restore.sh resets both to HEAD)" >&2
  exit 2
fi
cargo build --release --bin cobevmoe-infer
cargo bench --bench engine --no-run
cargo test --release --test kernels --test tuning --no-run
mkdir -p .device/bin .device/gl
newest() { ls -t target/release/deps/"$1"-* | grep -v '\.d$' | head -1; }
cp target/release/cobevmoe-infer .device/bin/
cp "$(newest engine)" .device/bin/engine
cp "$(newest kernels)" .device/bin/kernels
cp "$(newest tuning)" .device/bin/tuning
strip .device/bin/*
# The binaries find samples/ and tests' files under the path they were built at (their
# CARGO_MANIFEST_DIR): run.sh links it to the copy there.
pwd > .device/manifest_dir
if ! ls .device/gl/libvulkan1_*.deb >/dev/null 2>&1; then
  o='-oAPT::Architecture=amd64 -oAPT::Architectures=amd64 -oDir::State::Lists=/tmp/amd64'
  mkdir -p /tmp/amd64/partial
  apt-get $o update -qq
  (cd .device/gl && apt-get $o download libvulkan1)
fi
# Out of the index, and ignored, so that they do not travel (restore.sh undoes both).
git rm -r -q --cached weights tests/golden
{
  echo "# device: shrink (tools/device/restore.sh removes these)"
  echo "/weights/"
  echo "/tests/golden/"
} >> .git/info/exclude
tracked=$(git ls-files -z | xargs -0 du -cb 2>/dev/null | tail -1 | cut -f1)
untracked=$(git ls-files -z --others --exclude-standard | xargs -0 -r du -cb 2>/dev/null | tail -1 | cut -f1)
carried=$(du -sb .device | cut -f1)
echo "travels: tracked $((tracked / 1048576)) MiB, untracked $((${untracked:-0} / 1048576)) MiB, .device $((carried / 1048576)) MiB (limit 64 MiB in all)"
echo "now: the device tool's run with command 'bash tools/device/run.sh', carry ['.device'], timeout_s 540;"
echo "then: tools/device/restore.sh (before any commit)"
