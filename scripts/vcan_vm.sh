#!/usr/bin/env bash
# Proof on a real kernel: boots Debian's kernel under QEMU (TCG, no KVM), with the host's
# root shared over 9p, and inside it runs the boards in lock-step on real SocketCAN vcan0/vcan1
# while candump records both buses. This machine's own kernel has no CAN.
#
#   scripts/vcan_vm.sh [--out DIR] [--duration S] [--scenario NAME] [--timeout S]
#
# Setup (idempotent, cached in $VCAN_VM_CACHE, default ~/.cache/escooter-vm): the kernel
# package linux-image-amd64 depends on (apt-get download + dpkg -x) and an initramfs with
# static busybox, the virtio/9p/CAN modules and scripts/vm/init. Needs root (9p passthrough
# of /, and the guest is root) and the Debian packages qemu-system-x86 busybox-static cpio
# can-utils. Results in OUT (default out/vm): candump_vcan0.log, candump_vcan1.log,
# run.json, run.err, the launcher's logs (vehicle.log, io.log, trajectory.csv ...), console.log,
# timing.json. Exits non-zero with one line "vcan_vm: REASON" on any failure.
set -u
repo=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
out=$repo/out/vm
duration=1
scenario=push
timeout_s=${VCAN_VM_TIMEOUT:-900}
cache=${VCAN_VM_CACHE:-$HOME/.cache/escooter-vm}
while [ $# -gt 0 ]; do
    case $1 in
        --out) out=$2; shift 2 ;;
        --duration) duration=$2; shift 2 ;;
        --scenario) scenario=$2; shift 2 ;;
        --timeout) timeout_s=$2; shift 2 ;;
        -h|--help) sed -n '2,15p' "$0"; exit 0 ;;
        *) echo "vcan_vm: unknown argument $1" >&2; exit 2 ;;
    esac
done
mkdir -p "$out" && out=$(cd "$out" && pwd)
T0=$(date +%s.%N)
fail() { echo "vcan_vm: $1" >&2; exit 1; }
el() { awk -v a="$(date +%s.%N)" -v b="$T0" 'BEGIN{printf "%.1f", a - b}'; }
say() { printf 'vcan_vm [%6ss] %s\n' "$(el)" "$1" >&2; }

# ---- prerequisites
[ "$(id -u)" = 0 ] || fail "needs root (9p passthrough of / and a root guest); run it with sudo"
for tool in qemu-system-x86_64:qemu-system-x86 candump:can-utils cpio:cpio; do
    command -v "${tool%%:*}" >/dev/null || fail "${tool%%:*} missing; apt-get install -y ${tool#*:}"
done
bb=$(command -v busybox) || fail "busybox missing; apt-get install -y busybox-static"
ldd "$bb" >/dev/null 2>&1 && fail "$bb is not static; apt-get install -y busybox-static"
[ -x "$repo/.venv/bin/escooter" ] || fail "no $repo/.venv; run scripts/bootstrap.sh first"
"$repo/.venv/bin/python" -c "import can.interfaces.socketcan" 2>/dev/null \
    || fail "python-can's socketcan interface does not import from .venv"

