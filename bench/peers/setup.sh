#!/usr/bin/env bash
# Installs the peer pipelines S2P 1.0b25 and CARS 1.3.0, each in its own virtual environment
# under bench/peers/envs/ (git-ignored, never part of satpipe's dependencies).
#
# For a fresh Debian 12 machine, run as root. Idempotent: a finished environment carries a
# marker file and is skipped; Debian packages already present are not reinstalled.
#
#   bash bench/peers/setup.sh            # both
#   bash bench/peers/setup.sh s2p        # one of them
#
# Environment: PEERS_PYTHON (default python3; CARS 1.3.0 needs Python >= 3.10 and ships
# wheels for 3.10-3.12), PEERS_ENVS (default bench/peers/envs), PEERS_NICE (niceness of the
# pip steps, which compile S2P, srtm4 and a CARS plugin; default 10, so that other jobs on a
# shared machine keep their CPU).
set -euo pipefail

HERE=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
ENVS=${PEERS_ENVS:-$HERE/envs}
PYTHON=${PEERS_PYTHON:-python3}
S2P_VERSION=1.0b25
CARS_VERSION=1.3.0
NICE=${PEERS_NICE:-10}
WHAT=${1:-all}

log() { echo "[peers-setup] $*"; }

# Debian packages: compilers, the C libraries that S2P's and srtm4's C code link against
# (FFTW, libtiff, libpng, libjpeg, zlib), pkg-config (srtm4's makefile asks it for libtiff's
# flags), libgdal-dev (S2P's homography program includes gdal_priv.h and asks gdal-config
# for its flags) and gdal-bin (S2P calls gdalbuildvrt and gdal_translate to mosaic its tiles).
DEBS=(build-essential pkg-config libfftw3-dev libtiff-dev libpng-dev libjpeg-dev zlib1g-dev
      libgdal-dev gdal-bin python3-venv)

install_debs() {
    local missing=()
    for p in "${DEBS[@]}"; do
        dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" \
            || missing+=("$p")
    done
    if [ ${#missing[@]} -eq 0 ]; then
        log "Debian packages present"
        return
    fi
    log "installing Debian packages: ${missing[*]}"
    export DEBIAN_FRONTEND=noninteractive
    apt-get update
    apt-get install -y --no-install-recommends "${missing[@]}"
}

check_python() {
    "$PYTHON" - <<'EOF'
import sys
if not (3, 10) <= sys.version_info[:2] <= (3, 12):
    sys.exit(f"CARS 1.3.0 needs Python 3.10-3.12; {sys.executable} is {sys.version.split()[0]}"
             " (set PEERS_PYTHON)")
EOF
}

new_venv() {
    local dir=$1
    rm -rf "$dir"
    "$PYTHON" -m venv "$dir"
    nice -n "$NICE" "$dir/bin/python" -m pip install --upgrade pip setuptools wheel
}

# S2P. Its setup.py pins pyproj<3 (pyproj 2.6 ships no wheels for Python 3.11 and builds only
# against PROJ 6-7; Debian 12 has PROJ 9), while S2P itself runs with pyproj 3: install its
# dependencies ourselves, then S2P without its dependency list. Both S2P and srtm4 compile their C code in setup.py's
# build step (make). Wheels are built here, not taken from pip's cache, because S2P's makefile
# compiles with -march=native.
install_s2p() {
    local env=$ENVS/s2p
    if [ -f "$env/.installed-s2p-$S2P_VERSION" ]; then
        log "S2P $S2P_VERSION already installed in $env"
        return
    fi
    # srtm4's makefile takes libtiff's flags from pkg-config whenever pkg-config exists; with
    # pkg-config but no libtiff-4.pc it links without -ltiff and fails (undefined TIFFOpen).
    pkg-config --exists libtiff-4 || { log "libtiff-4.pc missing: install libtiff-dev"; exit 1; }
    command -v gdal-config >/dev/null || { log "gdal-config missing: install libgdal-dev"; exit 1; }
    log "creating $env"
    new_venv "$env"
    local pip=(nice -n "$NICE" "$env/bin/python" -m pip install --no-cache-dir)
    "${pip[@]}" numpy scipy "rasterio>=1.3" "pyproj>=3" utm plyfile "beautifulsoup4" lxml \
        requests filelock "srtm4>=1.1.2" "rpcm>=1.4.6" "plyflatten>=0.2.0" ransac
    "${pip[@]}" --no-deps --no-binary s2p "s2p==$S2P_VERSION"
    "$env/bin/python" - <<'EOF'
import os, s2p, srtm4
here = os.path.dirname(os.path.dirname(s2p.__file__))  # S2P looks in site-packages/{bin,lib}
for exe in ("bin/homography", "bin/mgm_multi", "lib/libsift4ctypes.so"):
    path = os.path.join(here, exe)
    if not os.path.exists(path):
        raise SystemExit(f"S2P's compiled program is missing: {path}")
print("S2P", s2p.__file__, "srtm4", srtm4.__file__)
EOF
    command -v gdalbuildvrt >/dev/null || { log "gdalbuildvrt missing (gdal-bin)"; exit 1; }
    touch "$env/.installed-s2p-$S2P_VERSION"
    log "S2P $S2P_VERSION installed in $env"
}

install_cars() {
    local env=$ENVS/cars
    if [ -f "$env/.installed-cars-$CARS_VERSION" ]; then
        log "CARS $CARS_VERSION already installed in $env"
        return
    fi
    log "creating $env"
    new_venv "$env"
    nice -n "$NICE" "$env/bin/python" -m pip install "cars==$CARS_VERSION"
    "$env/bin/cars" --version
    touch "$env/.installed-cars-$CARS_VERSION"
    log "CARS $CARS_VERSION installed in $env"
}

case "$WHAT" in
    all) install_debs; check_python; install_s2p; install_cars ;;
    s2p) install_debs; check_python; install_s2p ;;
    cars) install_debs; check_python; install_cars ;;
    *) echo "usage: $0 [all|s2p|cars]" >&2; exit 2 ;;
esac
log "done"
