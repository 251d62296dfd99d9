#!/usr/bin/env bash
# The side-by-side benchmark of issue #7: every stage of crates/skillrl/benches/stages.rs (ours)
# and of bench/peer/peer.py (PyTorch, CPU) at the same shapes, with the same thread count, the two
# sides interleaved stage by stage (and their order alternated), then one markdown table.
#
#   scripts/bench/peer.sh [STAGE...]      (every stage by default)
#
# Two rows set the stages against this machine: `matmul_1024`, one large product through each
# side's matmul library (the best rate either reaches here), and `fma_peak` (ours only, not a
# table row): multiply-adds in registers on every thread, this CPU's limit, against which the
# table gives each side's share.
#
# Environment: THREADS (2), REPS (10 timed calls per stage and side, after WARMUP = 2 untimed
# ones; DECISION_REPS = 200 and 20 for policy_decision_1, see below), CARGO_TARGET_DIR. Creates the peer's venv on first use (bench/peer/setup.sh). The raw
# JSON lines go to stderr as they arrive, the table to stdout. The machine's load (uptime) is
# printed before and after: other jobs on the machine skew both sides.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)"
cd "$root"
threads="${THREADS:-2}"
reps="${REPS:-10}"
warmup="${WARMUP:-2}"
# One count for every pool: rayon (burn flex, gemm), OpenMP and MKL (torch; peer.py also calls
# torch.set_num_threads with it and keeps one inter-op thread).
export RAYON_NUM_THREADS="$threads" OMP_NUM_THREADS="$threads" MKL_NUM_THREADS="$threads"
# OpenMP's threads spin at every barrier by default; with any other job on the machine one of
# them is descheduled and torch's steps took 2-20x longer (measured on the 2-core build machine),
# which measures the neighbour, not torch. Passive waiting sleeps instead, as rayon's idle
# threads do. Set OMP_WAIT_POLICY=ACTIVE to measure torch's default on a quiet machine.
export OMP_WAIT_POLICY="${OMP_WAIT_POLICY:-PASSIVE}"

peer_python="$root/bench/peer/.venv/bin/python"
[ -x "$peer_python" ] || "$root/bench/peer/setup.sh" >&2
ours="$(cargo bench -p skillrl --bench stages --no-run --message-format=json \
    | python3 -c 'import json, sys
for line in sys.stdin:
    m = json.loads(line)
    if m.get("reason") == "compiler-artifact" and m["target"]["name"] == "stages" and m.get("executable"):
        print(m["executable"])')"

if [ "$#" -gt 0 ]; then
    stages=("$@")
else
    stages=(vae_step prior_step_b32 prior_step_b128 sample_ddpm105 sample_ddim10 q_step policy_decision policy_decision_1 matmul_1024 fma_peak)
fi
raw="$(mktemp)"
trap 'rm -f "$raw"' EXIT
# One episode's decision is a latency of a few milliseconds, which on the 2-vCPU VM depends on
# whether the second core has just been busy: its first few dozen calls in a process run up to
# twice as slow, for both sides. It is timed back to back over at least DECISION_REPS calls
# (200) after at least 20 warm-up calls, so that the median is the steady state.
decision_reps="${DECISION_REPS:-200}"
reps_of() { if [ "$1" = policy_decision_1 ] && (( reps < decision_reps )); then echo "$decision_reps"; else echo "$reps"; fi; }
warmup_of() { if [ "$1" = policy_decision_1 ] && (( warmup < 20 )); then echo 20; else echo "$warmup"; fi; }
run_ours() { "$ours" --stage "$1" --reps "$(reps_of "$1")" --warmup "$(warmup_of "$1")"; }
run_peer() { "$peer_python" bench/peer/peer.py --stage "$1" --reps "$(reps_of "$1")" --warmup "$(warmup_of "$1")" --threads "$threads"; }
load_before="$(uptime)"
for i in "${!stages[@]}"; do
    s="${stages[$i]}"
    if [ "$s" = fma_peak ]; then
        # This CPU's limit, not a stage of either side: measured once.
        order=(run_ours)
    elif (( i % 2 == 0 )); then order=(run_ours run_peer); else order=(run_peer run_ours); fi
    for side in "${order[@]}"; do
        "$side" "$s" | tee -a "$raw" >&2
    done
done
load_after="$(uptime)"

echo "Threads $threads per side (OMP_WAIT_POLICY=$OMP_WAIT_POLICY); median of $reps calls after $warmup warm-up calls ($(reps_of policy_decision_1) after $(warmup_of policy_decision_1) for policy_decision_1); $(nproc) CPUs: $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | xargs)."
echo "Load before: $load_before"
echo "Load after:  $load_after"
echo
python3 bench/peer/table.py "$raw"
