"""
compile_update: the whole gradient step as one compiled graph, the same numbers as eager, the saved flag and the
eager fallback.

COMPILE TESTS: three of them compile a tiny model with inductor (about 20 s each on a busy 2-core machine); the
others only trace it (a few seconds) or make the compile attempt fail on purpose (no compiling at all).
"""

import warnings

import numpy as np
import pytest
import torch as th

import sb3_epr.common.compiled_update as compiled_update
from sb3_epr import EPR

pytestmark = pytest.mark.compile  # every test here: deselect them with -m "not compile"

LOSSES = ("train/critic_loss", "train/actor_loss", "train/representation_loss", "train/ent_coef", "train/ent_coef_loss")


def _model(small_kwargs, compile_update, **kwargs) -> EPR:
    model = EPR("MlpPolicy", "Pendulum-v1", seed=0, compile_update=compile_update, **{**small_kwargs, **kwargs})
    model.learn(small_kwargs["learning_starts"] + 20)  # random steps, then 20 updates (the first one compiles)
    return model


def _updates(model: EPR, n_updates: int) -> np.ndarray:
    """The logged losses of ``n_updates`` single updates, from fixed seeds (torch and numpy)."""
    th.manual_seed(7)
    np.random.seed(7)
    losses = []
    for _ in range(n_updates):
        model.train(1, model.batch_size)
        losses.append([model.logger.name_to_value[name] for name in LOSSES])
    return np.array(losses)


def _max_parameter_difference(first: EPR, second: EPR) -> float:
    pairs = zip(first.policy.state_dict().values(), second.policy.state_dict().values(), strict=True)
    return max(float((a - b).abs().max()) for a, b in pairs)


@pytest.fixture(scope="module")
def eager_reference():
    """An eager model and its 50 updates (shared by the compiled tests)."""
    from tests.conftest import SMALL

    th.set_num_threads(1)
    # the paper's critic (one f shared by the heads): its round-off stays near float precision for many updates
    small = {**SMALL, "policy_kwargs": {**SMALL["policy_kwargs"], "encoder_per_head": False}}
    model = _model(small, False)
    return small, model, _updates(model, 50)


@pytest.mark.parametrize("mode", ["none", "pessimistic", "actor reads a GRU"])
def test_one_graph_without_breaks(small_kwargs, mode):
    """
    torch._dynamo.explain: the whole step (with the LCB's bonus terms too, or with a GRU f whose encoding the actor
    reads) is one graph, no break.
    """
    kwargs: dict = dict(bonus_coef=1.0) if mode == "pessimistic" else dict(n_extra_negatives=8)
    if mode == "actor reads a GRU":
        kwargs["history_length"] = 3
        small_kwargs["policy_kwargs"].update(
            history_encoder="gru", history_encoder_kwargs=dict(hidden_dim=8), actor_reads_encoding=True
        )
        mode = "none"
    model = _model(small_kwargs, False, **kwargs)
    model.compile_update = True  # explain() traces the step once (nothing is compiled)
    if mode != "none":
        model.bonus_state.attach(model.elliptical_bonus, 0.5)
    step = model._compiled_step()
    explanation = step.explain(
        model.sample_batch(model.batch_size), model.sample_extra_negatives(), True, mode, model._compiled_beta
    )
    reasons = [str(reason.reason)[:300] for reason in explanation.break_reasons]
    assert explanation.graph_break_count == 0, reasons
    assert explanation.graph_count == 1


def test_same_numbers_as_eager(eager_reference):
    """The same seed: the first 50 updates give eager's losses and parameters within float round-off (inductor)."""
    small, eager, eager_losses = eager_reference
    model = _model(small, True)
    assert model.update_is_compiled
    losses = _updates(model, 50)
    assert model._compiled_update is not None and model._compiled_update.n_compiled_calls == 70
    # The first updates agree to float round-off; round-off then grows (Adam divides by small moments)
    np.testing.assert_allclose(losses[:5], eager_losses[:5], rtol=1e-3, atol=1e-4)  # seen: 1.1e-5
    np.testing.assert_allclose(losses, eager_losses, rtol=2e-2, atol=2e-2)  # seen: 16% of this
    assert _max_parameter_difference(eager, model) < 1e-3  # seen: 7e-5 (a wrong draw or lr: > 1e-2)
    # Polyak moved the targets (a wrong tau or a missing lerp_ would show here)
    policy, reference = model.policy, eager.policy
    for target in ("history_encoder_target", "critic_target"):
        ours, theirs = getattr(policy, target).state_dict(), getattr(reference, target).state_dict()
        assert max(float((ours[k] - theirs[k]).abs().max()) for k in ours) < 1e-3
    # Adam's step counts went on in the optimizers' own state (what save/load keeps)
    step = next(iter(model.policy.critic_optimizer.state.values()))["step"]
    assert float(step) == float(next(iter(eager.policy.critic_optimizer.state.values()))["step"]) == 70


