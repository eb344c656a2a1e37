!!python/object/apply:collections.OrderedDict
- - - buffer_size
    - 100000
  - - env_wrapper
    - sb3_anq.zoo.wrappers.FastOffscreenRendering
  - - gradient_steps
    - 50
  - - n_timesteps
    - 100000.0
  - - policy
    - MlpPolicy
  - - policy_kwargs
    - acting_rule: elite_ars
      acting_rule_kwargs:
        elite_episodes: 10
        elite_neighbors: 16
        n_directions: 1
        top_directions: 1
  - - train_freq
    - 1000
