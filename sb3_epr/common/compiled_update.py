"""
The pieces that let ``torch.compile`` capture EPR's whole gradient step as one graph (``EPR(compile_update=...)``).

Three things in a plain PyTorch training step stop the compiler; inside the compiled step they are replaced by
equivalents it can trace, and the eager step is left exactly as it was:

* ``loss.backward()`` and ``torch.autograd.grad`` break the graph unless ``torch._dynamo.config.trace_autograd_ops``
  is on (torch >= 2.11); :class:`CompiledUpdate` turns it on while it compiles and runs the step.
* ``Optimizer.step()`` always breaks the graph (``_use_grad_for_differentiable`` calls
  ``torch._dynamo.graph_break()``), and so does ``zero_grad()``. :class:`CompiledAdam` takes the gradients with
  ``torch.autograd.grad`` and applies the same Adam update through the functional ``torch.optim.adam.adam``, on the
  optimizer's own state (so eager steps, ``save`` and ``load`` see the same moments and step counts). The learning
  rate is a 0-d tensor filled once per ``train()`` call, so a schedule never recompiles and never syncs.
* Polyak averaging is one ``torch._foreach_lerp_`` (:meth:`CompiledAdam.polyak`).

Inductor's own random numbers differ from eager's; the step is compiled with ``fallback_random=True`` so that the
actor's samples are eager's draws, in the same order, and a compiled run follows the eager one within float
round-off.
"""

import contextlib
import warnings
from collections.abc import Callable, Iterable, Iterator, Sequence
from typing import Any

import torch as th
from torch import nn
from torch.optim.adam import adam as functional_adam

# The torch.compile arguments of compile_update=True; a dict given by the user is merged over them
DEFAULT_COMPILE_KWARGS: dict[str, Any] = {"fullgraph": True, "dynamic": False}
_ADAMS = (th.optim.Adam, th.optim.AdamW)


def compile_kwargs(compile_update: bool | dict[str, Any]) -> dict[str, Any] | None:
    """
    The ``torch.compile`` arguments of a ``compile_update`` value, or None for the eager step.

    :param compile_update: False, True, or a dict of ``torch.compile`` arguments (merged over
        ``fullgraph=True, dynamic=False``)
    """
    if compile_update is False or compile_update is None:
        return None
    if compile_update is True:
        return dict(DEFAULT_COMPILE_KWARGS)
    if isinstance(compile_update, dict):
        unknown = set(compile_update) - {"fullgraph", "dynamic", "backend", "mode", "options", "disable"}
        if unknown:
            raise ValueError(f"compile_update got unknown torch.compile arguments {sorted(unknown)}")
        return {**DEFAULT_COMPILE_KWARGS, **compile_update}
    raise TypeError(f"compile_update must be False, True or a dict of torch.compile arguments, got {compile_update!r}")


def check_adam(optimizer: th.optim.Optimizer) -> None:
    """The compiled step applies Adam's update itself: refuse other optimizers (and Adam options it does not do)."""
    if not isinstance(optimizer, _ADAMS):
        raise TypeError(f"compile_update supports Adam and AdamW optimizers, got {type(optimizer).__name__}")
    for group in optimizer.param_groups:
        if group.get("differentiable") or isinstance(group["betas"][0], th.Tensor):
            raise ValueError("compile_update does not support differentiable Adam or tensor betas")


def init_adam_state(optimizer: th.optim.Optimizer) -> None:
    """Create Adam's state of every parameter that has none, as ``Adam._init_group`` does before its first step."""
    for group in optimizer.param_groups:
        for param in group["params"]:
            state = optimizer.state[param]
            if len(state) != 0:
                continue
            if group["capturable"] or group["fused"]:
                dtype = th.float32 if group["fused"] else th.get_default_dtype()
                state["step"] = th.zeros((), dtype=dtype, device=param.device)
            else:
                state["step"] = th.tensor(0.0, dtype=th.get_default_dtype(), device="cpu")
            state["exp_avg"] = th.zeros_like(param, memory_format=th.preserve_format)
            state["exp_avg_sq"] = th.zeros_like(param, memory_format=th.preserve_format)
            if group["amsgrad"]:
                state["max_exp_avg_sq"] = th.zeros_like(param, memory_format=th.preserve_format)


