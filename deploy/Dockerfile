# dycot serve in a container, and (stages ray-worker, ray-worker-prebuilt) the image of a Ray
# cluster that runs `dycot run --executor ray`'s trainings (docs/ray.md). From the repository
# root, with Docker or Podman:
#
#   docker build -f deploy/Dockerfile -t localhost/dycot-serve .
#       compiles dycot inside the image (stage `build`, a Rust image), then the runtime;
#   podman build -f deploy/Dockerfile --target prebuilt --build-arg DYCOT_BIN=target/release/dycot \
#       -t localhost/dycot-serve .
#       copies a dycot you built (`cargo build --release --bin dycot`) into the runtime.
#
# The runtime is Debian with the compilers reward snippets need at run time: Debian's rustc
# (a plain executable, not a rustup proxy) with the wasm32 standard library and its linker
# (`rust-lld`, from lld), and node with the
# project's pinned AssemblyScript compiler. The compiler jail needs Landlock (Linux 5.13+;
# nothing else, no --privileged). It cuts each compiler's network with a network namespace,
# made inside a new user namespace when the container may not make one itself: Podman's default
# seccomp profile allows that; Docker's and Kubernetes' RuntimeDefault profiles refuse
# unshare(2), and the jail then cuts TCP with Landlock alone (ABI 4+, Linux 6.7+), which
# `dycot doctor --for serve` reports. `dycot doctor --for serve` below fails the build where
# the jail cannot run at all.
ARG DEBIAN=debian:bookworm-slim
ARG RUST=rust:1-bookworm

FROM ${DEBIAN} AS runtime
RUN apt-get update \
    && apt-get install -y --no-install-recommends rustc libstd-rust-dev-wasm32 lld nodejs ca-certificates \
    && rm -rf /var/lib/apt/lists/*
ENV DYCOT_GUEST_SDK=/opt/dycot/guest-sdk DYCOT_CACHE_DIR=/var/cache/dycot DYCOT_WASM_RUSTC=/usr/bin/rustc
EXPOSE 8080
VOLUME ["/data"]
ENTRYPOINT ["dycot", "serve", "--listen", "0.0.0.0:8080", "--tenants", "/etc/dycot/tenants.toml", "--data-dir", "/data", "--log-format", "json"]

# A dycot built outside the image, with the guest SDK as `bash scripts/bootstrap.sh` left it
# (the pinned AssemblyScript compiler in guest-sdk/assemblyscript/node_modules).
FROM runtime AS prebuilt
ARG DYCOT_BIN=target/release/dycot
COPY guest-sdk /opt/dycot/guest-sdk
COPY ${DYCOT_BIN} /usr/local/bin/dycot
RUN chmod -R a+rX /opt/dycot && dycot doctor --for serve

# dycot and the AssemblyScript compiler installed inside the image.
FROM ${RUST} AS build
RUN apt-get update && apt-get install -y --no-install-recommends cmake clang libclang-dev nodejs npm \
    && rm -rf /var/lib/apt/lists/*
WORKDIR /src
COPY . .
RUN npm ci --prefix guest-sdk/assemblyscript --no-audit --no-fund --loglevel=error \
    && cargo build --release --locked --bin dycot

FROM runtime AS serve
COPY --from=build /src/guest-sdk /opt/dycot/guest-sdk
COPY --from=build /src/target/release/dycot /usr/local/bin/dycot
RUN chmod -R a+rX /opt/dycot && dycot doctor --for serve

# A Ray node for `dycot run --executor ray` (docs/ray.md): Ray at the version the tests pin,
# and the dycot binary; no compiler and no snippet source (the host ships compiled, validated
# modules, and `dycot worker` validates them again before running one).
FROM ${DEBIAN} AS ray-base
RUN apt-get update \
    && apt-get install -y --no-install-recommends python3 python3-venv ca-certificates \
    && rm -rf /var/lib/apt/lists/* \
    && python3 -m venv /opt/ray \
    && /opt/ray/bin/pip install --no-cache-dir "ray[default]==2.61.0"
ENV PATH=/opt/ray/bin:$PATH RAY_USAGE_STATS_ENABLED=0
ENTRYPOINT []

FROM ray-base AS ray-worker-prebuilt
ARG DYCOT_BIN=target/release/dycot
COPY ${DYCOT_BIN} /usr/local/bin/dycot

FROM ray-base AS ray-worker
COPY --from=build /src/target/release/dycot /usr/local/bin/dycot
