#!/usr/bin/env bash
# A real Slurm cluster of one node on this machine, for testing deploy/slurm/maskrl.sbatch:
# slurmctld and slurmd from Debian's packages, munge for their authentication, a config and
# state of their own under DIR (the machine's /etc/slurm is not used; clients find the
# cluster through SLURM_CONF=DIR/slurm.conf). Needs root.
#   deploy/slurm/one-node-cluster.sh install         apt-get install the packages (root + apt)
#   deploy/slurm/one-node-cluster.sh up DIR [CPUS]   start munged, slurmctld, slurmd; wait idle
#   deploy/slurm/one-node-cluster.sh down DIR        stop them (munged is left running)
#   deploy/slurm/one-node-cluster.sh check           exit 0 when the packages are installed
# CPUS (default 8) is what the node offers jobs: more than the machine has is allowed
# (config_overrides) so that a learner, an evaluator and actors with their own cores fit on
# a 2-core test machine.
set -euo pipefail

PACKAGES=(slurmctld slurmd slurm-client munge)
say() { echo "one-node-cluster: $*" >&2; }
die() { say "$*"; exit 1; }

install() {
  [[ $(id -u) -eq 0 ]] || die "install needs root"
  command -v apt-get >/dev/null || die "no apt-get: install ${PACKAGES[*]} by hand"
  apt-get update -qq >&2 || true
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${PACKAGES[@]}" >&2
}

check() {
  for b in slurmctld slurmd sbatch munged; do
    command -v "$b" >/dev/null || { echo "no $b (deploy/slurm/one-node-cluster.sh install)"; exit 1; }
  done
  [[ $(id -u) -eq 0 ]] || { echo "a one-node cluster needs root"; exit 1; }
  # Jobs dial the node by its name, as on a real cluster.
  getent hosts "$(hostname -s)" >/dev/null ||
    { echo "the host name $(hostname -s) does not resolve (add it to /etc/hosts)"; exit 1; }
}

start_munge() {
  if munge -n </dev/null >/dev/null 2>&1; then return; fi
  mkdir -p /run/munge /var/log/munge /var/lib/munge
  chown munge:munge /run/munge /var/log/munge /var/lib/munge
  chmod 0755 /run/munge
  [[ -s /etc/munge/munge.key ]] || {
    dd if=/dev/urandom of=/etc/munge/munge.key bs=128 count=1 2>/dev/null
    chown munge:munge /etc/munge/munge.key
    chmod 0400 /etc/munge/munge.key
  }
  runuser -u munge -- /usr/sbin/munged
  for _ in $(seq 50); do munge -n </dev/null >/dev/null 2>&1 && return; sleep 0.1; done
  die "munged did not start"
}

up() {
  local dir=$1 cpus=${2:-8}
  check >/dev/null || die "$(check)"
  dir=$(mkdir -p "$dir" && cd "$dir" && pwd)
  mkdir -p "$dir/state" "$dir/spool" "$dir/log"
  local host mem
  host=$(hostname -s)
  mem=$(( $(awk '/MemTotal/ {print $2}' /proc/meminfo) / 1024 * 9 / 10 ))
  cat >"$dir/slurm.conf" <<EOF
ClusterName=maskrl-test
SlurmctldHost=$host(127.0.0.1)
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
CredType=cred/munge
SlurmctldPort=16817
SlurmdPort=16818
StateSaveLocation=$dir/state
SlurmdSpoolDir=$dir/spool
SlurmctldPidFile=$dir/slurmctld.pid
SlurmdPidFile=$dir/slurmd.pid
SlurmctldLogFile=$dir/log/slurmctld.log
SlurmdLogFile=$dir/log/slurmd.log
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
MpiDefault=none
SwitchType=switch/none
SelectType=select/cons_tres
SelectTypeParameters=CR_CPU
SlurmdParameters=config_overrides
ReturnToService=2
JobRequeue=1
KillWait=10
InactiveLimit=0
MinJobAge=60
NodeName=$host NodeAddr=127.0.0.1 CPUs=$cpus RealMemory=$mem State=UNKNOWN
PartitionName=test Nodes=$host Default=YES MaxTime=INFINITE State=UP
EOF
  start_munge
  /usr/sbin/slurmctld -f "$dir/slurm.conf"
  /usr/sbin/slurmd -f "$dir/slurm.conf"
  export SLURM_CONF=$dir/slurm.conf
  for _ in $(seq 150); do
    if [[ $(sinfo -h -N -o %T 2>/dev/null) == idle* ]]; then
      say "up: node $host idle with $cpus CPUs (SLURM_CONF=$dir/slurm.conf)"
      return
    fi
    sleep 0.2
  done
  sinfo -N -l >&2 || true
  tail -20 "$dir/log/slurmctld.log" "$dir/log/slurmd.log" >&2 || true
  die "the node did not become idle"
}

down() {
  local dir=$1 f
  for f in slurmd slurmctld; do
    if [[ -s $dir/$f.pid ]]; then
      kill "$(cat "$dir/$f.pid")" 2>/dev/null || true
    fi
  done
  for _ in $(seq 50); do
    pgrep -f "slurm(ctl)?d -f $dir/slurm.conf" >/dev/null || return 0
    sleep 0.1
  done
  pkill -KILL -f "slurm(ctl)?d -f $dir/slurm.conf" || true
}

case ${1:-} in
  install) install ;;
  check) check ;;
  up) [[ $# -ge 2 ]] || { sed -n '2,12p' "$0" >&2; exit 2; }; up "$2" "${3:-8}" ;;
  down) [[ $# -eq 2 ]] || { sed -n '2,12p' "$0" >&2; exit 2; }; down "$2" ;;
  *) sed -n '2,12p' "$0" >&2; exit 2 ;;
esac
