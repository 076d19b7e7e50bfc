# SB3's SAC at SB3's own defaults (actor and critics 256x256, learning rate 3e-4, batch 256), with EPR's warm-up of
# 1,000 random steps on Pendulum: the SAC of benchmarks.compare's "learning" and "pomdp_learning" configurations
# (``--config``). The "pomdp_learning" configuration sets learning_starts to 5,000 for every algorithm (--params).
Pendulum-v1: &pendulum
  n_timesteps: 20000
  policy: 'MlpPolicy'
  learning_starts: 1000
PendulumNoVel-v1: *pendulum
HopperNoVel-v5:
  n_timesteps: 50000
  policy: 'MlpPolicy'
