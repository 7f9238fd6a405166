"""A grid of MPC hyperparameters x tasks, as one vmapped program in the simulator.

Every combination of ``control.sweep_learning_rates``, ``sweep_grad_steps``,
``sweep_waypoints``, ``sweep_switch_tols`` and ``sweep_horizons`` (steps per waypoint,
which is also the MPC horizon) runs on every task of ``control.sweep_suite``
(:func:`grid`). One waypoint is position-only MPC with that horizon, so the switching
threshold does not apply and those rows are not repeated. :func:`sweep` writes
``sweep_mpc.json``, a Markdown table ``sweep_mpc.md`` and ``sweep_mpc.png`` (success
and RMSE per setting); ``python -m experiments.sweep_mpc`` is its command line.
"""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np

from dlom_jax import cli, config as config_lib
from dlom_jax.control import metrics, tasks as tasks_lib
from dlom_jax.control.strategies import Setting, with_guards
from dlom_jax.sim import DLOEnv
from dlom_jax.control.benchmark import check_models, default_model_dirs, load_models, run_settings
from dlom_jax.utils import atomic_write_text, provenance, save_figure, write_json


def grid(cc: config_lib.ControlConfig) -> list[Setting]:
  """The settings of the sweep, in a fixed order, each under ``control.max_tension`` and
  ``control.hold_tol``, then again under each guard of ``control.max_tension_sweep``
  (`` max_tension=N``)."""
  settings, seen = [], set()
  for lr, n, w, tol, h in itertools.product(cc.sweep_learning_rates, cc.sweep_grad_steps,
                                            cc.sweep_waypoints, cc.sweep_switch_tols,
                                            cc.sweep_horizons):
    tol = tol if w > 1 else 0.0
    key = (lr, n, w, tol, h)
    if key in seen:
      continue
    seen.add(key)
    settings.append(Setting(f"lr={lr:g} N={n} W={w} tol={tol:g} H={h}", lr, n, w, h, tol,
                            cc.optimizer, max_tension=cc.max_tension, hold_tol=cc.hold_tol))
  return with_guards(settings, cc.max_tension_sweep, separator=" ")


def markdown(rows: list[dict]) -> str:
  lines = ["| setting | success (large) | success (small) | success (all) | mean RMSE (mm) |",
           "|---|---|---|---|---|"]
  for r in rows:
    s = r["summary"]
    cell = lambda c: "–" if c not in s else f"{s[c]['success_rate']:.0%}"
    mean = s["all"]["final_rmse_mm_mean"]
    lines.append(f"| {r['label']} | {cell('large')} | {cell('small')} | {cell('all')} | "
                 f"{'–' if mean is None else f'{mean:.1f}'} |")
  return "\n".join(lines) + "\n"


def plot(rows: list[dict], path: Path) -> None:
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  y = np.arange(len(rows))
  fig, (a, b) = plt.subplots(1, 2, figsize=(11, 0.28 * len(rows) + 1.5), sharey=True)
  a.barh(y, [r["summary"]["all"]["success_rate"] for r in rows], color="tab:green")
  a.set(xlabel="success rate", xlim=(0, 1), yticks=y, yticklabels=[r["label"] for r in rows])
  b.barh(y, [r["summary"]["all"]["final_rmse_mm_mean"] or np.nan for r in rows], color="tab:blue")
  b.set(xlabel="mean final RMSE (mm)", xscale="log")
  a.invert_yaxis()
  fig.tight_layout()
  save_figure(fig, path)


def sweep(cfg: config_lib.Config, workdir: str | Path, transformers_dir=None, dynamics_dir=None,
          tasks_path=None) -> dict:
  """Runs the grid on the chosen suite; writes the JSON, table and figure."""
  workdir = Path(workdir)
  env = DLOEnv(cfg.sim)
  suites = tasks_lib.named_or_drawn_suites(env, cfg, tasks_path, workdir / "tasks.npz")
  suite = tasks_lib.select_suites(suites, (cfg.control.sweep_suite,))[cfg.control.sweep_suite]
  t_dir, d_dir = default_model_dirs(cfg.name)
  models = load_models(transformers_dir or t_dir, dynamics_dir or d_dir, sim=cfg.sim)
  check_models(models, cfg)
  cli.write_config(cfg, workdir)  # once the inputs are read: a refused run changes nothing
  settings = grid(cfg.control)
  resume = workdir / "sweep.resume.npz"
  out, timing = run_settings(env, models, settings, suite, cfg, resume)
  m = metrics.episode_metrics(out["rmse"], out["keypoints"], out["actions"],
                              suite.start_keypoints[None], cfg.sim, cfg.control, out["unstable"],
                              wrench=out.get("wrench"))
  rows = []
  for s, setting in enumerate(settings):
    summary = metrics.summarise({k: v[s] for k, v in m.items()}, suite.large)
    rows.append({"label": setting.label, "setting": vars(setting), "summary": summary})
  rows.sort(key=lambda r: (-r["summary"]["all"]["success_rate"],
                           r["summary"]["all"]["final_rmse_mm_mean"] or float("inf")))
  results = {"provenance": provenance(), "preset": cfg.name, "suite": cfg.control.sweep_suite,
             "optimizer": cfg.control.optimizer, "n_tasks": len(suite),
             "n_settings": len(settings), "timing": timing, "rows": rows,
             **({"perturb": config_lib.to_dict(cfg.control.perturb)}
                if cfg.control.perturb.active else {})}
  write_json(workdir / "sweep_mpc.json", results)
  atomic_write_text(workdir / "sweep_mpc.md", markdown(rows))
  plot(rows, workdir / "sweep_mpc.png")
  resume.unlink(missing_ok=True)
  return results
