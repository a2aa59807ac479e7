# ferl across machines: one Zenoh router (the only thing that must be reachable) and one container
# per service in client mode, multicast scouting off, recordings on the `recordings` volume (the
# recorder writes every message of the session to /recordings/<session>/session.mcap).
#
#   docker compose up --build            # router, recorder, sim, capture, feature-learner, reward-learner (until Ctrl-C)
#   docker compose run --rm teacher      # a scripted person teaches laptop and table
#   FERL_SESSION=lab2 docker compose up  # another session name (key prefix and recordings folder)
#
# Services on other machines join with `ferl serve NAME --mode client --connect tcp/<router-host>:7447`.
# tests/test_compose.py parses this file: keep to block mappings, `- item` lists and JSON-style
# flow lists.
name: ferl

services:
  router:
    image: eclipse/zenoh:1.10.2
    command: ["--no-multicast-scouting", "--listen", "tcp/0.0.0.0:7447", "--rest-http-port", "none"]
    ports:
      - "7447:7447"
    restart: unless-stopped

  recorder:
    image: ferl:0.1.0
    command: ["serve", "recorder", "--session", "${FERL_SESSION:-demo}", "--mode", "client", "--connect", "tcp/router:7447", "--recordings", "/recordings", "--rerun", "off", "--scenario", "compose"]
    volumes:
      - recordings:/recordings
    depends_on:
      - router
    restart: on-failure
    stop_signal: SIGINT
    stop_grace_period: 30s

  sim:
    build: .
    image: ferl:0.1.0
    command: ["serve", "sim", "--session", "${FERL_SESSION:-demo}", "--mode", "client", "--connect", "tcp/router:7447", "--recordings", "/recordings", "--rerun", "save", "--viewer", "off"]
    volumes:
      - recordings:/recordings
    depends_on:
      - router
    restart: on-failure
    stop_signal: SIGINT
    stop_grace_period: 30s

  capture:
    image: ferl:0.1.0
    command: ["serve", "capture", "--session", "${FERL_SESSION:-demo}", "--mode", "client", "--connect", "tcp/router:7447", "--recordings", "/recordings", "--rerun", "save"]
    volumes:
      - recordings:/recordings
    depends_on:
      - router
      - sim
    restart: on-failure
    stop_signal: SIGINT
    stop_grace_period: 30s

  feature-learner:
    image: ferl:0.1.0
    command: ["serve", "feature-learner", "--session", "${FERL_SESSION:-demo}", "--mode", "client", "--connect", "tcp/router:7447", "--recordings", "/recordings", "--rerun", "save", "--feature", "laptop", "--feature", "table", "--n-traces", "10"]
    volumes:
      - recordings:/recordings
    depends_on:
      - router
      - sim
    restart: on-failure
    stop_signal: SIGINT
    stop_grace_period: 30s

  reward-learner:
    image: ferl:0.1.0
    command: ["serve", "reward-learner", "--session", "${FERL_SESSION:-demo}", "--mode", "client", "--connect", "tcp/router:7447", "--recordings", "/recordings", "--rerun", "save", "--wait-for", "sim", "--wait-timeout", "120"]
    volumes:
      - recordings:/recordings
    depends_on:
      - router
      - sim
    restart: on-failure
    stop_signal: SIGINT
    stop_grace_period: 30s

  teacher:
    image: ferl:0.1.0
    command: ["serve", "teacher", "--session", "${FERL_SESSION:-demo}", "--mode", "client", "--connect", "tcp/router:7447", "--recordings", "/recordings", "--rerun", "save", "--wait-for", "sim", "--wait-for", "capture", "--wait-for", "feature-learner", "--wait-timeout", "120", "--feature", "laptop", "--feature", "table", "--n-traces", "10"]
    volumes:
      - recordings:/recordings
    depends_on:
      - sim
      - capture
      - feature-learner
    profiles:
      - teach
    stop_signal: SIGINT

volumes:
  recordings: {}
