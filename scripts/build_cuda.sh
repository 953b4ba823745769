#!/usr/bin/env bash
# Build robust-wam with the `cuda` feature (docs/gpu.md).
#
#   scripts/build_cuda.sh [--install-only] [--debug] [--cuda13] [-- extra cargo args]
#
# Idempotent. Finds nvcc (PATH, $CUDA_HOME/bin, /usr/local/cuda/bin); where there is none and
# this is Debian 12 run as root, installs Debian's non-free CUDA toolkit 11.8
# (`nvidia-cuda-toolkit`, plus `g++-11`, the newest host compiler CUDA 11.8 accepts), adding
# `contrib non-free non-free-firmware` in /etc/apt/sources.list.d/robust-wam-nonfree.sources
# when no apt source offers the toolkit. Then:
#
#   cargo build --release --features cuda --target-dir $CARGO_TARGET_DIR
#
# --cuda13: link against CUDA 13's libraries instead of the toolkit's own (for a machine whose
# driver and libraries are CUDA 13, e.g. the PyTorch cu130 wheels' nvidia/cu13/lib): fetches
# nvidia-cublas 13.0, nvidia-cuda-nvrtc 13.0, nvidia-cuda-runtime 13.0 and nvidia-curand 10.4
# from PyPI into $CARGO_TARGET_DIR/cu13/lib (once, ~600 MB of wheels) and builds with
# CUDARC_CUDA_VERSION=13000 CUDA_ROOT=$CARGO_TARGET_DIR/cu13. The kernels are still compiled
# by the local nvcc (PTX, JIT-compiled by the newer driver).
#
# Environment:
#   CARGO_TARGET_DIR   build folder (default: target-cuda in the checkout, apart from the CPU
#                      build's target/ so neither invalidates the other)
#   CUDA_COMPUTE_CAP   GPU architecture of the kernels, e.g. 80 (A100), 90 (H100/H200)
#                      (default: the visible GPU's, from nvidia-smi; 80 without a GPU; the
#                      kernels are PTX, which the driver JIT-compiles for newer GPUs)
#   NVCC_PREPEND_FLAGS extra nvcc flags; `-ccbin g++-11` is added when nvcc is 11.x and the
#                      default g++ is newer than 11
#
# Prints the binary's path last. The first build takes ~15 min on 2 cores (candle's CUDA
# kernels are compiled by nvcc); later ones only rebuild what changed.
set -euo pipefail

cd "$(dirname "$0")/.."
ROOT=$(pwd)

install_only=0
cuda13=0
profile=release
extra=()
while [[ $# -gt 0 ]]; do
    case "$1" in
        --install-only) install_only=1 ;;
        --debug) profile=debug ;;
        --cuda13) cuda13=1 ;;
        --) shift; extra=("$@"); break ;;
        -h | --help) sed -n '2,31p' "$0"; exit 0 ;;
        *) echo "build_cuda.sh: unknown argument $1 (see --help)" >&2; exit 2 ;;
    esac
    shift
done

log() { echo "build_cuda: $*" >&2; }
die() { echo "build_cuda: error: $*" >&2; exit 1; }

find_nvcc() {
    local c
    for c in "$(command -v nvcc || true)" "${CUDA_HOME:-/nonexistent}/bin/nvcc" \
        "${CUDA_PATH:-/nonexistent}/bin/nvcc" /usr/local/cuda/bin/nvcc /usr/bin/nvcc; do
        if [[ -n "$c" && -x "$c" ]]; then
            echo "$c"
            return 0
        fi
    done
    return 1
}

apt_install() {
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "$@"
}

install_debian_toolkit() {
    [[ $(id -u) -eq 0 ]] || die "no nvcc found, and installing Debian's nvidia-cuda-toolkit needs root; \
install a CUDA toolkit (https://developer.nvidia.com/cuda-downloads) or rerun as root"
    grep -qs '^ID=debian' /etc/os-release || die "no nvcc found and this is not Debian; install a CUDA \
toolkit (https://developer.nvidia.com/cuda-downloads) and put nvcc on PATH or set CUDA_HOME"
    if ! apt-cache policy nvidia-cuda-toolkit 2>/dev/null | grep -q 'Candidate: [0-9]'; then
        local codename
        codename=$(. /etc/os-release && echo "${VERSION_CODENAME:-bookworm}")
        log "adding Debian contrib/non-free for $codename (/etc/apt/sources.list.d/robust-wam-nonfree.sources)"
        cat >/etc/apt/sources.list.d/robust-wam-nonfree.sources <<EOF
# Added by robust-wam scripts/build_cuda.sh: Debian's non-free CUDA toolkit (nvidia-cuda-toolkit).
Types: deb
URIs: http://deb.debian.org/debian
Suites: $codename $codename-updates
Components: contrib non-free non-free-firmware
Signed-By: /usr/share/keyrings/debian-archive-keyring.gpg
EOF
        apt-get update -qq
    fi
    apt-cache policy nvidia-cuda-toolkit | grep -q 'Candidate: [0-9]' ||
        die "apt offers no nvidia-cuda-toolkit even with non-free enabled"
    log "installing nvidia-cuda-toolkit and g++-11 (several GB; once)"
    apt_install nvidia-cuda-toolkit g++-11
}

