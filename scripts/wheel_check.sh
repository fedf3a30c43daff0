#!/usr/bin/env bash
# Build derbench's wheel and check it as a user would get it: installed into a fresh virtual
# environment outside the checkout (torch==2.13.0 first, the CPU wheel, from pip's cache or
# its configured indexes; then the derbench wheel with its marl extra, the other dependencies
# from the index) and run from another folder: the command's help (timed) and `python -m
# derbench`, `derbench info`, `derbench demo --epochs 1`, one evaluation episode on each of
# IEEE 13, 37 and 123 (the feeder data come from the wheel), Gymnasium's env checker on
# "derbench:derbench/IEEE37-Oscillation-v0" and PettingZoo's parallel_api_test on the
# deployed mode (derbench.envs.pettingzoo). .ci/run runs it after the tests.
#
#   scripts/wheel_check.sh            # in a temporary folder, removed at the end
#   WHEEL_CHECK_DIR=/tmp/wc scripts/wheel_check.sh   # keep the wheel, venv and outputs there
#
# Exits non-zero at the first failure. Needs the repository's .venv (scripts/bootstrap.sh).
set -euo pipefail
repo=$(cd "$(dirname "$0")/.." && pwd)
py="$repo/.venv/bin/python"
[ -x "$py" ] || { echo "wheel_check: $py missing: run scripts/bootstrap.sh first" >&2; exit 2; }
if [ -n "${WHEEL_CHECK_DIR:-}" ]; then
    work=$WHEEL_CHECK_DIR
    rm -rf "$work/src" "$work/wheel" "$work/venv" "$work/run" "$work/demo"
    mkdir -p "$work"
else
    work=$(mktemp -d "${TMPDIR:-/tmp}/derbench-wheel-check.XXXXXX")
    trap 'rm -rf "$work"' EXIT
fi
case "$work/" in "$repo"/*) echo "wheel_check: $work is inside the checkout" >&2; exit 2 ;; esac
unset DERBENCH_FEEDERS PYTHONPATH  # the feeders must come from the installed package
start=$SECONDS
step() { echo "== wheel_check [$((SECONDS - start)) s]: $*"; }  # (elapsed: where the time goes)

step "building the wheel ($work/wheel)"
# from a copy of the checkout's files (tracked and untracked, not ignored): a build folder left
# in the checkout keeps files deleted since, and setuptools would put them in the wheel
"$py" - "$repo" "$work/src" <<'PY'
import os, shutil, subprocess, sys
repo, dst = sys.argv[1:]
listed = subprocess.run(["git", "-C", repo, "ls-files", "-z", "-co", "--exclude-standard"],
                        capture_output=True, check=True).stdout.decode().split("\0")
for name in filter(None, listed):
    if os.path.isfile(os.path.join(repo, name)):  # (a deleted, still tracked file is skipped)
        os.makedirs(os.path.dirname(os.path.join(dst, name)), exist_ok=True)
        shutil.copy2(os.path.join(repo, name), os.path.join(dst, name))
PY
"$py" -m pip wheel "$work/src" --no-deps --quiet --disable-pip-version-check -w "$work/wheel"
wheel=$(ls "$work"/wheel/derbench-*.whl)
"$py" - "$wheel" <<'PY'
import sys, zipfile
names = zipfile.ZipFile(sys.argv[1]).namelist()
need = ["derbench/feeders/ieee37.toml", "derbench/feeders/pycigar/ieee37busdata/ieee37.dss",
        "derbench/feeders/profiles/load_solar_data.csv", "derbench/feeders/README.md",
        "derbench/configs/oscillation.toml", "derbench/__main__.py"]
missing = [n for n in need if n not in names]
sys.exit(f"the wheel lacks {missing}" if missing else 0)
PY

step "installing it with the marl extra into a fresh venv ($work/venv)"
"$py" -m venv "$work/venv"  # (from the interpreter under .venv: a bare venv, not a copy of .venv)
pip=("$work/venv/bin/python" -m pip install --quiet --disable-pip-version-check)
"${pip[@]}" "torch==2.13.0"
"${pip[@]}" "${wheel}[marl]"
bin="$work/venv/bin"

mkdir -p "$work/run" && cd "$work/run"
"$bin/python" - <<'PY'
import derbench, sys
assert "site-packages" in derbench.__file__, f"derbench imported from {derbench.__file__}"
PY

step "derbench --help"
t0=$(date +%s.%N)
"$bin/derbench" --help >/dev/null
t1=$(date +%s.%N)
help_s=$("$bin/python" -c "print(f'{$t1 - $t0:.2f}')")
echo "derbench --help: ${help_s} s"
"$bin/python" -m derbench --help >/dev/null
step "derbench info"
"$bin/derbench" info
step "derbench demo --epochs 1 (results.json before the figures)"
"$bin/derbench" demo --epochs 1 --out "$work/demo" --no-progress
test -s "$work/demo/results.json" && test -s "$work/demo/episode.png"
for feeder in ieee13 ieee37 ieee123; do
    step "derbench evaluate --policy none --episodes 1 --feeder $feeder"
    "$bin/derbench" evaluate --policy none --episodes 1 --feeder "$feeder" --out "$feeder.json"
    test -s "$feeder.json"
done

step "gymnasium's check_env on derbench:derbench/IEEE37-Oscillation-v0 (warnings are errors)"
"$bin/python" - <<'PY'
import warnings

import gymnasium
from gymnasium.utils.env_checker import check_env

with warnings.catch_warnings():
    warnings.simplefilter("error")
    env = gymnasium.make("derbench:derbench/IEEE37-Oscillation-v0", render_mode="rgb_array",
                         episode_s=150, attack_start_s=60, warmup_s=20)
    check_env(env.unwrapped)
print("check_env: passed, no warning")
PY

step "pettingzoo's parallel_api_test on the deployed mode (IEEE 13, warnings are errors)"
"$bin/python" - <<'PY'
import warnings

from pettingzoo.test import parallel_api_test

from derbench.envs.pettingzoo import parallel_env

with warnings.catch_warnings():
    warnings.simplefilter("error")
    env = parallel_env(feeder="ieee13", task="oscillation", episode_s=150, attack_start_s=60,
                       warmup_s=20)
    parallel_api_test(env, num_cycles=50)
assert env.agents == [] and len(env.possible_agents) == 15
PY
echo "wheel_check: ok in $((SECONDS - start)) s (derbench --help ${help_s} s)"
