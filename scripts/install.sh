#!/usr/bin/env bash
# Installs glassnav and everything it needs on Debian/Ubuntu (root or sudo) with Python >= 3.11.
#   bash scripts/install.sh          # runtime
#   bash scripts/install.sh dev      # runtime + tests + benchmarks
set -euo pipefail
cd "$(dirname "$0")/.."
extras="${1:-}"

# open3d's wheels link against these system libraries.
sys_pkgs=(libusb-1.0-0 libgl1 libegl1)
if command -v dpkg >/dev/null 2>&1 && ! dpkg -s "${sys_pkgs[@]}" >/dev/null 2>&1; then
    sudo=""
    [ "$(id -u)" -eq 0 ] || sudo="sudo"
    $sudo apt-get update -q
    DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -q --no-install-recommends "${sys_pkgs[@]}"
fi

python=${PYTHON:-python3}
# torch 2.13.0 unless one is installed. Plain PyPI serves Linux x86_64 a CUDA build of several GB;
# TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu takes the CPU build from PyTorch's index.
if ! "$python" -c "import torch" >/dev/null 2>&1; then
    if [ -n "${TORCH_INDEX_URL:-}" ]; then
        "$python" -m pip install -q "torch==2.13.0" --index-url "$TORCH_INDEX_URL"
    else
        "$python" -m pip install -q "torch==2.13.0"
    fi
fi
if [ -n "$extras" ]; then
    "$python" -m pip install -q -e ".[$extras]"
else
    "$python" -m pip install -q -e .
fi
