"""
Training that turns non-finite stops with the last finite state: :class:`FiniteStateGuard`.

Before each ``train()`` call the guard copies the tensors the call changes (parameters, buffers, optimizer
states) into one preallocated copy; after the call one host read tells whether the losses and parameters are
finite. If not, the copy is put back in place (the compiled step keeps working on the same tensors) and a
``FloatingPointError`` names the loss and the update, so that ``save()`` writes the last finite parameters.
"""

import torch as th

from sb3_epr.epr.train_logs import TrainLogs

_CAUSES = (
    "Common causes: observations or rewards of a huge magnitude (normalize them, e.g. with VecNormalize), or too "
    "large learning rates."
)


class FiniteStateGuard:
    """The state before the current ``train()`` call, and the checks that restore it."""

    def __init__(self) -> None:
        self.optimizers: list[th.optim.Optimizer] = []
        self.sources: list[th.Tensor] = []
        self.copies: list[th.Tensor] = []
        self.n_checked = 0
        self.known_states: list[set[int]] = []

    def keep(self, tensors: list[th.Tensor], optimizers: list[th.optim.Optimizer]) -> None:
        """
        Copy ``tensors`` and the optimizers' current states (reusing the copies of the previous call).

        :param tensors: the tensors a ``train()`` call changes (parameters, buffers, ``log_ent_coef``)
        :param optimizers: the optimizers whose state to keep (a state created during the call is dropped on restore)
        """
        self.optimizers = optimizers
        self.known_states = [{id(param) for param in optimizer.state} for optimizer in optimizers]
        states = [
            value
            for optimizer in optimizers
            for state in optimizer.state.values()
            for value in state.values()
            if isinstance(value, th.Tensor)
        ]
        sources = [tensor.detach() for tensor in [*tensors, *states]]
        self.n_checked = len(tensors)  # Adam's states turn non-finite only with the parameters: these are checked
        same = len(sources) == len(self.sources) and all(a is b for a, b in zip(sources, self.sources, strict=True))
        if not same:
            self.sources = sources
            self.copies = [source.clone() for source in sources]
            return
        with th.no_grad():
            th._foreach_copy_(self.copies, self.sources)

    def all_finite(self, extra: list[th.Tensor]) -> bool:
        """Whether ``extra`` (e.g. the losses) and the kept floating tensors are finite: one host read."""
        floating = [source for source in self.sources[: self.n_checked] if source.is_floating_point()]
        norms = [th.stack(th._foreach_norm(floating))] if floating else []
        values = [value.detach().reshape(-1).float() for value in [*extra, *norms]]
        return bool(th.isfinite(th.cat(values)).all()) if values else True

    def restore(self) -> None:
        """Put the copied values back in place, and drop the optimizer states created since the copy."""
        with th.no_grad():
            th._foreach_copy_(self.sources, self.copies)
        for optimizer, known in zip(self.optimizers, self.known_states, strict=True):
            for param in [param for param in optimizer.state if id(param) not in known]:
                del optimizer.state[param]

    def check_updates(self, logs: TrainLogs, updates_before: int, gradient_steps: int) -> None:
        """
        After the updates of a ``train()`` call: if a loss or a parameter is NaN or inf, restore the state of
        before the call and raise a ``FloatingPointError`` naming the loss and the update.

        :param logs: the call's logged losses
        :param updates_before: the number of updates done before the call
        :param gradient_steps: the number of updates of the call
        """
        if self.all_finite(logs.losses()):
            return
        self.restore()
        first, last = updates_before + 1, updates_before + gradient_steps
        culprit = f"the parameters became non-finite in updates {first} to {last}"
        for name, values in logs.values.items():
            bad = [index for index, value in enumerate(values) if not bool(th.isfinite(value).all())]
            if bad:
                per_update = max(len(values) // max(gradient_steps, 1), 1)
                update = first + bad[0] // per_update
                culprit = f"train/{name} became {float(values[bad[0]].reshape(-1)[0])} at update {update}"
                break
        raise FloatingPointError(
            f"EPR stopped: {culprit}. The parameters and optimizer states were restored to their values after "
            f"update {updates_before}, the last finite ones (save() writes those). {_CAUSES}"
        )

    def check_error(self, error: ValueError, updates_before: int, gradient_step: int) -> None:
        """
        A ``ValueError`` raised inside a ``train()`` call: if it comes from NaN or inf (torch's check of the actor's
        distribution, or parameters that are no longer finite), restore the state of before the call and raise a
        ``FloatingPointError`` naming the update; otherwise return (the caller re-raises the error).

        :param error: the error
        :param updates_before: the number of updates done before the call
        :param gradient_step: the index of the failing update inside the call
        """
        if "invalid values" not in str(error) and self.all_finite([]):
            return
        self.restore()
        raise FloatingPointError(
            f"EPR stopped: the actor's action distribution received NaN or inf at update "
            f"{updates_before + gradient_step + 1} (from the observations or the parameters). The parameters and "
            f"optimizer states were restored to their values after update {updates_before}, the last finite ones "
            f"(save() writes those). {_CAUSES}"
        ) from error
