#!/usr/bin/env bash
# One-command setup: find a Python >= 3.12 (PATH first, then pyenv), make .venv, install -e .[dev].
#   bash scripts/setup.sh             CPU jax (the default)
#   bash scripts/setup.sh --cuda      the CUDA 12 build of the pinned jax as well (--cuda=13: CUDA 13)
set -euo pipefail
cd "$(dirname "$0")/.."

extras=dev
for arg in "$@"; do
  case "$arg" in
    --cuda|--cuda=12) extras=dev,cuda12 ;;
    --cuda=13) extras=dev,cuda13 ;;
    *) echo "setup: unknown option '$arg'; valid: --cuda, --cuda=12, --cuda=13" >&2; exit 2 ;;
  esac
done

python_is_new_enough() {
  "$1" -c 'import sys; sys.exit(0 if sys.version_info >= (3, 12) else 1)' >/dev/null 2>&1
}

find_python() {
  local candidate
  for candidate in python3.12 python3 python python3.13; do
    if command -v "$candidate" >/dev/null 2>&1 && python_is_new_enough "$candidate"; then
      command -v "$candidate"; return 0
    fi
  done
  # pyenv: ask it for any installed 3.12+ without changing the global version.
  local root="${PYENV_ROOT:-$HOME/.pyenv}"
  for candidate in $(ls -d "$root"/versions/3.12* "$root"/versions/3.1[3-9]* 2>/dev/null); do
    if [ -x "$candidate/bin/python3" ] && python_is_new_enough "$candidate/bin/python3"; then
      echo "$candidate/bin/python3"; return 0
    fi
  done
  if command -v pyenv >/dev/null 2>&1; then
    for candidate in 3.12 3.12.1 3.13; do
      if PYENV_VERSION=$candidate pyenv which python3 >/dev/null 2>&1; then
        local path; path=$(PYENV_VERSION=$candidate pyenv which python3)
        python_is_new_enough "$path" && { echo "$path"; return 0; }
      fi
    done
  fi
  return 1
}

if ! PYTHON=$(find_python); then
  echo "setup: no Python >= 3.12 found (looked on PATH for python3.13/python3.12/python3 and in" \
       "pyenv's versions folder). Install one, e.g. 'pyenv install 3.12', and rerun." >&2
  exit 1
fi
echo "setup: using $PYTHON ($("$PYTHON" --version))"
if [ ! -x .venv/bin/python ] || ! python_is_new_enough .venv/bin/python; then
  rm -rf .venv
  "$PYTHON" -m venv .venv
fi
.venv/bin/python -m pip install -q --upgrade pip
.venv/bin/python -m pip install -q -e ".[$extras]"
echo "setup: done. Activate with 'source .venv/bin/activate'."
