#!/usr/bin/env bash
# A single-node SLURM on this machine for the `slurm` test tier (python -m pytest -m slurm): installs Debian's
# slurm-wlm and munge (skipped when installed), writes a minimal slurm.conf (this host as the only node, with its
# real CPUs and memory; one partition `debug`; no accounting database), starts munged, slurmctld and slurmd as
# daemons and waits until the node is idle. Run as root; safe to run again (running daemons are kept).
# `bash .ci/slurm_up.sh stop` stops the three daemons.
set -euo pipefail
export PATH="$PATH:/usr/sbin:/sbin"  # the daemons live in /usr/sbin, not on every CI PATH

CONF_DIR=/etc/slurm
STATE_DIR=/var/spool/slurm-ci
LOG_DIR=/var/log/slurm-ci

die() { echo "slurm_up: $*" >&2; exit 1; }
# A daemon runs when the process named in its pid file is alive (no procps needed).
pidfile() { case "$1" in munged) echo /run/munge/munged.pid ;; *) echo "$STATE_DIR/$1.pid" ;; esac; }
running() { local f; f=$(pidfile "$1"); [ -s "$f" ] && kill -0 "$(cat "$f")" 2>/dev/null; }
stop_daemon() {
  local name=$1
  running "$name" || return 0
  kill "$(cat "$(pidfile "$name")")"
  for _ in $(seq 50); do running "$name" || break; sleep 0.2; done
  echo "slurm_up: stopped $name"
}

stop() {
  local name
  for name in slurmd slurmctld munged; do stop_daemon "$name"; done
}

if [ "${1:-}" = stop ]; then stop; exit 0; fi
[ "$(id -u)" = 0 ] || die "run as root (it installs packages and starts slurmctld/slurmd)"

if ! command -v slurmctld >/dev/null || ! command -v slurmd >/dev/null || ! command -v munged >/dev/null \
   || ! command -v sinfo >/dev/null; then
  command -v apt-get >/dev/null || die "slurm-wlm and munge are not installed and there is no apt-get to install them"
  export DEBIAN_FRONTEND=noninteractive
  apt-get update -q >/dev/null
  apt-get install -y -q --no-install-recommends slurm-wlm munge >/dev/null
fi

# munge: one key shared by the controller and the node (the package creates it; make one if it did not).
mkdir -p /etc/munge /var/lib/munge /var/log/munge /run/munge
if [ ! -s /etc/munge/munge.key ]; then
  dd if=/dev/urandom of=/etc/munge/munge.key bs=1 count=1024 status=none
fi
chown -R munge:munge /etc/munge /var/lib/munge /var/log/munge /run/munge
chmod 0700 /etc/munge && chmod 0400 /etc/munge/munge.key
if ! running munged; then
  su -s /bin/sh munge -c "/usr/sbin/munged" || die "munged did not start (see /var/log/munge/munged.log)"
fi
munge -n | unmunge >/dev/null || die "munge does not round-trip a credential (see /var/log/munge/munged.log)"

# The node as slurmd sees it (CPUs, sockets, memory), minus a little memory for the daemons themselves.
host=$(hostname -s)
node=$(slurmd -C | head -n 1)
[[ "$node" == NodeName=* ]] || die "slurmd -C printed no node line: $node"
mem=$(sed -n 's/.*RealMemory=\([0-9]*\).*/\1/p' <<<"$node")
node_line=$(sed "s/RealMemory=[0-9]*/RealMemory=$((mem * 9 / 10))/" <<<"$node")

mkdir -p "$CONF_DIR" "$STATE_DIR/ctld" "$STATE_DIR/d" "$LOG_DIR"
conf=$(cat <<EOF
# Written by .ci/slurm_up.sh: a single-node SLURM for the tests.
ClusterName=romni-ci
SlurmctldHost=$host
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
StateSaveLocation=$STATE_DIR/ctld
SlurmdSpoolDir=$STATE_DIR/d
SlurmctldPidFile=$STATE_DIR/slurmctld.pid
SlurmdPidFile=$STATE_DIR/slurmd.pid
SlurmctldLogFile=$LOG_DIR/slurmctld.log
SlurmdLogFile=$LOG_DIR/slurmd.log
SlurmctldDebug=info
SlurmdDebug=info
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
SelectType=select/cons_tres
SelectTypeParameters=CR_Core_Memory
SchedulerType=sched/backfill
MpiDefault=none
ReturnToService=2
JobRequeue=1
# Finished jobs stay visible to squeue/scontrol this long (seconds): the tests read their final state.
MinJobAge=120
DefMemPerCPU=1000
KillWait=10
# A requeued job may start again this many seconds after its requeue (the default is 120).
AuthInfo=cred_expire=10
InactiveLimit=0
# No accounting database: sacct is unavailable; job states come from squeue/scontrol.
AccountingStorageType=accounting_storage/none
JobAcctGatherType=jobacct_gather/none
JobCompType=jobcomp/none
$node_line State=UNKNOWN
PartitionName=debug Nodes=$host Default=YES MaxTime=INFINITE State=UP
EOF
)
changed=0
if [ ! -f "$CONF_DIR/slurm.conf" ] || [ "$(cat "$CONF_DIR/slurm.conf")" != "$conf" ]; then
  printf '%s\n' "$conf" >"$CONF_DIR/slurm.conf"
  changed=1
fi

if [ "$changed" = 1 ] && { running slurmctld || running slurmd; }; then
  echo "slurm_up: slurm.conf changed: restarting the daemons"
  stop_daemon slurmd
  stop_daemon slurmctld
fi
running slurmctld || slurmctld || die "slurmctld did not start (see $LOG_DIR/slurmctld.log)"
running slurmd || slurmd || die "slurmd did not start (see $LOG_DIR/slurmd.log)"

# Wait for the node to register and be idle; a node left down/drained by an earlier run is resumed.
for _ in $(seq 60); do
  state=$(sinfo -h -n "$host" -o '%T' 2>/dev/null | head -n 1 || true)
  case "$state" in
    idle|mixed|allocated) echo "slurm_up: node $host is $state (partition debug)"; exit 0 ;;
    down*|drain*|drained*) scontrol update NodeName="$host" State=RESUME >/dev/null 2>&1 || true ;;
  esac
  sleep 1
done
die "node $host did not become idle within 60 s (sinfo: ${state:-nothing}); see $LOG_DIR/slurmctld.log and $LOG_DIR/slurmd.log"
