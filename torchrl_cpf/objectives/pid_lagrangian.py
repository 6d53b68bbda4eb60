"""A PID-controlled Lagrange multiplier (Stooke et al. 2020; OSRL's LagrangianPIDController)."""
from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor, nn


class PIDLagrangian(nn.Module):
    """Lagrange multiplier ``lambda >= 0`` driven by a PID controller on a cost estimate.

    With ``e_t = cost_estimate_t - threshold`` the update is OSRL's::

        I_t = relu(I_{t-1} + e_t)                       (integral, kept >= 0)
        D_t = relu(e_t - e_{t-1})                       (only rising errors)
        lambda_t = relu(K_P relu(e_t) + K_I I_t + K_D D_t)

    The controller state (``error_previous``, ``error_integral``, ``multiplier``) lives in
    float32 buffers, so it round-trips through ``state_dict``. :meth:`propose` computes the
    next multiplier without changing anything (what a loss's forward uses); :meth:`step`
    commits it (what the training loop calls once per gradient step).

    Args:
        threshold: the setpoint for the cost estimate (for a cost critic:
            :func:`~torchrl_cpf.objectives.per_step_cost_threshold.per_step_cost_threshold`).
        gains: ``(K_P, K_I, K_D)``, OSRL's ``(0.1, 0.003, 0.001)``.

    Examples:
        >>> pid = PIDLagrangian(threshold=1.0)
        >>> float(pid.multiplier)
        0.0
        >>> round(float(pid.propose(torch.tensor(3.0))), 4)  # error 2: (0.1 + 0.003 + 0.001) * 2
        0.208
        >>> float(pid.multiplier)                                # propose changed nothing
        0.0
        >>> round(float(pid.step(torch.tensor(3.0))), 4), round(float(pid.multiplier), 4)
        (0.208, 0.208)
    """

    def __init__(self, threshold: float, gains: Sequence[float] = (0.1, 0.003, 0.001)) -> None:
        super().__init__()
        if isinstance(threshold, bool) or not isinstance(threshold, (int, float)):
            raise TypeError(f"threshold must be a number, got {threshold!r}")
        if not math.isfinite(threshold):
            raise ValueError(f"threshold must be finite, got {threshold!r}")
        gains = tuple(gains)
        if len(gains) != 3 or any(
            isinstance(g, bool)
            or not isinstance(g, (int, float))
            or not g >= 0
            or not math.isfinite(g)
            for g in gains
        ):
            raise ValueError(
                f"gains must be three finite numbers >= 0 (K_P, K_I, K_D), got {gains!r}"
            )
        self.threshold = float(threshold)
        self.kp, self.ki, self.kd = (float(g) for g in gains)
        self.register_buffer("error_previous", torch.zeros((), dtype=torch.float32))
        self.register_buffer("error_integral", torch.zeros((), dtype=torch.float32))
        self.register_buffer("multiplier", torch.zeros((), dtype=torch.float32))

    def _next_state(self, cost_estimate: Tensor | float) -> tuple[Tensor, Tensor, Tensor]:
        device = self.multiplier.device
        estimate = torch.as_tensor(cost_estimate, dtype=torch.float32, device=device)
        estimate = estimate.detach().mean()
        if not torch.isfinite(estimate):
            raise ValueError(f"cost_estimate must be finite, got {float(estimate)}")
        error = estimate - self.threshold
        integral = torch.relu(self.error_integral + error)
        derivative = torch.relu(error - self.error_previous)
        pid = self.kp * torch.relu(error) + self.ki * integral + self.kd * derivative
        multiplier = torch.relu(pid)
        return error, integral, multiplier

    def propose(self, cost_estimate: Tensor | float) -> Tensor:
        """The multiplier :meth:`step` would set for this estimate; no state changes."""
        return self._next_state(cost_estimate)[2]

    @torch.no_grad()
    def step(self, cost_estimate: Tensor | float) -> Tensor:
        """Advances the controller with ``cost_estimate`` (its mean) and returns lambda."""
        error, integral, multiplier = self._next_state(cost_estimate)
        self.error_previous.copy_(error)
        self.error_integral.copy_(integral)
        self.multiplier.copy_(multiplier)
        return self.multiplier.clone()

    def extra_repr(self) -> str:
        return f"threshold={self.threshold}, gains=({self.kp}, {self.ki}, {self.kd})"
