# ANQ with the paper's settings (section 4.1) on every task, by name:
#
#     python -m rl_zoo3.train --algo anq --env Hopper-v4 -conf paper
#
# (sb3-anq resolves `-conf paper` to this file; `-conf path/to/anq_paper.yml` works too). These are
# also the ANQ class defaults: learning rate 3e-4, batch 512, memory of 500,000 rows, HNSW M=16 and
# ef=10 (`replay_buffer_kwargs`, the memory's index), a learning phase every 40,000 env steps, 10
# neighbours; the paper does not state the number of encoder minibatches per phase (100 here), the
# exploration noise (`noise_std`: sigma 0.1 of ANQ's Gaussian noise, in scaled action units [-1, 1])
# or gamma (0.99). The keys are described in hyperparams/anq.yml and docs/hyperparameters.md.
# The paper's budget is 10 million steps on its tasks (Hopper, Walker2d, HalfCheetah, Ant, and
# Humanoid here); the other tasks, which the paper did not run, keep the budget of anq.yml.
# hyperparams/anq.yml (the default without -conf) holds the settings tuned in this project's
# ablation (docs/results.md).

Hopper-v4: &paper
  n_timesteps: !!float 1e7
  policy: 'MlpPolicy'
  learning_rate: !!float 3e-4
  batch_size: 512
  buffer_size: 500000
  replay_buffer_kwargs: "dict(hnsw_m=16, ef_search=10)"
  train_freq: 40000
  gradient_steps: 100
  n_neighbors: 10
  noise_std: 0.1
  gamma: 0.99
  env_wrapper: sb3_anq.zoo.wrappers.FastOffscreenRendering
Walker2d-v4: *paper
HalfCheetah-v4: *paper
Ant-v4: *paper
Humanoid-v4: *paper
Hopper-v5: *paper
Walker2d-v5: *paper
HalfCheetah-v5: *paper
Ant-v5: *paper
Humanoid-v5: *paper

Swimmer-v4: &paper-1m
  <<: *paper
  n_timesteps: !!float 1e6
InvertedDoublePendulum-v4: *paper-1m
Reacher-v4: *paper-1m
Swimmer-v5: *paper-1m
InvertedDoublePendulum-v5: *paper-1m
Reacher-v5: *paper-1m

InvertedPendulum-v4: &paper-100k
  <<: *paper
  n_timesteps: !!float 1e5
InvertedPendulum-v5: *paper-100k

# Not MuJoCo: no render wrapper.
MountainCarContinuous-v0: &paper-classic
  n_timesteps: !!float 1e5
  policy: 'MlpPolicy'
  learning_rate: !!float 3e-4
  batch_size: 512
  buffer_size: 500000
  replay_buffer_kwargs: "dict(hnsw_m=16, ef_search=10)"
  train_freq: 40000
  gradient_steps: 100
  n_neighbors: 10
  noise_std: 0.1
  gamma: 0.99
Pendulum-v1:
  <<: *paper-classic
  n_timesteps: !!float 5e4
