#!/usr/bin/env bash
# Installs the Cortex-M cross compiler (Debian's gcc-arm-none-eabi and its C library
# libnewlib-arm-none-eabi) that tests/test_cortex_m.py and the flash/RAM line of
# `slmpcgen build` use, and the emulator (qemu-system-arm: its mps2-an386 board is a Cortex-M4F)
# on which tests/test_qemu.py runs the cross-compiled controller. Idempotent: exits 0 at once
# when every package is already installed; runs `apt-get update` only when something is missing.
# Non-interactive and quiet.
#
# .ci/run calls it before the tests and does not stop when it fails (no root, no registry):
# without arm-none-eabi-gcc or qemu-system-arm the Cortex-M tests skip with that reason and the
# rest of the suite still decides the run. Exit status: 0 installed (or already there), 1 could
# not install.
set -euo pipefail

PACKAGES=(gcc-arm-none-eabi libnewlib-arm-none-eabi qemu-system-arm)

installed() {
    [ "$(dpkg-query -W -f='${Status}' "$1" 2>/dev/null)" = "install ok installed" ]
}

missing=()
for pkg in "${PACKAGES[@]}"; do
    installed "$pkg" || missing+=("$pkg")
done
if [ "${#missing[@]}" -eq 0 ]; then
    exit 0
fi

if ! command -v apt-get >/dev/null 2>&1; then
    echo "install-arm: apt-get not found; cannot install ${missing[*]}" >&2
    exit 1
fi
if [ "$(id -u)" -ne 0 ]; then
    if command -v sudo >/dev/null 2>&1; then
        SUDO=(sudo -n)
    else
        echo "install-arm: not root and no sudo; cannot install ${missing[*]}" >&2
        exit 1
    fi
else
    SUDO=()
fi

echo "install-arm: installing ${missing[*]}"
export DEBIAN_FRONTEND=noninteractive
"${SUDO[@]}" apt-get update -qq
"${SUDO[@]}" apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
for command in arm-none-eabi-gcc qemu-system-arm; do
    command -v "$command" >/dev/null 2>&1 || {
        echo "install-arm: $command still not on PATH after installing" >&2
        exit 1
    }
done
