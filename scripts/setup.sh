#!/usr/bin/env bash
# Idempotent set-up: .venv with the project and its test extras, plus the system libraries that
# SAPIEN (Vulkan via Mesa lavapipe >= 24) and open3d (libusb) need. A second run changes nothing.
set -euo pipefail
cd "$(dirname "$0")/.."

VENV=${VENV:-.venv}
STAMP=.setup-stamp
say() { printf '[setup] %s\n' "$*"; }

# --- Python environment --------------------------------------------------------------------
if [ ! -x "$VENV/bin/python" ]; then
  PYTHON=${PYTHON:-}
  if [ -z "$PYTHON" ]; then
    for p in python3.11 python3.12 python3.10 python3; do command -v "$p" >/dev/null && { PYTHON=$p; break; }; done
  fi
  say "creating $VENV with $PYTHON"
  "$PYTHON" -m venv "$VENV"
fi
want=$(cat pyproject.toml | sha256sum | cut -d' ' -f1)
have=$(cat "$STAMP" 2>/dev/null || true)
if [ "$want" != "$have" ] || ! "$VENV/bin/python" -c "import opa, opa_tasks" 2>/dev/null; then
  say "installing the project and its test extras into $VENV"
  "$VENV/bin/python" -m pip install -q --upgrade pip
  "$VENV/bin/python" -m pip install -q -e ".[test]"
  echo "$want" > "$STAMP"
else
  say "$VENV is up to date"
fi

# --- System libraries ----------------------------------------------------------------------
need_root() {
  if [ "$(id -u)" -ne 0 ]; then
    say "ERROR: $1 needs root (apt-get). Run 'sudo make setup' or install it yourself."; exit 1
  fi
}
is_bookworm() { [ -r /etc/os-release ] && . /etc/os-release && [ "${ID:-}" = debian ] && [ "${VERSION_CODENAME:-}" = bookworm ]; }

if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
  if command -v apt-get >/dev/null; then
    need_root "libusb-1.0-0 (open3d)"
    say "installing libusb-1.0-0 (open3d needs it)"
    DEBIAN_FRONTEND=noninteractive apt-get install -y -q libusb-1.0-0 >/dev/null || {
      apt-get update -q >/dev/null; DEBIAN_FRONTEND=noninteractive apt-get install -y -q libusb-1.0-0 >/dev/null; }
  else
    say "ERROR: libusb-1.0 is missing; install it with your package manager (open3d needs it)"; exit 1
  fi
fi

if "$VENV/bin/python" scripts/check_render.py >/dev/null 2>&1; then
  say "SAPIEN can render on this machine"
else
  say "SAPIEN cannot create a render system: installing Mesa >= 24 lavapipe (Vulkan on CPU)"
  if is_bookworm; then
    need_root "Mesa lavapipe from bookworm-backports"
    list=/etc/apt/sources.list.d/opa-bookworm-backports.sources
    if ! grep -rqs 'bookworm-backports' /etc/apt/sources.list /etc/apt/sources.list.d/; then
      # Reuse the URIs of the machine's own Debian source: never hard-code a mirror host.
      uris=$(grep -hE '^URIs:' /etc/apt/sources.list.d/*.sources 2>/dev/null | grep -v security | awk '{print $2}' | grep -i debian | head -1 || true)
      if [ -z "$uris" ]; then
        uris=$(grep -hE '^deb ' /etc/apt/sources.list 2>/dev/null | grep -v security | awk '{for(i=2;i<=NF;i++) if ($i ~ /^[a-z]+:\/\//) {print $i; exit}}' | head -1 || true)
      fi
      [ -n "$uris" ] || { say "ERROR: found no Debian apt source to reuse for bookworm-backports"; exit 1; }
      keyring=/usr/share/keyrings/debian-archive-keyring.gpg
      { echo "Types: deb"; echo "URIs: $uris"; echo "Suites: bookworm-backports"; echo "Components: main";
        [ -f "$keyring" ] && echo "Signed-By: $keyring"; } > "$list"
      say "added $list (URIs: $uris)"
    fi
    apt-get update -q >/dev/null
    DEBIAN_FRONTEND=noninteractive apt-get install -y -q -t bookworm-backports mesa-vulkan-drivers libvulkan1 >/dev/null
    say "installed mesa-vulkan-drivers and libvulkan1 from bookworm-backports"
  else
    say "ERROR: not Debian 12. Install a Vulkan loader and Mesa >= 24 lavapipe (package 'mesa-vulkan-drivers') yourself."
    exit 1
  fi
  if "$VENV/bin/python" scripts/check_render.py; then
    say "SAPIEN render check passes now"
  else
    say "ERROR: SAPIEN still cannot render after installing Mesa; see the message above"; exit 1
  fi
fi
say "done"
