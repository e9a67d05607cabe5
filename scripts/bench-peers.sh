#!/usr/bin/env bash
# Side by side: our NMPC tick and trainer next to their JAX and PyTorch peers (issue 15
# item 3), one thread each, on this machine; prints one markdown table and one JSON line.
#
#   scripts/bench-peers.sh [--quick] [--rounds R]
#
# - Makes (or reuses) a venv under target/peers-venv and installs pinned torch and jax[cpu]
#   from PyPI with pip, as any user would (torch from PyPI pulls the CUDA nvidia-* wheels,
#   several GB; the install time of each is printed). A peer that does not install (or takes
#   longer than PEERS_INSTALL_TIMEOUT seconds, default 900) is shown as "not installed" in the
#   table, never left out silently.
# - Builds nmpc-bench and train-bench in release (niced).
# - Each round runs, for h,j,N in (20,128,10) and (10,64,5): nmpc-bench --simd avx2, the
#   JAX-jit peer limited to AVX2 (XLA_FLAGS=--xla_cpu_max_isa=AVX2), nmpc-bench --simd auto,
#   the JAX-jit peer unrestricted, the PyTorch-eager peer (scripts/peers/tick_peer.py); then
#   train-bench (RAYON_NUM_THREADS=1) and the PyTorch training peer
#   (scripts/peers/train_peer.py) at b=256, h=20, j=128, N=10. Ratios are taken within a round
#   (absolute times drift on a shared machine); the table shows the median over rounds and
#   the range of the per-round ratios.
# - --quick: one round, fewer ticks and steps (a smoke run, not figures to quote).
# - Every measured process is pinned to one CPU (taskset -c PEERS_CPU, default the last one):
#   JAX-jit left free keeps a second thread busy (process CPU time 1.35x its wall time in
#   the measured ticks; tick_peer.py's cpu_per_wall) and runs slower than pinned.
#
# Environment: CARGO_TARGET_DIR (default ./target), PEERS_VENV (default target/peers-venv),
# PEERS_INSTALL_TIMEOUT (seconds per pip install, default 900), PEERS_OUT (directory for the raw
# lines, default target/bench-peers), PEERS_CPU (the CPU the runs are pinned to).
set -euo pipefail

ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$ROOT"

TORCH_PIN="torch==2.16.0"
JAX_PIN="jax[cpu]==0.10.2"

QUICK=0
ROUNDS=""
while [ $# -gt 0 ]; do
    case "$1" in
        --quick) QUICK=1 ;;
        --rounds)
            ROUNDS=${2:?--rounds needs a value}
            shift
            ;;
        -h | --help)
            awk 'NR > 1 && /^#/ { sub(/^# ?/, ""); print; next } NR > 1 { exit }' "$0"
            exit 0
            ;;
        *)
            echo "unknown argument $1 (see --help)" >&2
            exit 2
            ;;
    esac
    shift
done
if [ "$QUICK" = 1 ]; then
    : "${ROUNDS:=1}"
    TICKS=200 WARMUP=200 TORCH_TICKS=30 TORCH_WARMUP=5 STEPS=5
else
    : "${ROUNDS:=5}"
    TICKS=1000 WARMUP=200 TORCH_TICKS=300 TORCH_WARMUP=30 STEPS=40
fi

TD=${CARGO_TARGET_DIR:-$ROOT/target}
VENV=${PEERS_VENV:-$ROOT/target/peers-venv}
OUT=${PEERS_OUT:-$ROOT/target/bench-peers}
TIMEOUT=${PEERS_INSTALL_TIMEOUT:-900}
PIN_CPU=${PEERS_CPU:-$(($(nproc) - 1))}
mkdir -p "$OUT"
RAW="$OUT/raw.tsv"
LOG="$OUT/stderr.log"
: >"$RAW"
: >"$LOG"

say() { echo "bench-peers: $*" >&2; }

