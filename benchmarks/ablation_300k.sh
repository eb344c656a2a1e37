#!/usr/bin/env bash
# The learning-quality ablation (issue 8): each lever alone on the paper's settings, then their
# combination, at 300k env steps through the comparison harness (rl_zoo3.train; 10 deterministic
# eval episodes every 20k steps). Every column spells out its settings with -params, so the table
# does not depend on what hyperparams/anq.yml holds. Resumable: rerun it and finished jobs are kept.
#
#   bash benchmarks/ablation_300k.sh              # seeds 0 1 2, one seed of every column after another
#   SEEDS="0" bash benchmarks/ablation_300k.sh    # a first pass
#
# Columns: paper = the paper's settings (a phase every 40k steps, memory 500k, 100 encoder
# minibatches per phase); tf10k = a phase every 10k steps; traj = q_lower_bound "trajectory";
# decay = noise_std 0.1 decayed linearly to 0 over the budget; combo = all three; faiss40 = the
# paper's settings with FAISS's default build (efConstruction 40) and the plain HNSW search of every
# s_t+1 (the speed work's result-changing defaults switched off, issue 6); online = online_writes
# (each finished episode valued by its return and inserted into the index at once). On
# InvertedPendulum-v4: paper, online, small = the small-task preset of hyperparams/anq.yml (a phase
# every 2k steps, memory 100k, 50 minibatches), and small-traj / small-faiss40 / small-online on it.
# RUNS and OUT move the run and result folders (defaults logs/ablation, results/ablation).
set -euo pipefail
PY=${PYTHON:-python}
SEEDS=${SEEDS:-"0 1 2"}
common=(--n-timesteps 300000 --eval-freq 20000 --runs "${RUNS:-logs/ablation}" --out "${OUT:-results/ablation}")
TRAJ="q_lower_bound:'trajectory'"
DECAY="noise_std_final:0.0"
FAISS40="ef_construction:40 search_from_successor:False"
ONLINE="online_writes:True"

column() {  # column LABEL KEY:VALUE...  ->  LABEL:KEY:VALUE per setting
    local label=$1; shift
    for kv in "$@"; do printf '%s:%s\n' "$label" "$kv"; done
}
paper() { column "$1" train_freq:40000 buffer_size:500000 gradient_steps:100 "${@:2}"; }
small() { column "$1" train_freq:2000 buffer_size:100000 gradient_steps:50 "${@:2}"; }

LOCO=(--envs Hopper-v4 HalfCheetah-v4 --algos paper tf10k traj decay combo faiss40 online)
IP=(--envs InvertedPendulum-v4 --algos paper small small-traj small-faiss40 online small-online)
# One seed at a time, so that a partial sweep has every column; then one table over all seeds.
for seed in $SEEDS ""; do
    if [ -z "$seed" ]; then report=(--report-only --seeds $SEEDS); else report=(--seeds "$seed"); fi
    # shellcheck disable=SC2046
    $PY -m benchmarks.compare "${LOCO[@]}" "${report[@]}" "${common[@]}" \
        --variant paper=anq tf10k=anq traj=anq decay=anq combo=anq faiss40=anq online=anq \
        --hyperparams $(paper paper) \
            $(column tf10k train_freq:10000 buffer_size:500000 gradient_steps:100) \
            $(paper traj "$TRAJ") $(paper decay "$DECAY") \
            $(column combo train_freq:10000 buffer_size:500000 gradient_steps:100 "$TRAJ" "$DECAY") \
            $(paper faiss40 $FAISS40) $(paper online $ONLINE)
    # shellcheck disable=SC2046
    $PY -m benchmarks.compare "${IP[@]}" "${report[@]}" "${common[@]}" \
        --variant paper=anq small=anq small-traj=anq small-faiss40=anq online=anq small-online=anq \
        --hyperparams $(paper paper) $(small small) $(small small-traj "$TRAJ") $(small small-faiss40 $FAISS40) \
            $(paper online $ONLINE) $(small small-online $ONLINE)
done
