#!/usr/bin/env bash
# The learning-quality ablation (issue 8): each lever alone on the paper's settings, then their
# combination, at 300k env steps through the comparison harness (rl_zoo3.train; 10 deterministic
# eval episodes every 20k steps, every 10k on InvertedPendulum-v4 as in the PPO comparison).
# Every column is the paper preset (`-conf paper`, hyperparams/anq_paper.yml) plus its own -params,
# so the table does not depend on the tuned defaults of hyperparams/anq.yml. Resumable: rerun it and
# finished jobs are kept. (The runs in results/ablation were made before `--conf` existed, at commit
# 2f3ded5, whose anq.yml entries for these three tasks held the paper's settings, the same as
# anq_paper.yml; rerunning this script now reruns them under `-conf paper`, moving the old aside.)
#
#   bash benchmarks/ablation_300k.sh                      # seeds 0 1 2, every column, one seed after another
#   SEEDS="1" LOCO="paper tf10k" IP="small" bash benchmarks/ablation_300k.sh   # some columns only
#   SEEDS="1" LOCO_ENVS="Hopper-v4" LOCO="faiss40" IP="" bash benchmarks/ablation_300k.sh
#   REPORT=1 bash benchmarks/ablation_300k.sh             # only rebuild the tables from the runs
#
# Columns (each "paper + one lever" unless it says otherwise):
#   paper    the paper's settings: a phase every 40k steps, memory 500k, 100 encoder minibatches/phase
#   tf10k    a phase every 10k steps
#   traj     q_lower_bound "trajectory" (q >= the return along the row's own stored trajectory)
#   decay    noise_std 0.1 decayed linearly to 0 over the budget (noise_std_final 0)
#   online   online_writes (each finished episode valued by its return and indexed at once)
#   faiss40  FAISS's default build (efConstruction 40) and the plain HNSW search of every s_t+1: the
#            speed work's result-changing defaults switched off (issue 6)
#   combo    tf10k + traj + decay
#   tf10k-online  tf10k + online
#   combo-g999    combo with gamma 0.999 (the zoo's PPO setting for Hopper): standing still for 1000
#            steps (return 1000) is worth less than a 135-step forward dive (about 320) at gamma 0.99
#            once discounted (100 against 178); at gamma 0.999 it is worth more (632 against 303)
#   combo-min     combo with q_aggregation "min": v(s_t+1) is the lowest q among its neighbours, not
#            their mean (on Hopper the mean leaves q about 44 one step before a fall whose return is 5)
#   combo-norm    combo with normalize_observations (the Sim-Encoder's inputs standardised by the
#            memory's mean and std: in the Hopper memory the velocities' std is 0.5-2.7, the positions' 0.08-0.37)
#   combo-noise3  combo with noise_std 0.3 (still decayed to 0): more exploration early
#   combo-r80     combo with a radius cut-off: neighbours of s_t+1 with cosine similarity < 0.8 are left
#            out of v(s_t+1) (min_similarity 0.8, unknown_value "ignore")
#   combo-opt80   combo with optimism for them instead (unknown_value "max": they count at the highest
#            q in memory, C-PACE-style directed exploration)
#   combo-soft5   combo with Boltzmann exploration: while collecting, the neighbour is drawn by a
#            softmax over q with temperature 5 (softmax_temperature 5; Hopper's ten neighbours span
#            about 24 in q) instead of the argmax, then the noise as usual; evaluation keeps the argmax
#   combo-idw     combo with distance-weighted averaging in eq. (6): each neighbour of s_t+1 weighs
#            1 / (d**2 + 0.01), NEC's kernel on the unit-norm embeddings (neighbor_weighting
#            "inverse_distance", kernel_delta 0.01), instead of the plain mean
#   combo-norm-idw  combo-norm with that weighting (the HalfCheetah entry of anq.yml plus it)
#   combo-idw-d01, combo-norm-idw-d01  the same with kernel_delta 0.1: the exact duplicate weighs 10,
#            a neighbour at cosine 0.9 about 3.3, at 0.8 about 2 (closer to the plain mean)
#   small    (InvertedPendulum) the small-task preset of hyperparams/anq.yml: a phase every 2k steps,
#            memory 100k, 50 minibatches; small-traj / small-faiss40 / small-online / small-decay add
#            one lever to it
# RUNS and OUT move the run and result folders (defaults logs/ablation, results/ablation); JOBS sets
# how many jobs run at once (default: the number of cores).
set -euo pipefail
PY=${PYTHON:-python}
SEEDS=${SEEDS:-"0 1 2"}
LOCO=${LOCO-"paper tf10k traj decay online faiss40 combo tf10k-online combo-g999 combo-min combo-norm combo-noise3 combo-r80 combo-opt80 combo-soft5 combo-idw combo-norm-idw combo-idw-d01 combo-norm-idw-d01"}
IP=${IP-"paper online small small-traj small-faiss40 small-online small-decay"}
LOCO_ENVS=${LOCO_ENVS:-"Hopper-v4 HalfCheetah-v4"}
common=(--n-timesteps 300000 --conf anq=paper --runs "${RUNS:-logs/ablation}" --out "${OUT:-results/ablation}")

