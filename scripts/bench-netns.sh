#!/usr/bin/env bash
# The learner's frames/s fed by actors on other "hosts" (network namespaces, scripts/netns.sh)
# beside the same process counts on loopback, measured one after the other in one sitting.
# TLS and a token are on in every case. One learner (--threads 1 by default), 1..N actors,
# one per namespace; the rate is the learner's frame counter (its Prometheus endpoint) over
# a window after a warm-up.
#   scripts/bench-netns.sh [--json] [--curricula ct8,procgen] [--max-actors 3]
#                          [--warmup-s 10] [--window-s 30] [--learner-threads 1]
# Needs root, iproute2, openssl and a release build (target/release/maskrl, or MASKRL_BIN).
# Prints one line per case, or with --json one {"bench","case","value","unit"} object.
set -euo pipefail
cd "$(dirname "$0")/.."

json=0 curricula=ct8,procgen max_actors=3 warmup=10 window=30 learner_threads=1
while [[ $# -gt 0 ]]; do
  case $1 in
    --json) json=1; shift ;;
    --curricula) curricula=$2; shift 2 ;;
    --max-actors) max_actors=$2; shift 2 ;;
    --warmup-s) warmup=$2; shift 2 ;;
    --window-s) window=$2; shift 2 ;;
    --learner-threads) learner_threads=$2; shift 2 ;;
    *) sed -n '2,10p' "$0" >&2; exit 2 ;;
  esac
done
bin=${MASKRL_BIN:-$PWD/target/release/maskrl}
[[ -x $bin ]] || { echo "no $bin: cargo build --release -p cli" >&2; exit 2; }
scripts/netns.sh check >/dev/null || { echo "bench-netns: $(scripts/netns.sh check)" >&2; exit 2; }

work=$(mktemp -d)
prefix=mrb$$
subnet=10.214.$(($$ % 250))
pids=()
cleanup() {
  kill "${pids[@]}" 2>/dev/null || true
  wait 2>/dev/null || true
  scripts/netns.sh down "$prefix" || true
  rm -rf "$work"
}
trap cleanup EXIT
scripts/netns.sh up "$prefix" $((max_actors + 1)) "$subnet"
deploy/tls/make-certs.sh "$work/tls" localhost 127.0.0.1 "$subnet.1" >/dev/null
export MASKRL_TOKEN=bench-netns-token MASKRL_TLS_CA=$work/tls/ca.pem RUST_LOG=warn

config_of() {
  case $1 in
    # Long tasks: the run must not end within the window.
    ct8) printf "curriculum = 'ct8'\nmethod = 'mask-lc'\nalgorithm = 'impala'\nsteps_per_task = 100000000\n[impala]\nn_actors = 1\nenvs_per_actor = 8\nbatch_size = 32\neval_interval_steps = 1000000000\n" ;;
    procgen) printf "curriculum = 'procgen'\nmethod = 'mask-lc'\nalgorithm = 'impala'\nsteps_per_task = 100000000\n[impala]\nn_actors = 1\neval_interval_steps = 1000000000\n" ;;
    *) echo "unknown curriculum $1" >&2; exit 2 ;;
  esac
}

frames_total() {
  local body
  body=$(python3 - "$1" <<'EOF'
import sys, urllib.request
print(urllib.request.urlopen(f"http://{sys.argv[1]}/metrics", timeout=5).read().decode())
EOF
  ) || return 1
  awk '$1 == "maskrl_learner_frames_total" {print $2}' <<<"$body"
}

# measure CURRICULUM WHERE ACTORS: WHERE is loopback or netns.
measure() {
  local cur=$1 where=$2 n=$3 run=$work/run-$1-$2-$3 ns_learner=() host=127.0.0.1
  mkdir -p "$run"
  config_of "$cur" >"$run/config.toml"
  if [[ $where == netns ]]; then ns_learner=(ip netns exec "$prefix-0"); host=$subnet.1; fi
  "${ns_learner[@]}" "$bin" learner "$run/config.toml" --out "$run/out" --listen "$host:50051" \
    --metrics-listen "$host:9464" --tls-cert "$work/tls/server.pem" --tls-key "$work/tls/server.key" \
    --threads "$learner_threads" >"$run/learner.log" 2>&1 &
  pids=($!)
  for i in $(seq "$n"); do
    local ns=()
    [[ $where == netns ]] && ns=(ip netns exec "$prefix-$i")
    "${ns[@]}" "$bin" actor --learner "$host:50051" --tls-domain "$host" --name "actor-$i" \
      --patience-s 60 >"$run/actor-$i.log" 2>&1 &
    pids+=($!)
  done
  local metrics_ns=("${ns_learner[@]}")
  sleep "$warmup"
  local f0 f1 t0 t1
  f0=$("${metrics_ns[@]}" bash -c "$(declare -f frames_total); frames_total $host:9464")
  t0=$(date +%s.%N)
  sleep "$window"
  f1=$("${metrics_ns[@]}" bash -c "$(declare -f frames_total); frames_total $host:9464")
  t1=$(date +%s.%N)
  kill "${pids[@]}" 2>/dev/null || true
  wait 2>/dev/null || true
  pids=()
  local fps
  fps=$(python3 -c "print(round(($f1 - $f0) / ($t1 - $t0), 1))")
  if [[ $json -eq 1 ]]; then
    printf '{"bench":"netns","case":"%s/%s/%d-actors","value":%s,"unit":"frames/s"}\n' "$cur" "$where" "$n" "$fps"
  else
    printf '%-8s %-8s %d actor(s)  %10s frames/s\n' "$cur" "$where" "$n" "$fps"
  fi
}

IFS=, read -ra curs <<<"$curricula"
for cur in "${curs[@]}"; do
  for n in $(seq "$max_actors"); do
    measure "$cur" loopback "$n"
    measure "$cur" netns "$n"
  done
done
