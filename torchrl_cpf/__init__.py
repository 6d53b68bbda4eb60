"""torchrl-cpf: chance-constrained policy filtering for safe offline RL, TorchRL-native."""
from __future__ import annotations

__version__ = "0.1.0"
