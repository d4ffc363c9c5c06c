#!/usr/bin/env bash
# Set up a fresh machine: system libraries where we can install them, then a virtual
# environment in .venv with the package and its test dependencies.
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-python3}

# open3d (the optional viewer) needs libusb-1.0; OpenCV's headless wheel needs no X libraries.
if command -v apt-get >/dev/null 2>&1 && [ "$(id -u)" = 0 ]; then
    if ! ldconfig -p 2>/dev/null | grep -q libusb-1.0; then
        (apt-get update -qq && apt-get install -y -qq libusb-1.0-0 >/dev/null) \
            || echo "setup: could not install libusb-1.0-0; only the open3d viewer needs it" >&2
    fi
fi

if [ ! -x .venv/bin/python ]; then
    "$PYTHON" -m venv .venv
fi
.venv/bin/python -m pip install -q --upgrade pip
.venv/bin/python -m pip install -q -e ".[dev]"
# An editable install leaves our own modules uncompiled, and where PYTHONDONTWRITEBYTECODE is
# set every `sfm` command would compile them again (~0.1 s of each start-up).
.venv/bin/python -m compileall -q sfm_cli
# Bundle adjustment's compiled loops: numba's (cached beside their module), compiled here once
# rather than by the first reconstruction, and their ahead-of-time build, which small problems
# run without importing numba (sfm_cli/geometry/ba_kernels.py). Without a C compiler only the
# first is made, and every problem takes numba's.
.venv/bin/python -m sfm_cli.geometry.ba_loops
