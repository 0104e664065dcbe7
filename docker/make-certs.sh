#!/usr/bin/env bash
# make-certs.sh - a TEST certificate authority and one certificate per dcmg identity,
# for Zenoh TLS / mutual TLS (docker/zenoh/*.json5) and the ACL that matches identities by
# certificate common name (CN).  Test material only: for production use your own PKI.
#
#   docker/make-certs.sh [OUTDIR]            (default OUTDIR: docker/certs)
#
# Environment:
#   DCMG_CERT_IDENTITIES  space-separated client identities (CNs); default:
#                         "manager plant recorder monitor launcher controller-0 controller-1 controller-2 controller-3"
#   DCMG_ROUTERS          space-separated router names; each gets <name>.pem with
#                         SAN DNS:<name>, DNS:localhost, IP:127.0.0.1; default "router"
#   DCMG_ROUTER_SANS      extra SANs for every router cert, e.g. "DNS:grid-a.example,IP:10.0.0.5"
#   DCMG_CERT_DAYS        validity in days (default 30)
#   DCMG_CONFIG_KEY_DGS   space-separated DG indices for the config-signing keys (default "0 1 2 3")
#
# Writes into OUTDIR (existing files are replaced):
#   ca.pem ca.key                     the test CA (keep ca.key off the hosts)
#   <id>.pem <id>.key                 client cert (CN=<id>, extendedKeyUsage clientAuth) + key
#   <router>.pem <router>.key         server+client cert of each router (CN=<router>)
#   config-master.key                 64 hex chars: the manager's config-signing master key
#   config-controller-<i>.key         HMAC-SHA256(master, "dcmg-config/controller-<i>") in hex:
#                                     controller i's key (services/security.py: derive_key)
# Keys are ECDSA P-256 in PKCS#8 PEM (accepted by Zenoh's rustls), mode 0600.
set -euo pipefail
command -v openssl >/dev/null || { echo "make-certs.sh: openssl not found" >&2; exit 2; }
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
out="${1:-$here/certs}"
days="${DCMG_CERT_DAYS:-30}"
ids="${DCMG_CERT_IDENTITIES:-manager plant recorder monitor launcher controller-0 controller-1 controller-2 controller-3}"
routers="${DCMG_ROUTERS:-router}"
extra_sans="${DCMG_ROUTER_SANS:-}"
key_dgs="${DCMG_CONFIG_KEY_DGS:-0 1 2 3}"
mkdir -p "$out"
umask 077
tmp="$(mktemp -d)"
trap 'rm -rf "$tmp"' EXIT

newkey() { openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$1" 2>/dev/null; }

# --- the CA
newkey "$out/ca.key"
openssl req -x509 -new -key "$out/ca.key" -sha256 -days "$days" -subj "/CN=dcmg-test-ca" \
    -addext "basicConstraints=critical,CA:TRUE" -addext "keyUsage=critical,keyCertSign,cRLSign" \
    -out "$out/ca.pem" 2>/dev/null

# sign NAME EXTFILE: <out>/NAME.key + <out>/NAME.pem with CN=NAME
sign() {
    local name="$1" ext="$2"
    newkey "$out/$name.key"
    openssl req -new -key "$out/$name.key" -subj "/CN=$name" -out "$tmp/$name.csr" 2>/dev/null
    openssl x509 -req -in "$tmp/$name.csr" -CA "$out/ca.pem" -CAkey "$out/ca.key" -CAcreateserial \
        -CAserial "$tmp/ca.srl" -days "$days" -sha256 -extfile "$ext" -out "$out/$name.pem" 2>/dev/null
}

for r in $routers; do
    sans="DNS:$r,DNS:localhost,IP:127.0.0.1"
    [ -n "$extra_sans" ] && sans="$sans,$extra_sans"
    cat > "$tmp/$r.ext" <<EOF
basicConstraints=critical,CA:FALSE
keyUsage=critical,digitalSignature,keyEncipherment
extendedKeyUsage=serverAuth,clientAuth
subjectAltName=$sans
EOF
    sign "$r" "$tmp/$r.ext"
done

for id in $ids; do
    cat > "$tmp/$id.ext" <<EOF
basicConstraints=critical,CA:FALSE
keyUsage=critical,digitalSignature,keyEncipherment
extendedKeyUsage=clientAuth
subjectAltName=DNS:$id
EOF
    sign "$id" "$tmp/$id.ext"
done

# --- config-signing keys (HMAC-SHA256, see services/security.py and docs/deploy.md)
master="$(openssl rand -hex 32)"
printf '%s\n' "$master" > "$out/config-master.key"
for i in $key_dgs; do
    printf 'dcmg-config/controller-%s' "$i" \
        | openssl dgst -sha256 -mac HMAC -macopt "hexkey:$master" -r | cut -d' ' -f1 \
        > "$out/config-controller-$i.key"
done
# certificates are public; keys stay 0600 (containers run as uid 10001, see docker/Dockerfile:
# on a real host chown the keys to that uid or mount them as secrets)
chmod 0644 "$out"/*.pem
# never commit test keys
[ -f "$out/.gitignore" ] || printf '*\n' > "$out/.gitignore"
echo "make-certs.sh: wrote CA, routers ($routers), clients ($ids) and config keys into $out" >&2
