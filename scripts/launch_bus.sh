#!/usr/bin/env bash
# The four boards and the plant on the scooter's CAN buses, in real time, with the HMI's
# LCD in this terminal; records vehicle.log and io.log (candump -L) and prints a summary.
#
#   scripts/launch_bus.sh [--scenario NAME|FILE] [--duration S] [any `escooter run` option]
#
# SCENARIO (default ride) and LOG_DIR (default out/bus) may also come from the environment.
# Uses vcan0/vcan1 when they exist or can be made (root and the vcan module); otherwise the
# loopback multicast fallback, which never leaves this host. Ctrl-C stops every node cleanly.
# Exit status: that of `escooter run`, passed through (escooter/exit_codes.py): 0 the ride
# ran to its end, 2 bad input, 3 the rider fell, 130/143 SIGINT/SIGTERM, 1 a failure (a
# node, a bus, a full disk), 4 a board's safety stop, 5 the run ended early.
# Needs scripts/bootstrap.sh to have been run once (it creates .venv).
set -euo pipefail
cd "$(dirname "$0")/.."
escooter=.venv/bin/escooter
if [ ! -x "$escooter" ]; then
    echo "launch_bus: $escooter is missing: run scripts/bootstrap.sh first" >&2
    exit 2
fi

scenario=${SCENARIO:-ride}
log_dir=${LOG_DIR:-out/bus}
args=()
while [ $# -gt 0 ]; do
    case "$1" in
        --scenario) scenario=$2; shift 2 ;;
        --scenario=*) scenario=${1#*=}; shift ;;
        --log-dir) log_dir=$2; shift 2 ;;
        --log-dir=*) log_dir=${1#*=}; shift ;;
        *) args+=("$1"); shift ;;
    esac
done

# vcan0 / vcan1 where they exist or can be made; otherwise the fallback, said in one line.
if why=$(scripts/vcan_up.sh vcan0 vcan1 2>&1); then
    buses=(--vehicle socketcan:vcan0 --io socketcan:vcan1)
else
    why=${why#vcan_up: }
    echo "launch_bus: ${why%%;*}, so the buses run on the loopback multicast fallback (this host only)" >&2
    # Unnamed ports: this run gets buses of its own (a second launch never meets it).
    buses=(--vehicle loopback --io loopback)
fi

mkdir -p "$log_dir"
# The HMI's LCD on this terminal; with the output redirected it goes into $log_dir/hmi.out,
# and stdout carries only what `escooter run` prints (e.g. --json).
hmi=()
[ -t 1 ] && hmi=(--hmi-terminal)
# An option given later (--mode lockstep, say) overrides the default before it. The run goes
# in the background so that a SIGTERM or SIGHUP of this script reaches it at once (bash runs
# a trap only between commands): `escooter run` then stops every node cleanly, and this
# script waits for it. stdin stays the terminal's (a background job's default is /dev/null).
"$escooter" run --mode realtime --scenario "$scenario" --log-dir "$log_dir" "${hmi[@]}" \
    "${buses[@]}" "${args[@]}" <&0 &
run=$!
trap 'kill -TERM "$run" 2>/dev/null' TERM HUP INT
status=0
while :; do
    wait "$run" && status=0 || status=$?
    kill -0 "$run" 2>/dev/null || break  # a trapped signal interrupted the wait: wait again
done
echo "logs: $log_dir/vehicle.log $log_dir/io.log (cantools decode can_db/escooter.dbc < $log_dir/vehicle.log; python -m can.player $log_dir/vehicle.log)" >&2
exit "$status"
