#!/usr/bin/env bash
# Create the project's virtual environment (.venv) and install the project into it, once.
# Re-runs only when pyproject.toml changed since the last install. The test extra holds all the
# console needs too: after `scripts/test`, `scripts/console` installs nothing.
set -euo pipefail
cd "$(dirname "$0")/.."
extras="${1:-}"
stamp=".venv/.installed${extras:+-$extras}"
fresh() { [ -f "$1" ] && [ ! pyproject.toml -nt "$1" ]; }
if [ ! -x .venv/bin/python ]; then
  python3 -m venv .venv
fi
if ! fresh "$stamp" && ! { [ -z "$extras" ] && fresh .venv/.installed-test; }; then
  .venv/bin/python -m pip install --quiet --upgrade pip
  .venv/bin/python -m pip install --quiet -e ".${extras:+[$extras]}"
  # compile the numba kernels into their cache once, so that no request waits for the compiler
  .venv/bin/python -m model.warmup || echo "kernel warm-up failed: the kernels compile on first use" >&2
  touch "$stamp"
fi
