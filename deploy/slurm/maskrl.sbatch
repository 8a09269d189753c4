#!/usr/bin/env bash
# One maskrl run on a Slurm allocation: the learner and the evaluator on the first node,
# actors on the others (on the first too when the job has one node). TLS (a CA and a
# certificate for the first node, made afresh each start) and a bearer token (made once per
# run root) are always on. Requeue-safe: a requeued, cancelled-and-resubmitted or crashed
# job resumes the run from its last checkpoint, and the evaluator neither loses nor repeats
# an eval point.
#
#   export MASKRL_CONFIG=$PWD/configs/procgen.toml MASKRL_METHOD=mask-lc MASKRL_SEED=86
#   export MASKRL_OUT=/shared/maskrl/runs MASKRL_RUN_DIR=$MASKRL_OUT/procgen-mask-lc-s86
#   sbatch deploy/slurm/maskrl.sbatch --actors-per-node 8
#
# Arguments (after the script): --actors-per-node N (default: the node's CPUs; on a
# one-node job, what the learner and evaluator leave), --learner-cpus N (default: the first
# node's CPUs less the evaluator's one and its actors'), and anything after `--` goes to
# the learner (e.g. `-- --scale 0.1 --set impala.n_actors=16`).
#
# Environment: MASKRL_CONFIG, MASKRL_OUT, MASKRL_RUN_DIR (= MASKRL_OUT/<curriculum>-
# <method>-s<seed>, the folder the learner makes) are required; MASKRL_METHOD and
# MASKRL_SEED are optional (default: the config's); MASKRL_BIN (default `maskrl` on PATH),
# MASKRL_HOME (the maskrl checkout, for deploy/tls/make-certs.sh; default: the submit
# directory), MASKRL_PORT (50051), MASKRL_EVAL_PORT (50052), MASKRL_METRICS_PORT (9464;
# the learner's Prometheus endpoint), MASKRL_PROCGEN_LIB for ProcGen. MASKRL_OUT must be on
# a file system every node sees.
#
# The lines to change for a cluster are the #SBATCH ones below: nodes, partition, account,
# time limit.
#SBATCH --job-name=maskrl
#SBATCH --nodes=2
#SBATCH --exclusive
#SBATCH --requeue
#SBATCH --open-mode=append
#SBATCH --output=maskrl-%j.out
##SBATCH --partition=cpu
##SBATCH --account=my-lab
##SBATCH --time=24:00:00
set -euo pipefail

say() { echo "maskrl.sbatch [job ${SLURM_JOB_ID:-?} start ${SLURM_RESTART_COUNT:-0}] $*"; }
die() { say "error: $*" >&2; exit 2; }

actors_per_node="" learner_cpus="" learner_extra=()
while [[ $# -gt 0 ]]; do
  case $1 in
    --actors-per-node) actors_per_node=${2:?--actors-per-node N}; shift 2 ;;
    --learner-cpus) learner_cpus=${2:?--learner-cpus N}; shift 2 ;;
    --) shift; learner_extra=("$@"); break ;;
    *) die "unknown argument $1 (--actors-per-node N, --learner-cpus N, -- LEARNER ARGS)" ;;
  esac
done

: "${SLURM_JOB_ID:?run me with sbatch}"
: "${MASKRL_CONFIG:?set MASKRL_CONFIG to the run config}"
: "${MASKRL_OUT:?set MASKRL_OUT to the run root (shared by every node)}"
: "${MASKRL_RUN_DIR:?set MASKRL_RUN_DIR to MASKRL_OUT/<curriculum>-<method>-s<seed>}"
bin=${MASKRL_BIN:-maskrl}
home=${MASKRL_HOME:-${SLURM_SUBMIT_DIR:-$PWD}}
port=${MASKRL_PORT:-50051}
eval_port=${MASKRL_EVAL_PORT:-50052}
metrics_port=${MASKRL_METRICS_PORT:-9464}
make_certs=$home/deploy/tls/make-certs.sh
[[ -x $make_certs ]] || die "no $make_certs: set MASKRL_HOME to the maskrl checkout"
command -v "$bin" >/dev/null || die "no maskrl binary $bin: set MASKRL_BIN"

