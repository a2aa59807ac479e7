# ferl across machines with TLS, user/password authentication and per-session ACLs: the variant of
# compose.yaml for a router that others can reach. The router runs deploy/router.json5 (Zenoh's own
# config: TLS on 7447, users from deploy/certs/users.txt, session demo only on ferl/demo/**, lab2
# only on ferl/lab2/**); every service is a client with deploy/certs/client-<session>.json5.
#
#   sh deploy/make_demo_certs.sh                          # demo CA, router certificate, users, client configs
#   docker compose -f compose.secure.yaml up --build
#   FERL_SESSION=lab2 docker compose -f compose.secure.yaml up   # the other session of the ACL
#
# tests/test_compose.py parses this file: keep to block mappings, `- item` lists and JSON-style
# flow lists.
name: ferl-secure

services:
  router:
    image: eclipse/zenoh:1.10.2
    command: ["-c", "/config/router.json5"]
    ports:
      - "7447:7447"
    volumes:
      - ./deploy/router.json5:/config/router.json5:ro
      - ./deploy/certs:/config/certs:ro
    restart: unless-stopped

  recorder:
    image: ferl:0.1.0
    command: ["serve", "recorder", "--session", "${FERL_SESSION:-demo}", "--mode", "client", "--connect", "tls/router:7447", "--zenoh-config", "/config/certs/client-${FERL_SESSION:-demo}.json5", "--recordings", "/recordings", "--rerun", "off", "--scenario", "compose"]
    volumes:
      - recordings:/recordings
      - ./deploy/certs:/config/certs:ro
    depends_on:
      - router
    restart: on-failure
    stop_signal: SIGINT
    stop_grace_period: 30s

  sim:
    build: .
    image: ferl:0.1.0
    command: ["serve", "sim", "--session", "${FERL_SESSION:-demo}", "--mode", "client", "--connect", "tls/router:7447", "--zenoh-config", "/config/certs/client-${FERL_SESSION:-demo}.json5", "--recordings", "/recordings", "--rerun", "save", "--viewer", "off"]
    volumes:
      - recordings:/recordings
      - ./deploy/certs:/config/certs:ro
    depends_on:
      - router
    restart: on-failure
    stop_signal: SIGINT
    stop_grace_period: 30s

  capture:
    image: ferl:0.1.0
    command: ["serve", "capture", "--session", "${FERL_SESSION:-demo}", "--mode", "client", "--connect", "tls/router:7447", "--zenoh-config", "/config/certs/client-${FERL_SESSION:-demo}.json5", "--recordings", "/recordings", "--rerun", "save"]
    volumes:
      - recordings:/recordings
      - ./deploy/certs:/config/certs:ro
    depends_on:
      - router
      - sim
    restart: on-failure
    stop_signal: SIGINT
    stop_grace_period: 30s

  feature-learner:
    image: ferl:0.1.0
    command: ["serve", "feature-learner", "--session", "${FERL_SESSION:-demo}", "--mode", "client", "--connect", "tls/router:7447", "--zenoh-config", "/config/certs/client-${FERL_SESSION:-demo}.json5", "--recordings", "/recordings", "--rerun", "save", "--feature", "laptop", "--feature", "table", "--n-traces", "10"]
    volumes:
      - recordings:/recordings
      - ./deploy/certs:/config/certs:ro
    depends_on:
      - router
      - sim
    restart: on-failure
    stop_signal: SIGINT
    stop_grace_period: 30s

  reward-learner:
    image: ferl:0.1.0
    command: ["serve", "reward-learner", "--session", "${FERL_SESSION:-demo}", "--mode", "client", "--connect", "tls/router:7447", "--zenoh-config", "/config/certs/client-${FERL_SESSION:-demo}.json5", "--recordings", "/recordings", "--rerun", "save", "--wait-for", "sim", "--wait-timeout", "120"]
    volumes:
      - recordings:/recordings
      - ./deploy/certs:/config/certs:ro
    depends_on:
      - router
      - sim
    restart: on-failure
    stop_signal: SIGINT
    stop_grace_period: 30s

  teacher:
    image: ferl:0.1.0
    command: ["serve", "teacher", "--session", "${FERL_SESSION:-demo}", "--mode", "client", "--connect", "tls/router:7447", "--zenoh-config", "/config/certs/client-${FERL_SESSION:-demo}.json5", "--recordings", "/recordings", "--rerun", "save", "--wait-for", "sim", "--wait-for", "capture", "--wait-for", "feature-learner", "--wait-timeout", "120", "--feature", "laptop", "--feature", "table", "--n-traces", "10"]
    volumes:
      - recordings:/recordings
      - ./deploy/certs:/config/certs:ro
    depends_on:
      - sim
      - capture
      - feature-learner
    profiles:
      - teach
    stop_signal: SIGINT

volumes:
  recordings: {}