nvcc=$(find_nvcc) || { install_debian_toolkit; nvcc=$(find_nvcc) || die "nvcc still not found after installing"; }
export PATH="$(dirname "$nvcc"):$PATH"
cuda_ver=$("$nvcc" --version | sed -n 's/.*release \([0-9][0-9]*\.[0-9][0-9]*\).*/\1/p')
cuda_major=${cuda_ver%%.*}
log "nvcc $nvcc (CUDA $cuda_ver)"

# CUDA 11.x accepts host compilers up to GCC 11; Debian 12's default is 12.
if [[ "$cuda_major" == 11 ]]; then
    gxx_major=$(g++ -dumpversion 2>/dev/null | cut -d. -f1 || echo 0)
    if [[ "${gxx_major:-0}" -gt 11 && "${NVCC_PREPEND_FLAGS:-}" != *-ccbin* ]]; then
        if ! command -v g++-11 >/dev/null; then
            [[ $(id -u) -eq 0 ]] && grep -qs '^ID=debian' /etc/os-release ||
                die "CUDA $cuda_ver needs g++ <= 11 (found g++ $gxx_major): install g++-11"
            apt_install g++-11
        fi
        export NVCC_PREPEND_FLAGS="${NVCC_PREPEND_FLAGS:+$NVCC_PREPEND_FLAGS }-ccbin g++-11"
        log "host compiler for nvcc: g++-11 (NVCC_PREPEND_FLAGS=$NVCC_PREPEND_FLAGS)"
    fi
fi

if [[ $install_only == 1 ]]; then
    log "toolkit ready (--install-only)"
    exit 0
fi

if [[ -z "${CUDA_COMPUTE_CAP:-}" ]]; then
    cap=$(nvidia-smi --query-gpu=compute_cap --format=csv,noheader 2>/dev/null | head -1 | tr -d ' .' || true)
    CUDA_COMPUTE_CAP=${cap:-80}
fi
# CUDA 11.8 knows up to sm_90; newer GPUs JIT the PTX.
if [[ "$cuda_major" == 11 && "$CUDA_COMPUTE_CAP" -gt 90 ]]; then
    CUDA_COMPUTE_CAP=90
fi
export CUDA_COMPUTE_CAP
export CARGO_TARGET_DIR=${CARGO_TARGET_DIR:-$ROOT/target-cuda}

if [[ $cuda13 == 1 ]]; then
    lib=$CARGO_TARGET_DIR/cu13/lib
    if [[ ! -e $lib/libcublasLt.so || ! -e $lib/libnvrtc.so || ! -e $lib/libcurand.so || ! -e $lib/libcudart.so ]]; then
        log "fetching the CUDA 13 libraries to link against into $lib (PyPI wheels, once)"
        wheels=$CARGO_TARGET_DIR/cu13/wheels
        mkdir -p "$lib" "$wheels"
        python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 \
            --platform manylinux_2_27_x86_64 --platform manylinux2014_x86_64 \
            --platform manylinux_2_17_x86_64 -d "$wheels" \
            nvidia-cublas==13.0.2.14 nvidia-cuda-nvrtc==13.0.88 nvidia-cuda-runtime==13.0.96 \
            nvidia-curand==10.4.0.35 || die "pip download of the CUDA 13 wheels failed"
        python3 -c '
import os, sys, zipfile
wheels, lib = sys.argv[1:]
for w in sorted(os.listdir(wheels)):
    with zipfile.ZipFile(os.path.join(wheels, w)) as z:
        for n in z.namelist():
            if n.startswith("nvidia/cu13/lib/") and ".so" in n:
                with open(os.path.join(lib, os.path.basename(n)), "wb") as f:
                    f.write(z.read(n))
' "$wheels" "$lib" || die "could not unpack the CUDA 13 wheels"
        for l in cublas.so.13 cublasLt.so.13 curand.so.10 nvrtc.so.13 cudart.so.13; do
            [[ -e $lib/lib$l ]] || die "the wheels did not hold lib$l"
            ln -sf "lib$l" "$lib/lib${l%%.so.*}.so"
        done
        rm -rf "$wheels"
    fi
    export CUDARC_CUDA_VERSION=13000 CUDA_ROOT=$CARGO_TARGET_DIR/cu13
    log "linking against CUDA 13 ($lib, CUDARC_CUDA_VERSION=13000): run it with CUDA 13's libraries on LD_LIBRARY_PATH"
fi
log "CUDA_COMPUTE_CAP=$CUDA_COMPUTE_CAP CARGO_TARGET_DIR=$CARGO_TARGET_DIR profile=$profile"

args=(build --features cuda --bin robust-wam)
[[ $profile == release ]] && args+=(--release)
start=$(date +%s)
cargo "${args[@]}" "${extra[@]}"
log "cargo ${args[*]} took $(($(date +%s) - start)) s"
bin="$CARGO_TARGET_DIR/$profile/robust-wam"
[[ -x "$bin" ]] || die "no binary at $bin"
missing=$(ldd "$bin" 2>/dev/null | grep 'not found' || true)
[[ -z "$missing" ]] || log "warning: shared libraries not found here (needed where it runs):
$missing"
echo "$bin"
