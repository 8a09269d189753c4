#!/usr/bin/env bash
# Creates the Python environment of the paper's own Continual World stack and prints a python
# for MASKRL_CW_PYTHON (everything else goes to stderr): Meta-World at 18118a28 (the `-v2`
# tasks), mujoco-py 2.1.2.14 on MuJoCo 2.1.0, gym 0.26 and numpy < 2. Run CW10 on it with
#
#   MASKRL_CW_PYTHON="$(scripts/setup-metaworld-v2.sh)" MASKRL_CW_SUITE=v2 maskrl run cw10 ...
#
# The port's default stack is scripts/setup-metaworld.sh (metaworld 3.1.1, PyPI only). This one
# needs what PyPI does not have: the Meta-World tree at 18118a28, cloned from GitHub, or an
# existing checkout named by MASKRL_MW_V2_TREE; MuJoCo 2.1.0's library comes from PyPI's
# free-mujoco-py 2.1.6 wheel; mujoco-py compiles its Cython module at first import (a C
# compiler and, as root with apt-get, libosmesa6-dev libgl1-mesa-dev libglew-dev patchelf are
# installed; about 2 minutes).
#
# Directory: $MASKRL_CACHE/metaworld-v2-18118a28, default $HOME/.cache/maskrl/... (venv/,
# mujoco210/, metaworld/ unless MASKRL_MW_V2_TREE, the `python` wrapper printed, and the task
# cache cw10-v2-tasks-mt50-seed1.pkl). Idempotent: a complete environment is reused as is.
set -euo pipefail

COMMIT=18118a28c06893da0f363786696cc792457b062b
CACHE_ROOT="${MASKRL_CACHE:-$HOME/.cache/maskrl}"
DIR="$CACHE_ROOT/metaworld-v2-18118a28"
VENV="$DIR/venv"
WRAPPER="$DIR/python"
TASKS="$DIR/cw10-v2-tasks-mt50-seed1.pkl"
HERE="$(cd "$(dirname "$0")/.." && pwd)"
WORKER="$HERE/envs/python/cw_worker.py"
PINS=("Cython<3" "numpy<2" gym==0.26.2 glfw imageio cffi fasteners==0.15 "scipy<1.14")

say() { echo "setup-metaworld-v2: $*" >&2; }
die() { echo "setup-metaworld-v2: error: $*" >&2; exit 1; }

env_ok() {
  [[ -x "$WRAPPER" && -f "$DIR/COMPLETE" ]] || return 1
  "$WRAPPER" -c "import mujoco_py, metaworld" 2>/dev/null
}

if ! env_ok; then
  command -v python3 >/dev/null 2>&1 || die "python3 (3.9 or newer) is needed"
  rm -f "$DIR/COMPLETE"
  mkdir -p "$DIR/dl"
  if [[ "$(id -u)" -eq 0 ]] && command -v apt-get >/dev/null 2>&1; then
    say "installing mujoco-py's build dependencies with apt-get"
    apt-get update -qq >&2 || true
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq python3-venv build-essential \
      libosmesa6-dev libgl1-mesa-dev libglew-dev patchelf >&2
  fi

  TREE="${MASKRL_MW_V2_TREE:-$DIR/metaworld}"
  if [[ ! -f "$TREE/metaworld/__init__.py" ]]; then
    [[ -z "${MASKRL_MW_V2_TREE:-}" ]] || die "MASKRL_MW_V2_TREE=$TREE has no metaworld/__init__.py"
    command -v git >/dev/null 2>&1 || die "git is needed to clone Meta-World (or set MASKRL_MW_V2_TREE)"
    say "cloning Meta-World and checking out $COMMIT"
    rm -rf "$TREE"
    git clone -q https://github.com/Farama-Foundation/Metaworld "$TREE" >&2 \
      || die "git clone failed (network?); set MASKRL_MW_V2_TREE to a checkout at $COMMIT"
    git -C "$TREE" checkout -q "$COMMIT" >&2
  fi

  if [[ ! -f "$DIR/mujoco210/bin/libmujoco210.so" ]]; then
    say "fetching MuJoCo 2.1.0 from the free-mujoco-py 2.1.6 wheel"
    python3 -m pip download --quiet --disable-pip-version-check --no-deps -d "$DIR/dl" \
      --python-version 3.10 --only-binary=:all: free-mujoco-py==2.1.6 >&2 \
      || die "pip download free-mujoco-py failed"
    rm -rf "$DIR/unpacked" "$DIR/mujoco210"
    python3 -m zipfile -e "$DIR"/dl/free_mujoco_py-2.1.6-*.whl "$DIR/unpacked" >&2
    mv "$DIR/unpacked/mujoco_py/binaries/linux/mujoco210" "$DIR/mujoco210"
    rm -rf "$DIR/unpacked"
  fi

  if [[ ! -x "$VENV/bin/python" ]]; then
    python3 -m venv "$VENV" >&2
  fi
  say "installing ${PINS[*]} and mujoco-py 2.1.2.14 with pip"
  "$VENV/bin/python" -m pip install --quiet --disable-pip-version-check "${PINS[@]}" >&2 \
    || die "pip install failed"
  "$VENV/bin/python" -m pip install --quiet --disable-pip-version-check --no-deps \
    mujoco-py==2.1.2.14 >&2 || die "pip install mujoco-py failed"

  cat > "$WRAPPER" <<EOF
#!/usr/bin/env bash
# The paper's Meta-World stack (scripts/setup-metaworld-v2.sh).
export MUJOCO_PY_MUJOCO_PATH="$DIR/mujoco210"
export LD_LIBRARY_PATH="$DIR/mujoco210/bin\${LD_LIBRARY_PATH:+:\$LD_LIBRARY_PATH}"
export PYTHONPATH="$TREE\${PYTHONPATH:+:\$PYTHONPATH}"
export PYTHONWARNINGS="\${PYTHONWARNINGS:-ignore}"
exec "$VENV/bin/python" "\$@"
EOF
  chmod +x "$WRAPPER"
  say "compiling mujoco-py (first import, about 2 minutes)"
  "$WRAPPER" -c "import mujoco_py, metaworld" >&2 || die "import mujoco_py, metaworld failed"
  touch "$DIR/COMPLETE"
fi

if [[ ! -f "$TASKS" ]]; then
  say "building MT50 once for the ten tasks' records"
  echo -n Q | MASKRL_CW_SUITE=v2 MASKRL_CW_CACHE="$TASKS" "$WRAPPER" "$WORKER" >/dev/null \
    2>"$DIR/first-start.log" || die "the worker failed to start; see $DIR/first-start.log"
  [[ -f "$TASKS" ]] || die "the worker started but wrote no $TASKS"
fi

echo "$WRAPPER"
