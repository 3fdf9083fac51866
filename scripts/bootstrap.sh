#!/usr/bin/env bash
# Installs what DyCoT-RE needs and is missing, and nothing else. Safe to run again.
#   - cargo (the host toolchain) must already exist;
#   - a rustc whose sysroot has the wasm32-unknown-unknown std (probed like the engine does:
#     $DYCOT_WASM_RUSTC, rustup's, PATH, Debian's), else Debian's rustc + libstd-rust-dev-wasm32;
#   - node + npm, else Debian's;
#   - the AssemblyScript compiler, project-local, at the version pinned by the lockfile.
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
log() { echo "[bootstrap] $*" >&2; }

as_root() {
  if [ "$(id -u)" = 0 ]; then "$@"
  elif command -v sudo >/dev/null 2>&1; then sudo "$@"
  else log "root is needed for: $*"; return 1
  fi
}
apt_updated=0
apt_install() {
  if [ "$apt_updated" = 0 ]; then as_root apt-get update -qq; apt_updated=1; fi
  DEBIAN_FRONTEND=noninteractive as_root apt-get install -y -qq "$@" >/dev/null
}

has_wasm_std() {
  local rc=$1 sysroot
  [ -n "$rc" ] && [ -x "$rc" ] || return 1
  sysroot=$("$rc" --print sysroot 2>/dev/null) || return 1
  compgen -G "$sysroot/lib/rustlib/wasm32-unknown-unknown/lib/libstd-*" >/dev/null
}
wasm_rustc() {
  local c
  for c in "${DYCOT_WASM_RUSTC:-}" "$(rustup which rustc 2>/dev/null || true)" "$(command -v rustc 2>/dev/null || true)" /usr/bin/rustc; do
    if has_wasm_std "$c"; then echo "$c"; return 0; fi
  done
  return 1
}

if ! command -v cargo >/dev/null 2>&1; then
  log "cargo is not installed; install Rust first (https://rustup.rs)"; exit 1
fi

if ! rc=$(wasm_rustc); then
  log "no rustc with the wasm32 standard library; installing Debian's rustc + libstd-rust-dev-wasm32"
  apt_install rustc libstd-rust-dev-wasm32
  rc=$(wasm_rustc) || { log "still no wasm-capable rustc after installing"; exit 1; }
fi

if ! command -v node >/dev/null 2>&1 || ! command -v npm >/dev/null 2>&1; then
  log "installing node and npm"
  apt_install nodejs npm
fi

asc_dir="$root/guest-sdk/assemblyscript"
want=$(node -p "require('$asc_dir/package-lock.json').packages['node_modules/assemblyscript'].version")
have=$(node -p "require('$asc_dir/node_modules/assemblyscript/package.json').version" 2>/dev/null || echo none)
if [ "$want" != "$have" ]; then
  log "installing the AssemblyScript compiler $want (project-local)"
  npm ci --prefix "$asc_dir" --no-audit --no-fund --loglevel=error >/dev/null
fi
log "ready: wasm rustc $rc, asc $want"
