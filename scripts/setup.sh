#!/usr/bin/env bash
# Create .venv with Python 3.11 and install torchprobe into it (editable) with the
# extras given as a comma list (default: none). Re-running is cheap: pip is skipped
# when pyproject.toml and the constraints are unchanged and the extras asked for are
# already installed; extras installed earlier are kept.
set -euo pipefail
cd "$(dirname "$0")/.."
want_extras="${1:-}"
py="${PYTHON:-$(command -v python3.11 || command -v python3)}"
if [ ! -x .venv/bin/python ]; then
  "$py" -m venv .venv
fi
stamp=".venv/.torchprobe-installed"
hash="$(cat pyproject.toml constraints/cpu.txt | sha256sum | cut -c1-16)"
have_hash="" have_extras=""
if [ -f "$stamp" ]; then
  read -r have_hash have_extras < "$stamp" || true
fi
# the union of what is installed and what is asked for, sorted, comma-separated
extras="$(printf '%s\n' ${have_extras//,/ } ${want_extras//,/ } | sort -u | paste -sd, -)"
if [ "$have_hash" != "$hash" ] || [ "$extras" != "$have_extras" ]; then
  echo "torchprobe: installing into .venv${extras:+ with extras [$extras]} (about 3 minutes the first time) ..." >&2
  # pip's and setuptools' chatter goes to a log, shown only if the install fails
  log=".venv/setup.log"
  if ! .venv/bin/python -m pip install -c constraints/cpu.txt -e ".${extras:+[$extras]}" >"$log" 2>&1; then
    cat "$log" >&2
    echo "torchprobe: installation failed (log above, also in $log)" >&2
    exit 1
  fi
  echo "$hash $extras" > "$stamp"
fi
