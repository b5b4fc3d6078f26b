#!/usr/bin/env bash
# Set up dinoreg-edge in ./.venv on a fresh Debian machine with Python 3.11.
#
#   bash scripts/setup.sh          # the torch-free edge runtime (what `dinoreg-edge demo` and `run` need)
#   bash scripts/setup.sh --model  # plus PyTorch for train / export (the reference model)
#   bash scripts/setup.sh --dev    # plus the test tools (transformers for parity tests, pytest)
#
# Installs the system libraries Open3D needs (libusb-1.0-0, libgomp1) and python3-venv when they
# are missing (as root, or through sudo). Safe to re-run: it only installs what is missing.
set -euo pipefail
cd "$(dirname "$0")/.."

extras="runtime"
case "${1:-}" in
    --model) extras="model" ;;
    --dev) extras="dev" ;;
    "") ;;
    *) echo "setup: unknown option '$1' (expected --model or --dev)" >&2; exit 2 ;;
esac
target="."
[[ "$extras" != "runtime" ]] && target=".[$extras]"

need_apt=()
for pkg in libusb-1.0-0 libgomp1; do
    dpkg -s "$pkg" >/dev/null 2>&1 || need_apt+=("$pkg")
done
python3 -c "import venv, ensurepip" >/dev/null 2>&1 || need_apt+=("python3-venv")
if (( ${#need_apt[@]} )); then
    echo "setup: installing system packages: ${need_apt[*]}"
    sudo_cmd=""
    [[ "$(id -u)" != "0" ]] && sudo_cmd="sudo"
    $sudo_cmd apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $sudo_cmd apt-get install -y -qq "${need_apt[@]}" >/dev/null
fi

if [[ ! -x .venv/bin/python ]]; then
    echo "setup: creating .venv"
    python3 -m venv .venv
fi
# Only reinstall when the requirements changed (pyproject.toml) or the extras grew.
stamp=".venv/.dinoreg-edge-$extras-$(sha256sum pyproject.toml | cut -c1-16)"
if [[ ! -f "$stamp" ]]; then
    echo "setup: installing dinoreg-edge ($extras) into .venv (with PyTorch this takes a few minutes)"
    .venv/bin/python -m pip install -q --upgrade pip
    .venv/bin/python -m pip install -q -e "$target"
    touch "$stamp"
fi
echo "setup: ready (.venv/bin/dinoreg-edge)"
