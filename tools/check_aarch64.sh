#!/usr/bin/env bash
# make check-aarch64: build the fused CPU kernels (zipmvs_ros/model/csrc) for aarch64 and run
# their equivalence tests there, under emulation on an x86 host.
#
#   1. host tools from Debian: debootstrap, qemu-user-static, binfmt-support (apt-get);
#   2. an arm64 Debian root (debootstrap, second stage under qemu) with python3, g++ and ninja;
#   3. a venv in it with the aarch64 CPU torch wheel from PyPI, numpy, opencv, pytest (the large
#      wheels fetched by the host's pip when it has one, natively; their small pure-Python
#      dependencies by pip in the root: pip evaluates the dependency markers for the host);
#   4. this checkout copied in, test/test_model_cpu_kernels.py and
#      test/test_model_cpu_kernels_fallback.py run there (the kernels compiled by the root's g++).
#
# The root lives outside the repository and is reused on the next run (steps 1-3 are skipped when
# done; step 3 is redone when the package list changes). Needs root (debootstrap, chroot, mount).
# Every heavy step runs under `nice -n 19`: emulated builds and tests take minutes, not seconds.
#
# Settings (environment):
#   ZIPMVS_AARCH64_ROOT  the arm64 root (default ${XDG_CACHE_HOME:-$HOME/.cache}/zipmvs-aarch64/rootfs)
#   ZIPMVS_AARCH64_SUITE Debian suite (default bookworm: Python 3.11, gcc 12)
#   ZIPMVS_AARCH64_MIRROR Debian mirror (default http://deb.debian.org/debian)
#   AARCH64_TORCH_SPEC   the torch wheel (default torch==2.10.0: PyPI's aarch64 torch 2.11-2.13
#                        wheels are CUDA 13 builds that pull in GBs of nvidia-* packages; 2.10.0
#                        is the newest CPU-only one there)
#   PYTEST_ARGS          extra pytest arguments (default -x), e.g. "-x -k gru" for a subset
set -euo pipefail

