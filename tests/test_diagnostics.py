"""The learning diagnostics: their values mean what they say, and they leave training unchanged."""

import json
import pathlib

import numpy as np
import pytest
import torch as th
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.logger import configure

from sb3_epr import EPR
from sb3_epr.epr.diagnostics import DiagnosticsCallback, discounted_returns, effective_rank, gradient_norm, q_bias
from tests.conftest import SMALL



def parameters_of(model: EPR) -> th.Tensor:
    return th.cat([p.detach().flatten() for p in model.policy.state_dict().values() if p.is_floating_point()])


def test_effective_rank_counts_directions() -> None:
    basis = th.eye(6)[:4]  # 4 orthonormal rows: a flat spectrum
    assert effective_rank(basis) == pytest.approx(4.0)
    rank_one = th.ones(5, 1) @ th.randn(1, 7)
    assert effective_rank(rank_one) == pytest.approx(1.0, abs=1e-6)
    assert effective_rank(th.zeros(3, 3)) == 0.0


def test_gradient_norm_matches_autograd_and_leaves_grad() -> None:
    weight = th.tensor([3.0, 4.0], requires_grad=True)
    other = th.tensor([1.0], requires_grad=True)  # unused by the loss: counts as zero
    loss = 0.5 * (weight**2).sum()  # gradient = weight, norm 5
    assert gradient_norm(loss, [weight, other]) == pytest.approx(5.0)
    assert weight.grad is None


def test_discounted_returns() -> None:
    returns = discounted_returns(np.array([1.0, 0.0, 2.0]), gamma=0.5)
    assert returns.tolist() == pytest.approx([1.0 + 0.25 * 2.0, 0.5 * 2.0, 2.0])


def test_train_logs_diagnostics_at_verbose_1_and_trains_the_same() -> None:
    models = []
    for verbose in (0, 1):
        model = EPR("MlpPolicy", "Pendulum-v1", seed=3, verbose=verbose, diagnostics_interval=10, **SMALL)
        model.set_logger(configure(None, []))  # no output: the values stay readable in name_to_value
        recorded: dict[str, float] = {}
        record = model.logger.record

        def keep(key: str, value, exclude=None, record=record, recorded=recorded) -> None:  # type: ignore[no-untyped-def]
            recorded[key] = value
            record(key, value, exclude)

        model.logger.record = keep  # type: ignore[method-assign]
        model.learn(150)
        models.append((model, recorded))
    (quiet, quiet_keys), (loud, loud_keys) = models
    assert "train/contrastive_accuracy" not in quiet_keys
    for key in ("contrastive_accuracy", "phi_effective_rank", "f_grad_norm_td", "f_grad_norm_representation",
                "energy_positive", "energy_log_partition_sq", "q_head_gap", "ent_coef"):
        assert np.isfinite(loud_keys[f"train/{key}"]), key
    assert 0.0 <= loud_keys["train/contrastive_accuracy"] <= 1.0
    assert 1.0 <= loud_keys["train/phi_effective_rank"] <= 16.0
    assert loud_keys["train/f_grad_norm_td"] > 0.0 and loud_keys["train/f_grad_norm_representation"] > 0.0
    # read-only: the same seed trains to the same parameters with and without diagnostics
    assert th.equal(parameters_of(quiet), parameters_of(loud))


def test_detached_critic_sends_no_td_gradient_into_f() -> None:
    model = EPR("MlpPolicy", "Pendulum-v1", seed=0, critic_trains_encoder=False, **SMALL)
    model.learn(100)
    values = model.diagnose()
    assert values["f_grad_norm_td"] == 0.0 and values["f_grad_norm_representation"] > 0.0


def test_q_bias_of_a_constant_critic() -> None:
    """With every critic weight zeroed but the bias c, Q = c everywhere, so Q - G is c minus the returns."""
    model = EPR("MlpPolicy", "Pendulum-v1", seed=0, gamma=0.9, **SMALL)
    with th.no_grad():
        for p in model.critic.parameters():
            p.zero_()
        model.critic.linear.bias.fill_(-5.0)
    env = make_vec_env("Pendulum-v1", n_envs=1, seed=1)
    values = q_bias(model, env, n_episodes=2)
    # the rewards of the same two episodes, by hand
    env = make_vec_env("Pendulum-v1", n_envs=1, seed=1)
    obs, state, start = env.reset(), None, np.ones(1, dtype=bool)
    returns: list[float] = []
    rewards: list[float] = []
    while len(returns) < 2:
        action, state = model.predict(obs, state=state, episode_start=start, deterministic=True)
        obs, reward, start, _ = env.step(action)
        rewards.append(float(reward[0]))
        if start[0]:
            returns.append(float(discounted_returns(np.asarray(rewards), 0.9)[0]))
            rewards = []
    assert values["q_bias_start"] == pytest.approx(-5.0 - np.mean(returns), rel=1e-5)
    assert values["q_mean_eval"] == pytest.approx(-5.0)


