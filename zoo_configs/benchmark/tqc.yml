# sb3-contrib TQC for benchmarks/compare.py: rl-zoo3's own Pendulum-v1 entry (also for PendulumNoVel-v1);
# ``default`` (rl-zoo3's MuJoCo settings) for every other env id.
Pendulum-v1: &pendulum
  n_timesteps: 20000
  policy: 'MlpPolicy'
  learning_rate: !!float 1e-3
PendulumNoVel-v1: *pendulum
default:
  n_timesteps: !!float 1e6
  policy: 'MlpPolicy'
  learning_starts: 10000