# --- the machine ----------------------------------------------------------------------
lscpu_field() { lscpu | sed -n "s/^$1:[[:space:]]*//p" | head -n1; }
CPU_MODEL=$(lscpu_field "Model name")
CPU_FAMILY=$(lscpu_field "CPU family")
CPU_COUNT=$(nproc)
FLAGS=$(lscpu_field "Flags")
has_flag() { if grep -qw "$1" <<<"$FLAGS"; then echo yes; else echo no; fi; }
AVX2=$(has_flag avx2)
AVX512F=$(has_flag avx512f)
DATE=$(date -u +%Y-%m-%dT%H:%MZ)
MACHINE="$CPU_MODEL (family $CPU_FAMILY), $CPU_COUNT CPUs, avx2 $AVX2, avx512f $AVX512F, $DATE"
command -v taskset >/dev/null || {
    echo "bench-peers: taskset (util-linux) is needed to pin the runs to one CPU" >&2
    exit 1
}
say "machine: $MACHINE"

# --- the venv and the peers -----------------------------------------------------------
if [ ! -x "$VENV/bin/python" ]; then
    say "creating the venv $VENV"
    python3 -m venv "$VENV"
fi
PY="$VENV/bin/python"
# name, pip requirement, module, version: sets <NAME>_STATUS (ok or "not installed ...") and
# <NAME>_INSTALL_S (seconds pip took, 0 when reused).
install_peer() {
    local name=$1 spec=$2 module=$3 version=$4 t0 rc
    if "$PY" -c "import $module, sys; sys.exit($module.__version__.split('+')[0] != '$version')" \
        2>/dev/null; then
        say "$name $version already in the venv"
        printf -v "${name}_STATUS" ok
        printf -v "${name}_INSTALL_S" 0
        return
    fi
    say "pip install $spec (timeout ${TIMEOUT}s) ..."
    t0=$(date +%s)
    rc=0
    timeout "$TIMEOUT" "$PY" -m pip install --progress-bar off "$spec" >>"$LOG" 2>&1 || rc=$?
    printf -v "${name}_INSTALL_S" %s "$(($(date +%s) - t0))"
    if [ "$rc" = 0 ] && "$PY" -c "import $module" 2>>"$LOG"; then
        printf -v "${name}_STATUS" ok
        say "$name installed in $(eval echo "\$${name}_INSTALL_S") s"
    else
        printf -v "${name}_STATUS" "not installed (pip rc %s)" "$rc"
        say "WARNING: $name did NOT install (pip rc $rc, see $LOG): its columns say 'not installed'"
    fi
}
install_peer JAX "$JAX_PIN" jax 0.10.2
install_peer TORCH "$TORCH_PIN" torch 2.16.0

# --- our binaries -----------------------------------------------------------------------
say "building nmpc-bench and train-bench (release, niced)"
CARGO_TARGET_DIR=$TD nice cargo build --release -p controller --bin nmpc-bench \
    --bin train-bench >>"$LOG" 2>&1 || {
    tail -n 30 "$LOG" >&2
    exit 1
}
NMPC="$TD/release/nmpc-bench"
TRAIN="$TD/release/train-bench"

# --- the runs -------------------------------------------------------------------------
# tag, command...: one JSON line of the command into $RAW as "round<TAB>tag<TAB>json".
record() {
    local tag=$1 line
    shift
    if line=$("$@" 2>>"$LOG" | grep '^{' | tail -n1) && [ -n "$line" ]; then
        printf '%s\t%s\t%s\n' "$ROUND" "$tag" "$line" >>"$RAW"
    else
        say "WARNING: $tag failed in round $ROUND (see $LOG)"
        printf '%s\t%s\t%s\n' "$ROUND" "$tag" '{"failed": true}' >>"$RAW"
    fi
}
ours_tick() { "$NMPC" --json --simd "$1" --only "$2" --ticks "$TICKS" --warmup "$WARMUP"; }
# h,j,N and XLA_FLAGS ("" for XLA's own choice of ISA).
jax_tick() {
    local h j n
    IFS=, read -r h j n <<<"$1"
    XLA_FLAGS=$2 "$PY" scripts/peers/tick_peer.py --framework jax --h "$h" --j "$j" --N "$n" \
        --ticks "$TICKS" --warmup "$WARMUP"
}
torch_tick() {
    local h j n
    IFS=, read -r h j n <<<"$1"
    "$PY" scripts/peers/tick_peer.py --framework torch --h "$h" --j "$j" --N "$n" \
        --ticks "$TORCH_TICKS" --warmup "$TORCH_WARMUP"
}

