#!/usr/bin/env bash
# Creates .venv beside the checkout (once) and installs the project and its dev tools into it.
# Needs only python3 (3.11 or newer) and access to the package index.
set -euo pipefail
cd "$(dirname "$0")/.."
py=${PYTHON:-python3}
if ! "$py" -c 'import sys; sys.exit(sys.version_info < (3, 11))' 2>/dev/null; then
    echo "bootstrap: $py is missing or older than Python 3.11; set PYTHON=/path/to/python3.11" >&2
    exit 2
fi
if [ ! -x .venv/bin/python ]; then
    echo "bootstrap: creating .venv" >&2
    "$py" -m venv .venv
fi
echo "bootstrap: installing escooter and its dependencies into .venv" >&2
.venv/bin/python -m pip install --quiet --disable-pip-version-check -e '.[dev,cluster]'
