"""Data collection (random-destination policy, batched MJX rollouts) and the dataset."""

from dlom_jax.data.collect import (CollectStats, collect, collection_program, open_dataset,
                                   trajectory_program,
                                   trajectory_keys, trajectory_mesh)
from dlom_jax.data.dataset import (SCHEMA_VERSION, Dataset, DatasetError, DatasetWriter,
                                   FieldStats, dataset_id, gather_windows, load_dataset,
                                   split_indices, window_index)
from dlom_jax.data.policy import PolicyState, RandomDestinationPolicy, sample_destination

__all__ = [
    "SCHEMA_VERSION", "CollectStats", "Dataset", "DatasetError", "DatasetWriter", "FieldStats",
    "PolicyState", "RandomDestinationPolicy", "collect", "collection_program", "dataset_id",
    "gather_windows", "load_dataset", "open_dataset", "sample_destination", "split_indices",
    "trajectory_program", "trajectory_keys", "trajectory_mesh", "window_index",
]
