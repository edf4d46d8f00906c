#!/usr/bin/env bash
# Make sure SAPIEN finds a Vulkan rendering device.
#
# Does nothing when SAPIEN already renders. Otherwise installs Mesa's lavapipe (CPU Vulkan, Mesa >= 24.3,
# which SAPIEN 3 needs for VK_KHR_external_semaphore_fd): on Debian 12 from bookworm-backports, whose apt
# entry reuses the URIs of this machine's own Debian source (no mirror is written here); on Debian 13 the
# stock package. Also installs libusb-1.0-0 (open3d) and the Sweet Home 3D furniture library when absent.
set -euo pipefail
PY="${PYTHON:-.venv/bin/python}"

probe() {
  "$PY" - <<'PYEOF' >/dev/null 2>&1
import sapien
sapien.render.RenderSystem()
PYEOF
}

install_extras() {
  local missing=()
  dpkg -s libusb-1.0-0 >/dev/null 2>&1 || missing+=(libusb-1.0-0)
  dpkg -s sweethome3d-furniture >/dev/null 2>&1 || missing+=(sweethome3d-furniture)
  if [ "${#missing[@]}" -gt 0 ] && [ "$(id -u)" = 0 ]; then
    echo "ensure_vulkan: installing ${missing[*]}"
    apt-get update -qq >/dev/null 2>&1 || true
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${missing[@]}" >/dev/null 2>&1 \
      || echo "ensure_vulkan: could not install ${missing[*]} (procedural furniture will be used)"
  fi
}

install_extras
if probe; then
  exit 0
fi
if [ "$(id -u)" != 0 ]; then
  echo "ensure_vulkan: SAPIEN finds no rendering device and this is not root; install Mesa >= 24.3 lavapipe (mesa-vulkan-drivers)" >&2
  exit 1
fi
. /etc/os-release
if [ "${VERSION_CODENAME:-}" = bookworm ]; then
  SRC=/etc/apt/sources.list.d/debian.sources
  URI=""
  if [ -f "$SRC" ]; then
    URI=$(awk '/^URIs:/ && $2 !~ /security/ {print $2; exit}' "$SRC")
  fi
  if [ -z "$URI" ] && [ -f /etc/apt/sources.list ]; then
    URI=$(awk '$1=="deb" && $3 ~ /^bookworm$/ {print $2; exit}' /etc/apt/sources.list)
  fi
  if [ -z "$URI" ]; then
    echo "ensure_vulkan: found no Debian apt source to reuse for bookworm-backports" >&2
    exit 1
  fi
  if ! grep -rqs "bookworm-backports" /etc/apt/sources.list /etc/apt/sources.list.d/; then
    cat > /etc/apt/sources.list.d/cnav-backports.sources <<SRCEOF
Types: deb
URIs: $URI
Suites: bookworm-backports
Components: main
Signed-By: /usr/share/keyrings/debian-archive-keyring.gpg
SRCEOF
  fi
  echo "ensure_vulkan: installing mesa-vulkan-drivers from bookworm-backports (lavapipe for SAPIEN)"
  apt-get update -qq >/dev/null
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq -t bookworm-backports mesa-vulkan-drivers libvulkan1 >/dev/null
else
  echo "ensure_vulkan: installing mesa-vulkan-drivers (lavapipe for SAPIEN)"
  apt-get update -qq >/dev/null
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq mesa-vulkan-drivers libvulkan1 >/dev/null
fi
if probe; then
  echo "ensure_vulkan: SAPIEN now renders with lavapipe"
else
  echo "ensure_vulkan: SAPIEN still finds no rendering device after installing lavapipe" >&2
  exit 1
fi