def test_callback_writes_records_and_leaves_training_unchanged(tmp_path) -> None:
    # gamma 0.9: the last 44 steps of a 200-step Pendulum episode have no return to compare with; 156 have
    plain = EPR("MlpPolicy", "PendulumNoVel-v1", seed=5, history_length=2, gamma=0.9, **SMALL)
    plain.learn(200)
    watched = EPR("MlpPolicy", "PendulumNoVel-v1", seed=5, history_length=2, gamma=0.9, **SMALL)
    callback = DiagnosticsCallback("PendulumNoVel-v1", eval_freq=100, n_eval_episodes=1, log_path=str(tmp_path))
    watched.learn(200, callback=callback)
    lines = (tmp_path / "diagnostics.jsonl").read_text().splitlines()
    records = [json.loads(line) for line in lines]
    assert [r["timesteps"] for r in records] == [100, 200]
    assert all(np.isfinite(r["q_bias"]) and 0 <= r["contrastive_accuracy"] <= 1 for r in records)
    assert th.equal(parameters_of(plain), parameters_of(watched))


def test_callback_refuses_bad_arguments() -> None:
    with pytest.raises(ValueError, match="eval_freq"):
        DiagnosticsCallback("Pendulum-v1", eval_freq=0)
    with pytest.raises(ValueError, match="diagnostics_interval"):
        EPR("MlpPolicy", "Pendulum-v1", diagnostics_interval=-1)
    with pytest.raises(ValueError, match="one env"):
        q_bias(EPR("MlpPolicy", "Pendulum-v1", **SMALL), make_vec_env("Pendulum-v1", n_envs=2), 1)


def test_compare_passes_the_callback_to_rl_zoo3_and_diagnose_reports_it(tmp_path) -> None:
    """The -params entry of compare --diagnostics parses (rl-zoo3's StoreDict) into a callback rl-zoo3 can build."""
    import argparse

    from rl_zoo3.utils import StoreDict, get_callback_list

    from benchmarks import compare, diagnose
    from benchmarks.protocol import RunResult

    spec = dict(algo="epr", env="PendulumNoVel-v1", seed=0, steps=100, eval_freq=50, eval_episodes=1,
                epr_config="zoo_configs/epr.yml", params=["gamma:0.9"], threads=1, device="cpu", diagnostics=True)
    arguments = compare.zoo_arguments(spec, str(tmp_path))
    params = arguments[arguments.index("-params") + 1 :]
    parser = argparse.ArgumentParser()
    parser.add_argument("-params", nargs="+", action=StoreDict)
    hyperparams = parser.parse_args(["-params", *params]).params
    assert hyperparams["gamma"] == 0.9
    (callback,) = get_callback_list(hyperparams)
    assert isinstance(callback, DiagnosticsCallback) and callback.eval_freq == 50
    assert "-params" not in compare.zoo_arguments({**spec, "algo": "sac", "params": []}, str(tmp_path))

    records = [{"timesteps": 50.0, "q_bias": 1.5}, {"timesteps": 100.0, "q_bias": -2.0}]
    run = RunResult("epr", "PendulumNoVel-v1", 0, [50, 100], [-900.0, -800.0], extra={"diagnostics": records})
    rows = diagnose.run_rows(run)
    assert [(r["return"], r["q_bias"]) for r in rows] == [(-900.0, 1.5), (-800.0, -2.0)]
    table = diagnose.markdown({"r": rows}, "header")
    assert table.count("\n| 50 |") + table.count("\n| 100 |") == 2
    # the script writes its report into a folder that does not exist yet
    run_file = tmp_path / "grid" / "runs" / "run.json"
    run_file.parent.mkdir(parents=True)
    run_file.write_text(json.dumps(run.to_json()))
    report = diagnose.main([str(run_file), "--out", str(tmp_path / "new" / "report")])
    assert [r["q_bias"] for r in report["runs"]["epr PendulumNoVel-v1 s0 (grid)"]] == [1.5, -2.0]
    assert all((tmp_path / "new" / "report" / name).is_file() for name in ("diagnose.png", "diagnose.md", "diagnose.json"))
    with pytest.raises(ValueError, match="no diagnostics"):
        diagnose.run_rows(RunResult("epr", "PendulumNoVel-v1", 0, [50], [-900.0]))


