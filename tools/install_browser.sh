#!/usr/bin/env bash
# Debian's chromium, for the tests that open the viewer's pages in a real browser. Where it
# cannot be installed the set-up goes on and those tests skip, saying why.
set -uo pipefail
if command -v chromium >/dev/null || command -v chromium-browser >/dev/null; then
  exit 0
fi
if [ "$(id -u)" -ne 0 ] && ! command -v sudo >/dev/null; then
  echo "browser tests will skip: no chromium, and no root or sudo to install it (apt-get install chromium)" >&2
  exit 0
fi
SUDO=$([ "$(id -u)" -eq 0 ] && echo "" || echo sudo)
if ! { $SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq chromium >/dev/null; }; then
  echo "browser tests will skip: apt-get could not install chromium" >&2
fi
exit 0
