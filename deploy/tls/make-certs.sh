#!/usr/bin/env bash
# Makes a test certificate authority and the certificates for zenoh's TLS transport:
# one for the router (zmpc-server's embedded router, or zenohd), and one per client
# (edge agents, Python and Rust clients) for mutual TLS. ECDSA P-256 keys, PKCS#8 PEM.
#
#   deploy/tls/make-certs.sh [-o DIR] [--host NAME|IP]... [--client NAME]... [--days N]
#
#   -o DIR         where the files go (default ./zmpc-tls); existing files are kept,
#                  so a second run adds clients to the same CA
#   --host NAME    a name or address the router is reached by (repeatable); the
#                  router's certificate names localhost and 127.0.0.1 besides
#   --client NAME  a client certificate with this common name (repeatable; default cart-1)
#   --days N       validity (default 825)
#
# Files in DIR: ca.pem, ca.key (keep it offline), router.pem, router.key,
# client-NAME.pem, client-NAME.key. This is a test CA: for production, have your own
# CA sign the same requests (the extensions below are what zenoh's rustls checks).
set -euo pipefail

out=./zmpc-tls
days=825
hosts=()
clients=()
while (($#)); do
  case "$1" in
    -o) out="$2"; shift 2 ;;
    --host) hosts+=("$2"); shift 2 ;;
    --client) clients+=("$2"); shift 2 ;;
    --days) days="$2"; shift 2 ;;
    -h|--help) sed -n '2,17p' "$0"; exit 0 ;;
    *) echo "make-certs.sh: unknown argument $1 (see --help)" >&2; exit 2 ;;
  esac
done
((${#clients[@]})) || clients=(cart-1)
command -v openssl >/dev/null || { echo "make-certs.sh: openssl is needed" >&2; exit 1; }

mkdir -p "$out"
cd "$out"
umask 077

key() { openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$1" 2>/dev/null; }

# A leaf certificate signed by the CA: NAME, common name, extensions.
sign() {
  local name="$1" subject="$2" extensions="$3"
  [[ -f "$name.key" ]] || key "$name.key"
  openssl req -new -key "$name.key" -subj "/O=zmpc/CN=$subject" -out "$name.csr"
  openssl x509 -req -in "$name.csr" -CA ca.pem -CAkey ca.key -CAcreateserial -days "$days" \
    -sha256 -extfile <(printf '%s\n' "$extensions") -out "$name.pem" 2>/dev/null
  rm -f "$name.csr"
  chmod 644 "$name.pem"
}

if [[ ! -f ca.pem ]]; then
  key ca.key
  openssl req -x509 -new -key ca.key -sha256 -days "$days" -subj "/O=zmpc/CN=zmpc test CA" \
    -addext "basicConstraints=critical,CA:TRUE" -addext "keyUsage=critical,keyCertSign,cRLSign" \
    -out ca.pem
  chmod 644 ca.pem
fi

san="DNS:localhost,IP:127.0.0.1"
for host in ${hosts[@]+"${hosts[@]}"}; do
  if [[ "$host" =~ ^[0-9.]+$ || "$host" == *:* ]]; then san+=",IP:$host"; else san+=",DNS:$host"; fi
done
# Routers also dial other routers of a mesh, so their certificate serves both ways.
sign router zmpc-router "basicConstraints=critical,CA:FALSE
keyUsage=critical,digitalSignature
extendedKeyUsage=serverAuth,clientAuth
subjectAltName=$san"

for client in "${clients[@]}"; do
  [[ "$client" =~ ^[A-Za-z0-9_-]{1,64}$ ]] || { echo "make-certs.sh: bad client name $client" >&2; exit 2; }
  sign "client-$client" "$client" "basicConstraints=critical,CA:FALSE
keyUsage=critical,digitalSignature
extendedKeyUsage=clientAuth"
done
rm -f ca.srl
echo "certificates in $(pwd): ca.pem, router.pem/.key ($san), client-{${clients[*]}}.pem/.key"
