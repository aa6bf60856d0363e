#!/bin/sh
# PID 1 inside the User-Mode Linux guest (docs/vcan.md): mount what a normal system has,
# bring up vcan0, mount the workspace writable, run the job, hand its exit code back, power off.
# Environment (from the kernel command line, set by tools/vcan/harness.py):
#   VCAN_JOBDIR  host directory with job.sh; rc and guest.log are written there (hostfs, rw)
#   VCAN_MODDIR folder holding the UML kernel's modules (modules.dep, kernel/...)
#   VCAN_RW      colon-separated host directories to mount writable at the same path
PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin
export PATH
export HOME=/tmp TMPDIR=/tmp LANG=C.UTF-8

say() { echo "vcan-init: $*"; }

finish() {
    rc=$1
    if [ -n "$VCAN_JOBDIR" ] && [ -d "$VCAN_JOBDIR" ]; then
        echo "$rc" > "$VCAN_JOBDIR/rc.tmp" && mv "$VCAN_JOBDIR/rc.tmp" "$VCAN_JOBDIR/rc"
    fi
    echo "$rc" > /proc/exitcode 2>/dev/null
    sync
    echo o > /proc/sysrq-trigger
    sleep 5
    poweroff -f
}

mount -t proc proc /proc
mountpoint -q /dev || mount -t devtmpfs devtmpfs /dev
mkdir -p /dev/shm /dev/pts
mount -t sysfs sysfs /sys
mount -t devpts devpts /dev/pts 2>/dev/null
for d in /run /tmp /dev/shm; do
    mount -t tmpfs -o mode=1777 tmpfs "$d" || { say "cannot mount tmpfs on $d"; finish 90; }
done
# Modules: VCAN_MODDIR is the folder of the UML kernel's modules (found by the harness). The
# host's read-only root may have no /lib/modules, so modprobe gets its own root under /run.
release=$(uname -r)
moddir=${VCAN_MODDIR:-/usr/lib/uml/modules/$release}
mkdir -p /run/modroot/lib/modules
ln -s "$moddir" "/run/modroot/lib/modules/$release" || { say "cannot link $moddir"; finish 91; }
[ -d /lib/modules ] && mount --bind /run/modroot/lib/modules /lib/modules 2>/dev/null
ip link set lo up

# The job directory first, so that setup failures can be reported through its rc file.
if [ -z "$VCAN_JOBDIR" ]; then say "VCAN_JOBDIR not set"; finish 92; fi
mkdir -p "$VCAN_JOBDIR"
mount -t hostfs hostfs "$VCAN_JOBDIR" -o "$VCAN_JOBDIR" || { say "cannot mount $VCAN_JOBDIR"; finish 93; }
old_ifs=$IFS; IFS=:
for d in $VCAN_RW; do
    [ -n "$d" ] || continue
    mkdir -p "$d" 2>/dev/null
    mount -t hostfs hostfs "$d" -o "$d" || { IFS=$old_ifs; say "cannot mount $d writable"; finish 94; }
done
IFS=$old_ifs

modprobe -d /run/modroot vcan || { say "modprobe vcan failed"; finish 95; }
modprobe -d /run/modroot can-raw || { say "modprobe can-raw failed"; finish 96; }
# can-bcm: python-can's socketcan send_periodic (canopen's SYNC producer) opens a CAN_BCM socket.
modprobe -d /run/modroot can-bcm || say "warning: modprobe can-bcm failed: send_periodic will not work"
ip link add dev vcan0 type vcan || { say "ip link add vcan0 failed"; finish 97; }
ip link set up vcan0 || { say "ip link set up vcan0 failed"; finish 98; }
# vcan1: the second bus of the tests with drives on two buses
ip link add dev vcan1 type vcan || { say "ip link add vcan1 failed"; finish 97; }
ip link set up vcan1 || { say "ip link set up vcan1 failed"; finish 98; }

echo "ready $(cat /proc/uptime)" > "$VCAN_JOBDIR/ready"
cd "$VCAN_JOBDIR"
sh "$VCAN_JOBDIR/job.sh"
finish $?
