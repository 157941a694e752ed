#!/usr/bin/env bash
# Set up everything vlmpose needs on this machine, idempotently:
#   system libraries (headless EGL for the renderer, libusb for Open3D; Chromium for the
#   browser tests with --test), a virtual environment in .venv, and the package itself.
# Usage: scripts/setup.sh [--test]     (called by ./demo.sh and ./test.sh)
set -euo pipefail
cd "$(dirname "$0")/.."
want_test=0
[ "${1:-}" = "--test" ] && want_test=1

log() { printf 'setup: %s\n' "$*" >&2; }

# --- system packages -------------------------------------------------------------------
missing=()
ldconfig_bin="$(command -v ldconfig || echo /sbin/ldconfig)"  # /sbin is not on every user's PATH
have_lib() { "$ldconfig_bin" -p 2>/dev/null | grep -F "$1" >/dev/null; }  # not grep -q: with pipefail, ldconfig may die of SIGPIPE
# Mesa's software rasteriser (what EGL falls back to without a GPU). Debian bookworm ships it
# as dri/swrast_dri.so (llvmpipe inside; there is no llvmpipe_dri.so); Mesa >= 24.2 (trixie)
# moves the driver code into libgallium-<version>.so next to the dri/ stubs.
have_soft_driver() {
  local f
  for f in /usr/lib/*/dri/swrast_dri.so /usr/lib/*/dri/llvmpipe_dri.so /usr/lib/*/dri/kms_swrast_dri.so \
           /usr/lib/*/libgallium*.so /usr/lib64/dri/swrast_dri.so /usr/lib/dri/swrast_dri.so; do
    [ -e "$f" ] && return 0
  done
  return 1
}
have_lib 'libEGL.so.1' || missing+=(libegl1)
have_lib 'libEGL_mesa.so.0' || missing+=(libegl-mesa0)
have_soft_driver || missing+=(libgl1-mesa-dri)
have_lib 'libusb-1.0.so.0' || missing+=(libusb-1.0-0)
if [ "$want_test" = 1 ] && ! command -v chromium >/dev/null 2>&1; then missing+=(chromium); fi
if [ "${#missing[@]}" -gt 0 ]; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
    log "installing system packages: ${missing[*]}"
    apt-get update -qq >/dev/null
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${missing[@]}" >/dev/null
  elif command -v sudo >/dev/null 2>&1 && command -v apt-get >/dev/null 2>&1; then
    log "installing system packages with sudo: ${missing[*]}"
    sudo apt-get update -qq >/dev/null
    sudo DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${missing[@]}" >/dev/null
  else
    log "missing system packages: ${missing[*]} (Debian/Ubuntu names); install them and run this again"
    exit 1
  fi
fi

# --- Python environment ----------------------------------------------------------------
py=""
for cand in python3.12 python3.11 python3; do
  if command -v "$cand" >/dev/null 2>&1 && "$cand" -c 'import sys; sys.exit(not ((3, 11) <= sys.version_info[:2] <= (3, 12)))' 2>/dev/null; then
    py="$cand"; break
  fi
done
[ -n "$py" ] || { log "vlmpose needs Python 3.11 or 3.12; none was found on PATH"; exit 1; }
if [ ! -x .venv/bin/python ]; then
  log "creating .venv with $($py --version)"
  "$py" -m venv .venv
fi
extras="."
[ "$want_test" = 1 ] && extras=".[test]"
stamp=".venv/.vlmpose-installed-$(sha256sum pyproject.toml | cut -c1-16)-$want_test"
if [ ! -f "$stamp" ]; then
  log "installing vlmpose and its dependencies into .venv (first run takes a minute)"
  .venv/bin/python -m pip install -q --disable-pip-version-check --upgrade pip >/dev/null 2>&1 || true
  .venv/bin/python -m pip install -q --disable-pip-version-check "setuptools>=77" wheel
  .venv/bin/python -m pip install -q --disable-pip-version-check -e "$extras"
  rm -f .venv/.vlmpose-installed-*
  touch "$stamp"
fi