settings() {  # the -params of one column
    local paper="train_freq:40000 buffer_size:500000 gradient_steps:100"
    local small="train_freq:2000 buffer_size:100000 gradient_steps:50"
    local tf10k="train_freq:10000 buffer_size:500000 gradient_steps:100"
    local traj="q_lower_bound:'trajectory'" decay="noise_std_final:0.0" online="online_writes:True"
    local faiss40="ef_construction:40 search_from_successor:False"
    local combo="$tf10k $traj $decay"
    case $1 in
        paper) echo "$paper" ;;
        tf10k) echo "$tf10k" ;;
        traj) echo "$paper $traj" ;;
        decay) echo "$paper $decay" ;;
        online) echo "$paper $online" ;;
        faiss40) echo "$paper $faiss40" ;;
        combo) echo "$combo" ;;
        tf10k-online) echo "$tf10k $online" ;;
        combo-g999) echo "$combo gamma:0.999" ;;
        combo-min) echo "$combo q_aggregation:'min'" ;;
        combo-norm) echo "$combo normalize_observations:True" ;;
        combo-noise3) echo "$combo noise_std:0.3" ;;
        combo-r80) echo "$combo min_similarity:0.8" ;;
        combo-opt80) echo "$combo min_similarity:0.8 unknown_value:'max'" ;;
        combo-soft5) echo "$combo softmax_temperature:5.0" ;;
        combo-idw) echo "$combo neighbor_weighting:'inverse_distance' kernel_delta:0.01" ;;
        combo-idw-d01) echo "$combo neighbor_weighting:'inverse_distance' kernel_delta:0.1" ;;
        combo-norm-idw-d01) echo "$combo normalize_observations:True neighbor_weighting:'inverse_distance' kernel_delta:0.1" ;;
        combo-norm-idw) echo "$combo normalize_observations:True neighbor_weighting:'inverse_distance' kernel_delta:0.01" ;;
        small) echo "$small" ;;
        small-traj) echo "$small $traj" ;;
        small-faiss40) echo "$small $faiss40" ;;
        small-online) echo "$small $online" ;;
        small-decay) echo "$small $decay" ;;
        *) echo "unknown column $1" >&2; exit 2 ;;
    esac
}

sweep() {  # sweep "ENVS" "COLUMNS" EXTRA-ARGS...
    local envs=$1 columns=$2; shift 2
    [ -n "$columns" ] || return 0
    local variants=() params=()
    for c in $columns; do
        variants+=("$c=anq")
        for kv in $(settings "$c"); do params+=("$c:$kv"); done
    done
    # shellcheck disable=SC2086
    $PY -m benchmarks.compare --envs $envs --algos $columns --variant "${variants[@]}" --hyperparams "${params[@]}" \
        "${common[@]}" ${JOBS:+--jobs "$JOBS"} "$@"
}

if [ -n "${REPORT:-}" ]; then
    # shellcheck disable=SC2086
    sweep "$LOCO_ENVS" "$LOCO" --eval-freq 20000 --seeds $SEEDS --report-only
    # shellcheck disable=SC2086
    sweep "InvertedPendulum-v4" "$IP" --eval-freq 10000 --seeds $SEEDS --report-only
    exit 0
fi
# One seed at a time, so that a partial sweep has every column.
for seed in $SEEDS; do
    sweep "$LOCO_ENVS" "$LOCO" --eval-freq 20000 --seeds "$seed"
    sweep "InvertedPendulum-v4" "$IP" --eval-freq 10000 --seeds "$seed"
done
