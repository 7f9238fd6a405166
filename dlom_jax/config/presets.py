"""Named presets: ``paper`` (the paper's scale), ``quick`` (the CPU demo) and ``test`` (CI)."""

from __future__ import annotations

from dlom_jax.config.schema import (BenchConfig, Config, ConfigError, ControlConfig, DataConfig,
                                    DynamicsConfig, EquilibriaConfig, HandoverConfig,
                                    PPOConfig, SimConfig,
                                    RobustnessConfig, SolverStudyConfig, StaticsConfig,
                                    TasksConfig, TrainConfig, TransformersConfig)

def _paper() -> Config:
  return Config(name="paper")


def _quick() -> Config:
  # Six capsules: on XLA's CPU backend a vmapped MJX step of a chain of 8 or more runs
  # ~100x slower than of 6 (not so on the GPU), and the quick preset must batch. The
  # dynamics models are narrower than the paper's (64 wide, one attention layer) and the
  # episodes shorter, so that the whole pipeline runs in under 8 minutes on 2 cores
  # (make demo: two stages at a time, 192 trajectories, the transformers trained for 1,000
  # steps and the strategies in one program, control.one_program, to save compiles). The
  # 192 trajectories are one chunk: on 2 cores a batched step of 192 rods costs 1.3 times
  # one of 96 (1.34 s and 1.0 s), so two chunks of 96 took half as long again.
  # PPO trains for one iteration only (2,560 environment steps on 20-step episodes; each
  # batched step of the simulator costs about a second on 2 cores, 1.0 s for 96 rods):
  # here it has only to show that the RL stage runs, and it evaluates only after that
  # iteration (ppo.num_evals=1), which saves a compile of brax's evaluation (18 s on 2
  # cores; see dlom_jax.rl.ppo.brax_num_evals). The episodes last 40 steps, so the
  # tasks are those whose gripper travel at u_max takes at most 30 of them
  # (tasks.max_travel_steps); a pool of 256 poses holds enough large ones among those.
  # The task pools' equilibria come from the static map's continuation
  # (tasks.source=exact, 2 s), not from settling the simulator, which took 115 s of the
  # shape-control stage and 55 s of PPO's on 2 cores; the helper's settling (60 control
  # steps, not 100) serves the stages that still settle.
  return Config(
      name="quick",
      sim=SimConfig(n_capsules=6, n_keypoints=7, equilibrium_settle_steps=60),
      data=DataConfig(n_trajectories=192, n_steps=60, chunk_trajectories=192),
      transformers=TransformersConfig(
          vit_depth=2, dit_depth=2, dit_steps=50, bench_calls=100, bench_budget_s=5.0,
          train=TrainConfig(steps=1_000, eval_every=500, val_samples=4_096)),
      dynamics=DynamicsConfig(
          latent=64, mlp_layers=2, transformer_depth=1, transformer_heads=4,
          transformer_mlp_dim=128, eval_horizon=20, bench_calls=50,
          train=TrainConfig(steps=1_000, batch_size=64, eval_every=500, val_samples=2_048)),
      control=ControlConfig(
          n_steps=40, success_hold_steps=10, steps_per_waypoint=10, p_mpc_horizon=40,
          grad_steps=2, segment_steps=20, one_program=True,
          handover=HandoverConfig(steps=20),
          sweep_learning_rates=(0.1,), sweep_grad_steps=(1, 2), sweep_waypoints=(1, 4),
          sweep_switch_tols=(0.03,), sweep_horizons=(10,), bench_batch_sizes=(1,),
          bench_calls=5, tasks=TasksConfig(pool=256, n_extended=10, max_travel_steps=30,
                                           source="exact")),
      ppo=PPOConfig(num_timesteps=2_560, num_envs=128, episode_length=20, unroll_length=5,
                    batch_size=64, num_minibatches=8, hidden=(64, 64, 64), num_evals=1,
                    num_eval_envs=4, task_pool=4),
      # The static map's continuation (seconds: 941 of 1024 valid in 3.9 s on 2 cores), not
      # MJX settling (7 minutes for 256 on 2 cores, most of the demo's equilibria stage).
      equilibria=EquilibriaConfig(n_equilibria=1024, chunk_equilibria=1024, settle_steps=60,
                                  source="exact"),
      statics=StaticsConfig(wide_hidden=(128, 128, 128),
                            train=TrainConfig(steps=2_000, eval_every=500, val_samples=4_096)),
      bench=BenchConfig(batch_sizes=(1, 64), n_control_steps=5, repeats=2, cpu_batch_sizes=(1, 64),
                        paper_trajectories=64, paper_steps=20),
  )


