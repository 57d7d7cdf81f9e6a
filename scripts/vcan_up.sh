#!/usr/bin/env bash
# Creates and raises vcan0 and vcan1 (loading the vcan module first). Idempotent: interfaces
# that exist are only set up. Exits 0 when both are up; otherwise says in one line why and,
# after a ';', what to do instead, and exits 1.
#
#   sudo scripts/vcan_up.sh [CHANNEL...]      (default: vcan0 vcan1)
set -u
channels=("$@")
[ ${#channels[@]} -gt 0 ] || channels=(vcan0 vcan1)

fail() {
    echo "vcan_up: $1" >&2
    exit 1
}

missing=()
for ch in "${channels[@]}"; do
    [ -e "/sys/class/net/$ch" ] || missing+=("$ch")
done
if [ ${#missing[@]} -gt 0 ]; then
    [ "$(id -u)" = 0 ] || fail "creating ${missing[*]} needs root; run it with sudo, or use the loopback fallback (escooter run --vehicle loopback --io loopback)"
    if ! modprobe vcan 2>/dev/null && [ ! -d /sys/module/vcan ]; then
        fail "this kernel has no vcan module (no SocketCAN, as in WSL2's stock kernel, macOS or most containers); use the loopback fallback (scripts/launch_bus.sh picks it by itself)"
    fi
    for ch in "${missing[@]}"; do
        ip link add dev "$ch" type vcan 2>/dev/null || fail "ip link add dev $ch type vcan failed; is SocketCAN enabled in this kernel (CONFIG_CAN_VCAN)?"
    done
fi
for ch in "${channels[@]}"; do
    if ! ip link show "$ch" 2>/dev/null | grep -q "state UP\|,UP"; then
        [ "$(id -u)" = 0 ] || fail "$ch exists but is down; bringing it up needs root (sudo ip link set up $ch)"
        ip link set up "$ch" || fail "ip link set up $ch failed"
    fi
done
echo "vcan_up: ${channels[*]} up (sniff with: candump -L ${channels[0]})" >&2
