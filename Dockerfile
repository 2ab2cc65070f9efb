# syntax=docker/dockerfile:1
# Multi-stage build: compile panoloc, fetch and convert the pinned model weights at build time,
# and ship a slim runtime image that runs as a non-root user.

FROM rust:1.95-bookworm AS build
WORKDIR /src
COPY Cargo.toml Cargo.lock rustfmt.toml ./
COPY src ./src
RUN cargo build --release --locked \
    && install -m 0755 target/release/panoloc /usr/local/bin/panoloc
# Weights are pinned by sha256 and converted to safetensors here, so the runtime needs no network.
ENV PANOLOC_HOME=/opt/panoloc
RUN panoloc models fetch

FROM debian:bookworm-slim
RUN apt-get update \
    && apt-get install -y --no-install-recommends ca-certificates \
    && rm -rf /var/lib/apt/lists/* \
    && useradd --system --uid 10001 --home-dir /var/lib/panoloc --create-home panoloc
COPY --from=build /usr/local/bin/panoloc /usr/local/bin/panoloc
COPY --from=build --chown=panoloc:panoloc /opt/panoloc /opt/panoloc
ENV PANOLOC_HOME=/opt/panoloc
USER panoloc
WORKDIR /var/lib/panoloc
# The HTTP service (and its HEALTHCHECK on /healthz) arrives with the service issue; until then the
# image runs the CLI, e.g. `docker run IMAGE embed photo.jpg`.
ENTRYPOINT ["panoloc"]
CMD ["--help"]
