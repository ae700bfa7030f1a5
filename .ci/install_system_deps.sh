#!/usr/bin/env bash
# System (Debian) packages the test suite needs, installed only when missing: idempotent and quiet,
# a no-op (no apt-get update) when everything is there. Run as root, or with sudo available.
#   libtbb12: Intel oneTBB runtime, loaded by ecospy's libecosc.so (tests/test_ecos.py).
set -euo pipefail

PACKAGES=(libtbb12)

missing=()
for pkg in "${PACKAGES[@]}"; do
    dpkg-query -W -f='${Status}' "$pkg" 2>/dev/null | grep -q "install ok installed" || missing+=("$pkg")
done
[ ${#missing[@]} -eq 0 ] && exit 0

if [ "$(id -u)" -eq 0 ]; then
    SUDO=()
elif command -v sudo >/dev/null 2>&1; then
    SUDO=(sudo -n)
else
    echo "error: need root (or sudo) to install ${missing[*]}: apt-get install ${missing[*]}" >&2
    exit 1
fi

export DEBIAN_FRONTEND=noninteractive
log=$(mktemp)
trap 'rm -f "$log"' EXIT
if ! { "${SUDO[@]}" apt-get update -qq && \
       "${SUDO[@]}" apt-get install -y -qq --no-install-recommends "${missing[@]}"; } >"$log" 2>&1; then
    cat "$log" >&2
    echo "error: apt-get could not install ${missing[*]}" >&2
    exit 1
fi
echo "installed ${missing[*]}"
