# One image with every miles binary; each compose service runs one of them.
# Build from the repository root: docker build -f deploy/compose/Dockerfile -t miles .
FROM rust:1-bookworm AS build
WORKDIR /src
COPY . .
RUN cargo build --release --locked -p miles-robot-sim -p miles-perception -p miles-trainer -p miles-orchestrator \
    --features miles-orchestrator/rerun

FROM debian:bookworm-slim AS models
RUN apt-get update && apt-get install -y --no-install-recommends python3 python3-pip python3-venv ca-certificates curl unzip && rm -rf /var/lib/apt/lists/*
WORKDIR /src
# fetch-models.sh runs python-env.sh: the pinned packages and the client package (its stubs from proto/).
COPY scripts/ scripts/
COPY models/ models/
COPY proto/ proto/
COPY examples/python/requirements.txt examples/python/requirements.txt
COPY clients/python/ clients/python/
RUN MILES_MODELS=/models bash scripts/fetch-models.sh

FROM debian:bookworm-slim
RUN apt-get update && apt-get install -y --no-install-recommends ca-certificates && rm -rf /var/lib/apt/lists/*
COPY --from=build /src/target/release/miles-sim /src/target/release/miles-perception \
     /src/target/release/miles-trainer /src/target/release/miles-orchestrator /src/target/release/miles /usr/local/bin/
COPY --from=models /models /var/lib/miles/models
# Not root: the services need no privilege. The named volumes mounted at /var/lib/miles/…
# take this ownership when first created.
RUN useradd --system --uid 10001 --home-dir /var/lib/miles --shell /usr/sbin/nologin miles \
 && mkdir -p /var/lib/miles/data && chown -R miles:miles /var/lib/miles
USER miles
ENV MILES_MODELS=/var/lib/miles/models RUST_LOG=info
