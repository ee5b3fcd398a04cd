#!/usr/bin/env bash
# The system packages the set-up needs, each installed from apt only when missing:
#   libusb    open3d loads libusb-1.0 at import (required)
#   node      Node.js and npm build the offline pages' JavaScript in viewer/ (required)
#   chromium  the browser tests open those pages in it (optional: without it they skip)
# Usage: bash tools/install_system_deps.sh libusb|node|chromium
set -uo pipefail
case "${1:-}" in
  libusb) present() { ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; }; packages="libusb-1.0-0"; needed=1;;
  node) present() { command -v npm >/dev/null && command -v node >/dev/null; }; packages="nodejs npm"; needed=1;;
  chromium) present() { command -v chromium >/dev/null || command -v chromium-browser >/dev/null; }; packages="chromium"; needed=0;;
  *) echo "usage: $0 libusb|node|chromium" >&2; exit 2;;
esac
present && exit 0
give_up() {
  if [ "$needed" -eq 1 ]; then
    echo "$1: install $packages with your package manager (e.g. apt-get install $packages)" >&2
    exit 1
  fi
  echo "$1: the tests that need $packages will skip (apt-get install $packages)" >&2
  exit 0
}
if [ "$(id -u)" -ne 0 ] && ! command -v sudo >/dev/null; then
  give_up "no root or sudo to install $packages"
fi
SUDO=$([ "$(id -u)" -eq 0 ] && echo "" || echo sudo)
# shellcheck disable=SC2086  # the package list splits on purpose
{ $SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq $packages >/dev/null; } \
  || give_up "apt-get could not install $packages"
