# rl-zoo3 hyper-parameters for EPR, sized for a CPU run (2 cores: the networks are EPR's CPU defaults,
# f and g 256x2, d = 64, n = 256 random features, critic hidden width 128).
#
#   python -m sb3_epr.zoo train --algo epr --env Pendulum-v1            # this file is the launcher's default
#   python -m sb3_epr.zoo train --algo epr --env HalfCheetahNoVel-v5 --eval-freq 5000 --eval-episodes 10
#
# The paper's sizes and settings (appendix D, Table 5) are in epr_paper.yml (for a GPU).
# Every env id that sb3_epr registers (and rl-zoo3's continuous-action classic NoVel ids) has an entry;
# POMDP ids (NoVel, -pomdp) use a history window of L = 4. Discrete-action ids (CartPoleNoVel-v1, ...) are left
# out: EPR is for Box actions.
# Bonus: the elliptical bonus coefficient is the paper's (Table 5): 5.0 for DM Control, 0 (EPR's default) elsewhere.
# Configuration "three heads, two steps" (EPR's defaults without the bonus, chosen on the tuning envs: see the docs'
# tuning page): three critic heads, each with its own f (EPR's policy defaults n_critics=3, encoder_per_head=True),
# the TD gradient into f in full (critic_encoder_grad_scale = 1.0), and two gradient steps per env step
# (gradient_steps: 2, the constructor's default). With the bonus (the DM Control entries) the critic is the
# paper's, twin heads on one f with the full TD gradient, and one gradient step per env step: these entries were
# not tuned. The other settings that the baselines share (learning_starts, window, batch, widths) are those of
# SAC's entries in the benchmarks. Those entries keep rl-zoo3's one gradient step per env step; the test grid ran
# each baseline both ways (benchmarks.compare --params gradient_steps:2 for two steps).

# --- classic control --------------------------------------------------------------------------------------------
Pendulum-v1: &classic
  critic_encoder_grad_scale: 1.0
  gradient_steps: 2
  n_timesteps: 20000
  policy: 'MlpPolicy'
  learning_starts: 1000
  buffer_size: 100000

PendulumNoVel-v1:
  <<: *classic
  history_length: 4

MountainCarContinuousNoVel-v0:
  <<: *classic
  n_timesteps: 50000
  history_length: 4
  use_sde: True

LunarLanderContinuousNoVel-v3:
  <<: *classic
  n_timesteps: !!float 3e5
  buffer_size: 300000
  learning_starts: 10000
  history_length: 4

# --- MuJoCo v5 (MDP: Table 1) and their masked-velocity POMDPs (<Name>NoVel-v5: Table 3) ------------------------
HalfCheetah-v5: &mujoco
  critic_encoder_grad_scale: 1.0
  gradient_steps: 2
  n_timesteps: !!float 2e5
  policy: 'MlpPolicy'
  learning_starts: 10000
  buffer_size: 200000
  batch_size: 256
Hopper-v5: *mujoco
Walker2d-v5: *mujoco
Ant-v5: *mujoco
Humanoid-v5: *mujoco
Swimmer-v5: &swimmer
  <<: *mujoco
  gamma: 0.9999
InvertedPendulum-v5: &inverted
  <<: *mujoco
  n_timesteps: 50000
  learning_starts: 1000
InvertedDoublePendulum-v5: *inverted
Reacher-v5: *inverted

HalfCheetahNoVel-v5: &mujoco_pomdp
  <<: *mujoco
  history_length: 4
HopperNoVel-v5: *mujoco_pomdp
Walker2dNoVel-v5: *mujoco_pomdp
AntNoVel-v5: *mujoco_pomdp
HumanoidNoVel-v5: *mujoco_pomdp
SwimmerNoVel-v5:
  <<: *swimmer
  history_length: 4
InvertedPendulumNoVel-v5: &inverted_pomdp
  <<: *inverted
  history_length: 4
InvertedDoublePendulumNoVel-v5: *inverted_pomdp
ReacherNoVel-v5: *inverted_pomdp

# --- DM Control: dense (Table 2), sparse (Table 2), POMDP with the last 3 velocity dims masked (Table 4) ----------
DMC-cheetah-run-v0: &dmc
  n_timesteps: !!float 2e5
  policy: 'MlpPolicy'
  bonus_coef: 5.0
  gradient_steps: 1
  learning_starts: 10000
  buffer_size: 200000
  batch_size: 256
DMC-walker-run-v0: *dmc
DMC-walker-walk-v0: *dmc
DMC-humanoid-run-v0: *dmc
DMC-cartpole-swingup-v0: *dmc
DMC-cartpole-balance-v0: *dmc
DMC-reacher-easy-v0: *dmc
DMC-finger-spin-v0: *dmc
DMC-pendulum-swingup-v0: *dmc
DMC-ball_in_cup-catch-v0: *dmc
DMC-cheetah-run-sparse-v0: *dmc
DMC-walker-run-sparse-v0: *dmc
DMC-cheetah-run-pomdp-v0: &dmc_pomdp
  <<: *dmc
  history_length: 4
DMC-walker-run-pomdp-v0: *dmc_pomdp
DMC-walker-walk-pomdp-v0: *dmc_pomdp
DMC-humanoid-run-pomdp-v0: *dmc_pomdp

# --- image-based goal reaching (Fig. 1): Box uint8 (3, 84, 84) -> CnnPolicy, Dict image + goal -> MultiInputPolicy --
FetchReachPixelsImage-v4: &pixels
  critic_encoder_grad_scale: 1.0
  gradient_steps: 2
  n_timesteps: !!float 1e5
  policy: 'CnnPolicy'
  learning_starts: 1000
  # 84x84x3 uint8 frames: 50k steps hold about 1 GiB
  buffer_size: 50000
  batch_size: 128
  optimize_memory_usage: True
  policy_kwargs: "dict(net_arch=dict(pi=[256, 256], f=[256], g=[256], qf=[128]))"
FetchReachPixels-v4: &pixels_dict
  <<: *pixels
  policy: 'MultiInputPolicy'
MetaWorldReachPixelsImage-v3: *pixels
MetaWorldReachPixels-v3: *pixels_dict
