#!/usr/bin/env bash
# The maskrl_envs Python package: builds its wheel with maturin (python/), installs the wheel
# into a fresh virtualenv, and runs the Python tests (python/tests) there.
#
#   scripts/python-package.sh [build|test]    (default: test)
#
# maturin comes from PyPI into a cached tools venv ($MASKRL_CACHE or ~/.cache/maskrl); the
# wheel lands in target/wheels; the test venv is target/python-test-venv, made anew each time.
# The tests need the maskrl binary: $MASKRL_BIN, else target/{debug,release}/maskrl.
set -euo pipefail
cd "$(dirname "$0")/.."
what="${1:-test}"
python="${PYTHON:-python3}"
cache="${MASKRL_CACHE:-$HOME/.cache/maskrl}"
tools="$cache/maturin-1-venv"

if [[ ! -x "$tools/bin/maturin" ]]; then
  echo "== maturin into $tools" >&2
  rm -rf "$tools"
  "$python" -m venv "$tools"
  "$tools/bin/pip" install -q --disable-pip-version-check "maturin>=1.9,<2"
fi

echo "== maturin build (release) -> target/wheels" >&2
rm -f target/wheels/maskrl_envs-*.whl
"$tools/bin/maturin" build --release --locked -m python/Cargo.toml -i "$python" \
  --out target/wheels >&2
wheel="$(ls target/wheels/maskrl_envs-*.whl)"
echo "$wheel"
[[ "$what" == build ]] && exit 0
[[ "$what" == test ]] || { echo "usage: $0 [build|test]" >&2; exit 2; }

venv=target/python-test-venv
echo "== a fresh virtualenv $venv with the wheel and pytest" >&2
rm -rf "$venv"
"$python" -m venv "$venv"
"$venv/bin/pip" install -q --disable-pip-version-check "$wheel" pytest
echo "== pytest python/tests" >&2
# From outside the source tree: the installed wheel is tested, not python/maskrl_envs.
cd python/tests
exec "../../$venv/bin/python" -m pytest -q -p no:cacheprovider .