# From here on this shell and every run it starts stay on one CPU (the build above did not).
taskset -cp "$PIN_CPU" $$ >/dev/null
T_START=$(date +%s)
for ROUND in $(seq 1 "$ROUNDS"); do
    say "round $ROUND of $ROUNDS"
    for HJN in 20,128,10 10,64,5; do
        record "ours-avx2 $HJN" ours_tick avx2 "$HJN"
        if [ "$JAX_STATUS" = ok ]; then
            record "jax-avx2 $HJN" jax_tick "$HJN" --xla_cpu_max_isa=AVX2
        fi
        record "ours-auto $HJN" ours_tick auto "$HJN"
        if [ "$JAX_STATUS" = ok ]; then
            record "jax $HJN" jax_tick "$HJN" ""
        fi
        if [ "$TORCH_STATUS" = ok ]; then
            record "torch $HJN" torch_tick "$HJN"
        fi
    done
    record "ours-train 20,128,10" env RAYON_NUM_THREADS=1 "$TRAIN" --only 20,128,10 \
        --batch 256 --steps "$STEPS"
    if [ "$TORCH_STATUS" = ok ]; then
        record "torch-train 20,128,10" "$PY" scripts/peers/train_peer.py --h 20 --j 128 --N 10 \
            --batch 256 --steps "$STEPS"
    fi
done
RUN_S=$(($(date +%s) - T_START))

# --- the table and the JSON line ------------------------------------------------------
BP_MACHINE=$MACHINE BP_CPU=$PIN_CPU BP_JAX=$JAX_STATUS BP_TORCH=$TORCH_STATUS BP_JAX_S=$JAX_INSTALL_S \
    BP_TORCH_S=$TORCH_INSTALL_S BP_QUICK=$QUICK BP_ROUNDS=$ROUNDS BP_RUN_S=$RUN_S \
    python3 - "$RAW" <<'EOF'
import json, os, statistics, sys
E = os.environ

rows = {}
for line in open(sys.argv[1]):
    r, tag, js = line.rstrip("\n").split("\t", 2)
    rows.setdefault(tag, {})[int(r)] = json.loads(js)

machine = E["BP_MACHINE"]
status = {"jax": E["BP_JAX"], "torch": E["BP_TORCH"]}
install_s = {"jax": int(E["BP_JAX_S"]), "torch": int(E["BP_TORCH_S"])}
quick = E["BP_QUICK"] == "1"
rounds = int(E["BP_ROUNDS"])
run_s = int(E["BP_RUN_S"])

def med(tag, key):
    v = [d[key] for d in rows.get(tag, {}).values() if key in d]
    return statistics.median(v) if v else None

def ratios(num, den, key):
    a, b = rows.get(num, {}), rows.get(den, {})
    v = [a[r][key] / b[r][key] for r in a if r in b and key in a[r] and key in b[r]]
    return v

def fmt_ms(tag, peer):
    if peer and status[peer] != "ok":
        return "not installed"
    m, p = med(tag, "tick_ms_median"), med(tag, "tick_ms_p99")
    if m is None:
        return "failed"
    return f"{m:.3f} ({p:.3f})"

def fmt_ratio(v):
    if not v:
        return "–"
    lo, hi, mid = min(v), max(v), statistics.median(v)
    return f"{mid:.2f}×" if len(v) == 1 else f"{mid:.2f}× ({lo:.2f}–{hi:.2f})"

print()
print(f"Machine: {machine}. One thread each, pinned to CPU {E['BP_CPU']}; {rounds} round(s)" + (" (--quick: a smoke run)" if quick else "") + ".")
print()
print("| h, j, N | path | ours tick ms median (p99) | JAX-jit tick | JAX / ours | PyTorch eager tick | PyTorch / ours |")
print("|---|---|---|---|---|---|---|")
out = {"machine": machine, "pinned_cpu": int(E["BP_CPU"]), "quick": quick, "rounds": rounds, "peers": status,
       "install_s": install_s, "tick": [], "train": None}
