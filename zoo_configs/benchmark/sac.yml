# SB3 SAC for benchmarks/compare.py: rl-zoo3's own Pendulum-v1 entry, used as is for PendulumNoVel-v1 (memoryless
# SAC on the POMDP); ``default`` (rl-zoo3's MuJoCo settings) for every other env id.
Pendulum-v1: &pendulum
  n_timesteps: 20000
  policy: 'MlpPolicy'
  learning_rate: !!float 1e-3
PendulumNoVel-v1: *pendulum
default: &mujoco
  n_timesteps: !!float 1e6
  policy: 'MlpPolicy'
  learning_starts: 10000
HalfCheetah-v5: *mujoco
HalfCheetahNoVel-v5: *mujoco
Walker2d-v5: *mujoco
Walker2dNoVel-v5: *mujoco
HopperNoVel-v5: *mujoco
AntNoVel-v5: *mujoco
