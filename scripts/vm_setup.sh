#!/usr/bin/env bash
# Installs what scripts/vcan_vm.sh needs on a Debian host: QEMU, busybox-static, cpio and
# can-utils (the kernel image itself is fetched by vcan_vm.sh). Idempotent: installs
# nothing when every tool is already there. Needs root and Debian's package registry.
#
#   scripts/vm_setup.sh
set -euo pipefail
packages=()
for tool in qemu-system-x86_64:qemu-system-x86 candump:can-utils cpio:cpio; do
    command -v "${tool%%:*}" >/dev/null || packages+=("${tool#*:}")
done
bb=$(command -v busybox || true)
if [ -z "$bb" ] || ldd "$bb" >/dev/null 2>&1; then packages+=(busybox-static); fi
if [ ${#packages[@]} -eq 0 ]; then
    echo "vm_setup: qemu-system-x86 busybox-static cpio can-utils already installed"
    exit 0
fi
[ "$(id -u)" = 0 ] || { echo "vm_setup: installing ${packages[*]} needs root; run it with sudo" >&2; exit 1; }
command -v apt-get >/dev/null || { echo "vm_setup: no apt-get; install ${packages[*]} by hand" >&2; exit 1; }
echo "vm_setup: installing ${packages[*]}"
export DEBIAN_FRONTEND=noninteractive
# The package lists of a fresh machine may be stale or empty: update once, then retry.
apt-get install -y -q --no-install-recommends "${packages[@]}" \
    || { apt-get update -q && apt-get install -y -q --no-install-recommends "${packages[@]}"; }
