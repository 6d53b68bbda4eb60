"""Utilities shared by the recipes: atomic checkpoints."""
from __future__ import annotations

from torchrl_cpf.utils.checkpoint_manager import CheckpointManager, atomic_torch_save

__all__ = ["CheckpointManager", "atomic_torch_save"]
