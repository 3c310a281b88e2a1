#!/bin/sh
# Make a private CA for one rig, the rig's certificate and one certificate per client.
#
#   config/zenoh/make-certs.sh DIR RIG_NAMES [CLIENT_CN ...]
#
#   DIR        where to write ca.pem/ca.key, rig.pem/rig.key and CN.pem/CN.key per client
#   RIG_NAMES  the names clients use to reach the rig, as a subjectAltName list:
#              "DNS:rig.local,IP:10.0.0.5" (a client checks the name it connects to)
#   CLIENT_CN  common names of client certificates (for mutual TLS; the rig's ACL in
#              rig-mtls.json5 matches them), e.g. operator viewer
#
# SERVER (default rig) names the server's files: SERVER=router writes router.pem/.key for a
# fleet's router (router-tls.json5), whose RIG_NAMES are then the router's names.
# Keys are ECDSA P-256, unencrypted (zenoh reads them unattended), mode 0600. Keep ca.key
# off the rig once the certificates are made. DAYS (default 825) sets the validity.
set -eu
if [ $# -lt 2 ]; then
    echo "usage: $0 DIR RIG_NAMES [CLIENT_CN ...]   (RIG_NAMES e.g. DNS:rig.local,IP:10.0.0.5)" >&2
    exit 2
fi
command -v openssl >/dev/null || { echo "$0: needs the openssl command" >&2; exit 2; }
dir=$1; rig_names=$2; shift 2
days=${DAYS:-825}
server=${SERVER:-rig}
mkdir -p "$dir"
umask 077
cd "$dir"

key() { openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$1" 2>/dev/null; }

if [ ! -f ca.pem ]; then
    key ca.key
    openssl req -x509 -new -key ca.key -out ca.pem -days "$days" -subj "/CN=shovel rig CA" \
        -addext "basicConstraints=critical,CA:TRUE" -addext "keyUsage=critical,keyCertSign,cRLSign"
fi

sign() {  # sign NAME CN EXTENSIONS
    key "$1.key"
    openssl req -new -key "$1.key" -out "$1.csr" -subj "/CN=$2"
    printf '%b\n' "$3" > "$1.ext"
    openssl x509 -req -in "$1.csr" -CA ca.pem -CAkey ca.key -CAcreateserial -days "$days" \
        -out "$1.pem" -extfile "$1.ext" 2>/dev/null
    rm -f "$1.csr" "$1.ext"
}

sign "$server" "$server" "subjectAltName=$rig_names\nbasicConstraints=CA:FALSE\nkeyUsage=digitalSignature\nextendedKeyUsage=serverAuth"
for cn in "$@"; do
    sign "$cn" "$cn" "basicConstraints=CA:FALSE\nkeyUsage=digitalSignature\nextendedKeyUsage=clientAuth"
done
chmod 644 ca.pem "$server.pem"
echo "$dir: ca.pem $server.pem $server.key${*:+ (clients: $*)}" >&2