for hjn in ("20,128,10", "10,64,5"):
    for path, jtag in (("avx2", "jax-avx2"), ("auto", "jax")):
        ours = f"ours-{path} {hjn}"
        jt, tt = f"{jtag} {hjn}", f"torch {hjn}"
        jr = ratios(jt, ours, "tick_ms_median")
        tr = ratios(tt, ours, "tick_ms_median")
        jlabel = "JAX AVX2-limited" if path == "avx2" else "JAX"
        simd = next((d.get("simd") for d in rows.get(ours, {}).values() if "simd" in d), None)
        plabel = ("avx2 (JAX: max ISA AVX2)" if path == "avx2"
                  else f"auto = {simd} (JAX: unrestricted)")
        print(f"| {hjn.replace(',', ', ')} | {plabel} | {fmt_ms(ours, None)} | "
              f"{fmt_ms(jt, 'jax')} | {fmt_ratio(jr) if status['jax'] == 'ok' else '–'} | "
              f"{fmt_ms(tt, 'torch')} | {fmt_ratio(tr) if status['torch'] == 'ok' else '–'} |")
        out["tick"].append({
            "h_j_N": hjn, "path": path, "simd": simd,
            "ours_tick_ms_median": med(ours, "tick_ms_median"),
            "ours_tick_ms_p99": med(ours, "tick_ms_p99"),
            "ours_online_ms_median": med(ours, "online_ms_median"),
            "jax": jlabel, "jax_tick_ms_median": med(jt, "tick_ms_median"),
            "jax_tick_ms_p99": med(jt, "tick_ms_p99"),
            "jax_cpu_per_wall": med(jt, "cpu_per_wall"),
            "jax_over_ours": [round(x, 3) for x in jr],
            "torch_tick_ms_median": med(tt, "tick_ms_median"),
            "torch_cpu_per_wall": med(tt, "cpu_per_wall"),
            "torch_over_ours": [round(x, 3) for x in tr],
            "peak_gflops": med(ours, "peak_gflops"),
        })
print()
print("| training b=256, h=20, j=128, N=10, Adam | ours (candle, RAYON_NUM_THREADS=1) samples/s | PyTorch eager samples/s | ours / PyTorch |")
print("|---|---|---|---|")
ot, pt = "ours-train 20,128,10", "torch-train 20,128,10"
o, p = med(ot, "samples_per_s"), med(pt, "samples_per_s")
rr = ratios(ot, pt, "samples_per_s")
ps = "not installed" if status["torch"] != "ok" else (f"{p:.0f}" if p is not None else "failed")
os_ = f"{o:.0f}" if o is not None else "failed"
print(f"| one Adam step | {os_} | {ps} | {fmt_ratio(rr) if status['torch'] == 'ok' else '–'} |")
out["train"] = {"ours_samples_per_s": o, "torch_samples_per_s": p,
                "torch_cpu_per_wall": med(pt, "cpu_per_wall"),
                "ours_over_torch": [round(x, 3) for x in rr]}
print()
# The targets of issue 15, judged on the medians over rounds (ratios: median of the rounds).
t = out["tick"][0]
def verdict(ok):
    return "n/a" if ok is None else ("met" if ok else "NOT met")
m, p99 = t["ours_tick_ms_median"], t["ours_tick_ms_p99"]
jm = statistics.median(t["jax_over_ours"]) if t["jax_over_ours"] else None
tm = statistics.median(out["train"]["ours_over_torch"]) if out["train"]["ours_over_torch"] else None
targets = [
    ("tick median <= 0.5 ms (h20 j128 N10, avx2)", m, None if m is None else m <= 0.5),
    ("tick p99 <= 0.8 ms (h20 j128 N10, avx2)", p99, None if p99 is None else p99 <= 0.8),
    (">= 3x JAX-jit AVX2-limited (h20 j128 N10)", jm, None if jm is None else jm >= 3.0),
    (">= 2x PyTorch training samples/s", tm, None if tm is None else tm >= 2.0),
]
print("Issue 15 targets: " + "; ".join(
    f"{name}: {'–' if v is None else f'{v:.3g}'} {verdict(ok)}" for name, v, ok in targets) + ".")
out["targets"] = {name: {"value": v, "met": ok} for name, v, ok in targets}
print()
vers = sorted({d["peer"] for t in rows.values() for d in t.values() if "peer" in d})
print("Peers: " + (", ".join(vers) if vers else "none") + "; "
      + "; ".join(f"{k} {v}" + (f" (pip {install_s[k]} s)" if install_s[k] else "")
                  for k, v in status.items()) + f". Runs took {run_s} s.")
print()
out["peer_versions"] = vers
out["run_s"] = run_s
print(json.dumps(out))
EOF
