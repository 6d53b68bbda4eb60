"""Utilities shared by the recipes: atomic checkpoints, a file lock for cached stages."""
from __future__ import annotations

from torchrl_cpf.utils.checkpoint_manager import CheckpointManager, atomic_torch_save
from torchrl_cpf.utils.file_lock import file_lock

__all__ = ["CheckpointManager", "atomic_torch_save", "file_lock"]
