"""MJX simulator of the planar rod: scene, pure environment, C MuJoCo reference."""

from dlom_jax.sim.env import (INTEGRATION_FIELDS, DLOEnv, SimulationError, State,
                              WorkspaceError, arc_qpos, arc_tip_pose, check_pose,
                              derived_data_mask, raise_if_unstable, travel_steps,
                              workspace_radius)
from dlom_jax.sim.scene import build_model, keypoint_weights, scene_xml

__all__ = [
    "INTEGRATION_FIELDS", "DLOEnv", "SimulationError", "State", "WorkspaceError", "arc_qpos",
    "arc_tip_pose", "build_model", "check_pose", "derived_data_mask", "keypoint_weights",
    "raise_if_unstable",
    "scene_xml", "travel_steps", "workspace_radius",
]
