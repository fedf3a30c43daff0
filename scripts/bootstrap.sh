#!/usr/bin/env bash
# Create the local virtual environment .venv and install derbench into it (idempotent).
# torch is installed first and pinned to the CPU wheel, so pip never pulls a CUDA build; the
# install builds the compiled kernels (setup.py) into derbench/native/.
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
    "$PYTHON" -m venv .venv
fi
stamp=.venv/.derbench-installed
# the stamp: the metadata, setup.py and the kernels' sources and flags (an edited kernel is rebuilt)
kernels=$(find derbench/native -type f \( -name '*.c' -o -name '*.h' \) | LC_ALL=C sort)
want=$(cat pyproject.toml setup.py scripts/bootstrap.sh derbench/native/libraries.py $kernels \
    | sha256sum | cut -d' ' -f1)
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
    .venv/bin/python -m pip install --quiet --disable-pip-version-check "torch==2.13.0"
    .venv/bin/python -m pip install --quiet --disable-pip-version-check -e ".[dev]"
    echo "$want" > "$stamp"
fi