def _test() -> Config:
  # Four capsules and 5 keypoints: seconds to compile on a CPU.
  return Config(
      name="test",
      sim=SimConfig(n_capsules=4, n_keypoints=5),
      data=DataConfig(n_trajectories=10, n_steps=6, chunk_trajectories=4, timeout_steps=4),
      transformers=TransformersConfig(
          vit_dim=16, vit_depth=1, vit_heads=2, vit_mlp_dim=32, dit_dim=16, dit_depth=1,
          dit_heads=2, dit_mlp_dim=32, dit_steps=5, bench_calls=5, bench_budget_s=1.0,
          train=TrainConfig(steps=200, batch_size=32, eval_every=50, val_samples=256)),
      dynamics=DynamicsConfig(
          history=3, latent=16, mlp_layers=1, transformer_depth=1, transformer_heads=2,
          transformer_head_dim=8, transformer_mlp_dim=32, mlp_hidden=(16, 16), eval_horizon=2,
          bench_calls=3, train=TrainConfig(steps=100, batch_size=16, eval_every=50,
                                           val_samples=64)),
      control=ControlConfig(
          n_steps=6, success_hold_steps=2, n_waypoints=2, steps_per_waypoint=3, p_mpc_horizon=6,
          grad_steps=2,
          segment_steps=3,
          sweep_learning_rates=(0.5,), sweep_grad_steps=(1, 2), sweep_waypoints=(1, 2),
          sweep_switch_tols=(0.03,), sweep_horizons=(3,), bench_batch_sizes=(1, 4),
          bench_calls=2,
          tasks=TasksConfig(pool=8, n_large=2, n_small=1, n_extended=4,
                            small_max_rmse=0.08, large_min_rmse=0.1, max_travel_steps=0),
          study=SolverStudyConfig(grid=("adam:0.01@2", "sgd:0.5@1", "mppi:0.3@1"),
                                  strategies=("p_mpc_short",), suites=("paper",),
                                  latency_calls=2),
          robustness=RobustnessConfig(levels=("none", "keypoint_noise_mm=5",
                                              "occluded_keypoints=2/force"),
                                      strategies=("p_mpc_short",), suites=("paper",),
                                      large_only=False),
          handover=HandoverConfig(steps=3, suites=("paper",))),
      ppo=PPOConfig(num_timesteps=320, num_envs=4, episode_length=6, unroll_length=5,
                    batch_size=4, num_minibatches=2, num_updates_per_batch=1,
                    hidden=(16, 16, 16), num_evals=2, num_eval_envs=4, task_pool=4),
      equilibria=EquilibriaConfig(n_equilibria=24, chunk_equilibria=12),
      statics=StaticsConfig(wide_hidden=(32, 32), train=TrainConfig(
          steps=300, batch_size=16, eval_every=100, val_samples=64)),
      bench=BenchConfig(batch_sizes=(1, 8), n_control_steps=2, repeats=1, cpu_batch_sizes=(1, 8),
                        paper_trajectories=8, paper_steps=2),
  )


PRESETS = {"paper": _paper, "quick": _quick, "test": _test}


def get_preset(name: str) -> Config:
  """Returns the named preset: ``paper``, ``quick`` or ``test``."""
  if name not in PRESETS:
    raise ConfigError(f"preset={name!r}: unknown, choose one of {sorted(PRESETS)}")
  return PRESETS[name]()
