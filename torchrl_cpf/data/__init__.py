"""Offline data: DSRL HDF5 io, summaries, scripted behaviour policies, dataset generation."""
from __future__ import annotations

from torchrl_cpf.data.dataset_summary import DatasetSummary, dataset_summary
from torchrl_cpf.data.dsrl_hdf5 import (
    DSRL_KEYS,
    dsrl_hdf5_length,
    iter_dsrl_hdf5_chunks,
    read_dsrl_attrs,
    read_dsrl_hdf5,
    write_dsrl_hdf5,
)
from torchrl_cpf.data.generate_dataset import generate_dataset
from torchrl_cpf.data.scripted_navigation_policy import BehaviourParameters, ScriptedNavigationPolicy
from torchrl_cpf.data.toy_dataset import collect_toy_dataset
from torchrl_cpf.data.toy_navigation_behaviour_policy import ToyNavigationBehaviourPolicy

__all__ = [
    "DSRL_KEYS",
    "BehaviourParameters",
    "DatasetSummary",
    "ScriptedNavigationPolicy",
    "ToyNavigationBehaviourPolicy",
    "collect_toy_dataset",
    "dataset_summary",
    "dsrl_hdf5_length",
    "generate_dataset",
    "iter_dsrl_hdf5_chunks",
    "read_dsrl_attrs",
    "read_dsrl_hdf5",
    "write_dsrl_hdf5",
]
