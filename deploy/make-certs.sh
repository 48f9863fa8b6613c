#!/usr/bin/env bash
# A private CA, one server certificate for the miles services and a client certificate, plus a
# random bearer token, into DIR (default deploy/certs). For a lab network; use your own PKI where
# you have one. Needs openssl.
#   bash deploy/make-certs.sh [DIR] [extra DNS names or IPs for the server certificate...]
set -euo pipefail
dir="${1:-$(dirname "$0")/certs}"
shift || true
mkdir -p "$dir"
cd "$dir"
umask 077
san="DNS:localhost,DNS:sim,DNS:perception,DNS:orchestrator,DNS:miles,IP:127.0.0.1"
for n in "$@"; do
  if [[ "$n" =~ ^[0-9.]+$ ]]; then san="$san,IP:$n"; else san="$san,DNS:$n"; fi
done
openssl req -x509 -newkey ec -pkeyopt ec_paramgen_curve:P-256 -nodes -days 825 \
  -subj "/CN=miles lab CA" -keyout ca.key -out ca.pem \
  -addext "basicConstraints=critical,CA:TRUE" -addext "keyUsage=critical,keyCertSign,cRLSign" 2>/dev/null
issue() {  # name, subject, extensions
  openssl req -newkey ec -pkeyopt ec_paramgen_curve:P-256 -nodes -subj "/CN=$2" \
    -keyout "$1.key" -out "$1.csr" 2>/dev/null
  openssl x509 -req -in "$1.csr" -CA ca.pem -CAkey ca.key -CAcreateserial -days 825 \
    -out "$1.pem" -extfile <(printf '%s\n' "$3") 2>/dev/null
  rm -f "$1.csr"
}
issue server "miles" "subjectAltName=$san
extendedKeyUsage=serverAuth"
issue client "miles client" "extendedKeyUsage=clientAuth"
openssl rand -hex 32 > token
chmod 644 ca.pem server.pem client.pem
echo "wrote $(pwd): ca.pem (give to clients), server.pem/server.key, client.pem/client.key, token"
