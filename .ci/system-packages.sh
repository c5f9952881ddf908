#!/usr/bin/env bash
# Debian packages the project needs at run and test time, installed only when missing.
# Renders: headless EGL with Mesa's llvmpipe (libegl1, libgl1-mesa-dri, libegl-mesa0).
# Dashboard browser test: headless Chromium and its driver (chromium, chromium-driver).
set -euo pipefail
packages=(libegl1 libgl1-mesa-dri libegl-mesa0 chromium chromium-driver)
missing=()
for p in "${packages[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
[ ${#missing[@]} -eq 0 ] && exit 0
if [ "$(id -u)" -ne 0 ] && ! command -v sudo >/dev/null; then
  echo "missing Debian packages: ${missing[*]} (install them with: apt-get install ${missing[*]})" >&2
  exit 1
fi
SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO=sudo
echo "installing Debian packages: ${missing[*]}"
$SUDO apt-get update -qq
DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends "${missing[@]}"
