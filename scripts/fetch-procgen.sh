#!/usr/bin/env bash
# Obtains procgen 0.10.7's `libenv.so` and its assets (SPEC.md §6.3) into a cache directory and
# prints the path of libenv.so on stdout (everything else goes to stderr).
#
# The library is a binary inside the PyPI wheel; it needs no Python, but the wheel is fetched with
# the ordinary pip client. Neither the wheel, the library nor the assets are ever committed.
#
#   scripts/fetch-procgen.sh            # idempotent: a verified cache is reused as is
#
# Cache directory: $MASKRL_CACHE/procgen-0.10.7, default $HOME/.cache/maskrl/procgen-0.10.7.
# Layout (the wheel's own, so the assets sit next to the library):
#   procgen/data/prebuilt/libenv.so   procgen/data/assets/...   SHA256SUMS
# Point the envs crate at it with MASKRL_PROCGEN_LIB=<printed path>, or leave it in the default
# cache directory, where `envs::procgen::library_path()` looks.
set -euo pipefail

VERSION=0.10.7
WHEEL_SHA256=4b594d14e42f0f2166e59a9e294477b906eb99c90c3343b570b7124cbc865f53
# sha256 of procgen/data/prebuilt/libenv.so inside that wheel.
LIBENV_SHA256=f44786431a902e9ae1a32cd44f4aa650f4bdad893240a322e49e6098d6a7a2ea
# The wheel has 1344 zip entries under procgen/data/assets/ (SPEC.md §6.3): 1289 files, 55 folders.
NUM_ASSETS=1289
# Debian packages providing the non-libc NEEDED entries (libglib-2.0, libgthread-2.0, libz).
APT_PACKAGES=(libglib2.0-0 zlib1g)

CACHE_ROOT="${MASKRL_CACHE:-$HOME/.cache/maskrl}"
DIR="$CACHE_ROOT/procgen-$VERSION"
LIB="$DIR/procgen/data/prebuilt/libenv.so"
ASSETS="$DIR/procgen/data/assets"
SUMS="$DIR/SHA256SUMS"

say() { echo "fetch-procgen: $*" >&2; }
die() { echo "fetch-procgen: error: $*" >&2; exit 1; }

# The cache is complete when the recorded sums still match and every asset is there.
cache_ok() {
  [[ -f "$LIB" && -f "$SUMS" && -d "$ASSETS" ]] || return 1
  (cd "$DIR" && sha256sum --check --status SHA256SUMS) || return 1
  [[ "$(find "$ASSETS" -type f | wc -l)" -eq "$NUM_ASSETS" ]]
}

# libenv.so links glib and zlib dynamically; install them when we may, else say what is missing.
ensure_shared_libs() {
  local missing
  missing="$(ldd "$LIB" 2>&1 | grep 'not found' || true)"
  [[ -z "$missing" ]] && return 0
  say "libenv.so has unresolved shared libraries:"
  echo "$missing" >&2
  if [[ "$(id -u)" -eq 0 ]] && command -v apt-get >/dev/null 2>&1; then
    say "installing ${APT_PACKAGES[*]} with apt-get"
    apt-get update -qq >&2 || true
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${APT_PACKAGES[@]}" >&2
    missing="$(ldd "$LIB" 2>&1 | grep 'not found' || true)"
    [[ -z "$missing" ]] || die "still unresolved after installing ${APT_PACKAGES[*]}: $missing"
  else
    die "install the system packages ${APT_PACKAGES[*]} (Debian/Ubuntu: sudo apt-get install -y ${APT_PACKAGES[*]}) and rerun"
  fi
}

if cache_ok; then
  ensure_shared_libs
  echo "$LIB"
  exit 0
fi

command -v python3 >/dev/null 2>&1 || die "python3 is needed to run pip (only to download the wheel)"
python3 -m pip --version >/dev/null 2>&1 || die "pip is needed: install it (e.g. apt-get install -y python3-pip) and rerun"
command -v sha256sum >/dev/null 2>&1 || die "sha256sum (coreutils) is needed"

mkdir -p "$DIR"
TMP="$(mktemp -d "$DIR/.fetch.XXXXXX")"
trap 'rm -rf "$TMP"' EXIT

# Wheels exist only for cp37..cp310; asking for 3.10 explicitly works from any Python version.
say "downloading procgen==$VERSION (cp310 manylinux2014 wheel, 36.4 MB) with pip"
python3 -m pip download "procgen==$VERSION" --no-deps --only-binary=:all: \
  --python-version 3.10 --platform manylinux2014_x86_64 -d "$TMP/wheel" --quiet >&2 \
  || die "pip download failed (network? index configuration?)"
WHEEL="$(find "$TMP/wheel" -name "procgen-$VERSION-cp310-cp310-*manylinux2014_x86_64.whl" | head -n 1)"
[[ -n "$WHEEL" ]] || die "pip did not produce the cp310 manylinux2014 wheel in $TMP/wheel"
GOT="$(sha256sum "$WHEEL" | cut -d' ' -f1)"
[[ "$GOT" == "$WHEEL_SHA256" ]] || die "wheel sha256 is $GOT, expected $WHEEL_SHA256 (SPEC.md §6.3)"

say "unpacking libenv.so and assets into $DIR"
# Python's zipfile, because `unzip` is not on every fresh machine while python3 is.
python3 - "$WHEEL" "$TMP/unpacked" <<'EOF'
import sys, zipfile
wheel, dest = sys.argv[1], sys.argv[2]
with zipfile.ZipFile(wheel) as z:
    members = [m for m in z.namelist()
               if m == "procgen/data/prebuilt/libenv.so" or m.startswith("procgen/data/assets/")]
    z.extractall(dest, members)
EOF
[[ -f "$TMP/unpacked/procgen/data/prebuilt/libenv.so" ]] || die "the wheel has no procgen/data/prebuilt/libenv.so"
GOT="$(sha256sum "$TMP/unpacked/procgen/data/prebuilt/libenv.so" | cut -d' ' -f1)"
[[ "$GOT" == "$LIBENV_SHA256" ]] || die "libenv.so sha256 is $GOT, expected $LIBENV_SHA256"
count="$(find "$TMP/unpacked/procgen/data/assets" -type f | wc -l)"
[[ "$count" -eq "$NUM_ASSETS" ]] || die "the wheel has $count asset files, expected $NUM_ASSETS (plus folders: 1344 zip entries)"

# Swap the new tree in whole, so an interrupted fetch never leaves a half cache behind.
rm -rf "$DIR/procgen"
mv "$TMP/unpacked/procgen" "$DIR/procgen"
(cd "$DIR" && sha256sum procgen/data/prebuilt/libenv.so >SHA256SUMS)
say "libenv.so sha256 $(cut -d' ' -f1 "$SUMS") (recorded in $SUMS; wheel sha256 $WHEEL_SHA256)"
printf '%s\n' "$WHEEL_SHA256  $(basename "$WHEEL")" >"$DIR/WHEEL_SHA256"

ensure_shared_libs
echo "$LIB"
