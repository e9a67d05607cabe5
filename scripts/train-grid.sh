#!/usr/bin/env bash
# The (h, N) grid of the paper's second table (issue 6): every model from scratch on the same
# collect logs, with the same seed and the same wall-clock budget, for `gateway eval --grid`.
#
#   scripts/train-grid.sh DATA_DIR OUT_DIR [BUDGET]      (BUDGET: e.g. 7m, the default)
#   cargo run --release -p gateway -- eval --model configs/models --grid OUT_DIR
#
# Uses `cargo run --release -p gateway`; one candle thread per model (sequential).
set -euo pipefail
data=${1:?usage: train-grid.sh DATA_DIR OUT_DIR [BUDGET]}
out=${2:?usage: train-grid.sh DATA_DIR OUT_DIR [BUDGET]}
budget=${3:-7m}
cd "$(dirname "$0")/.."
cargo build --release -p gateway --bin gateway
for hn in "10 5" "10 10" "10 20" "20 5" "20 10" "20 20"; do
  set -- $hn
  echo "==> h=$1 N=$2 ($budget)"
  cargo run --release -q -p gateway --bin gateway -- train --logs "$data" --out "$out/h$1-N$2" --h "$1" --N "$2" --j 128 \
    --steps 100000 --time-limit "$budget" --eval-every 250 --patience 0 --baseline-steps 0 --quiet
done
