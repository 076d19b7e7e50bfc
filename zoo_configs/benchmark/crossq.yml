# sb3-contrib CrossQ for benchmarks/compare.py: rl-zoo3's own Pendulum-v1 entry (also for PendulumNoVel-v1);
# ``default`` for every other env id.
Pendulum-v1: &pendulum
  n_timesteps: 20000
  policy: 'MlpPolicy'
  policy_delay: 2
  policy_kwargs: "dict(net_arch=[256, 256])"
PendulumNoVel-v1: *pendulum
default:
  n_timesteps: !!float 1e6
  policy: 'MlpPolicy'
