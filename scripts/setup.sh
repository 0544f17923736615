#!/usr/bin/env bash
# Prepares a fresh machine: the system library Open3D needs, a virtual environment, the CPU build of
# torch, then neucov itself with the extras given as arguments (default: dev,dask).
# Idempotent: a second run only checks.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV="${VENV:-.venv}"
EXTRAS="${1:-dev,dask}"
TORCH_VERSION="${TORCH_VERSION:-2.13.0}"

# Open3D 0.19+ does not import without libusb-1.0.
if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
    if [ "$(id -u)" = "0" ] && command -v apt-get >/dev/null; then
        echo "[setup] installing libusb-1.0-0 (needed by Open3D)"
        apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libusb-1.0-0 >/dev/null
    else
        echo "[setup] WARNING: libusb-1.0-0 is missing and this user cannot install it;" \
             "Open3D will not import. Install the Debian package libusb-1.0-0." >&2
    fi
fi

# The fast ICP engine compiles a small C++/OpenMP kernel at first use (it falls back to torch
# without a compiler, much slower).
if ! command -v g++ >/dev/null && [ "$(id -u)" = "0" ] && command -v apt-get >/dev/null; then
    echo "[setup] installing g++ (fast ICP engine kernel)"
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq g++ >/dev/null
fi

if [ ! -x "$VENV/bin/python" ]; then
    echo "[setup] creating virtual environment $VENV"
    python3 -m venv "$VENV"
    "$VENV/bin/pip" install -q --upgrade pip
fi

stamp="$VENV/.neucov-installed"
want="$(sha1sum pyproject.toml | cut -c1-12)-$EXTRAS-$TORCH_VERSION"
if [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want" ]; then
    exit 0
fi
# An unpinned torch would pull a multi-GB CUDA build; the CPU build is pinned first.
if ! "$VENV/bin/python" -c "import torch, sys; sys.exit(torch.__version__.split('+')[0] != '$TORCH_VERSION')" 2>/dev/null; then
    echo "[setup] installing torch==$TORCH_VERSION (CPU build)"
    "$VENV/bin/pip" install -q "torch==$TORCH_VERSION"
fi
echo "[setup] installing neucov[$EXTRAS]"
"$VENV/bin/pip" install -q -e ".[$EXTRAS]"
echo "$want" > "$stamp"
