"""
The optimizer and Polyak steps of a gradient step, behind one small interface (:class:`UpdateSteps`), so that the
step's code is the same whether it runs eagerly or compiled as one graph:

- :class:`EagerSteps`: ``zero_grad(); loss.backward(); step()`` of torch optimizers, SB3's ``polyak_update``, and
  parameters frozen with ``requires_grad_(False)`` while a loss that must not train them is formed;
- :class:`sb3_epr.common.compiled_update.CompiledAdam`: the same Adam update with ``torch.autograd.grad`` and the
  functional ``adam`` (the compiler cannot trace ``Optimizer.step``), Polyak averaging in one ``_foreach_lerp_``,
  and nothing to freeze (it takes the gradients of the named optimizers' parameters only).
"""

from collections.abc import Iterable, Iterator
from contextlib import AbstractContextManager, contextmanager
from typing import Protocol

import torch as th
from stable_baselines3.common.utils import polyak_update
from torch import nn


class UpdateSteps(Protocol):
    """The steps a gradient step takes on its losses and its target networks."""

    def step(self, loss: th.Tensor, *names: str) -> None:
        """One optimizer step of each named optimizer on ``loss`` (``zero_grad``, backward, ``step``)."""
        ...

    def polyak(self, params: Iterable[th.Tensor], target_params: Iterable[th.Tensor], tau: float) -> None:
        """``target <- (1 - tau) target + tau param``, in place."""
        ...

    def frozen(self, *modules: nn.Module) -> AbstractContextManager[None]:
        """Inside it, a loss sends no gradient into the parameters of ``modules`` (inputs still get gradients)."""
        ...


class EagerSteps:
    """
    :class:`UpdateSteps` with torch optimizers, as an eager training loop writes them.

    :param optimizers: the optimizers by name
    """

    def __init__(self, optimizers: dict[str, th.optim.Optimizer]):
        self.optimizers = optimizers

    def step(self, loss: th.Tensor, *names: str) -> None:
        for name in names:
            self.optimizers[name].zero_grad()
        loss.backward()
        for name in names:
            self.optimizers[name].step()

    def polyak(self, params: Iterable[th.Tensor], target_params: Iterable[th.Tensor], tau: float) -> None:
        polyak_update(params, target_params, tau)

    @contextmanager
    def frozen(self, *modules: nn.Module) -> Iterator[None]:
        params = [param for module in modules for param in module.parameters() if param.requires_grad]
        for param in params:
            param.requires_grad_(False)
        try:
            yield
        finally:
            for param in params:
                param.requires_grad_(True)
