# The paper's "GRU" history baseline (Table 3): SB3 SAC on rl-zoo3's HistoryWrapper(horizon=4), with the
# same settings as sac_history.yml (the "MLP history" baseline: rl-zoo3's SAC entries), and as features extractor
# a GRU (hidden size 64) over the 4 steps, its last hidden state:
# sb3_epr.common.history_encoders.HistoryWrapperExtractor, which splits the wrapper's observation into 4 steps
# (observation, previous action) and masks the zero padding before the episode start.
# rl-zoo3 eval()s policy_kwargs inside its exp_manager module, where `importlib` is in scope; the actor and the
# critic each get their own extractor (SAC's default share_features_extractor=False).
Pendulum-v1: &pendulum
  n_timesteps: 20000
  policy: 'MlpPolicy'
  learning_rate: !!float 1e-3
  env_wrapper:
    - rl_zoo3.wrappers.HistoryWrapper:
        horizon: 4
  policy_kwargs: "dict(features_extractor_class=importlib.import_module('sb3_epr.common.history_encoders').HistoryWrapperExtractor, features_extractor_kwargs=dict(history_length=4, encoder='gru'))"
PendulumNoVel-v1: *pendulum
default: &mujoco
  n_timesteps: !!float 1e6
  policy: 'MlpPolicy'
  learning_starts: 10000
  env_wrapper:
    - rl_zoo3.wrappers.HistoryWrapper:
        horizon: 4
  policy_kwargs: "dict(features_extractor_class=importlib.import_module('sb3_epr.common.history_encoders').HistoryWrapperExtractor, features_extractor_kwargs=dict(history_length=4, encoder='gru'))"
HalfCheetahNoVel-v5: *mujoco
Walker2dNoVel-v5: *mujoco
HopperNoVel-v5: *mujoco
AntNoVel-v5: *mujoco