def test_same_numbers_as_eager_with_an_f_per_head(small_kwargs):
    """EPR's default f per head, compiled: eager's losses and parameters within round-off (looser than the shared f)."""
    assert EPR("MlpPolicy", "Pendulum-v1", **small_kwargs).policy.encoder_per_head  # the default
    eager = _model(small_kwargs, False)
    eager_losses = _updates(eager, 20)
    model = _model(small_kwargs, True)
    assert model.update_is_compiled
    losses = _updates(model, 20)
    # Round-off grows faster here: from the second update, Adam's normalised steps of the small actor amplify the
    # compiled kernels' last-bit differences (seen: 1e-5 in the actor's weights after 3 updates, 1.2% at most in a loss
    # after 25 updates; a wrong draw, learning rate or head gives differences of order 1)
    np.testing.assert_allclose(losses, eager_losses, rtol=5e-2, atol=2e-2)
    assert _max_parameter_difference(eager, model) < 1e-3  # seen: 2.4e-4 after 70 updates


def test_reduce_overhead_path_runs_on_cpu(eager_reference):
    """compile_update=dict(mode="reduce-overhead") (CUDA graphs on a GPU) runs on CPU, with eager's numbers."""
    small, _, eager_losses = eager_reference
    model = _model(small, dict(mode="reduce-overhead"))
    assert model.update_is_compiled
    losses = _updates(model, 3)
    np.testing.assert_allclose(losses, eager_losses[:3], rtol=1e-3, atol=1e-4)


def _broken_compile(*args, **kwargs):
    raise RuntimeError("no working C++ compiler (simulated)")


def _compile_that_fails_when_called(function, **kwargs):
    def compiled(*args):
        raise RuntimeError("inductor: C++ compile error (simulated)")

    return compiled


@pytest.mark.parametrize("broken", [_broken_compile, _compile_that_fails_when_called])
def test_saved_flag_and_eager_fallback(small_kwargs, tmp_path, monkeypatch, broken):
    """The flag is saved; where the compiler fails, load() + train() warn and run the eager step (eager's numbers)."""
    setting = dict(mode="max-autotune-no-cudagraphs")
    model = _model(small_kwargs, False)
    model.compile_update = setting  # as if built with it (nothing compiled yet in this test)
    model.save(tmp_path / "model")
    model.save_replay_buffer(tmp_path / "buffer")
    model.compile_update = False
    monkeypatch.setattr(compiled_update.th, "compile", broken)
    loaded = EPR.load(tmp_path / "model", env=model.get_env())
    assert loaded.compile_update == setting
    loaded.load_replay_buffer(tmp_path / "buffer")
    loaded.set_logger(model.logger)
    with pytest.warns(RuntimeWarning, match="runs eagerly"):
        loaded_losses = _updates(loaded, 3)
    assert not loaded.update_is_compiled
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # one warning, not one per update
        _updates(loaded, 1)
    loaded.compile_update = False
    # The fallback is the eager step itself: same numbers as the eager model, exactly
    np.testing.assert_array_equal(loaded_losses, _updates(model, 3))


def test_compile_update_checks(small_kwargs):
    with pytest.raises(TypeError, match="compile_update"):
        EPR("MlpPolicy", "Pendulum-v1", compile_update="yes", **small_kwargs)
    with pytest.raises(ValueError, match="unknown torch"):
        EPR("MlpPolicy", "Pendulum-v1", compile_update=dict(modes="default"), **small_kwargs)
    with pytest.raises(ValueError, match="use_sde"):
        EPR("MlpPolicy", "Pendulum-v1", compile_update=True, use_sde=True, **small_kwargs)
    model = EPR("MlpPolicy", "Pendulum-v1", compile_update=True, **small_kwargs)
    model.policy.critic_optimizer = th.optim.SGD(model.critic.parameters(), lr=1e-3)
    with pytest.raises(TypeError, match="Adam"):
        model._compiled_step()


def test_learning_rate_schedule_does_not_recompile(small_kwargs):
    """The learning rates are tensors filled once per train() call: a schedule changes them, not the graph."""
    small_kwargs["learning_starts"] = 60
    model = EPR("MlpPolicy", "Pendulum-v1", seed=0, compile_update=dict(backend="eager"), learning_rate=lambda p: 1e-3 * p,
                **small_kwargs)
    model.learn(small_kwargs["learning_starts"] + 10)
    from torch._dynamo.utils import counters

    graphs = counters["stats"]["unique_graphs"]
    model._current_progress_remaining = 0.5
    model.train(3, model.batch_size)  # several steps a call: nothing the step reads grows from step to step
    critic_lr = model._compiled_adam.learning_rate("critic")
    assert float(critic_lr) == pytest.approx(5e-4) == model.policy.critic_optimizer.param_groups[0]["lr"]
    assert counters["stats"]["unique_graphs"] == graphs  # no new graph for the new learning rate


def test_set_parameters_rebuilds_the_compiled_step(small_kwargs):
    """set_parameters replaces the optimizers' state: the next train() builds the compiled step again, on it."""
    model = _model(small_kwargs, True)
    first = model._compiled_update
    assert model.update_is_compiled and first is not None
    donor = EPR("MlpPolicy", "Pendulum-v1", seed=1, **small_kwargs)
    donor.learn(small_kwargs["learning_starts"] + 5)
    model.set_parameters(donor.get_parameters())
    model.train(1, model.batch_size)
    assert model._compiled_update is not first and model.update_is_compiled
    step = next(iter(model.policy.critic_optimizer.state.values()))["step"]
    assert float(step) == 5 + 1  # the donor's 5 Adam steps, then this one: the compiled step updates the new state
