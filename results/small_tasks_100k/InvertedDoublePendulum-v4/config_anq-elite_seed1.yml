!!python/object/apply:collections.OrderedDict
- - - batch_size
    - 512
  - - buffer_size
    - 500000
  - - env_wrapper
    - sb3_anq.zoo.wrappers.FastOffscreenRendering
  - - gamma
    - 0.99
  - - gradient_steps
    - 100
  - - learning_rate
    - 0.0003
  - - n_neighbors
    - 10
  - - n_timesteps
    - 1000000.0
  - - noise_std
    - 0.1
  - - noise_std_final
    - 0.0
  - - normalize_observations
    - true
  - - policy
    - MlpPolicy
  - - policy_kwargs
    - acting_rule: elite
      acting_rule_kwargs:
        elite_episodes: 10
        elite_neighbors: 16
  - - q_lower_bound
    - trajectory
  - - replay_buffer_kwargs
    - dict(hnsw_m=16, ef_search=10)
  - - train_freq
    - 10000
