# sb3-contrib RecurrentPPO (rl-zoo3's ``ppo_lstm``) for benchmarks/compare.py, on the POMDPs: rl-zoo3's own
# PendulumNoVel-v1 entry; ``default`` for every other env id.
PendulumNoVel-v1:
  normalize: True
  n_envs: 4
  n_timesteps: !!float 1e5
  policy: 'MlpLstmPolicy'
  n_steps: 1024
  gae_lambda: 0.95
  gamma: 0.9
  n_epochs: 10
  ent_coef: 0.0
  learning_rate: !!float 1e-3
  clip_range: 0.2
  use_sde: True
  sde_sample_freq: 4
  policy_kwargs: "dict(ortho_init=False, activation_fn=nn.ReLU, lstm_hidden_size=64, enable_critic_lstm=True,
    net_arch=dict(pi=[64], vf=[64]))"
default:
  normalize: True
  n_envs: 8
  n_timesteps: !!float 1e6
  policy: 'MlpLstmPolicy'
  n_steps: 512
  batch_size: 128
  gae_lambda: 0.95
  gamma: 0.99
  n_epochs: 10
  learning_rate: !!float 3e-4
  clip_range: 0.2
  policy_kwargs: "dict(ortho_init=False, activation_fn=nn.ReLU, lstm_hidden_size=128, enable_critic_lstm=True,
    net_arch=dict(pi=[64], vf=[64]))"