class _AdamGroup:
    """One param group of an Adam optimizer as the compiled step reads it: tensors and constants, no optimizer."""

    def __init__(self, optimizer: th.optim.Optimizer, group: dict[str, Any]):
        self.group = group
        self.params: list[th.Tensor] = list(group["params"])
        states = [optimizer.state[param] for param in self.params]
        self.exp_avgs = [state["exp_avg"] for state in states]
        self.exp_avg_sqs = [state["exp_avg_sq"] for state in states]
        self.max_exp_avg_sqs = [state["max_exp_avg_sq"] for state in states] if group["amsgrad"] else []
        for param, state in zip(self.params, states, strict=True):
            if state["step"].device != param.device:  # a CPU step counter (unfused Adam) would keep CUDA graphs off
                state["step"] = state["step"].to(param.device)
        self.steps = [state["step"] for state in states]
        self.lr = th.tensor(float(group["lr"]), device=self.params[0].device)  # filled by refresh(): no recompile
        self.options: dict[str, Any] = dict(
            capturable=group["capturable"],
            decoupled_weight_decay=group.get("decoupled_weight_decay", isinstance(optimizer, th.optim.AdamW)),
            amsgrad=group["amsgrad"],
            beta1=group["betas"][0],
            beta2=group["betas"][1],
            weight_decay=group["weight_decay"],
            eps=group["eps"],
            maximize=group["maximize"],
        )

    def is_current(self, optimizer: th.optim.Optimizer) -> bool:
        """Whether the optimizer still holds these very state tensors (``load_state_dict`` replaces them)."""
        pairs = zip(self.params, self.exp_avgs, strict=True)
        return all(optimizer.state[param].get("exp_avg") is avg for param, avg in pairs)

    def step(self, grads: Sequence[th.Tensor | None]) -> None:
        """Adam's update of the parameters that got a gradient (eager Adam skips the others as well)."""
        chosen = [i for i, grad in enumerate(grads) if grad is not None]
        if not chosen:
            return
        functional_adam(
            [self.params[i] for i in chosen],
            [grads[i] for i in chosen],  # type: ignore[misc]
            [self.exp_avgs[i] for i in chosen],
            [self.exp_avg_sqs[i] for i in chosen],
            [self.max_exp_avg_sqs[i] for i in chosen] if self.max_exp_avg_sqs else [],
            [self.steps[i] for i in chosen],
            foreach=False,
            fused=False,
            lr=self.lr,
            **self.options,
        )


class CompiledAdam:
    """
    The Adam optimizers of a model in the form the compiled step uses (its
    :class:`~sb3_epr.common.update_steps.UpdateSteps`): ``step(loss, *names)`` is
    ``zero_grad(); loss.backward(); step()`` of each named optimizer. It takes the gradients of ``loss`` for those
    optimizers' parameters only (``torch.autograd.grad``), then applies Adam's update (``torch.optim.adam.adam``)
    to the optimizers' own state, which is created here if missing (as Adam creates it lazily). Nothing inside
    reads the optimizer objects (torch.compile guards every hyper-parameter of an optimizer it sees, so a new
    learning rate would recompile): the learning rates are 0-d tensors that :meth:`refresh` fills once per
    ``train()`` call (a host write, no sync).

    :param optimizers: the optimizers by name
    """

    def __init__(self, optimizers: dict[str, th.optim.Optimizer]):
        for optimizer in optimizers.values():
            check_adam(optimizer)
            init_adam_state(optimizer)
        self.optimizers = dict(optimizers)
        self.groups = {
            name: [_AdamGroup(optimizer, group) for group in optimizer.param_groups]
            for name, optimizer in optimizers.items()
        }

    def is_current(self) -> bool:
        """False when an optimizer's state was replaced (``load_state_dict``) since this was built."""
        return all(
            group.is_current(self.optimizers[name]) for name, groups in self.groups.items() for group in groups
        )

    def refresh(self) -> None:
        """Copy the param groups' current (float) learning rates into the tensors the compiled step reads."""
        for groups in self.groups.values():
            for group in groups:
                group.lr.fill_(float(group.group["lr"]))

    def learning_rate(self, name: str) -> th.Tensor:
        """The learning-rate tensor of the first param group of optimizer ``name``."""
        return self.groups[name][0].lr

    def step(self, loss: th.Tensor, *names: str) -> None:
        """
        One Adam step of each named optimizer on ``loss``.

        :param loss: the scalar loss
        :param names: which optimizers
        """
        groups = [group for name in names for group in self.groups[name]]
        params = [param for group in groups for param in group.params]
        grads = th.autograd.grad(loss, params, allow_unused=True)
        start = 0
        with th.no_grad():
            for group in groups:
                group.step(grads[start : start + len(group.params)])
                start += len(group.params)

    def polyak(self, params: Iterable[th.Tensor], target_params: Iterable[th.Tensor], tau: float) -> None:
        """Polyak averaging in place, ``target <- target + tau (param - target)``, in one ``_foreach_lerp_``."""
        with th.no_grad():
            th._foreach_lerp_(list(target_params), list(params), tau)

    @contextlib.contextmanager
    def frozen(self, *modules: nn.Module) -> Iterator[None]:
        """Nothing to do: :meth:`step` takes the gradients of the named optimizers' parameters only."""
        yield




