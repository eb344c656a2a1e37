# resolved: hyperparams/anq.yml at a174127, entry MountainCarContinuous-v0 (the run's zoo config.yml was not kept)
!!python/object/apply:collections.OrderedDict
- - - buffer_size
    - 100000
  - - gradient_steps
    - 50
  - - n_timesteps
    - 100000.0
  - - noise_std
    - 0.5
  - - policy
    - MlpPolicy
  - - train_freq
    - 2000
