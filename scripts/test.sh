#!/usr/bin/env bash
# Set everything up (scripts/setup.sh), lint, run the test suite. Extra arguments go to pytest.
# Fails when a test fails, when the linter complains, and when no test ran (pytest exit 5).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
echo "test: ruff check" >&2
.venv/bin/python -m ruff check .
echo "test: pytest" >&2
rc=0
.venv/bin/python -m pytest "$@" || rc=$?
if [ "$rc" -eq 5 ]; then
    echo "test: error: pytest collected no tests" >&2
    exit 1
fi
exit "$rc"
