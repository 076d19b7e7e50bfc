"""A user's subclass of EPRPolicy saves and loads like the shipped policies."""

import numpy as np
import torch as th

from sb3_epr import EPR
from sb3_epr.epr.policies import EPRPolicy


class WiderActorPolicy(EPRPolicy):
    """A subclass defined in a user's module, with its own default widths."""

    def __init__(self, *args, **kwargs):  # type: ignore[no-untyped-def]
        kwargs.setdefault("net_arch", dict(pi=[24, 24], f=[16], g=[16], qf=[8]))
        super().__init__(*args, **kwargs)


def test_user_policy_subclass_saves_and_loads(tmp_path) -> None:
    model = EPR(WiderActorPolicy, "PendulumNoVel-v1", history_length=2, learning_starts=32, batch_size=16,
                embedding_dim=8, n_random_features=16, seed=0)
    model.learn(64)
    model.save(tmp_path / "subclass")
    loaded = EPR.load(tmp_path / "subclass")
    assert type(loaded.policy) is WiderActorPolicy
    assert loaded.policy.net_arch["pi"] == [24, 24]
    for name, tensor in model.policy.state_dict().items():
        assert th.equal(tensor, loaded.policy.state_dict()[name]), name
    obs = np.zeros(model.observation_space.shape, dtype=np.float32)
    expected, _ = model.predict(obs, deterministic=True)
    action, _ = loaded.predict(obs, deterministic=True)
    assert np.allclose(action, expected)
