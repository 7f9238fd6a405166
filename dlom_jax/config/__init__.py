"""Typed, frozen configuration with named presets and command-line overrides.

Every experiment takes ``--preset NAME`` and any number of ``--section.field=value``
overrides, e.g. ``--sim.n_capsules=10 --sim.timestep=0.001``. The resolved config is
written next to the results so that a run can be reproduced from its output.

* :mod:`~dlom_jax.config.schema`: the sections (``SimConfig``, ``DataConfig``, ...) and
  their validation;
* :mod:`~dlom_jax.config.presets`: ``paper``, ``quick`` and ``test``;
* :mod:`~dlom_jax.config.overrides`: ``apply_overrides`` and the JSON round trip.
"""

from dlom_jax.config.overrides import (apply_overrides, as_saved, from_dict, override,
                                       section_differences, to_dict, to_json)
from dlom_jax.config.presets import PRESETS, get_preset
from dlom_jax.config.schema import (DYNAMICS_MODELS, REPRESENTATION_MODELS, STRATEGIES,
                                    STATIC_MODELS, STRATEGY_NAMES, BenchConfig, Config,
                                    ConfigError, ControlConfig, DataConfig, DynamicsConfig,
                                    EquilibriaConfig, HandoverConfig, PPOConfig,
                                    PerturbConfig, SimConfig, RobustnessConfig,
                                    SolverStudyConfig, StaticsConfig, TasksConfig,
                                    TrainConfig, TransformersConfig)

__all__ = [
    "DYNAMICS_MODELS", "PRESETS", "REPRESENTATION_MODELS", "STATIC_MODELS", "STRATEGIES",
    "STRATEGY_NAMES", "BenchConfig", "Config", "ConfigError", "ControlConfig", "DataConfig",
    "DynamicsConfig", "EquilibriaConfig", "HandoverConfig", "PPOConfig", "PerturbConfig",
    "SimConfig", "RobustnessConfig", "SolverStudyConfig", "StaticsConfig", "TasksConfig",
    "TrainConfig", "TransformersConfig",
    "apply_overrides", "as_saved", "from_dict", "get_preset", "override",
    "section_differences", "to_dict", "to_json",
]
