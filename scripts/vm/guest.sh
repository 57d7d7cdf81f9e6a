#!/bin/bash
# Runs inside the VM, chrooted into the host's root (shared over 9p): vcan up, candump on
# both buses, the four-node bus script in lock-step (on socketcan, found by itself),
# candump stopped. Writes $VM_OUT/guest_rc.
# Console lines starting with VMSTAGE/VMFAIL are read by scripts/vcan_vm.sh on the host.
set -u
cd "$VM_REPO" || { echo "VMFAIL no repo at $VM_REPO in the guest"; exit 1; }
out=$VM_OUT
mkdir -p "$out"
rm -f "$out/guest_rc" "$out"/candump_vcan*.log "$out/run.json" "$out/run.err"
up() { cut -d' ' -f1 /proc/uptime; }
done_rc() { echo "$1" > "$out/guest_rc"; sync; exit "$1"; }

if ! scripts/vcan_up.sh vcan0 vcan1 2> "$out/vcan_up.err"; then
    echo "VMFAIL $(tail -1 "$out/vcan_up.err")"; done_rc 10
fi
echo "VMSTAGE vcan-up $(up) $(ip -br link show type vcan | tr -s ' \n' ' ')"
candump -L vcan0 > "$out/candump_vcan0.log" & c0=$!
candump -L vcan1 > "$out/candump_vcan1.log" & c1=$!
sleep 0.5
# progress: frames seen so far, every 15 s
( while sleep 15; do
    echo "VMSTAGE frames $(up) vcan0=$(wc -l < "$out/candump_vcan0.log") vcan1=$(wc -l < "$out/candump_vcan1.log")"
  done ) & ticker=$!
echo "VMSTAGE run-start $(up)"
t0=$(up)
date +%s.%N > "$out/run_start.epoch"
# The four-node bus script itself, with no bus flags: it must find vcan0/vcan1 on its own.
scripts/launch_bus.sh --mode lockstep --scenario "$VM_SCENARIO" --duration "$VM_DURATION" \
    --log-dir "$out" --json > "$out/run.json" 2> "$out/run.err"
rc=$?
echo "VMSTAGE run-end $(up) rc=$rc started=$t0"
kill "$ticker" 2>/dev/null
sleep 0.5
kill -INT "$c0" "$c1" 2>/dev/null
wait "$c0" "$c1" 2>/dev/null
echo "VMSTAGE frames $(up) vcan0=$(wc -l < "$out/candump_vcan0.log") vcan1=$(wc -l < "$out/candump_vcan1.log")"
if [ "$rc" != 0 ]; then
    # The launcher's last line only points at the logs: the cause is the line before it.
    why=$(grep -v -e '^escooter run exited' -e '^$' "$out/run.err" | tail -1)
    case $why in *"the plant exited"*) why="$why; plant: $(tail -1 "$out/plant.out" 2>/dev/null)" ;; esac
    echo "VMFAIL escooter run exited $rc: $why"; done_rc 20
fi
done_rc 0
