# The paper's "MLP history" baseline (Tables 3 and 4): SB3 SAC on rl-zoo3's HistoryWrapper, which concatenates the
# last 4 observations and actions (the same window as EPR's history_length: 4) and feeds them to SAC's MLPs.
Pendulum-v1: &pendulum
  n_timesteps: 20000
  policy: 'MlpPolicy'
  learning_rate: !!float 1e-3
  env_wrapper:
    - rl_zoo3.wrappers.HistoryWrapper:
        horizon: 4
PendulumNoVel-v1: *pendulum
default: &mujoco
  n_timesteps: !!float 1e6
  policy: 'MlpPolicy'
  learning_starts: 10000
  env_wrapper:
    - rl_zoo3.wrappers.HistoryWrapper:
        horizon: 4
HalfCheetahNoVel-v5: *mujoco
Walker2dNoVel-v5: *mujoco
HopperNoVel-v5: *mujoco
AntNoVel-v5: *mujoco
