#!/usr/bin/env bash
# Writes a private CA and a learner/evaluator server certificate signed by it, for
# `--tls-cert/--tls-key` (servers) and `--tls-ca` (clients).
#   deploy/tls/make-certs.sh OUT_DIR NAME [NAME...]
# NAMEs are the DNS names or IP addresses the clients dial (e.g. learner.example.internal
# 10.0.0.5); the first is the certificate's common name.
set -euo pipefail
out=${1:?usage: make-certs.sh OUT_DIR NAME [NAME...]}
shift
[ $# -ge 1 ] || { echo "make-certs.sh: give at least one NAME" >&2; exit 2; }
mkdir -p "$out"
san=""
for n in "$@"; do
  if [[ $n =~ ^[0-9.]+$ || $n == *:* ]]; then san+="IP:$n,"; else san+="DNS:$n,"; fi
done
san=${san%,}
openssl req -x509 -newkey rsa:2048 -nodes -days 825 -subj "/CN=maskrl CA" \
  -keyout "$out/ca.key" -out "$out/ca.pem" 2>/dev/null
openssl req -newkey rsa:2048 -nodes -subj "/CN=$1" \
  -keyout "$out/server.key" -out "$out/server.csr" 2>/dev/null
openssl x509 -req -in "$out/server.csr" -CA "$out/ca.pem" -CAkey "$out/ca.key" \
  -CAcreateserial -days 825 -out "$out/server.pem" \
  -extfile <(printf 'subjectAltName=%s\nbasicConstraints=CA:FALSE\nkeyUsage=digitalSignature,keyEncipherment\nextendedKeyUsage=serverAuth\n' "$san") 2>/dev/null
rm -f "$out/server.csr" "$out/ca.srl"
chmod 600 "$out/ca.key" "$out/server.key"
echo "$out/ca.pem $out/server.pem $out/server.key"
