#!/usr/bin/env bash
# Creates the private Python environment Continual World (CW10) runs in (SPEC.md §6.4) and prints
# its python on stdout (everything else goes to stderr): metaworld 3.1.1 + mujoco 3.3.0 and their
# pinned dependencies from PyPI, headless, no system packages. It also builds, once, the cache of
# the ten tasks' MT50(seed=1) records the worker reads (building MT50 takes minutes).
#
#   scripts/setup-metaworld.sh          # idempotent: a complete environment is reused as is
#
# Directory: $MASKRL_CACHE/metaworld-3.1.1, default $HOME/.cache/maskrl/metaworld-3.1.1
# (venv/ and cw10-tasks-mt50-seed1.pkl). The envs crate finds it there, or through
# MASKRL_CW_PYTHON=<printed path>.
set -euo pipefail

VERSION=3.1.1
# The versions the golden vectors were made with (vectors/metaworld_*.json "versions"), and the
# rest of what pip resolved for them, pinned so that a fresh machine gets the same stack.
PINS=(
  metaworld==3.1.1 mujoco==3.3.0 numpy==2.4.6 gymnasium==1.4.0 packaging==26.4
  scipy==1.17.1 cloudpickle==3.1.3 Farama-Notifications==0.0.6 typing_extensions==4.16.0
  absl-py==2.5.1 etils==1.15.0 fsspec==2026.9.0 glfw==2.11.1 ImageIO==2.38.2 pillow==13.0.0
  PyOpenGL==4.0.0 zipp==4.1.2
)

CACHE_ROOT="${MASKRL_CACHE:-$HOME/.cache/maskrl}"
DIR="$CACHE_ROOT/metaworld-$VERSION"
VENV="$DIR/venv"
PY="$VENV/bin/python"
TASKS="$DIR/cw10-tasks-mt50-seed1.pkl"
HERE="$(cd "$(dirname "$0")/.." && pwd)"
WORKER="$HERE/envs/python/cw_worker.py"

say() { echo "setup-metaworld: $*" >&2; }
die() { echo "setup-metaworld: error: $*" >&2; exit 1; }

env_ok() {
  [[ -x "$PY" && -f "$DIR/COMPLETE" ]] || return 1
  "$PY" -c "import metaworld, mujoco; assert mujoco.__version__ == '3.3.0'" 2>/dev/null
}

if ! env_ok; then
  command -v python3 >/dev/null 2>&1 || die "python3 (3.9 or newer) is needed"
  if ! python3 -c "import venv, ensurepip" 2>/dev/null; then
    if [[ "$(id -u)" -eq 0 ]] && command -v apt-get >/dev/null 2>&1; then
      say "installing python3-venv with apt-get"
      apt-get update -qq >&2 || true
      DEBIAN_FRONTEND=noninteractive apt-get install -y -qq python3-venv >&2
    fi
    python3 -c "import venv, ensurepip" 2>/dev/null \
      || die "python3's venv module is needed (Debian/Ubuntu: apt-get install -y python3-venv)"
  fi
  rm -rf "$VENV" "$DIR/COMPLETE"
  mkdir -p "$DIR"
  say "creating $VENV and installing ${PINS[*]} (about 100 MB) with pip"
  python3 -m venv "$VENV" >&2
  "$PY" -m pip install --quiet --disable-pip-version-check --only-binary=:all: "${PINS[@]}" >&2 \
    || die "pip install failed (network? index configuration?)"
  touch "$DIR/COMPLETE"
fi

if [[ ! -f "$TASKS" ]]; then
  say "building MT50(seed=1) once for the ten tasks' records (minutes on a small machine)"
  echo -n Q | MASKRL_CW_CACHE="$TASKS" "$PY" "$WORKER" >/dev/null 2>"$DIR/first-start.log" \
    || die "the worker failed to start; see $DIR/first-start.log"
  [[ -f "$TASKS" ]] || die "the worker started but wrote no $TASKS"
fi

echo "$PY"
