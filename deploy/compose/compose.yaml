# The three services on one host. From the repository root:
#   bash deploy/make-certs.sh                 # deploy/certs: a lab CA, certificates, a token
#   docker compose -f deploy/compose/compose.yaml up -d --build
#   export MILES_CA=deploy/certs/ca.pem MILES_TOKEN=$(cat deploy/certs/token)
#   MILES_ADDR=localhost:50053 miles start pipeline --task usb_insertion --watch
# Every service listens on the compose network, so each serves TLS and checks the token (they
# refuse to start on 0.0.0.0 without both). Only the orchestrator is published on the host.
# The models volume is shared: perception serves what the orchestrator's trainer registers.
services:
  sim:
    build: { context: ../.., dockerfile: deploy/compose/Dockerfile }
    image: miles
    command: ["miles-sim", "--listen", "0.0.0.0:50051", "--task", "usb_insertion",
              "--tls-cert", "/certs/server.pem", "--tls-key", "/certs/server.key",
              "--token-file", "/certs/token"]
    volumes: ["../certs:/certs:ro"]
  perception:
    image: miles
    command: ["miles-perception", "--listen", "0.0.0.0:50052", "--models", "/var/lib/miles/models",
              "--tls-cert", "/certs/server.pem", "--tls-key", "/certs/server.key",
              "--token-file", "/certs/token"]
    volumes: ["models:/var/lib/miles/models", "../certs:/certs:ro"]
  orchestrator:
    image: miles
    command: ["miles-orchestrator", "--listen", "0.0.0.0:50053",
              "--robot", "sim:50051", "--perception", "perception:50052",
              "--data", "/var/lib/miles/data", "--models", "/var/lib/miles/models",
              "--trainer", "/usr/local/bin/miles-trainer",
              "--tls-cert", "/certs/server.pem", "--tls-key", "/certs/server.key",
              "--token-file", "/certs/token",
              "--ca-cert", "/certs/ca.pem", "--client-token-file", "/certs/token"]
    volumes: ["models:/var/lib/miles/models", "data:/var/lib/miles/data", "../certs:/certs:ro"]
    ports: ["50053:50053"]
    stop_signal: SIGINT
    depends_on: [sim, perception]
volumes:
  models:
  data:
