# ANQ hyperparameters in the RL Zoo's format: `python -m rl_zoo3.train --algo anq --env ENV` reads
# this file without -conf (sb3-anq registers it with the zoo); `-params key:value` overrides any
# entry, e.g. `-params train_freq:2000 n_neighbors:5`. The zoo requires `n_timesteps` and `policy`.
# The paper's settings on every task, by name: `-conf paper` (hyperparams/anq_paper.yml).
# What each entry measured: docs/results.md (the results table, with the commands that made it).
#
# The keys (ANQ's arguments unless said otherwise; docs/hyperparameters.md has every one):
#   n_timesteps, policy: the zoo's budget and policy ('MlpPolicy', ANQ's only one)
#   learning_rate, batch_size, gradient_steps: the Sim-Encoder's optimiser, minibatch and minibatches per phase
#   buffer_size: the memory's capacity in rows (the oldest dropped first)
#   train_freq: env steps between learning phases; n_neighbors: rows per choice and per value estimate
#   gamma, q_lower_bound: the discount and the q bound ('trajectory': at least the row's own stored return)
#   replay_buffer_kwargs: the memory's HNSW index, `hnsw_m` (graph degree) and `ef_search`
#   noise_std: sigma of ANQ's Gaussian exploration noise (eq. 10) in scaled action units [-1, 1], drawn
#     from ANQ's own noise stream; noise_std_final (sb3-anq's zoo key): the sigma it decays to, linearly
#     over n_timesteps. With the zoo's `noise_type` (normal, ornstein-uhlenbeck) the zoo builds its own
#     noise from noise_std instead (in env action units), and noise_std_final must be dropped
#     (`-params noise_std_final:None`): it schedules ANQ's own noise only
#   normalize_observations: standardise the Sim-Encoder's inputs by the memory's mean and std at each phase
#   policy_kwargs: the policy's acting rule; "dict(acting_rule='elite', acting_rule_kwargs=dict(
#     elite_episodes=10, elite_neighbors=16))" acts from the 10 best stored episodes, with a locally
#     weighted regression over the 16 nearest of their rows (not in the paper); 'elite_ars' adds to it a
#     linear correction of the state improved by Augmented Random Search from the episodes' returns
#   env_wrapper: FastOffscreenRendering only lowers MuJoCo's offscreen render quality (shadow map,
#     multisampling) for `rl_zoo3.record_video`, faster without a GPU; training is untouched
#
# MuJoCo tasks: the paper's settings (learning rate 3e-4, batch 512, memory of 500,000 rows, HNSW M=16
# and ef=10, 10 neighbours, 100 encoder minibatches per phase, gamma 0.99) with three changes, chosen
# in the learning-quality ablation (research/ablation_300k.sh): train_freq 10000 (the paper: 40000),
# q_lower_bound 'trajectory', and the noise (0.1) decayed to 0 over the budget. The zoo's usual 1M
# steps (the paper ran 10M).

Tuned: &tuned  # not a task: the settings the entries below build on
  n_timesteps: !!float 1e6
  policy: 'MlpPolicy'
  learning_rate: !!float 3e-4
  batch_size: 512
  buffer_size: 500000
  replay_buffer_kwargs: "dict(hnsw_m=16, ef_search=10)"
  train_freq: 10000
  gradient_steps: 100
  n_neighbors: 10
  noise_std: 0.1
  noise_std_final: 0.0
  q_lower_bound: 'trajectory'
  gamma: 0.99
  env_wrapper: sb3_anq.zoo.wrappers.FastOffscreenRendering
# Hopper: the tuned settings plus the elite regression with an ARS correction ('elite_ars', kept by
# issue 35's ten-seed paired rule over 'elite'), its ARS scored without the survival bonus
# (alive_bonus_offset -1, as ARS and the RL Zoo's ARS entry score Hopper; kept by issue 42's ten-seed
# rule: docs/results.md). A smaller memory (250,000 rows): a phase costs in proportion to the rows it
# embeds, indexes and searches; to 250k steps the runs are identical.
Hopper-v4: &tuned-elite-ars
  <<: *tuned
  buffer_size: 250000
  policy_kwargs: "dict(acting_rule='elite_ars', acting_rule_kwargs=dict(elite_episodes=10, elite_neighbors=16, alive_bonus_offset=-1.0))"
