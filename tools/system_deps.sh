#!/usr/bin/env bash
# The Debian packages the test suite needs beyond Python, in one list that `make test` and .ci/run
# both use. As root, installs what is missing (one `apt-get update`, then one install). Without
# root, prints the one apt-get line that is needed and exits 3, so that the caller can run the fast
# suite and say plainly that the vcan tests did not run.
#   make, gcc          the build of the UML ptrace shim and of the machine-floor benchmark
#   python3-venv       the project's .venv
#   user-mode-linux    the kernel with vcan in which the vcan tests run (this host's kernel has no CAN)
#   can-utils          log2asc, candump, cansend: the tests check our CAN logs and frames with them
#   iproute2, kmod     ip link (vcan0, the socketcan bitrate read-back), modprobe in the guest
set -euo pipefail
PACKAGES=(make gcc python3-venv user-mode-linux can-utils iproute2 kmod)
if [ "${1:-}" = "--list" ]; then
  echo "${PACKAGES[*]}"
  exit 0
fi
if ! command -v dpkg >/dev/null 2>&1; then
  echo "system_deps: not a Debian system (no dpkg): install the equivalents of: ${PACKAGES[*]}" >&2
  exit 3
fi
missing=()
for p in "${PACKAGES[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
[ ${#missing[@]} -eq 0 ] && exit 0
if [ "$(id -u)" != 0 ] || ! command -v apt-get >/dev/null 2>&1; then
  echo "system_deps: missing ${missing[*]}; as root run: apt-get update && apt-get install -y ${missing[*]}" >&2
  exit 3
fi
echo "system_deps: installing ${missing[*]}" >&2
export DEBIAN_FRONTEND=noninteractive
apt-get update -qq
apt-get install -y -qq "${missing[@]}" >/dev/null
