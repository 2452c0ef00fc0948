#!/usr/bin/env bash
# Create .venv with Python 3.11 and install torchprobe into it (editable) with the
# extras given as arguments (default: test,bench,plots,ray). Re-running is cheap: pip is skipped when
# pyproject.toml and the constraints have not changed since the last install.
set -euo pipefail
cd "$(dirname "$0")/.."
extras="${1:-test,bench,plots,ray}"
py="${PYTHON:-$(command -v python3.11 || command -v python3)}"
if [ ! -x .venv/bin/python ]; then
  "$py" -m venv .venv
fi
stamp=".venv/.torchprobe-installed"
want="$(cat pyproject.toml constraints/cpu.txt | sha256sum | cut -c1-16)-$extras"
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
  echo "torchprobe: installing into .venv (first run only; about a minute) ..." >&2
  # pip's and setuptools' chatter goes to a log, shown only if the install fails
  log=".venv/setup.log"
  if ! .venv/bin/python -m pip install -c constraints/cpu.txt -e ".[$extras]" >"$log" 2>&1; then
    cat "$log" >&2
    echo "torchprobe: installation failed (log above, also in $log)" >&2
    exit 1
  fi
  echo "$want" > "$stamp"
fi
