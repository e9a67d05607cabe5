#!/usr/bin/env bash
# The whole test suite, from a fresh Debian machine of this kind to a verdict.
#   1. installs what the tests need (apt packages, only where missing);
#   2. cargo fmt --check, clippy with -D warnings, cargo test --workspace;
#   3. the vcan suite on real SocketCAN (host vcan, else inside User-Mode Linux).
# Any failure stops the script with a non-zero status.
set -euo pipefail
cd "$(dirname "$0")/.."

step() { printf '\n==> %s\n' "$*"; }
t_all=$(date +%s)
# A one-shot build gains nothing from incremental caches (1.2 GB of target/ on a clean clone),
# and CI disks can be small.
export CARGO_INCREMENTAL="${CARGO_INCREMENTAL:-0}"

need=()
for p in user-mode-linux kmod iproute2 can-utils gcc libc6-dev fonts-dejavu-core cmake g++ python3-venv; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q 'install ok installed' || need+=("$p")
done
if [ "${#need[@]}" -gt 0 ]; then
  step "installing ${need[*]}"
  SUDO=""
  [ "$(id -u)" -eq 0 ] || SUDO="sudo"
  $SUDO env DEBIAN_FRONTEND=noninteractive apt-get update -qq
  $SUDO env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${need[@]}"
else
  step "apt packages present: user-mode-linux kmod iproute2 can-utils gcc libc6-dev fonts-dejavu-core cmake g++ python3-venv"
fi

step "free disk: $(df -h --output=avail . | tail -1 | tr -d ' ') (a clean run fills target/ with about 3.6 GB)"

step "cargo fmt --check"
cargo fmt --all --check

step "cargo clippy --workspace --all-targets -- -D warnings"
cargo clippy --workspace --all-targets -- -D warnings

step "cargo test --workspace"
cargo test --workspace

step "vcan suite (vcan-runner)"
cargo run --release -p vcan_tests --bin vcan-runner -- --release

step "target/ is $(du -sh "${CARGO_TARGET_DIR:-target}" | cut -f1)"
step "all green in $(( $(date +%s) - t_all )) s"
