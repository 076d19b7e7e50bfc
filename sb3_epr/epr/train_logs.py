"""The values that one ``train()`` call logs, kept as tensors and read once at its end (no host sync per step)."""

from typing import Any, ClassVar

import torch as th


class TrainLogs:
    """The losses (and bonuses) of the gradient steps of one ``train()`` call, as detached tensors."""

    names: ClassVar[tuple[str, ...]] = ("representation_loss", "critic_loss", "actor_loss", "ent_coef", "ent_coef_loss")

    def __init__(self) -> None:
        self.values: dict[str, list[th.Tensor]] = {name: [] for name in self.names}
        self.bonuses: list[th.Tensor] = []

    def add(self, name: str, value: th.Tensor) -> None:
        self.values[name].append(value)

    def add_bonus(self, bonus: th.Tensor) -> None:
        self.bonuses.append(bonus.detach().reshape(-1))

    def cloned(self) -> "TrainLogs":
        """A copy with copied tensors (a CUDA-graph replay overwrites the previous replay's outputs)."""
        copy = TrainLogs()
        copy.values = {name: [value.clone() for value in values] for name, values in self.values.items()}
        copy.bonuses = [bonus.clone() for bonus in self.bonuses]
        return copy

    def extend(self, other: "TrainLogs") -> None:
        """Append the values of ``other`` (one gradient step's) to these."""
        for name, values in other.values.items():
            self.values[name].extend(values)
        self.bonuses.extend(other.bonuses)

    def losses(self) -> list[th.Tensor]:
        """Every logged value, in one list."""
        return [value for values in self.values.values() for value in values]

    def record(self, logger: Any) -> None:
        """Record the means as ``train/<name>`` (and the bonus's mean and max) in an SB3 logger."""
        for name, values in self.values.items():
            if values:
                logger.record(f"train/{name}", th.stack(values).mean().item())
        if self.bonuses:
            bonuses = th.cat(self.bonuses)
            logger.record("train/bonus_mean", bonuses.mean().item())
            logger.record("train/bonus_max", bonuses.max().item())
