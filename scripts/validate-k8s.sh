#!/usr/bin/env bash
# Validates every manifest in deploy/k8s/ against the Kubernetes schemas (strict: unknown
# fields are errors) of the oldest and newest versions we support, with the
# `kubernetes-validate` package from PyPI in a cached virtualenv.
#   scripts/validate-k8s.sh [MANIFEST...]     default: deploy/k8s/*.yaml
# Cache: $MASKRL_CACHE/kubernetes-validate-$VERSION (default $HOME/.cache/maskrl/...).
set -euo pipefail
VERSION=1.37.0
KUBERNETES=(1.30.0 1.37.0)
cd "$(dirname "$0")/.."
venv="${MASKRL_CACHE:-$HOME/.cache/maskrl}/kubernetes-validate-$VERSION"
if [[ ! -x $venv/bin/kubernetes-validate ]]; then
  echo "validate-k8s: installing kubernetes-validate==$VERSION into $venv" >&2
  python3 -m venv "$venv" >&2
  "$venv/bin/pip" install --quiet "kubernetes-validate==$VERSION" >&2
fi
if [[ $# -eq 0 ]]; then set -- deploy/k8s/*.yaml; fi
for k in "${KUBERNETES[@]}"; do
  "$venv/bin/kubernetes-validate" --strict --quiet -k "$k" "$@"
done
echo "validate-k8s: $# manifest(s) valid for Kubernetes ${KUBERNETES[*]}"
