#!/usr/bin/env bash
# Installs every tool the test suite uses besides Python packages, from Debian's packages:
# the Cortex-M cross compiler (gcc-arm-none-eabi and its C library libnewlib-arm-none-eabi) that
# tests/test_cortex_m.py and the flash/RAM line of `slmpcgen build` use, the emulator
# (qemu-system-arm: its mps2-an386 board is a Cortex-M4F) on which tests/test_qemu.py runs the
# cross-compiled controller, clang (the generated C is compiled with gcc and clang), cmake (the
# CMake snippet is built in a project), valgrind and make (the safety tests). Idempotent: exits 0
# at once when every package is already installed; runs `apt-get update` only when something is
# missing. Non-interactive and quiet.
#
# .ci/run calls it before the tests and stops when it fails: under CI a test whose tool is
# missing fails (tests/conftest.py), so a tool that cannot be installed is reported here first.
# Outside CI such tests skip with the reason. Exit status: 0 installed (or already there), 1
# could not install.
set -euo pipefail

PACKAGES=(gcc-arm-none-eabi libnewlib-arm-none-eabi qemu-system-arm clang cmake valgrind make gcc)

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
    echo "install-tools: apt-get not found; cannot install ${missing[*]}" >&2
    exit 1
fi
if [ "$(id -u)" -ne 0 ]; then
    if command -v sudo >/dev/null 2>&1; then
        SUDO=(sudo -n)
    else
        echo "install-tools: not root and no sudo; cannot install ${missing[*]}" >&2
        exit 1
    fi
else
    SUDO=()
fi

echo "install-tools: installing ${missing[*]}"
export DEBIAN_FRONTEND=noninteractive
"${SUDO[@]}" apt-get update -qq
"${SUDO[@]}" apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
for command in arm-none-eabi-gcc qemu-system-arm clang cmake valgrind make gcc; do
    command -v "$command" >/dev/null 2>&1 || {
        echo "install-tools: $command still not on PATH after installing" >&2
        exit 1
    }
done
