#!/usr/bin/env bash
# A one-node Slurm cluster on localhost for CI and for trying `npf run --executor slurm`:
# Debian's slurm-wlm and munge, daemons started by hand (no systemd), no accounting.
# Usage: scripts/slurm-local.sh [up|down|status]   (up installs the packages when missing)
# Follows the recipe in ../shared/notes/slurm-local.md; the settings that matter for npf:
#   batch_sched_delay=0      ~1 s per dependency hop instead of 3 s
#   kill_invalid_depend      dependents of a failed job are cancelled, not left PENDING
#   MinJobAge=3600           finished jobs stay visible to `squeue -t all` for an hour
set -euo pipefail

CMD=${1:-up}
NODE=localhost
CONF=/etc/slurm/slurm.conf
RUN=/run/slurm
LOGS=/var/log/slurm
STATE=/var/lib/slurm/slurmctld
SPOOL=/var/lib/slurm/slurmd
SUDO=""
[ "$(id -u)" = 0 ] || SUDO=sudo

log() { printf '[slurm-local %s] %s\n' "$(date +%T)" "$*"; }
die() { log "ERROR: $*" >&2; exit 1; }

alive() { # alive NAME PIDFILE
  local pid
  [ -f "$2" ] || return 1
  pid=$(cat "$2" 2>/dev/null) || return 1
  [ -n "$pid" ] && [ "$(cat "/proc/$pid/comm" 2>/dev/null)" = "$1" ]
}

wait_until() { # wait_until SECONDS WHAT CMD...
  local until=$(( $(date +%s) + $1 )) what=$2; shift 2
  until "$@" >/dev/null 2>&1; do
    [ "$(date +%s)" -lt "$until" ] || { log "timed out: $what"; return 1; }
    sleep 0.2
  done
}

install_packages() {
  command -v slurmctld >/dev/null && command -v munged >/dev/null && return 0
  log "installing slurm-wlm and munge"
  # Keep package scripts from starting daemons (no init system here).
  local added=0
  if [ ! -e /usr/sbin/policy-rc.d ]; then
    printf '#!/bin/sh\nexit 101\n' | $SUDO tee /usr/sbin/policy-rc.d >/dev/null
    $SUDO chmod +x /usr/sbin/policy-rc.d; added=1
  fi
  $SUDO apt-get -o DPkg::Lock::Timeout=600 update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get -o DPkg::Lock::Timeout=600 install -y -qq \
    --no-install-recommends slurm-wlm munge >/dev/null
  [ $added = 1 ] && $SUDO rm -f /usr/sbin/policy-rc.d
  return 0
}

config() {
  local cpus mem topo
  cpus=$(nproc)
  mem=$(awk '/^MemTotal:/ { m = int($2 / 1024 / 2 / 1024) * 1024; if (m < 1024) m = 1024; print m }' /proc/meminfo)
  topo=$(slurmd -C 2>/dev/null | head -1 | tr ' ' '\n' \
    | grep -E '^(Boards|SocketsPerBoard|CoresPerSocket|ThreadsPerCore)=' | tr '\n' ' ' || true)
  cat <<EOF
# Written by npf's scripts/slurm-local.sh: a one-node test cluster.
ClusterName=npf
SlurmctldHost=$NODE
SlurmUser=slurm
SlurmdUser=root
AuthType=auth/munge
CredType=cred/munge
StateSaveLocation=$STATE
SlurmdSpoolDir=$SPOOL
SlurmctldPidFile=$RUN/slurmctld.pid
SlurmdPidFile=$RUN/slurmd.pid
SlurmctldLogFile=$LOGS/slurmctld.log
SlurmdLogFile=$LOGS/slurmd.log
MailProg=/bin/true
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
JobCompType=jobcomp/filetxt
JobCompLoc=$LOGS/jobcomp.log
MinJobAge=3600
SelectType=select/cons_tres
SelectTypeParameters=CR_Core
SchedulerType=sched/backfill
SchedulerParameters=batch_sched_delay=0
DependencyParameters=kill_invalid_depend
MpiDefault=none
ReturnToService=2
NodeName=$NODE NodeAddr=127.0.0.1 CPUs=$cpus ${topo}RealMemory=$mem State=UNKNOWN
PartitionName=debug Nodes=$NODE Default=YES MaxTime=INFINITE State=UP OverSubscribe=FORCE:4
EOF
}