REPO=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
ROOT=${ZIPMVS_AARCH64_ROOT:-${XDG_CACHE_HOME:-$HOME/.cache}/zipmvs-aarch64/rootfs}
SUITE=${ZIPMVS_AARCH64_SUITE:-bookworm}
MIRROR=${ZIPMVS_AARCH64_MIRROR:-http://deb.debian.org/debian}
TORCH_SPEC=${AARCH64_TORCH_SPEC:-torch==2.10.0}
PYTEST_ARGS=${PYTEST_ARGS:--x}
DEBIAN_PACKAGES=python3,python3-venv,python3-dev,g++,ninja-build,ca-certificates
PIP_PACKAGES=("$TORCH_SPEC" "numpy>=1.24" "opencv-python-headless>=4.8" "pytest>=7")
WHEELS=/opt/zipmvs-wheels
VENV=/opt/zipmvs-venv
SRC=/opt/zipmvs-src
TESTS=(test/test_model_cpu_kernels.py test/test_model_cpu_kernels_fallback.py)
NICE=(nice -n 19)

log() { echo "[check-aarch64] $*"; }
die() { echo "[check-aarch64] error: $*" >&2; exit 1; }

# Runs "$@" and logs how long it took (named by $1 of the call: the step's name).
timed() {
  local name=$1 t0=$SECONDS
  shift
  "$@"
  log "$name: $((SECONDS - t0)) s"
}

[ "$(id -u)" -eq 0 ] || die "needs root (debootstrap, chroot and mount); run it as root or under sudo"
[ "$(uname -m)" != aarch64 ] || log "this host is aarch64 already: the root runs natively"

host_tools() {
  local missing=()
  command -v debootstrap >/dev/null || missing+=(debootstrap)
  command -v qemu-aarch64-static >/dev/null || missing+=(qemu-user-static)
  command -v update-binfmts >/dev/null || missing+=(binfmt-support)
  if [ ${#missing[@]} -gt 0 ]; then
    log "installing ${missing[*]} (apt-get)"
    apt-get update -q
    DEBIAN_FRONTEND=noninteractive apt-get install -y -q "${missing[@]}"
  fi
}

binfmt() {
  [ "$(uname -m)" = aarch64 ] && return 0
  local dir=/proc/sys/fs/binfmt_misc
  [ -e "$dir/register" ] || mount -t binfmt_misc binfmt_misc "$dir" ||
    die "binfmt_misc is not mounted and cannot be mounted here (a container without it?)"
  [ -e "$dir/qemu-aarch64" ] || update-binfmts --enable qemu-aarch64 ||
    die "could not register qemu-aarch64 with binfmt_misc (update-binfmts --enable qemu-aarch64)"
  grep -q '^enabled' "$dir/qemu-aarch64" || die "binfmt entry qemu-aarch64 is disabled"
}

rootfs() {
  if [ ! -e "$ROOT/.zipmvs-stage1" ]; then
    rm -rf "$ROOT"
    mkdir -p "$ROOT"
    timed "debootstrap first stage ($SUITE arm64)" \
      "${NICE[@]}" debootstrap --arch=arm64 --variant=minbase --foreign --include="$DEBIAN_PACKAGES" \
      "$SUITE" "$ROOT" "$MIRROR"
    # With binfmt's fix-binary flag the host's interpreter serves the chroot; without it qemu
    # must be found inside the root.
    cp /usr/bin/qemu-aarch64-static "$ROOT/usr/bin/"
    touch "$ROOT/.zipmvs-stage1"
  fi
  if [ ! -e "$ROOT/.zipmvs-stage2" ]; then
    timed "debootstrap second stage (emulated)" "${NICE[@]}" chroot "$ROOT" /debootstrap/debootstrap --second-stage
    touch "$ROOT/.zipmvs-stage2"
  fi
}

MOUNTED=()
PIP_CERT_ARGS=()
unmount_all() {
  local i
  for ((i = ${#MOUNTED[@]} - 1; i >= 0; i--)); do umount -l "${MOUNTED[i]}" || true; done
}

mounts() {
  trap unmount_all EXIT
  local target
  # /sys: torch's cpuinfo reads the CPU list there.
  for target in proc sys dev; do
    if ! mountpoint -q "$ROOT/$target"; then
      case $target in
        proc) mount -t proc proc "$ROOT/proc" ;;
        sys) mount --rbind /sys "$ROOT/sys" && mount --make-rslave "$ROOT/sys" ;;
        dev) mount --bind /dev "$ROOT/dev" ;;
      esac
      MOUNTED+=("$ROOT/$target")
    fi
  done
  cp -L /etc/resolv.conf "$ROOT/etc/resolv.conf"
  # pip in the root trusts what the host trusts (e.g. the CA of a TLS-inspecting proxy).
  if [ -r /etc/ssl/certs/ca-certificates.crt ]; then
    cp -L /etc/ssl/certs/ca-certificates.crt "$ROOT/etc/ssl/zipmvs-host-ca.crt"
    PIP_CERT_ARGS=(--cert /etc/ssl/zipmvs-host-ca.crt)
  fi
}

# Prefix that runs a command inside the root with a clean environment.
IN_ROOT=(chroot "$ROOT" /usr/bin/env -i HOME=/root LANG=C.UTF-8 PATH=$VENV/bin:/usr/sbin:/usr/bin:/sbin:/bin)

venv() {
  local want
  want=$(printf '%s\n' "${PIP_PACKAGES[@]}")
  if [ ! -e "$ROOT$VENV/.zipmvs-packages" ] || [ "$(cat "$ROOT$VENV/.zipmvs-packages")" != "$want" ]; then
    rm -rf "${ROOT:?}$VENV"
    mkdir -p "$ROOT$WHEELS"
    if python3 -m pip --version >/dev/null 2>&1; then
      timed "pip download (host, aarch64 wheels)" "${NICE[@]}" python3 -m pip download --quiet --progress-bar off \
        --no-deps --only-binary=:all: --platform manylinux_2_28_aarch64 --platform manylinux2014_aarch64 \
        --python-version "$("${IN_ROOT[@]}" /usr/bin/python3 -c 'import sys; print("%d.%d" % sys.version_info[:2])')" \
        -d "$ROOT$WHEELS" "${PIP_PACKAGES[@]}"
    fi
    timed "venv" "${NICE[@]}" "${IN_ROOT[@]}" /usr/bin/python3 -m venv "$VENV"
    timed "pip install ${PIP_PACKAGES[*]} (emulated)" \
      "${NICE[@]}" "${IN_ROOT[@]}" "$VENV/bin/pip" install --no-cache-dir --quiet --progress-bar off \
      "${PIP_CERT_ARGS[@]}" --find-links "$WHEELS" "${PIP_PACKAGES[@]}"
    echo "$want" >"$ROOT$VENV/.zipmvs-packages"
  fi
  "${IN_ROOT[@]}" "$VENV/bin/python" -c 'import platform, torch, numpy; print("torch", torch.__version__, "numpy", numpy.__version__, "on", platform.machine())'
}

checkout() {
  rm -rf "${ROOT:?}$SRC"
  mkdir -p "$ROOT$SRC"
  (cd "$REPO" && git ls-files -z --cached --others --exclude-standard | tar --null -T - -cf -) | tar -xf - -C "$ROOT$SRC"
}

run_tests() {
  local machine
  machine=$("${IN_ROOT[@]}" /usr/bin/uname -m)
  [ "$machine" = aarch64 ] || die "the root runs as $machine, not aarch64"
  # The kernels' build cache stays in the root between runs (its name follows the sources).
  timed "pytest ${TESTS[*]} (emulated aarch64; compile included on a first run)" \
    "${NICE[@]}" "${IN_ROOT[@]}" PYTHONPATH=$SRC TORCH_EXTENSIONS_DIR=/var/cache/zipmvs-torch-extensions OMP_WAIT_POLICY=PASSIVE \
    /bin/sh -c "cd $SRC && exec python -m pytest -q -p no:cacheprovider $PYTEST_ARGS ${TESTS[*]}"
}

t_start=$SECONDS
timed "host tools" host_tools
timed "binfmt" binfmt
rootfs
mounts
venv
checkout
run_tests
log "check-aarch64 passed in $((SECONDS - t_start)) s (root $ROOT)"
