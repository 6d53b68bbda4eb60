r"""A hand-built, nearly exact safety-margin estimator for the toy navigation task.

On :class:`~torchrl_cpf.envs.toy_navigation_env.ToyNavigationEnv` the next hazard lidar follows
from the current one to first order: a step moves the agent by ``Delta p = max_step * a``, and the
closeness ``(R - dist) / R`` of a hazard seen in bin ``h`` changes by about
``(Delta p . u_h) / R`` with ``u_h`` the bin's centre direction. So

    z^h(s, a) = o_h(s) + (max_step / R) * (a . u_h) - m_h

is a good model of the training target ``z^h(s') = o_h(s') - m_h`` (its errors: the bin's width,
the curvature of the distance and bin changes, none of which moves ``max_h z^h`` much). It is
exactly representable by a
:class:`~torchrl_cpf.modules.safety_margin_estimator.SafetyMarginEstimator` with ReLU layers of
width ``n_h + 4``: the first layer copies the (non-negative) lidar entries and splits the action
into ``relu(a_x), relu(-a_x), relu(a_y), relu(-a_y)``, the second is the
identity, the head layer combines them. Measured on 12,800 transitions of
``collect_toy_dataset(128, seed=99, env_kwargs={"horizon": 100})``: mean absolute error of
``d = max_h z^h`` 0.001 (max 0.009); every ``c = 1`` step scores above the 99th percentile of the
``c = 0`` steps. The guarantee harness uses it as its *good* estimator, next to trained MLPs that
are much worse on this task (their heads must learn each bin's discontinuous target).

Examples:
    >>> import torch
    >>> from torchrl_cpf.envs.toy_navigation_env import ToyNavigationEnv
    >>> from torchrl_cpf.modules.first_order_lidar_estimator import first_order_lidar_estimator
    >>> env = ToyNavigationEnv(num_envs=64, seed=0)
    >>> estimator = first_order_lidar_estimator(env)
    >>> td = env.rand_step(env.reset())
    >>> predicted = estimator(td)["unsafe_logit"].squeeze(-1)
    >>> target = estimator.target_margins(td["next", "observation"]).max(-1).values
    >>> bool((predicted - target).abs().max() < 0.02)
    True
"""
from __future__ import annotations

import math
from typing import Any

import torch

from torchrl_cpf.envs.toy_navigation_env import ToyNavigationEnv
from torchrl_cpf.modules.safety_margin_estimator import SafetyMarginEstimator

__all__ = ["first_order_lidar_estimator"]


def first_order_lidar_estimator(env: Any) -> SafetyMarginEstimator:
    """The first-order lidar model of the module docstring as a ``SafetyMarginEstimator``.

    Args:
        env: the ``ToyNavigationEnv`` (or a ``TransformedEnv`` around one) whose geometry
            (lidar bins and range, step size, hazard threshold) the model uses.

    Returns:
        A ``SafetyMarginEstimator`` on the ``hazards_lidar`` components with margins
        ``env.hazard_lidar_threshold``, hidden sizes ``[n_h + 4, n_h + 4]`` and
        ``calibration_bias = 0``.

    Raises:
        TypeError: ``env`` is not a ``ToyNavigationEnv`` (or a transformed one).

    Examples:
        >>> env = ToyNavigationEnv(num_envs=1, lidar_bins=8)
        >>> first_order_lidar_estimator(env).hidden_sizes
        [12, 12]
    """
    base = getattr(env, "base_env", env)
    if not isinstance(base, ToyNavigationEnv):
        raise TypeError(
            f"env must be a ToyNavigationEnv or a TransformedEnv around one, got "
            f"{type(env).__name__}"
        )
    indices = base.observation_layout().indices(["hazards_lidar"])
    heads = int(indices.numel())
    width = heads + 4
    estimator = SafetyMarginEstimator(
        base.observation_dim, 2, indices, margins=base.hazard_lidar_threshold,
        hidden_sizes=[width, width],
    )
    network = estimator.module
    gain = base.max_step / base.lidar_max_dist
    angles = (torch.arange(heads, dtype=torch.float64) + 0.5) * (2.0 * math.pi / heads)
    cos, sin = gain * angles.cos(), gain * angles.sin()
    rows = torch.arange(heads)
    with torch.no_grad():
        observation_weight, action_weight = network.first_layer.weights
        observation_weight.zero_()
        observation_weight[rows, indices] = 1.0  # relu(o_h) = o_h: lidar entries are >= 0
        action_weight.zero_()
        action_weight[heads:, :] = torch.tensor([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])
        network.first_layer.bias.zero_()
        network.trunk[1].weight.copy_(torch.eye(width))
        network.trunk[1].bias.zero_()
        head = torch.zeros(heads, width, dtype=torch.float64)
        head[rows, rows] = 1.0
        head[:, heads], head[:, heads + 1] = cos, -cos
        head[:, heads + 2], head[:, heads + 3] = sin, -sin
        network.trunk[3].weight.copy_(head.to(torch.float32))
        network.trunk[3].bias.fill_(-base.hazard_lidar_threshold)
    return estimator
