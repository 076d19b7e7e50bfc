"""
Smoke test of an installed wheel (run by .ci/wheel_smoke.sh from a folder outside the checkout).

It checks what a user of ``pip install sb3_epr`` meets: the package imports from site-packages (not the checkout),
ships py.typed and its zoo configs, trains EPR on a POMDP with gradient steps, and a saved model loads and acts with
its history state as the original does. (.ci/wheel_smoke.sh checks the archives' file lists afterwards.)
"""

import os
import pathlib
import sys

import gymnasium as gym
import numpy as np

import sb3_epr
from sb3_epr import EPR

checkout = pathlib.Path(os.environ["SB3_EPR_CHECKOUT"]).resolve()
package = pathlib.Path(sb3_epr.__file__).resolve().parent
assert checkout not in package.parents, f"sb3_epr was imported from the checkout ({package}), not from the wheel"
assert pathlib.Path.cwd().resolve() != checkout and checkout not in pathlib.Path.cwd().resolve().parents
print(f"sb3_epr {sb3_epr.__version__} from {package}")

model = EPR("MlpPolicy", "PendulumNoVel-v1", history_length=4, learning_starts=100, batch_size=32, seed=0)
model.learn(200)
assert model.num_timesteps == 200 and model._n_updates > 0, (model.num_timesteps, model._n_updates)
model.save("smoke_model")
loaded = EPR.load("smoke_model", device="cpu")
assert loaded.history_length == 4

env = gym.make("PendulumNoVel-v1")
obs, _ = env.reset(seed=0)
state_a = state_b = None
start = np.array([True])
for _ in range(20):
    action_a, state_a = model.predict(obs, state=state_a, episode_start=start, deterministic=True)
    action_b, state_b = loaded.predict(obs, state=state_b, episode_start=start, deterministic=True)
    np.testing.assert_allclose(action_a, action_b, rtol=1e-6)
    obs, _, terminated, truncated, _ = env.step(action_a)
    start = np.array([terminated or truncated])
print(f"EPR: 200 steps, {model._n_updates} gradient steps, saved, loaded, predicted with state: OK", file=sys.stderr)