mapfile -t nodes < <(scontrol show hostnames "$SLURM_JOB_NODELIST")
head=${nodes[0]}
cpus=${SLURM_CPUS_ON_NODE:-$(nproc)}
if [[ ${#nodes[@]} -gt 1 ]]; then
  actor_nodes=("${nodes[@]:1}")
  actors_per_node=${actors_per_node:-$cpus}
  learner_cpus=${learner_cpus:-$((cpus > 2 ? cpus - 1 : 1))}
else
  actor_nodes=("$head")
  actors_per_node=${actors_per_node:-$((cpus > 3 ? (cpus - 1) / 2 : 1))}
  learner_cpus=${learner_cpus:-$((cpus - 1 - actors_per_node > 0 ? cpus - 1 - actors_per_node : 1))}
fi
n_actors=$((actors_per_node * ${#actor_nodes[@]}))
say "learner and evaluator on $head ($learner_cpus + 1 CPUs), $n_actors actors on ${actor_nodes[*]}"

# The token: one per run root, readable only by its owner.
mkdir -p "$MASKRL_OUT"
token_file=$MASKRL_OUT/.maskrl-token
if [[ ! -s $token_file ]]; then
  (umask 077 && head -c 32 /dev/urandom | od -An -tx1 | tr -d ' \n' >"$token_file")
fi
MASKRL_TOKEN=$(cat "$token_file")
export MASKRL_TOKEN
# TLS for the first node of this start (a requeued job may land elsewhere).
tls=$MASKRL_OUT/.tls/job-$SLURM_JOB_ID-$head
head_ip=$(srun --nodes=1 --ntasks=1 --nodelist="$head" --cpus-per-task=1 --exact \
  hostname -I 2>/dev/null | awk '{print $1}') || true
"$make_certs" "$tls" "$head" ${head_ip:+"$head_ip"} >/dev/null
export MASKRL_TLS_CA=$tls/ca.pem MASKRL_TLS_DOMAIN=$head
serve_tls=(--tls-cert "$tls/server.pem" --tls-key "$tls/server.key")

# Start or resume the run.
if [[ -f $MASKRL_RUN_DIR/config.toml ]]; then
  say "resuming $MASKRL_RUN_DIR"
  start=(--resume "$MASKRL_RUN_DIR")
else
  start=("$MASKRL_CONFIG" --out "$MASKRL_OUT")
  [[ -n ${MASKRL_METHOD:-} ]] && start+=(--method "$MASKRL_METHOD")
  [[ -n ${MASKRL_SEED:-} ]] && start+=(--seed "$MASKRL_SEED")
  # A folder without its config is a start killed before it wrote anything worth keeping.
  [[ -d $MASKRL_RUN_DIR ]] && start+=(--force)
  say "starting $MASKRL_RUN_DIR"
fi
rm -f "$MASKRL_RUN_DIR/learner.addr"
# A requeued job can start on the node its previous start is still leaving: wait (up to a
# minute) until nothing listens on this start's ports. This script runs on the first node.
for p in "$port" "$eval_port" "$metrics_port"; do
  for _ in $(seq 60); do
    (exec 3<>"/dev/tcp/127.0.0.1/$p") 2>/dev/null || break
    say "port $p is still taken; waiting"
    sleep 1
  done
done

pids=()
stop_all() { kill "${pids[@]}" 2>/dev/null || true; }
trap 'say "stopping (signal)"; stop_all; wait; exit 143' TERM INT

srun --nodes=1 --ntasks=1 --nodelist="$head" --cpus-per-task="$learner_cpus" --exact \
  --kill-on-bad-exit=1 \
  "$bin" learner "${start[@]}" "${learner_extra[@]}" --listen "0.0.0.0:$port" \
  --external-evaluator --metrics-listen "0.0.0.0:$metrics_port" "${serve_tls[@]}" \
  --threads "$learner_cpus" &
learner=$!
pids+=("$learner")
for _ in $(seq 600); do
  [[ -s $MASKRL_RUN_DIR/learner.addr ]] && break
  kill -0 "$learner" 2>/dev/null || { wait "$learner" || true; die "the learner did not start"; }
  sleep 1
done
[[ -s $MASKRL_RUN_DIR/learner.addr ]] || die "the learner wrote no $MASKRL_RUN_DIR/learner.addr"

srun --nodes=1 --ntasks=1 --nodelist="$head" --cpus-per-task=1 --exact \
  "$bin" evaluator --learner "$head:$port" --store "$MASKRL_RUN_DIR/results.sqlite" \
  --listen "0.0.0.0:$eval_port" "${serve_tls[@]}" --patience-s 600 &
evaluator=$!
pids+=("$evaluator")

actor_list=$(IFS=,; echo "${actor_nodes[*]}")
srun --nodes="${#actor_nodes[@]}" --nodelist="$actor_list" --ntasks-per-node="$actors_per_node" \
  --cpus-per-task=1 --exact --kill-on-bad-exit=0 \
  bash -c 'exec "$0" actor --learner "$1" --name "$(hostname -s)-actor-$SLURM_PROCID" --patience-s 600' \
  "$bin" "$head:$port" &
actors=$!
pids+=("$actors")

rc=0
wait "$learner" || rc=$?
say "learner exited with $rc"
wait "$evaluator" || rc=$((rc == 0 ? $? : rc))
say "evaluator done"
# Actors end on the learner's `Finished`; one cut off at that moment would wait for ever.
for _ in $(seq 60); do kill -0 "$actors" 2>/dev/null || break; sleep 1; done
kill "$actors" 2>/dev/null || true
wait "$actors" 2>/dev/null || true
say "done rc=$rc"
exit "$rc"
