# rl-zoo3 hyper-parameters for EPR at the paper's sizes and settings (appendix D, Table 5), for a GPU.
#
#   python -m sb3_epr.zoo train --algo epr --env HalfCheetah-v5 --conf-file zoo_configs/epr_paper.yml \
#       --eval-freq 5000 --eval-episodes 10 --device cuda --seed 0
#
# Table 5 (MuJoCo and DM Control):
#   actor lr 3e-4, model lr 3e-4, discount 0.99, target tau 0.005, model tau 0.005, batch 256;
#   actor (256, 256) MuJoCo / (1024, 1024) DM Control; EPR embedding network (1024, 1024, 1024) for f and g;
#   critic (1024, 1): one hidden layer of 1024 on phi -> net_arch qf=[1024];
#   bonus coefficient 0.0 MuJoCo, 5.0 DM Control.
# Not in Table 5, so these are this package's choices: n_random_features 1024 (the critic's input width),
# embedding_dim 256, learning_starts 10000, a history window of L = 4 for the POMDPs, 200K env steps (the
# paper's MuJoCo budget, section 5.1; it does not state the DM Control budget).
# One gradient step per env step (gradient_steps: 1): Table 5 does not state EPR's update ratio, and one is SAC's.
# The critic is the paper's (twin heads sharing f, the full TD gradient into f), not the tuned "three heads"
# configuration of epr.yml: for that one at these sizes, drop encoder_per_head=False and n_critics=2 (both take the
# full TD gradient).
# The paper evaluates every 5K steps over 10 episodes: pass --eval-freq 5000 --eval-episodes 10.

# --- classic control --------------------------------------------------------------------------------------------
Pendulum-v1: &paper_mujoco
  n_timesteps: !!float 2e5
  policy: 'MlpPolicy'
  learning_rate: !!float 3e-4
  model_learning_rate: !!float 3e-4
  gamma: 0.99
  tau: 0.005
  model_tau: 0.005
  batch_size: 256
  buffer_size: 1000000
  learning_starts: 10000
  gradient_steps: 1
  embedding_dim: 256
  n_random_features: 1024
  # the paper's critic: the heads share f, and the TD gradient reaches f in full (EPR's CPU defaults differ)
  critic_encoder_grad_scale: 1.0
  policy_kwargs: "dict(net_arch=dict(pi=[256, 256], f=[1024, 1024, 1024], g=[1024, 1024, 1024], qf=[1024]), encoder_per_head=False, n_critics=2)"
PendulumNoVel-v1: &paper_mujoco_pomdp
  <<: *paper_mujoco
  history_length: 4
MountainCarContinuousNoVel-v0: *paper_mujoco_pomdp
LunarLanderContinuousNoVel-v3: *paper_mujoco_pomdp

# --- MuJoCo v5: Table 1 (MDP), Table 3 (masked velocities) ---------------------------------------------------------
HalfCheetah-v5: *paper_mujoco
Hopper-v5: *paper_mujoco
Walker2d-v5: *paper_mujoco
Ant-v5: *paper_mujoco
Humanoid-v5: *paper_mujoco
Swimmer-v5: *paper_mujoco
InvertedPendulum-v5: *paper_mujoco
InvertedDoublePendulum-v5: *paper_mujoco
Reacher-v5: *paper_mujoco
HalfCheetahNoVel-v5: *paper_mujoco_pomdp
HopperNoVel-v5: *paper_mujoco_pomdp
Walker2dNoVel-v5: *paper_mujoco_pomdp
AntNoVel-v5: *paper_mujoco_pomdp
HumanoidNoVel-v5: *paper_mujoco_pomdp
SwimmerNoVel-v5: *paper_mujoco_pomdp
InvertedPendulumNoVel-v5: *paper_mujoco_pomdp
InvertedDoublePendulumNoVel-v5: *paper_mujoco_pomdp
ReacherNoVel-v5: *paper_mujoco_pomdp

# --- DM Control: Table 2 (dense and sparse), Table 4 (last 3 velocity dims masked) --------------------------------
DMC-cheetah-run-v0: &paper_dmc
  <<: *paper_mujoco
  bonus_coef: 5.0
  policy_kwargs: "dict(net_arch=dict(pi=[1024, 1024], f=[1024, 1024, 1024], g=[1024, 1024, 1024], qf=[1024]))"
DMC-walker-run-v0: *paper_dmc
DMC-walker-walk-v0: *paper_dmc
DMC-humanoid-run-v0: *paper_dmc
DMC-cartpole-swingup-v0: *paper_dmc
DMC-cartpole-balance-v0: *paper_dmc
DMC-reacher-easy-v0: *paper_dmc
DMC-finger-spin-v0: *paper_dmc
DMC-pendulum-swingup-v0: *paper_dmc
DMC-ball_in_cup-catch-v0: *paper_dmc
DMC-cheetah-run-sparse-v0: *paper_dmc
DMC-walker-run-sparse-v0: *paper_dmc
DMC-cheetah-run-pomdp-v0: &paper_dmc_pomdp
  <<: *paper_dmc
  history_length: 4
DMC-walker-run-pomdp-v0: *paper_dmc_pomdp
DMC-walker-walk-pomdp-v0: *paper_dmc_pomdp
DMC-humanoid-run-pomdp-v0: *paper_dmc_pomdp

# --- image-based reaching (Fig. 1; Table 7 repeats Table 5's values) -------------------------------------------------
FetchReachPixelsImage-v4: &paper_pixels
  <<: *paper_mujoco
  policy: 'CnnPolicy'
  n_timesteps: !!float 2e5
  # 84x84x3 uint8 frames: 200k steps hold about 4 GiB
  buffer_size: 200000
  optimize_memory_usage: True
FetchReachPixels-v4: &paper_pixels_dict
  <<: *paper_pixels
  policy: 'MultiInputPolicy'
MetaWorldReachPixelsImage-v3: *paper_pixels
MetaWorldReachPixels-v3: *paper_pixels_dict
