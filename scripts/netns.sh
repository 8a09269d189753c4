#!/usr/bin/env bash
# Hosts on one machine, for tests and measurements across a real network stack: N network
# namespaces PREFIX-0 … PREFIX-(N-1), each with its own loopback and an eth0 at
# SUBNET.(i+1)/24, all on one bridge inside a hub namespace PREFIX-hub (whose port to host i
# is `h<i>`: `ip -n PREFIX-hub link set h2 down` cuts host 2 off). The machine's own
# namespace is not touched. Needs root (CAP_NET_ADMIN, CAP_SYS_ADMIN) and iproute2.
#   scripts/netns.sh up PREFIX N SUBNET     e.g. up mr42 4 10.213.7
#   scripts/netns.sh down PREFIX            removes every PREFIX-* namespace
#   scripts/netns.sh check                  exit 0 when namespaces can be made here
# Run a process on host i: ip netns exec PREFIX-i COMMAND...
set -euo pipefail

usage() { sed -n '2,10p' "$0" >&2; exit 2; }

up() {
  local p=$1 n=$2 subnet=$3
  ip netns add "$p-hub"
  ip -n "$p-hub" link set lo up
  ip -n "$p-hub" link add br0 type bridge
  ip -n "$p-hub" link set br0 up
  for ((i = 0; i < n; i++)); do
    ip netns add "$p-$i"
    ip -n "$p-$i" link set lo up
    ip link add eth0 netns "$p-$i" type veth peer name "h$i" netns "$p-hub"
    ip -n "$p-hub" link set "h$i" master br0
    ip -n "$p-hub" link set "h$i" up
    ip -n "$p-$i" addr add "$subnet.$((i + 1))/24" dev eth0
    ip -n "$p-$i" link set eth0 up
  done
}

down() {
  local p=$1 ns
  for ns in $(ip netns list | awk '{print $1}'); do
    case $ns in "$p"-*) ip netns delete "$ns" || true ;; esac
  done
}

check() {
  command -v ip >/dev/null || { echo "no iproute2 (ip)"; exit 1; }
  local probe="maskrl-probe-$$"
  ip netns add "$probe" 2>/dev/null || { echo "cannot create network namespaces here (needs root)"; exit 1; }
  ip netns delete "$probe"
}

case ${1:-} in
  up) [ $# -eq 4 ] || usage; up "$2" "$3" "$4" ;;
  down) [ $# -eq 2 ] || usage; down "$2" ;;
  check) check ;;
  *) usage ;;
esac
