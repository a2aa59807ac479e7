#!/bin/sh
# Demo TLS material for deploy/router.json5 and compose.secure.yaml: a CA and a router certificate
# valid for the names "router" and "localhost" and for 127.0.0.1. For a demo only: keep real keys
# out of the repository and use your own CA.
#
#   sh deploy/make_demo_certs.sh [OUT_DIR]      # default: deploy/certs
set -eu
out="${1:-$(dirname "$0")/certs}"
days="${DAYS:-30}"
mkdir -p "$out"
cd "$out"
openssl req -x509 -newkey rsa:2048 -nodes -days "$days" -subj "/CN=ferl demo CA" \
    -keyout ca.key -out ca.pem 2>/dev/null
openssl req -newkey rsa:2048 -nodes -subj "/CN=router" -keyout router.key -out router.csr 2>/dev/null
printf 'subjectAltName=DNS:router,DNS:localhost,IP:127.0.0.1\nextendedKeyUsage=serverAuth\n' > router.ext
openssl x509 -req -in router.csr -CA ca.pem -CAkey ca.key -CAcreateserial -days "$days" \
    -extfile router.ext -out router.pem 2>/dev/null
rm -f router.csr router.ext ca.srl
chmod 600 ca.key router.key
echo "demo certificates in $out: ca.pem (give it to every client), router.pem + router.key (the router's)"

# One user per session of deploy/router.json5, with a random password, and each session's client
# configuration (what `ferl serve NAME --zenoh-config deploy/certs/client-SESSION.json5` reads).
: > users.txt
for session in demo lab2; do
    pw="$(openssl rand -hex 16)"
    echo "$session:$pw" >> users.txt
    cat > "client-$session.json5" <<JSON
// Client of session $session: TLS to the router (trusting the demo CA) as user $session.
{
  mode: "client",
  connect: { endpoints: ["tls/router:7447"] },
  scouting: { multicast: { enabled: false } },
  transport: {
    link: { tls: { root_ca_certificate: "/config/certs/ca.pem" } },
    auth: { usrpwd: { user: "$session", password: "$pw" } },
  },
}
JSON
done
chmod 600 users.txt client-*.json5
echo "users.txt and client-demo.json5, client-lab2.json5 (user/password of each session) in $out"
