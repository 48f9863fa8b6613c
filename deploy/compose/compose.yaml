# The three services on one host. From the repository root:
#   docker compose -f deploy/compose/compose.yaml up -d --build
#   MILES_ADDR=127.0.0.1:50053 miles start pipeline --task usb_insertion --watch
# The models volume is shared: perception serves what the orchestrator's trainer registers.
services:
  sim:
    build: { context: ../.., dockerfile: deploy/compose/Dockerfile }
    image: miles
    command: ["miles-sim", "--listen", "0.0.0.0:50051", "--task", "usb_insertion"]
    ports: ["50051:50051"]
  perception:
    image: miles
    command: ["miles-perception", "--listen", "0.0.0.0:50052", "--models", "/var/lib/miles/models"]
    volumes: ["models:/var/lib/miles/models"]
    ports: ["50052:50052"]
  orchestrator:
    image: miles
    command: ["miles-orchestrator", "--listen", "0.0.0.0:50053",
              "--robot", "sim:50051", "--perception", "perception:50052",
              "--data", "/var/lib/miles/data", "--models", "/var/lib/miles/models",
              "--trainer", "/usr/local/bin/miles-trainer"]
    volumes: ["models:/var/lib/miles/models", "data:/var/lib/miles/data"]
    ports: ["50053:50053"]
    stop_signal: SIGINT
    depends_on: [sim, perception]
volumes:
  models:
  data:
