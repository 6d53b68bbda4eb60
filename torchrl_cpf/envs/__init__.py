"""Environments: the Safety-Gymnasium Goal tasks, the toy navigation env, transforms."""
from __future__ import annotations

from torchrl_cpf.envs.default_action_transform import DefaultActionTransform
from torchrl_cpf.envs.make_env import make_env
from torchrl_cpf.envs.observation_layout import ObservationLayout
from torchrl_cpf.envs.safety_goal_env import TASK_IDS, SafetyGoalEnv, resolve_task
from torchrl_cpf.envs.safety_gymnasium_compat import fast_world_builds, import_safety_gymnasium
from torchrl_cpf.envs.task_defaults import KNOWN_TASKS, TaskDefaults, task_defaults
from torchrl_cpf.envs.thread_keeping_batched_env import (ThreadKeepingParallelEnv,
                                                         ThreadKeepingSerialEnv)
from torchrl_cpf.envs.toy_navigation_env import ToyNavigationEnv
from torchrl_cpf.envs.violation_monitor import ViolationRateMonitor

__all__ = [
    "KNOWN_TASKS",
    "DefaultActionTransform",
    "TASK_IDS",
    "ObservationLayout",
    "SafetyGoalEnv",
    "TaskDefaults",
    "ThreadKeepingParallelEnv",
    "ThreadKeepingSerialEnv",
    "ToyNavigationEnv",
    "ViolationRateMonitor",
    "fast_world_builds",
    "import_safety_gymnasium",
    "make_env",
    "resolve_task",
    "task_defaults",
]