# ---- kernel (cached)
mkdir -p "$cache" || fail "cannot create cache $cache"
kver_file=$cache/kernel.version
if [ ! -s "$kver_file" ] || [ ! -e "$cache/kernel/boot/vmlinuz-$(cat "$kver_file")" ]; then
    say "fetching the kernel package (apt-get download)"
    pkg=$(apt-cache depends linux-image-amd64 2>/dev/null | awk '/Depends: linux-image-[0-9]/{print $2; exit}')
    [ -n "$pkg" ] || fail "apt-cache knows no linux-image-amd64; run apt-get update"
    rm -rf "$cache/kernel" "$cache"/*.deb
    (cd "$cache" && apt-get download "$pkg" >/dev/null 2>"$cache/download.err") \
        || fail "apt-get download $pkg failed: $(tail -1 "$cache/download.err")"
    dpkg -x "$cache"/"$pkg"_*.deb "$cache/kernel" || fail "dpkg -x of $pkg failed"
    kver=${pkg#linux-image-}
    [ -e "$cache/kernel/boot/vmlinuz-$kver" ] || fail "no boot/vmlinuz-$kver in $pkg"
    dpkg-deb -f "$cache"/"$pkg"_*.deb Package Version | tr '\n' ' ' > "$cache/kernel.package"
    rm -f "$cache"/"$pkg"_*.deb
    echo "$kver" > "$kver_file"
fi
kver=$(cat "$kver_file")
vmlinuz=$cache/kernel/boot/vmlinuz-$kver

# ---- initramfs (rebuilt when the init script or busybox changes)
mods="virtio_ring virtio virtio_pci_modern_dev virtio_pci_legacy_dev virtio_pci netfs fscache 9pnet 9pnet_virtio 9p can can-raw can-dev vcan"
initrd=$cache/initrd-$kver.cpio.gz
stamp=$(cat "$repo/scripts/vm/init" "$bb" | md5sum | cut -d' ' -f1)
if [ ! -s "$initrd" ] || [ "$(cat "$initrd.stamp" 2>/dev/null)" != "$stamp" ]; then
    say "building the initramfs"
    root=$(mktemp -d)
    mkdir -p "$root"/{bin,proc,sys,dev,host,modules}
    cp "$bb" "$root/bin/busybox"
    cp "$repo/scripts/vm/init" "$root/init"
    chmod +x "$root/init"
    for m in $mods; do
        f=$(find "$cache/kernel/lib/modules/$kver" -name "$m.ko*" | head -1)
        [ -n "$f" ] || { rm -rf "$root"; fail "module $m missing from the kernel package"; }
        case $f in
            *.xz) xz -dc "$f" > "$root/modules/$m.ko" ;;
            *.zst) zstd -dcq "$f" > "$root/modules/$m.ko" ;;
            *) cp "$f" "$root/modules/$m.ko" ;;
        esac
    done
    (cd "$root" && find . | cpio -o -H newc --quiet | gzip -1) > "$initrd.tmp" \
        || { rm -rf "$root"; fail "cpio of the initramfs failed"; }
    rm -rf "$root"
    mv "$initrd.tmp" "$initrd" && echo "$stamp" > "$initrd.stamp"
fi

# ---- boot and run
console=$out/console.log
rm -f "$out/guest_rc"
say "booting $kver under QEMU TCG (timeout ${timeout_s}s); console in $console"
qemu-system-x86_64 -accel tcg -cpu max -m 1024 -smp 2 -nographic -no-reboot \
    -kernel "$vmlinuz" -initrd "$initrd" \
    -append "console=ttyS0 quiet panic=-1 VM_REPO=$repo VM_OUT=$out VM_DURATION=$duration VM_SCENARIO=$scenario VM_GUEST=$repo/scripts/vm/guest.sh" \
    -fsdev local,id=hr,path=/,security_model=passthrough,multidevs=remap \
    -device virtio-9p-pci,fsdev=hr,mount_tag=hostroot \
    < /dev/null > "$console" 2>&1 &
qpid=$!
trap 'kill $qpid 2>/dev/null' EXIT
trap 'exit 130' INT TERM
seen=0
t_boot=""; t_vcan=""; t_run0=""; t_run1=""
deadline=$(( $(date +%s) + ${timeout_s%.*} ))
while :; do
    running=1; kill -0 $qpid 2>/dev/null || running=0
    n=$(wc -l < "$console")
    if [ "$n" -gt "$seen" ]; then
        while IFS= read -r line; do
            line=${line%$'\r'}
            case $line in *VMSTAGE*) line=VMSTAGE${line#*VMSTAGE} ;; *VMFAIL*) line=VMFAIL${line#*VMFAIL} ;; esac
            case $line in
                VMSTAGE\ kernel-up*) t_boot=$(el); say "kernel up (guest uptime ${line##* } s)" ;;
                VMSTAGE\ hostroot-mounted*) say "host root mounted over 9p" ;;
                VMSTAGE\ vcan-up*) t_vcan=$(el); say "vcan up: ${line#VMSTAGE vcan-up }" ;;
                VMSTAGE\ run-start*) t_run0=$(el); say "escooter run started (lock-step on socketcan:vcan0/vcan1)" ;;
                VMSTAGE\ frames*) say "frames seen: ${line#VMSTAGE frames * }" ;;
                VMSTAGE\ run-end*) t_run1=$(el); say "escooter run ended: ${line#VMSTAGE run-end }" ;;
                VMSTAGE\ guest-exit*) say "guest job exited; powering off" ;;
                VMFAIL*) say "guest: ${line#VMFAIL }" ;;
                *"Kernel panic"*) say "guest: $line" ;;
            esac
        done < <(sed -n "$((seen + 1)),${n}p" "$console")
        seen=$n
    fi
    [ $running = 1 ] || break
    if [ "$(date +%s)" -ge "$deadline" ]; then
        kill $qpid 2>/dev/null; sleep 1; kill -9 $qpid 2>/dev/null
        fail "timeout: QEMU killed after ${timeout_s}s (last console line: $(tail -1 "$console" | tr -d '\r'))"
    fi
    sleep 1
done
wait $qpid; qrc=$?
trap - EXIT
total=$(el)
cat > "$out/timing.json" <<JSON
{"kernel": "$kver", "boot_s": ${t_boot:-null}, "vcan_up_s": ${t_vcan:-null}, "run_start_s": ${t_run0:-null}, "run_end_s": ${t_run1:-null}, "total_s": $total, "qemu_rc": $qrc}
JSON
[ -n "$t_boot" ] || fail "boot failure: the guest never reached init (QEMU exit $qrc; see $console)"
grep -q VMFAIL "$console" && fail "$(grep -m1 VMFAIL "$console" | tr -d '\r' | sed 's/^VMFAIL //')"
[ -s "$out/guest_rc" ] || fail "the guest job did not finish (QEMU exit $qrc; see $console)"
grc=$(cat "$out/guest_rc")
[ "$grc" = 0 ] || fail "the guest job failed with status $grc (see $out/run.err)"
say "done in ${total}s: $(wc -l < "$out/candump_vcan0.log") frames on vcan0, $(wc -l < "$out/candump_vcan1.log") on vcan1; results in $out"
