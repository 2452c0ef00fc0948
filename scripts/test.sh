#!/usr/bin/env bash
# Set up (first time only) and run the test suite. Extra arguments go to pytest.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh test,bench,plots,ray,docs  # every test runs, none skipped (docs: the mkdocs build)
exec .venv/bin/python -m pytest -q "$@"
