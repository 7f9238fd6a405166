"""Training and multi-step evaluation of the dynamics models (EA-PE-GAT and its baselines).

:func:`train_all` trains every model of ``dynamics.models`` on the one-step windows
(``dynamics.history`` states and the next one) of the training trajectories with the
shared loop (:func:`dlom_jax.train.fit`), keeps each best checkpoint by validation loss
under ``WORKDIR/<model>/`` and resumes from there; it writes ``dynamics_training.json``.
:func:`evaluate_prediction` rolls each trained model out open-loop on windows of the
test trajectories under the recorded actions for ``dynamics.eval_horizon`` steps and
writes ``dynamics.json`` (RMSE per prediction step, the error ratios beside the paper's,
single-step inference times at batch 1 and 1024) with ``dynamics_rmse.png`` (the paper's
Fig. 6) and ``dynamics_time.png`` (Fig. 7). ``python -m experiments.train_dynamics`` and
``python -m experiments.eval_prediction`` are their command lines.
"""

from __future__ import annotations

import functools
import statistics
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from dlom_jax import cli, config as config_lib
from dlom_jax.data import open_dataset
from dlom_jax.models import dynamics
from dlom_jax.train.trainer import CheckpointError, fit
from dlom_jax.utils import call_times_ms, map_padded, provenance, save_figure, write_json


def one_step_windows(ds, indices: np.ndarray, history: int) -> dict:
  """keypoints (N, H+1, K, 2), actions (N, H, 3), ee_pose (N, H+1, 3) of every window."""
  win = ds.windows(indices, history, 1)
  batch = ds.gather(win, history, 1)
  return {"keypoints": batch["keypoints"], "actions": batch["actions"][:, :history],
          "ee_pose": batch["ee_pose"]}


def build_model(name: str, cfg: config_lib.Config, ds, train_idx) -> dynamics.DynamicsModel:
  stats = dynamics.DynamicsStats.from_dataset(ds, train_idx)
  return dynamics.build(name, cfg.dynamics, stats, cfg.sim.n_keypoints, cfg.sim.control_dt)


def train_all(cfg: config_lib.Config, workdir: str | Path, dataset_path: str | Path | None = None,
              models: tuple[str, ...] | None = None, progress: bool = True) -> dict:
  """Trains the named models (default: cfg.dynamics.models); returns the training summary."""
  models = cfg.dynamics.models if models is None else tuple(models)
  if not models:
    raise ValueError("models=(): name at least one model to train, or leave it out for "
                     f"cfg.dynamics.models {cfg.dynamics.models}")
  workdir = Path(workdir)
  ds = open_dataset(cfg, Path(dataset_path) if dataset_path else workdir / "dataset",
                    collect_missing=dataset_path is None, progress=progress)
  # Once the dataset is read: the models' rod is read back from this file
  # (benchmark.check_model_rod), which a refused run must leave as it was.
  cli.write_config(cfg, workdir)
  splits = ds.splits(cfg.data.split, cfg.data.split_seed)
  h = cfg.dynamics.history
  train = one_step_windows(ds, splits["train"], h)
  val = one_step_windows(ds, splits["val"], h)
  summary = {"provenance": provenance(), "preset": cfg.name,
             "dataset": {"id": ds.manifest["dataset_id"], "train_windows": len(train["actions"]),
                         "val_windows": len(val["actions"])},
             "models": {}}
  for name in models:
    model = build_model(name, cfg, ds, splits["train"])
    params = model.init(jax.random.PRNGKey(cfg.dynamics.train.seed))
    result = fit(model.loss, params, train, val, cfg.dynamics.train, workdir / name,
                 card=model.card(), progress=progress, desc=name,
                 val_loss_fn=functools.partial(model.loss, noise=False))
    summary["models"][name] = {
        "best_step": result.best_step, "best_val_loss": result.best_val,
        "resumed_from": result.resumed_from, "train_s": result.train_s,
        "steps_per_s": result.steps_per_s, "samples_per_s": result.steps_per_s
        * cfg.dynamics.train.batch_size,
        "n_params": int(sum(np.size(p) for p in jax.tree_util.tree_leaves(params))),
        "history": result.history}
    write_json(workdir / "dynamics_training.json", summary)
  return summary


# The paper's reading of its Fig. 6 (Simulation Results, Dynamics Model).
PAPER_RATIOS = {
    "ea_gat_over_ga_net": {"paper": 0.6, "text": "EA-GAT about 40% below GA-Net"},
    "ea_pe_gat_over_ea_gat": {"paper": 0.5, "text": "EA-PE-GAT about 50% below EA-GAT"},
    "pe_gat_over_ga_net": {"paper": "> 1", "text": "PE-GAT worse than GA-Net"},
    "mlp_over_ea_pe_gat": {"paper": "10 to 100", "text": "MLP worst by 1-2 orders of magnitude"},
}


DEFINITIONS = {
    "rmse_mm": "per prediction step k: sqrt of the mean over test windows and keypoints of the "
               "squared Euclidean keypoint error, in mm (open-loop rollout under the recorded "
               "actions, starting from recorded history)",
    "mean_distance_mm": "per step: mean Euclidean keypoint error in mm (the paper's Fig. 6 "
                        "caption: average distance between predicted and actual keypoints)",
    "ratios": "ratio of the two models' RMSE averaged over all prediction steps",
    "inference_ms": "median wall time of one jitted single-step prediction, including "
                    "dispatch and block_until_ready",
}


def test_windows(ds, indices, history: int, horizon: int, stride: int = 5) -> dict:
  win = ds.windows(indices, history, horizon)
  win = win[win[:, 1] % stride == 0]
  return ds.gather(win, history, horizon)


