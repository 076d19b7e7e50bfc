# EPR with the elliptical bonus (beta = 5) and small networks, so that a 2-core CPU runs the grid: the EPR of
# benchmarks.compare's "exploration" configuration (``--config exploration``; its "EPR (no bonus)" runs set
# bonus_coef to 0, nothing else changed).
DMC-pendulum-swingup-v0: &exploration
  n_timesteps: 50000
  policy: 'MlpPolicy'
  learning_starts: 1000
  batch_size: 128
  ent_coef: 0.1  # fixed, as rl-zoo3's SAC for MountainCar: the auto-tuned one starts at 1 and drowns the bonus
  train_freq: 4
  gradient_steps: 1
  embedding_dim: 32
  n_random_features: 128
  bonus_coef: 5.0
  # the paper's critic in both arms (one f, the full TD gradient): "EPR (no bonus)" differs only in beta
  critic_encoder_grad_scale: 1.0
  policy_kwargs: "dict(net_arch=dict(pi=[64, 64], f=[64, 64], g=[64, 64], qf=[64]), encoder_per_head=False, n_critics=2)"
DMC-cheetah-run-sparse-v0: *exploration
MountainCarContinuous-v0:
  <<: *exploration
  # observations rescaled to [-1, 1] from the space's bounds: the velocity spans only +-0.07, which an
  # unnormalised MLP barely sees
  env_wrapper:
    - gymnasium.wrappers.RescaleObservation:
        min_obs: -1.0
        max_obs: 1.0
