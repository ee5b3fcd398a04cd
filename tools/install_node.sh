#!/usr/bin/env bash
# Node.js and npm build the 3D viewer's JavaScript (viewer/): the system's packages when missing.
set -euo pipefail
if command -v npm >/dev/null && command -v node >/dev/null; then
  exit 0
fi
if [ "$(id -u)" -ne 0 ] && ! command -v sudo >/dev/null; then
  echo "the 3D viewer needs Node.js and npm; install them with your package manager (e.g. apt-get install nodejs npm)" >&2
  exit 1
fi
SUDO=$([ "$(id -u)" -eq 0 ] && echo "" || echo sudo)
$SUDO apt-get update -qq
DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq nodejs npm >/dev/null
