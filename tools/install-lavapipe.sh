#!/usr/bin/env bash
# Install Mesa's lavapipe, the software Vulkan adapter the tests run on. On Debian 12 it takes
# Mesa 25 from bookworm-backports (about 3x faster frames than the suite's own 22.3, identical
# outputs) and upgrades an older one; elsewhere the distribution's mesa-vulkan-drivers. Does
# nothing when a recent enough lavapipe is already there. Needs root (apt-get).
set -euo pipefail

have_lvp() { ls /usr/share/vulkan/icd.d/lvp_icd*.json >/dev/null 2>&1; }
mesa_major() { dpkg-query -W -f='${Version}' mesa-vulkan-drivers 2>/dev/null | sed 's/^[0-9]*://; s/\..*//'; }

codename=""
if [ -r /etc/os-release ]; then
  codename="$(. /etc/os-release; echo "${VERSION_CODENAME:-}")"
fi

if [ "$codename" = "bookworm" ]; then
  major="$(mesa_major || true)"
  if have_lvp && [ -n "$major" ] && [ "$major" -ge 25 ]; then
    exit 0
  fi
  echo "installing mesa-vulkan-drivers from bookworm-backports (lavapipe, Mesa 25)"
  if ! grep -rqs "bookworm-backports" /etc/apt/sources.list /etc/apt/sources.list.d/; then
    # The backports suite lives in the same archive as the machine's own bookworm suite.
    uri="$(grep -hs '^URIs:' /etc/apt/sources.list.d/*.sources | head -1 | awk '{print $2}')"
    if [ -z "$uri" ]; then
      uri="$(grep -hs '^deb .* bookworm ' /etc/apt/sources.list | head -1 | awk '{print $2}')"
    fi
    if [ -n "$uri" ]; then
      echo "deb $uri bookworm-backports main" > /etc/apt/sources.list.d/bookworm-backports.list
    fi
  fi
  apt-get update -qq
  if DEBIAN_FRONTEND=noninteractive apt-get install -y -qq -t bookworm-backports mesa-vulkan-drivers >/dev/null; then
    exit 0
  fi
  echo "bookworm-backports unavailable; falling back to Debian 12's own Mesa" >&2
fi

if ! have_lvp; then
  echo "installing mesa-vulkan-drivers (lavapipe)"
  apt-get update -qq
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq mesa-vulkan-drivers >/dev/null
fi
