# syntax=docker/dockerfile:1.7
# The Picket image: picket-service, trainer and sim-client, built in one
# release build of the workspace, on a slim non-root runtime with the bundled
# (seeded, untrained) checkpoint. Build from the repository root:
#
#   docker build -f deploy/Dockerfile -t picket:0.1.0 .
#
# deploy/Dockerfile.dockerignore keeps target/ and .git out of the context.
# The default command serves the policy on 0.0.0.0:50051 with the config in
# /etc/picket/service.toml (deploy/k8s/base/service.toml, the same file the
# Kubernetes ConfigMap carries); `docker run picket:0.1.0 trainer ...` or
# `... sim-client ...` runs the other binaries.

# --- grpc_health_probe: the standard grpc.health.v1 client, for HEALTHCHECK.
# picket-service has no health subcommand; Docker's HEALTHCHECK runs a
# command, so the image carries the grpc-ecosystem probe, built from its Go
# module (no downloaded release binary). Kubernetes does not use it: its
# probes are native gRPC probes.
FROM golang:1.26-bookworm AS probe
ARG GRPC_HEALTH_PROBE_VERSION=v0.4.63
RUN CGO_ENABLED=0 GOBIN=/out go install \
        github.com/grpc-ecosystem/grpc-health-probe@${GRPC_HEALTH_PROBE_VERSION}

# --- The workspace build. Every member is copied (cargo needs them all to
# load the workspace); .proto files compile with protox, so no protoc.
FROM rust:1.95-bookworm AS build
WORKDIR /src
COPY Cargo.toml Cargo.lock ./
COPY proto proto
COPY domain domain
COPY wire wire
COPY charts charts
COPY service service
COPY trainer trainer
COPY sim-client sim-client
COPY tests tests
RUN --mount=type=cache,target=/usr/local/cargo/registry \
    --mount=type=cache,target=/src/target \
    cargo build --release --locked --bin picket-service --bin trainer --bin sim-client \
    && mkdir -p /out \
    && cp target/release/picket-service target/release/trainer target/release/sim-client /out/

# --- Runtime: glibc (the binaries link libc, libm, libgcc_s only), DejaVu
# for `sim-client plot`/`load --plot` text, a fixed non-root uid.
FROM debian:bookworm-slim AS runtime
RUN apt-get update \
    && apt-get install -y --no-install-recommends fonts-dejavu-core \
    && rm -rf /var/lib/apt/lists/* \
    && groupadd --system --gid 10001 picket \
    && useradd --system --uid 10001 --gid 10001 --home-dir /var/lib/picket \
        --shell /usr/sbin/nologin picket \
    && install -d -o 10001 -g 10001 -m 0750 /var/lib/picket
COPY --from=build /out/picket-service /out/trainer /out/sim-client /usr/local/bin/
COPY --from=probe /out/grpc-health-probe /usr/local/bin/grpc_health_probe
COPY checkpoints/default /opt/picket/checkpoints/default
COPY deploy/k8s/base/service.toml /etc/picket/service.toml
ENV PICKET_CONFIG=/etc/picket/service.toml \
    RUST_LOG=info
USER 10001:10001
WORKDIR /var/lib/picket
# 50051 policy API, 50052 admin API (when the admin issue lands), 9464 metrics.
EXPOSE 50051 50052 9464
# Readiness of the policy service itself (it turns NOT_SERVING when draining).
HEALTHCHECK --interval=10s --timeout=3s --start-period=20s --retries=3 \
    CMD ["grpc_health_probe", "-addr=127.0.0.1:50051", "-service=picket.policy.v1.PolicyService", "-connect-timeout=2s", "-rpc-timeout=2s"]
STOPSIGNAL SIGTERM
ENTRYPOINT []
CMD ["picket-service", "serve"]
