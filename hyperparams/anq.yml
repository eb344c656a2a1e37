# ANQ hyperparameters in the RL Zoo's format: `python -m rl_zoo3.train --algo anq --env ENV` reads
# this file without -conf (sb3-anq registers it with the zoo); `-params key:value` overrides any
# entry, e.g. `-params train_freq:2000 n_neighbors:5`. The zoo requires `n_timesteps` and `policy`.
# The paper's settings on every task, by name: `-conf paper` (hyperparams/anq_paper.yml).
#
# MuJoCo locomotion and the other MuJoCo tasks: the settings tuned in this project's ablation
# (README, Results, "Learning-quality ablation"; benchmarks/ablation_300k.sh), which are the paper's
# (learning rate 3e-4, batch 512, memory of 500,000 rows, HNSW M=16 and ef=10, 10 neighbours, 100
# encoder minibatches per phase, gamma 0.99) with three changes:
#   train_freq 10000 (the paper: 40000): four times as many learning phases;
#   q_lower_bound "trajectory": q is at least the return along the row's own stored trajectory;
#   noise_std_final 0.0: the exploration noise (0.1) decays linearly to 0 over n_timesteps.
# Measured at 300k steps on Hopper-v4 and HalfCheetah-v4, and at 1M on HalfCheetah-v4 (2241 +- 39
# without the normalisation below, 3 seeds; Hopper-v4 300 +- 16 at 950k, 3 seeds: README, Results);
# Walker2d-v4 and Ant-v4 at 300k (three seeds, figures at their entries); the other MuJoCo tasks once
# each (figures at their entries).
# Budget: the zoo's usual 1M steps (the paper ran 10M).
# HalfCheetah and the other MuJoCo tasks below Hopper add `normalize_observations: True` (the
# Sim-Encoder's inputs standardised by the memory's mean and std at each phase): HalfCheetah-v4
# at 1M 2388 +- 20 with it against 2241 +- 39 without (3 seeds each; 1454 +- 136 against
# 1350 +- 119 at 300k). Hopper-v4 keeps the entry without it: there it changed nothing at 300k
# (281 +- 49 against 287 +- 21, 2 seeds), and its 1M runs were made without it.
# Small tasks (Pendulum-v1, InvertedPendulum, MountainCarContinuous-v0) use a small-scale preset:
# a learning phase every 2,000 steps on a 100,000-row memory, 50 encoder minibatches per phase.
#
# Exploration noise: ANQ's own Gaussian noise, `noise_std` (sigma in [-1, 1] action units, eq. 10).
# The zoo's `noise_type: normal` + `noise_std` also work: the zoo then builds an `action_noise`
# (in env action units) that ANQ uses instead of its own (then drop noise_std_final, which only
# schedules ANQ's own noise).
#
# env_wrapper: FastOffscreenRendering only lowers MuJoCo's offscreen render quality (shadow map,
# multisampling) for `rl_zoo3.record_video`, about 4x faster without a GPU; training is untouched.

Tuned: &tuned  # not a task: the settings the entries below build on
  n_timesteps: !!float 1e6
  policy: 'MlpPolicy'
  learning_rate: !!float 3e-4
  batch_size: 512
  buffer_size: 500000
  hnsw_m: 16
  ef_search: 10
  train_freq: 10000
  gradient_steps: 100
  n_neighbors: 10
  noise_std: 0.1
  noise_std_final: 0.0
  q_lower_bound: 'trajectory'
  gamma: 0.99
  env_wrapper: sb3_anq.zoo.wrappers.FastOffscreenRendering
# Hopper: the tuned settings plus the elite (issue 17; docs/research/learning-redesign.md): the policy
# acts from a locally weighted regression over the 16 nearest rows of the 10 best stored episodes.
# Hopper-v4 at 300k: 974 +- 36 [928, 1015] (seeds 0, 1, 2; 10 eval episodes, benchmarks.compare) against
# 287 +- 21 without the elite and 509 +- 56 with the nearest elite row's action (seeds 0, 1); on a second
# machine over 17 seeds 724 +- 261 [245, 1019] (docs/results.md, issue 17 session 15); this entry (250k rows)
# over seeds 0-9 on a third machine 756 +- 166 [362, 1015] (docs/results.md, issue 17 session 19).
# It stands (about 1 reward per step for 1000 steps); it does not hop forward yet.
# buffer_size 250000 (the tuned 500000 elsewhere): a phase costs in proportion to the rows it embeds,
# indexes and searches. Hopper-v4 at 1M: 1016 / 886 with 2335 / 2251 s of training (seeds 0, 1; seed 2 771 in 2548 s) against
# 1016 / 997 with 3695 / 3536 s with 500000, same machine; at 300k paired with 500000 on seeds 0-2,
# 1015 / 808 / 827 against 1015 / 969 / 786 (docs/results.md, issue 17 session 18). To 250k steps the runs
# are the same. 300000 rows: 2838 / 2716 s; 200000: 1946 / 1930 s but -155 at 300k.
Hopper-v4: &tuned-elite
  <<: *tuned
  buffer_size: 250000
  elite_episodes: 10
  elite_neighbors: 16
