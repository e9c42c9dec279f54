#!/usr/bin/env bash
# The Debian packages the test suite needs beyond Python: installed when missing (as root), otherwise the one
# command to run is printed at once, before minutes of tests are spent. Usage: scripts/debian-packages.sh CMD=PKG...
# (CMD: the program the tests call; PKG: the Debian package that brings it).
set -euo pipefail
missing=()
for pair in "$@"; do
    command -v "${pair%%=*}" >/dev/null 2>&1 || missing+=("${pair#*=}")
done
[ ${#missing[@]} -eq 0 ] && exit 0
if [ "$(id -u)" -eq 0 ]; then
    echo "installing Debian packages the tests need: ${missing[*]}"
    export DEBIAN_FRONTEND=noninteractive
    apt-get update -qq && apt-get install -y -qq "${missing[@]}" >/dev/null
else
    echo "the tests need Debian packages that are not installed: ${missing[*]}" >&2
    echo "run: sudo apt-get install -y ${missing[*]}   (then make test again)" >&2
    exit 1
fi