node_ready() { case "$(sinfo -h -n $NODE -o %t 2>/dev/null | head -1)" in idle|mix|alloc) return 0;; *) return 1;; esac; }

up() {
  install_packages
  getent hosts localhost >/dev/null || die "localhost does not resolve"
  # munge
  [ -s /etc/munge/munge.key ] || { $SUDO mkdir -p /etc/munge; $SUDO dd if=/dev/urandom of=/etc/munge/munge.key bs=1024 count=1 status=none; $SUDO chown munge:munge /etc/munge/munge.key; $SUDO chmod 0400 /etc/munge/munge.key; }
  $SUDO install -d -o munge -g munge -m 0755 /run/munge
  if ! alive munged /run/munge/munged.pid; then
    $SUDO rm -f /run/munge/munge.socket.2
    $SUDO runuser -u munge -- /usr/sbin/munged
    wait_until 10 "munged answers" sh -c 'munge -n | unmunge' || die "munged did not start"
  fi
  $SUDO install -d -o slurm -g slurm -m 0755 "$RUN" "$LOGS" "$STATE"
  $SUDO install -d -m 0755 "$SPOOL" /etc/slurm
  local new; new=$(config)
  if [ ! -f "$CONF" ] || [ "$new" != "$(cat "$CONF")" ]; then
    printf '%s\n' "$new" | $SUDO tee "$CONF" >/dev/null
    log "wrote $CONF"
    stop slurmd "$RUN/slurmd.pid"; stop slurmctld "$RUN/slurmctld.pid"
  fi
  if ! alive slurmctld "$RUN/slurmctld.pid"; then
    $SUDO /usr/sbin/slurmctld -c
    wait_until 30 "slurmctld answers" sh -c 'scontrol ping | grep -q UP' || { tail -20 "$LOGS/slurmctld.log" >&2; die "slurmctld"; }
  fi
  if ! alive slurmd "$RUN/slurmd.pid"; then
    $SUDO /usr/sbin/slurmd -N $NODE
  fi
  if ! wait_until 30 "node up" node_ready; then
    $SUDO scontrol update NodeName=$NODE State=RESUME >/dev/null 2>&1 || true
    wait_until 15 "node resumed" node_ready || { sinfo -R >&2; die "node $NODE is not usable"; }
  fi
  sinfo
  log "up"
}

stop() { # stop NAME PIDFILE
  local pid i
  alive "$1" "$2" || return 0
  pid=$(cat "$2")
  $SUDO kill "$pid" 2>/dev/null || true
  for i in $(seq 50); do alive "$1" "$2" || return 0; sleep 0.2; done
  $SUDO kill -9 "$pid" 2>/dev/null || true
}

down() {
  stop slurmd "$RUN/slurmd.pid"
  stop slurmctld "$RUN/slurmctld.pid"
  stop munged /run/munge/munged.pid
  log "down"
}

status() {
  for d in "munged /run/munge/munged.pid" "slurmctld $RUN/slurmctld.pid" "slurmd $RUN/slurmd.pid"; do
    set -- $d
    if alive "$1" "$2"; then log "$1 running (pid $(cat "$2"))"; else log "$1 not running"; fi
  done
  sinfo 2>&1 || true
}

case "$CMD" in
  up) up ;;
  down) down ;;
  status) status ;;
  *) die "unknown command $CMD (up|down|status)" ;;
esac
