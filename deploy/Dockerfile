# dycot serve in a container. Build from the repository root:
#   docker build -f deploy/Dockerfile -t dycot-serve .
# The compiler jail needs Landlock (Linux >= 5.13, on by default on current distributions) and
# the capabilities to drop to nobody and unshare the network for each compiler run; the
# container runs as root with no other privilege (no --privileged).
FROM rust:1-bookworm AS build
RUN apt-get update && apt-get install -y --no-install-recommends cmake clang libclang-dev nodejs npm \
    && rm -rf /var/lib/apt/lists/*
WORKDIR /src
COPY . .
RUN rustup target add wasm32-unknown-unknown \
    && npm ci --prefix guest-sdk/assemblyscript \
    && cargo build --release --locked --bin dycot

FROM debian:bookworm-slim
RUN apt-get update && apt-get install -y --no-install-recommends nodejs ca-certificates \
    && rm -rf /var/lib/apt/lists/*
# The Rust toolchain with the wasm32 standard library compiles reward snippets at run time.
COPY --from=build /usr/local/rustup /usr/local/rustup
COPY --from=build /usr/local/cargo/bin/rustc /usr/local/cargo/bin/rustc
ENV RUSTUP_HOME=/usr/local/rustup PATH=/usr/local/cargo/bin:$PATH
COPY --from=build /src/target/release/dycot /usr/local/bin/dycot
COPY --from=build /src/guest-sdk /opt/dycot/guest-sdk
ENV DYCOT_GUEST_SDK=/opt/dycot/guest-sdk DYCOT_CACHE_DIR=/var/cache/dycot
RUN dycot doctor
EXPOSE 8080
VOLUME ["/data"]
ENTRYPOINT ["dycot", "serve", "--listen", "0.0.0.0:8080", "--tenants", "/etc/dycot/tenants.toml", "--data-dir", "/data"]
