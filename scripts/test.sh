#!/usr/bin/env bash
# Set up (first time only) and run the test suite, one process per core
# (TORCHPROBE_TEST_WORKERS=N to choose, 0 for one process). Extra arguments go to pytest.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh test,bench,plots,ray,docs  # every test runs, none skipped (docs: the mkdocs build)
# one thread per process for torch, OpenMP and the BLAS numpy uses: set before any import,
# as two threads per process on a shared 2-core machine ran several times slower
export OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 MKL_NUM_THREADS=1
exec .venv/bin/python -m pytest -q -n "${TORCHPROBE_TEST_WORKERS:-auto}" --dist loadfile "$@"
