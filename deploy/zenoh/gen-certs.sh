#!/usr/bin/env bash
# Test certificates for deploy/zenoh/*-tls.json5: a CA, a router certificate and a service
# certificate (common name triax-service), EC P-256, valid 30 days. For tests and trials only —
# a real deployment keeps its CA key elsewhere.
#   deploy/zenoh/gen-certs.sh DIR [ROUTER_HOSTNAME...]
set -euo pipefail
out=${1:?usage: gen-certs.sh DIR [ROUTER_HOSTNAME...]}
shift || true
hosts=("localhost" "router" "$@")
mkdir -p "$out"
cd "$out"
san="IP:127.0.0.1"
for h in "${hosts[@]}"; do san="$san,DNS:$h"; done

key() { openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$1" 2>/dev/null; }

key ca.key
openssl req -x509 -new -key ca.key -out ca.pem -days 30 -subj "/CN=triax test CA" 2>/dev/null

sign() {  # name common-name
  key "$1.key"
  openssl req -new -key "$1.key" -out "$1.csr" -subj "/CN=$2" 2>/dev/null
  printf 'subjectAltName=%s\nextendedKeyUsage=serverAuth,clientAuth\n' "$san" > "$1.ext"
  openssl x509 -req -in "$1.csr" -CA ca.pem -CAkey ca.key -CAcreateserial -out "$1.pem" \
    -days 30 -extfile "$1.ext" 2>/dev/null
  rm -f "$1.csr" "$1.ext"
}
sign router triax-router
sign service triax-service
chmod 600 ./*.key
echo "certificates in $(pwd): ca.pem, router.{key,pem}, service.{key,pem}"