Hopper-v5: *tuned-elite
HalfCheetah-v4: &tuned-norm
  <<: *tuned
  normalize_observations: True
HalfCheetah-v5: *tuned-norm
# Walker2d: the normalised settings plus the same elite: Walker2d-v4 at 300k 756 / 275 / 1011 on seeds
# 0 / 1 / 2 (681 +- 305) against 325 / 432 without it on seeds 0 / 1; PPO 2958 / 540 / 1008 (1502 +- 1047).
Walker2d-v4: &tuned-norm-elite
  <<: *tuned-norm
  elite_episodes: 10
  elite_neighbors: 16
Walker2d-v5: *tuned-norm-elite
# Ant: Ant-v4 at 300k 1113 / 1063 / 931 with the elite on seeds 0 / 1 / 2 (1036 +- 77); 869 without (seed 0).
Ant-v4: *tuned-norm-elite
Ant-v5: *tuned-norm-elite
# The tasks below were each run once (seed 0, 10 eval episodes, benchmarks.compare; docs/results.md,
# "Every entry of anq.yml") with the normalised settings and with the small preset's scale
# (train_freq 2000, buffer_size 100000, gradient_steps 50); the better is kept. All are far below PPO/SAC.
# Swimmer-v4 at 300k: 54.6 with gamma 0.9999 (as the zoo's PPO and TD3 entries) against 43.0 at 0.99
# (41.4 small scale, 40.6 with the elite); published PPO-1M 282. At 0.9999 the Q iteration stops at
# its 1000-sweep cap before it converges (train/q_converged 0; training 747 s against 392).
Swimmer-v4: &tuned-norm-swimmer
  <<: *tuned-norm
  gamma: 0.9999
Swimmer-v5: *tuned-norm-swimmer
# InvertedDoublePendulum-v4 at 300k: 165 (110 small scale, 137 with the elite).
InvertedDoublePendulum-v4: *tuned-norm
InvertedDoublePendulum-v5: *tuned-norm
# Reacher-v4 at 300k: -10.3 at the small scale against -11.1 (within the evaluations' spread of about 3).
Reacher-v4: &tuned-norm-small
  <<: *tuned-norm
  buffer_size: 100000
  train_freq: 2000
  gradient_steps: 50
Reacher-v5: *tuned-norm-small
# Humanoid-v4 at 100k (measured there only; a 1M run keeps just the last 100,000 rows): 342 at the
# small scale against 315 (evaluation std 110-150).
Humanoid-v4: *tuned-norm-small
Humanoid-v5: *tuned-norm-small

# Small-scale preset (benchmarks/learning.py's "small"; measured in the README's Results:
# InvertedPendulum-v4 reached >= 950 within 100k steps on 1 of 3 seeds, best returns 902, 680, 1000).
InvertedPendulum-v4: &small-mujoco
  n_timesteps: !!float 1e5
  policy: 'MlpPolicy'
  buffer_size: 100000
  train_freq: 2000
  gradient_steps: 50
  env_wrapper: sb3_anq.zoo.wrappers.FastOffscreenRendering
InvertedPendulum-v5: *small-mujoco

Pendulum-v1:
  n_timesteps: !!float 5e4
  policy: 'MlpPolicy'
  buffer_size: 100000
  train_freq: 2000
  gradient_steps: 50

# Small-scale preset with more exploration noise: the reward for reaching the flag is rare under
# small noise around the stored actions (not measured).
MountainCarContinuous-v0:
  n_timesteps: !!float 1e5
  policy: 'MlpPolicy'
  buffer_size: 100000
  train_freq: 2000
  gradient_steps: 50
  noise_std: 0.5
