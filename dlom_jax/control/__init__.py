"""Control: the force-space planner, the gradient MPC, its closed loop in the simulator,
the task suites, the strategies and their metrics."""

from dlom_jax.control.closed_loop import (Hyper, LoopCarry, ModelPlant, SimPlant, episode_init,
                                          episode_segment, model_loop, run_episode, shape_rmse)
from dlom_jax.control.mpc import OPTIMIZERS, optimise_actions, plan_errors, shape_error, warm_start
from dlom_jax.control.perturbations import Perturbation, stack_perturbations
from dlom_jax.control.planner import force_waypoints, plan_waypoints
from dlom_jax.control.strategies import (EpisodesProgram, Models, Setting, episodes_program,
                                         run_episodes, run_policy_episode, run_task,
                                         stack_settings, strategy_setting)
from dlom_jax.control.tasks import (TaskError, TaskSuite, check_target, load_suites,
                                    make_suites, open_or_make_suites, save_suites)

__all__ = ["OPTIMIZERS", "EpisodesProgram", "Hyper", "LoopCarry", "ModelPlant", "Models",
           "SimPlant", "Setting", "TaskError",
           "TaskSuite", "check_target", "episode_init", "episode_segment", "episodes_program",
           "force_waypoints", "load_suites", "make_suites", "model_loop", "open_or_make_suites",
           "optimise_actions", "Perturbation", "plan_errors", "plan_waypoints", "run_episode",
           "run_episodes", "run_policy_episode", "run_task", "save_suites", "shape_error",
           "shape_rmse", "stack_perturbations", "stack_settings", "strategy_setting",
           "warm_start"]
