#!/usr/bin/env bash
# Installs Debian's chromium (headless browser for the report.html screenshot test) when
# missing. Needs root (CI runs as root); idempotent.
set -euo pipefail
if [ -x /usr/bin/chromium ]; then exit 0; fi
if [ "$(id -u)" != 0 ]; then
  echo "the report test needs Debian's chromium: run 'apt-get install chromium' as root" >&2
  exit 1
fi
export DEBIAN_FRONTEND=noninteractive
apt-get install -y -q chromium >/dev/null 2>&1 || { apt-get update -q >/dev/null && apt-get install -y -q chromium >/dev/null; }
echo "chromium ready: $(/usr/bin/chromium --version 2>/dev/null || echo installed)"
