#!/usr/bin/env bash
# Installs every dependency of seathru from Debian 12 packages.  This is the
# only place packages are named.  Idempotent and quiet when all are present.
set -euo pipefail
PKGS=(
  build-essential cmake ninja-build pkg-config git
  clang libclang-rt-14-dev libomp-dev       # sanitizer + libFuzzer build
  colmap                                      # SfM and fusion (the real binary)
  libceres-dev libeigen3-dev                  # pose refinement
  libopencv-dev                               # undistortion
  libopenmesh-dev                             # meshes and point clouds
  libopenimageio-dev openimageio-tools        # image I/O
  python3 python3-numpy python3-matplotlib    # benchmark plots
  python3-scipy                               # bench_mesh nearest neighbours
  xvfb                                        # colmap's Qt needs a display on some builds
)
missing=()
for p in "${PKGS[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if [ ${#missing[@]} -eq 0 ]; then exit 0; fi
echo "install_deps: installing ${missing[*]}"
SUDO=""
[ "$(id -u)" -eq 0 ] || SUDO=sudo
export DEBIAN_FRONTEND=noninteractive
$SUDO apt-get update -qq
$SUDO apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
