#!/usr/bin/env bash
# Undoes prepare.sh's shrinking: weights/ and tests/golden/ back into the index as HEAD has
# them (the files on disk were never touched), and the exclude lines gone. Safe to run twice.
set -euo pipefail
cd "$(dirname "$0")/../.."
git reset -q HEAD -- weights tests/golden
ex=.git/info/exclude
if grep -q '^# device: shrink' "$ex"; then
  grep -v -e '^# device: shrink' -e '^/weights/$' -e '^/tests/golden/$' "$ex" > "$ex.new" || true
  mv "$ex.new" "$ex"
fi
if [ -n "$(git status --porcelain -- weights tests/golden)" ]; then
  echo "restore.sh: weights/ or tests/golden/ still differ from HEAD:" >&2
  git status --short -- weights tests/golden >&2
  exit 1
fi
echo "weights/ and tests/golden/ are tracked again"