Hopper-v5: *tuned-elite-ars
# HalfCheetah and the other MuJoCo tasks below Hopper: the tuned settings with normalised inputs.
HalfCheetah-v4: &tuned-norm
  <<: *tuned
  normalize_observations: True
HalfCheetah-v5: *tuned-norm
# Walker2d: the normalised settings plus Hopper's elite_ars, its ARS scored without the survival bonus
# (alive_bonus_offset -1, as the RL Zoo's ARS entry scores Walker2d; kept by the ten-seed paired rule of
# the research page: docs/results.md, the table of acting rules).
Walker2d-v4: &tuned-norm-elite-ars
  <<: *tuned-norm
  policy_kwargs: "dict(acting_rule='elite_ars', acting_rule_kwargs=dict(elite_episodes=10, elite_neighbors=16, alive_bonus_offset=-1.0))"
Walker2d-v5: *tuned-norm-elite-ars
# Ant: the normalised settings plus the elite acting rule.
Ant-v4: &tuned-norm-elite
  <<: *tuned-norm
  policy_kwargs: "dict(acting_rule='elite', acting_rule_kwargs=dict(elite_episodes=10, elite_neighbors=16))"
Ant-v5: *tuned-norm-elite
# The tasks below: the normalised settings, or the small preset's scale (train_freq 2000,
# buffer_size 100000, gradient_steps 50) where that measured better. Swimmer takes gamma 0.9999 (as the
# zoo's PPO and TD3 entries); there the Q iteration may stop at its 1000-sweep cap before it converges.
Swimmer-v4: &tuned-norm-swimmer
  <<: *tuned-norm
  gamma: 0.9999
Swimmer-v5: *tuned-norm-swimmer
# InvertedDoublePendulum: the paper's settings (ANQ()'s defaults, as -conf paper gives them); at 100k over
# five seeds the normalised settings did not beat them (docs/results.md, "The small tasks' entries at 100k").
InvertedDoublePendulum-v4: &paper-idp
  n_timesteps: !!float 1e6
  policy: 'MlpPolicy'
  env_wrapper: sb3_anq.zoo.wrappers.FastOffscreenRendering
InvertedDoublePendulum-v5: *paper-idp
Reacher-v4: &tuned-norm-small
  <<: *tuned-norm
  buffer_size: 100000
  train_freq: 2000
  gradient_steps: 50
Reacher-v5: *tuned-norm-small
# Humanoid: a 1M run keeps just the last 100,000 rows.
Humanoid-v4: *tuned-norm-small
Humanoid-v5: *tuned-norm-small

# Small-scale preset (benchmarks/learning.py's "small") for the small tasks: a learning phase every
# 2,000 steps on a 100,000-row memory, 50 encoder minibatches per phase.
# InvertedPendulum (README command 1): the preset with a phase every 1,000 steps and elite_ars taking an
# ARS step after every antithetic pair (one direction a batch); over ten seeds at 20k it beat the preset
# by +430 paired (docs/results.md, "InvertedPendulum-v4 at 20k").
InvertedPendulum-v4: &small-mujoco-ars
  n_timesteps: !!float 1e5
  policy: 'MlpPolicy'
  buffer_size: 100000
  train_freq: 1000
  gradient_steps: 50
  policy_kwargs: "dict(acting_rule='elite_ars', acting_rule_kwargs=dict(elite_episodes=10, elite_neighbors=16, n_directions=1, top_directions=1))"
  env_wrapper: sb3_anq.zoo.wrappers.FastOffscreenRendering
InvertedPendulum-v5: *small-mujoco-ars

Pendulum-v1:
  n_timesteps: !!float 5e4
  policy: 'MlpPolicy'
  buffer_size: 100000
  train_freq: 2000
  gradient_steps: 50

# Small-scale preset with more exploration noise (sigma 0.5): the reward for reaching the flag is rare
# under small noise around the stored actions.
MountainCarContinuous-v0:
  n_timesteps: !!float 1e5
  policy: 'MlpPolicy'
  buffer_size: 100000
  train_freq: 2000
  gradient_steps: 50
  noise_std: 0.5