@contextlib.contextmanager
def _compiler_settings() -> Iterator[None]:
    """Trace backward/autograd.grad into the graph; inductor draws random numbers as eager does."""
    import torch._dynamo
    import torch._inductor.config

    # Each model compiles its own entry of the one gradient_step code object: allow more than 8 models a process
    limit = max(int(torch._dynamo.config.recompile_limit), 64)
    dynamo = torch._dynamo.config.patch(trace_autograd_ops=True, recompile_limit=limit)
    with dynamo, torch._inductor.config.patch(fallback_random=True):
        yield


class CompiledUpdate:
    """
    A gradient step compiled with ``torch.compile`` and run with the settings of :func:`_compiler_settings`.

    The step takes its update steps (:class:`~sb3_epr.common.update_steps.UpdateSteps`) as its first argument:
    the compiled step gets ``compiled_steps`` (a :class:`CompiledAdam`), the eager fallback gets
    ``eager_steps()``. If the compiler cannot be used (no C++ compiler, an unsupported Python, a backend error),
    the first call warns and every call from then on runs the eager step: a model saved with ``compile_update``
    still trains anywhere. An error after the compiled step has run once is raised (it is not a missing compiler).

    With CUDA graphs (``mode="reduce-overhead"`` or ``"max-autotune"``), each call starts a new CUDA-graph step
    and its outputs are copied by ``copy_outputs`` (a replay overwrites the previous replay's outputs).

    :param step: the gradient step, ``step(update_steps, *args)``
    :param kwargs: the ``torch.compile`` arguments
    :param compiled_steps: the update steps of the compiled step
    :param eager_steps: makes the update steps of the eager step
    :param copy_outputs: copies the step's outputs (used with CUDA graphs)
    """

    def __init__(
        self,
        step: Callable[..., Any],
        kwargs: dict[str, Any],
        compiled_steps: CompiledAdam,
        eager_steps: Callable[[], Any],
        copy_outputs: Callable[[Any], Any] | None = None,
    ):
        self.step = step
        self.kwargs = kwargs
        self.compiled_steps = compiled_steps
        self.eager_steps = eager_steps
        self.cuda_graphs = kwargs.get("mode") in ("reduce-overhead", "max-autotune")
        self.copy_outputs = copy_outputs
        self.compiled: Callable[..., Any] | None = None
        self.fell_back = False
        self.n_compiled_calls = 0
        try:
            self.compiled = th.compile(step, **kwargs)
        except Exception as error:  # e.g. "Dynamo is not supported on this Python", an unknown backend
            self._fall_back(error)

    def _fall_back(self, error: BaseException) -> None:
        self.fell_back = True
        self.compiled = None
        warnings.warn(
            f"compile_update: torch.compile is not usable here ({type(error).__name__}: {str(error)[:300]}); "
            "the gradient step runs eagerly (same numbers, not faster).",
            RuntimeWarning,
            stacklevel=3,
        )

    def __call__(self, *args: Any) -> Any:
        if self.compiled is None:
            return self.step(self.eager_steps(), *args)
        try:
            with _compiler_settings():
                if self.cuda_graphs:
                    th.compiler.cudagraph_mark_step_begin()
                result = self.compiled(self.compiled_steps, *args)
                if self.cuda_graphs and self.copy_outputs is not None:
                    result = self.copy_outputs(result)
        except Exception as error:
            if self.n_compiled_calls > 0:
                raise
            # Compilation happens before the graph runs (on fake tensors, the RNG state restored): nothing moved
            self._fall_back(error)
            return self.step(self.eager_steps(), *args)
        self.n_compiled_calls += 1
        return result

    def explain(self, *args: Any) -> Any:
        """``torch._dynamo.explain`` of the step on these arguments (graph count and breaks), with its settings."""
        import torch._dynamo

        with _compiler_settings():
            return torch._dynamo.explain(self.step)(self.compiled_steps, *args)
