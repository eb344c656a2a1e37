#!/usr/bin/env bash
# The learning-quality ablation (issue 8): each lever alone on the paper's settings, then their
# combination, at 300k env steps through the comparison harness (rl_zoo3.train; 10 deterministic
# eval episodes every 20k steps, every 10k on InvertedPendulum-v4 as in the PPO comparison).
# Every column is the paper preset (`-conf paper`, hyperparams/anq_paper.yml) plus its own -params,
# so the table does not depend on the tuned defaults of hyperparams/anq.yml. Resumable: rerun it and
# finished jobs are kept. (The published columns, docs/results.md, were run before `--conf` existed,
# at commit 2f3ded5, whose anq.yml entries for these three tasks held the paper's settings, the same
# as anq_paper.yml; their run folders are in the history at 112c2db, results/ablation.)
#
#   bash research/ablation_300k.sh                      # seeds 0 1 2, every column, one seed after another
#   SEEDS="1" LOCO="paper tf10k" IP="small" bash research/ablation_300k.sh   # some columns only
#   SEEDS="1" LOCO_ENVS="Hopper-v4" LOCO="combo-norm" IP="" bash research/ablation_300k.sh
#   REPORT=1 bash research/ablation_300k.sh             # only rebuild the tables from the runs
#
# Columns (each "paper + one lever" unless it says otherwise):
#   paper    the paper's settings: a phase every 40k steps, memory 500k, 100 encoder minibatches/phase
#   tf10k    a phase every 10k steps
#   traj     q_lower_bound "trajectory" (q >= the return along the row's own stored trajectory)
#   decay    noise_std 0.1 decayed linearly to 0 over the budget (noise_std_final 0)
#   combo    tf10k + traj + decay
#   combo-g999    combo with gamma 0.999 (the zoo's PPO setting for Hopper): standing still for 1000
#            steps (return 1000) is worth less than a 135-step forward dive (about 320) at gamma 0.99
#            once discounted (100 against 178); at gamma 0.999 it is worth more (632 against 303)
#   combo-norm    combo with normalize_observations (the Sim-Encoder's inputs standardised by the
#            memory's mean and std: in the Hopper memory the velocities' std is 0.5-2.7, the positions' 0.08-0.37)
#   combo-noise3  combo with noise_std 0.3 (still decayed to 0): more exploration early
#   small    (InvertedPendulum) the small-task preset of hyperparams/anq.yml: a phase every 2k steps,
#            memory 100k, 50 minibatches; small-traj / small-decay add
#            one lever to it
# Columns of levers removed in sb3-anq 0.2 because they measured no gain (online, faiss40, tf10k-online,
# combo-min, combo-r80, combo-opt80, combo-soft5, combo-idw*, small-online, small-faiss40) ran at
# commit e734266 (sb3-anq 0.1): check it out to rerun them. Their rows stay in docs/results.md.
# RUNS and OUT move the run and result folders (defaults logs/ablation, results/ablation); JOBS sets
# how many jobs run at once (default: the number of cores).
set -euo pipefail
PY=${PYTHON:-python}
SEEDS=${SEEDS:-"0 1 2"}
LOCO=${LOCO-"paper tf10k traj decay combo combo-g999 combo-norm combo-noise3"}
IP=${IP-"paper small small-traj small-decay"}
LOCO_ENVS=${LOCO_ENVS:-"Hopper-v4 HalfCheetah-v4"}
common=(--n-timesteps 300000 --conf anq=paper --runs "${RUNS:-logs/ablation}" --out "${OUT:-results/ablation}")

settings() {  # the -params of one column
    local paper="train_freq:40000 buffer_size:500000 gradient_steps:100"
    local small="train_freq:2000 buffer_size:100000 gradient_steps:50"
    local tf10k="train_freq:10000 buffer_size:500000 gradient_steps:100"
    local traj="q_lower_bound:'trajectory'" decay="noise_std_final:0.0"
    local combo="$tf10k $traj $decay"
    case $1 in
        paper) echo "$paper" ;;
        tf10k) echo "$tf10k" ;;
        traj) echo "$paper $traj" ;;
        decay) echo "$paper $decay" ;;
        combo) echo "$combo" ;;
        combo-g999) echo "$combo gamma:0.999" ;;
        combo-norm) echo "$combo normalize_observations:True" ;;
        combo-noise3) echo "$combo noise_std:0.3" ;;
        small) echo "$small" ;;
        small-traj) echo "$small $traj" ;;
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
