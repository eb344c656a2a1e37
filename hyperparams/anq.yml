# ANQ hyperparameters in the RL Zoo's format: `python -m rl_zoo3.train --algo anq --env ENV` reads
# this file without -conf (sb3-anq registers it with the zoo); `-params key:value` overrides any
# entry, e.g. `-params train_freq:2000 n_neighbors:5`. The zoo requires `n_timesteps` and `policy`.
#
# Paper tasks (Hopper, Walker2d, HalfCheetah, Ant): the paper's settings (section 4.1), which are
# also the ANQ class defaults, written out here so that config.yml records them: learning rate
# 3e-4, batch 512, memory of 500,000 rows, HNSW M=16 and ef=10, a learning phase every 40,000 env
# steps, 10 neighbours, 10 million steps. Not tuned: nothing better was measured for these tasks.
# The other MuJoCo tasks use the same settings with the zoo's usual 1M-step budget (not measured).
# Small tasks (Pendulum-v1, InvertedPendulum, MountainCarContinuous-v0) use a small-scale preset:
# a learning phase every 2,000 steps on a 100,000-row memory, 50 encoder minibatches per phase.
#
# Exploration noise: ANQ's own Gaussian noise, `noise_std` (sigma in [-1, 1] action units, eq. 10).
# The zoo's `noise_type: normal` + `noise_std` also work: the zoo then builds an `action_noise`
# (in env action units) that ANQ uses instead of its own.
#
# env_wrapper: FastOffscreenRendering only lowers MuJoCo's offscreen render quality (shadow map,
# multisampling) for `rl_zoo3.record_video`, about 4x faster without a GPU; training is untouched.

Hopper-v4: &paper
  n_timesteps: !!float 1e7
  policy: 'MlpPolicy'
  learning_rate: !!float 3e-4
  batch_size: 512
  buffer_size: 500000
  hnsw_m: 16
  ef_search: 10
  train_freq: 40000
  gradient_steps: 100
  n_neighbors: 10
  noise_std: 0.1
  gamma: 0.99
  env_wrapper: sb3_anq.zoo.wrappers.FastOffscreenRendering
Walker2d-v4: *paper
HalfCheetah-v4: *paper
Ant-v4: *paper
Hopper-v5: *paper
Walker2d-v5: *paper
HalfCheetah-v5: *paper
Ant-v5: *paper

# Paper settings, 1M steps (not measured).
Swimmer-v4: &mujoco
  n_timesteps: !!float 1e6
  policy: 'MlpPolicy'
  learning_rate: !!float 3e-4
  batch_size: 512
  buffer_size: 500000
  hnsw_m: 16
  ef_search: 10
  train_freq: 40000
  gradient_steps: 100
  n_neighbors: 10
  noise_std: 0.1
  gamma: 0.99
  env_wrapper: sb3_anq.zoo.wrappers.FastOffscreenRendering
InvertedDoublePendulum-v4: *mujoco
Reacher-v4: *mujoco
Swimmer-v5: *mujoco
InvertedDoublePendulum-v5: *mujoco
Reacher-v5: *mujoco

# Paper settings and the paper's 10M-step budget: Humanoid is at least as hard as the paper tasks.
Humanoid-v4: *paper
Humanoid-v5: *paper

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
