# EPR with a GRU as the sequence encoder of its history encoder f (policy_kwargs history_encoder='gru': a GRU of
# hidden size 64 over the L = 4 steps of the window, then a_t and f's MLP head to d), for benchmarks/compare.py's
# epr_gru. Every other setting is EPR's shipped CPU config, zoo_configs/epr.yml (same entries, same values).
PendulumNoVel-v1:
  n_timesteps: 20000
  policy: 'MlpPolicy'
  learning_starts: 1000
  buffer_size: 100000
  history_length: 4
  policy_kwargs: "dict(history_encoder='gru')"
HalfCheetahNoVel-v5: &mujoco_pomdp
  n_timesteps: !!float 2e5
  policy: 'MlpPolicy'
  learning_starts: 10000
  buffer_size: 200000
  batch_size: 256
  history_length: 4
  policy_kwargs: "dict(history_encoder='gru')"
HopperNoVel-v5: *mujoco_pomdp
Walker2dNoVel-v5: *mujoco_pomdp