def rollout_errors(model, params, batch: dict, horizon: int, chunk: int = 1024) -> np.ndarray:
  """(N, horizon, K) Euclidean keypoint errors (m) of open-loop rollouts."""
  h = model.history
  fn = jax.jit(jax.vmap(lambda kp, past, pose, acts: model.rollout(params, kp, past, pose, acts)))
  kp, act, pose = batch["keypoints"], batch["actions"], batch["ee_pose"]
  pred = map_padded(fn, (kp[:, :h], act[:, :h - 1], pose[:, h - 1], act[:, h - 1:h - 1 + horizon]),
                    chunk)
  return np.linalg.norm(pred - kp[:, h:h + horizon], axis=-1)


def time_step(model, params, batch: dict, size: int, calls: int) -> float:
  h = model.history
  idx = np.arange(size) % len(batch["keypoints"])
  args = (jnp.asarray(batch["keypoints"][idx, :h]), jnp.asarray(batch["actions"][idx, :h]),
          jnp.asarray(batch["ee_pose"][idx, h - 1]))
  fn = jax.jit(lambda *a: model.predict(params, *a))
  return statistics.median(call_times_ms(fn, *args, calls=calls))


def _ratio(rmse: dict, a: str, b: str):
  if a in rmse and b in rmse:
    return float(np.mean(rmse[a]) / np.mean(rmse[b]))
  return None


def plot_prediction(results: dict, workdir: Path) -> None:
  import matplotlib

  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  fig, ax = plt.subplots(figsize=(6.5, 4.5))
  for name, r in results["models"].items():
    steps = np.arange(1, len(r["rmse_mm"]) + 1)
    ax.plot(steps, r["rmse_mm"], "o-", ms=3, label=name)
  ax.set(xlabel="prediction step", ylabel="RMSE (mm)", yscale="log",
         title="multi-step prediction error (test trajectories)")
  ax.legend()
  fig.tight_layout()
  save_figure(fig, workdir / "dynamics_rmse.png", dpi=120)

  fig, ax = plt.subplots(figsize=(6.5, 4.5))
  names = list(results["models"])
  x = np.arange(len(names))
  for j, size in enumerate(("1", "1024")):
    ax.bar(x + (j - 0.5) * 0.38, [results["models"][n]["inference_ms"][size] for n in names],
           0.38, label=f"batch {size}")
  ax.set(xticks=x, xticklabels=names, ylabel="ms", yscale="log",
         title=f"single-step inference ({results['provenance']['device']['devices'][0]})")
  ax.legend()
  fig.tight_layout()
  save_figure(fig, workdir / "dynamics_time.png", dpi=120)


def evaluate_prediction(cfg: config_lib.Config, workdir: str | Path,
                        dataset_path: str | Path | None = None, progress: bool = True) -> dict:
  """Evaluates each model of ``dynamics.models``, trained under ``workdir``; writes
  dynamics.json and figures. A named model that was not trained there is an error."""
  workdir = Path(workdir)
  missing = [n for n in cfg.dynamics.models if not (workdir / n / "card.json").exists()]
  if missing:
    raise CheckpointError(
        f"no trained {', '.join(missing)} under {workdir} (no card.json): train them there "
        "(python -m experiments.train_dynamics) or leave them out of --dynamics.models")
  ds = open_dataset(cfg, Path(dataset_path) if dataset_path else workdir / "dataset",
                    collect_missing=dataset_path is None, progress=progress)
  dcfg = cfg.dynamics
  test = ds.splits(cfg.data.split, cfg.data.split_seed)["test"]
  batch = test_windows(ds, test, dcfg.history, dcfg.eval_horizon)
  results = {"provenance": provenance(), "preset": cfg.name, "definitions": DEFINITIONS,
             "test_windows": len(batch["keypoints"]), "horizon": dcfg.eval_horizon,
             "models": {}}
  for name in dcfg.models:
    model, params = dynamics.load_model(workdir / name)
    err = rollout_errors(model, params, batch, dcfg.eval_horizon)
    results["models"][name] = {
        "rmse_mm": (np.sqrt((err ** 2).mean(axis=(0, 2))) * 1e3).tolist(),
        "mean_distance_mm": (err.mean(axis=(0, 2)) * 1e3).tolist(),
        "inference_ms": {str(size): time_step(model, params, batch, size, dcfg.bench_calls)
                         for size in (1, 1024)},
    }
  rmse = {n: r["rmse_mm"] for n, r in results["models"].items()}
  results["ratios"] = {
      key: {**PAPER_RATIOS[key], "ours": _ratio(rmse, *pair)}
      for key, pair in (("ea_gat_over_ga_net", ("ea_gat", "ga_net")),
                        ("ea_pe_gat_over_ea_gat", ("ea_pe_gat", "ea_gat")),
                        ("pe_gat_over_ga_net", ("pe_gat", "ga_net")),
                        ("mlp_over_ea_pe_gat", ("mlp", "ea_pe_gat")))}
  if rmse:
    mean = {n: float(np.mean(v)) for n, v in rmse.items()}
    results["order_best_first"] = sorted(mean, key=mean.get)
    results["ea_pe_gat_best_at_every_step"] = bool(
        "ea_pe_gat" in rmse and all(rmse["ea_pe_gat"][k] <= min(v[k] for v in rmse.values())
                                    for k in range(dcfg.eval_horizon)))
  write_json(workdir / "dynamics.json", results)
  if results["models"]:
    plot_prediction(results, workdir)
  return results