def test_diagnose_summary_gives_each_grid_the_median_and_range_from_a_step_on(tmp_path) -> None:
    from benchmarks import diagnose
    from benchmarks.protocol import RunResult

    def write(grid: str, seed: int, biases: list[float]) -> pathlib.Path:
        steps = [10 * (k + 1) for k in range(len(biases))]
        records = [{"timesteps": float(t), "q_bias_relative": b, "f_effective_rank": 2.0}
                   for t, b in zip(steps, biases, strict=True)]
        run = RunResult("epr", "PendulumNoVel-v1", seed, steps, [0.0] * len(steps), extra={"diagnostics": records})
        path = tmp_path / grid / "runs" / f"epr__PendulumNoVel-v1__{seed}.json"
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(run.to_json()))
        return path

    files = [write("a", 0, [9.0, 1.0, 3.0]), write("a", 1, [9.0, 2.0, 7.0]), write("b", 0, [-1.0, -5.0, 0.5])]
    report = diagnose.main([*map(str, files), "--summary-from", "20", "--out", str(tmp_path / "report")])
    a, b = report["summary"]["a"], report["summary"]["b"]
    # grid a from step 20 on: 1, 3, 2, 7 (the 9s at step 10 are left out)
    assert (a["runs"], a["records"]) == (2, 4) and a["q_bias_relative"] == (2.5, 1.0, 7.0)
    assert b["q_bias_relative"] == (-2.25, -5.0, 0.5) and b["f_effective_rank"] == (2.0, 2.0, 2.0)
    assert a["contrastive_accuracy"] is None  # not recorded: n/a, not a made-up number
    table = (tmp_path / "report" / "diagnose.md").read_text()
    assert "| a | 2 | 4 |" in table and "2.5 (1 to 7)" in table and "n/a" in table
    with pytest.raises(ValueError, match="no diagnostics record at 100 env steps"):
        diagnose.main([*map(str, files), "--summary-from", "100", "--out", str(tmp_path / "late")])


def test_critic_encoder_grad_scale_scales_the_td_gradient_into_f() -> None:
    from sb3_epr.epr.losses import scale_gradient

    x = th.tensor([1.0, -2.0], requires_grad=True)
    y = scale_gradient(x, 0.25)
    assert th.equal(y, x)  # the forward pass is exact
    y.sum().backward()
    assert th.equal(x.grad, th.full((2,), 0.25))
    assert scale_gradient(x, 1.0) is x
    norms = {}
    for scale in (1.0, 0.1):
        model = EPR("MlpPolicy", "Pendulum-v1", seed=2, critic_encoder_grad_scale=scale, **SMALL)
        model.learn(100)
        data = model.sample_batch(32)
        norms[scale] = (model, data)
    full, small = norms[1.0], norms[0.1]
    # on the same weights and batch, the diagnostic reads a 10 times smaller TD gradient
    small[0].policy.load_state_dict(full[0].policy.state_dict())
    ratio = small[0].diagnose(full[1])["f_grad_norm_td"] / full[0].diagnose(full[1])["f_grad_norm_td"]
    assert ratio == pytest.approx(0.1, rel=1e-4)
    with pytest.raises(ValueError, match="critic_encoder_grad_scale"):
        EPR("MlpPolicy", "Pendulum-v1", critic_encoder_grad_scale=0.0)


def test_the_default_gradient_scale_is_the_full_td_gradient_with_and_without_the_bonus(tmp_path) -> None:
    plain = EPR("MlpPolicy", "Pendulum-v1", **SMALL)
    assert plain.critic_encoder_grad_scale == 1.0 and plain.policy.encoder_per_head  # "per-head f"
    with_bonus = EPR("MlpPolicy", "Pendulum-v1", bonus_coef=1.0, **SMALL)
    assert with_bonus.critic_encoder_grad_scale == 1.0 and not with_bonus.policy.encoder_per_head  # the paper's critic
    with pytest.raises(ValueError, match="critic_encoder_grad_scale"):
        EPR("MlpPolicy", "Pendulum-v1", critic_encoder_grad_scale=None)  # type: ignore[arg-type]
    chosen = EPR("MlpPolicy", "Pendulum-v1", bonus_coef=1.0, critic_encoder_grad_scale=0.5, **SMALL)
    assert chosen.critic_encoder_grad_scale == 0.5  # an explicit value wins
    chosen.save(tmp_path / "chosen")
    assert EPR.load(tmp_path / "chosen").critic_encoder_grad_scale == 0.5  # the value is saved with the model
