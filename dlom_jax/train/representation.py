"""Training and evaluation of the representation transformers (P2FT, F2PT, ViT, DiT).

:func:`train_and_evaluate` trains every model of ``transformers.models`` on all states of
the dataset's training trajectories with the shared loop (:func:`dlom_jax.train.fit`),
keeps each best checkpoint by validation loss under ``WORKDIR/<model>/`` (resuming from
there if interrupted), and writes ``transformers.json`` (test metrics beside the paper's,
their definitions, single-sample inference times on the default device and the CPU) and
``transformers_cases.png`` (prediction cases, as the paper's Fig. 5).
``python -m experiments.train_transformers`` is its command line.
"""

from __future__ import annotations

import statistics
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from dlom_jax import cli, config as config_lib
from dlom_jax.data import open_dataset
from dlom_jax.models import representation
from dlom_jax.models.representation import load_model
from dlom_jax.train.trainer import fit
from dlom_jax.utils import call_times_ms, map_padded, provenance, save_figure, write_json


# The paper's Simulation Results, Representation Transformers (RTX 3090).
PAPER = {
    "p2ft": {"mae": [1.73e-3, 1.91e-3, 3.52e-4], "inference_ms": 0.44},
    "f2pt": {"keypoint_error_mm": 9.72, "inference_ms": 0.43},
    "vit_p2ft": {"mae": [1.95e-3, 2.45e-3, 4.10e-4], "inference_ms": 2.94},
    "dit_f2pt": {"keypoint_error_mm": 52.3, "inference_ms": 227.0},
}


DEFINITIONS = {
    "mae": "P2FT: mean absolute error of [Fx (N), Fy (N), Mz (N m)] over every state of the "
           "test trajectories. The paper says 'average prediction error' per component; we "
           "read it as the mean absolute error.",
    "keypoint_error_mm": "F2PT: Euclidean distance between predicted and true keypoints, "
                         "averaged over the keypoints and every state of the test "
                         "trajectories, in mm. The clamped keypoint (always at the origin) "
                         "is included, as the paper's 11 keypoints include both ends.",
    "r2": "coefficient of determination per output on the test states (1 = perfect, "
          "0 = no better than predicting the mean)",
    "inference_ms": "median wall time of one jitted call on a single sample, including "
                    "dispatch and block_until_ready; the DiT's call is its whole sampler",
    "data": "inputs and targets are (keypoints, wrench) of the same state; the wrench is "
            "what the clamp's force/torque sensor reads at that instant",
}


def state_pairs(ds, indices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
  """Flat keypoints (N, K*2) and wrench (N, 3) of every state of those trajectories."""
  kp = ds["keypoints"][indices]
  return (kp.reshape(-1, kp.shape[-2] * 2).astype(np.float32),
          ds["wrench"][indices].reshape(-1, 3).astype(np.float32))


def _io(name: str, keypoints, wrench):
  return (keypoints, wrench) if name.endswith("p2ft") else (wrench, keypoints)


def predict_batched(model, params, x: np.ndarray, batch: int = 4096) -> np.ndarray:
  return map_padded(jax.jit(lambda xb: model.predict(params, xb)), (x,), batch)


def time_single(model, params, x: np.ndarray, device, calls: int, budget_s: float) -> dict:
  """Median wall time (ms) of one jitted single-sample call on ``device``."""
  params = jax.device_put(params, device)
  sample = jax.device_put(jnp.asarray(x[:1]), device)
  times = call_times_ms(jax.jit(model.predict), params, sample, calls=calls, budget_s=budget_s)
  return {"median_ms": statistics.median(times), "calls": len(times),
          "device": device.device_kind, "platform": device.platform}


def metrics(name: str, pred: np.ndarray, true: np.ndarray) -> dict:
  r2 = 1.0 - ((pred - true) ** 2).sum(0) / ((true - true.mean(0)) ** 2).sum(0).clip(1e-30)
  if name.endswith("p2ft"):
    return {"mae": np.abs(pred - true).mean(0).tolist(), "r2": r2.tolist(),
            "test_std": true.std(0).tolist()}
  d = np.linalg.norm((pred - true).reshape(len(true), -1, 2), axis=-1)
  return {"keypoint_error_mm": float(d.mean() * 1e3),
          "keypoint_error_mm_per_keypoint": (d.mean(0) * 1e3).tolist(),
          "keypoint_rmse_mm": float(np.sqrt((d ** 2).mean()) * 1e3),
          "r2_mean": float(r2.reshape(-1, 2)[1:].mean())}


def _compare(name: str, ours: dict) -> dict:
  paper = PAPER[name]
  if "mae" in paper:
    ratio = [o / p for o, p in zip(ours["mae"], paper["mae"])]
  else:
    ratio = [ours["keypoint_error_mm"] / paper["keypoint_error_mm"]]
  return {"paper": paper, "ours_over_paper_error": ratio}


def plot_cases(ds, test_idx, models: dict, path: Path, n_cases: int = 4, seed: int = 0) -> None:
  import matplotlib

  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  kp, wr = state_pairs(ds, test_idx)
  rng = np.random.default_rng(seed)
  cases = rng.choice(len(kp), n_cases, replace=False)
  fig, axes = plt.subplots(2, n_cases, figsize=(4 * n_cases, 7.5))
  std = wr.std(0)
  for col, i in enumerate(cases):
    ax = axes[0, col]
    true = kp[i].reshape(-1, 2)
    ax.plot(true[:, 0], true[:, 1], "ko-", label="true", ms=4)
    for j, name in enumerate(n for n in models if n.endswith("f2pt")):
      model, params = models[name]
      pred = np.asarray(model.predict(params, jnp.asarray(wr[i:i + 1])))[0].reshape(-1, 2)
      ax.plot(pred[:, 0], pred[:, 1], "s--", color=f"C{j}", ms=3, label=name)
    ax.set(aspect="equal", title=f"F2PT: shape from wrench (case {col + 1})")
    ax.legend(fontsize=7)
    ax = axes[1, col]
    width = 0.25
    ax.bar(np.arange(3) - width, wr[i] / std, width, color="k", label="true")
    for j, name in enumerate(n for n in models if n.endswith("p2ft")):
      model, params = models[name]
      pred = np.asarray(model.predict(params, jnp.asarray(kp[i:i + 1])))[0]
      ax.bar(np.arange(3) + j * width, pred / std, width, color=f"C{j}", label=name)
    ax.set(xticks=range(3), xticklabels=["Fx", "Fy", "Mz"], title="P2FT: wrench / test std")
    ax.legend(fontsize=7)
  fig.tight_layout()
  save_figure(fig, path)


def train_and_evaluate(cfg: config_lib.Config, workdir: str | Path,
                       dataset_path: str | Path | None = None, progress: bool = True) -> dict:
  """Trains every model in ``cfg.transformers.models`` and writes the results JSON."""
  workdir = Path(workdir)
  collect_missing = dataset_path is None
  dataset_path = Path(dataset_path) if dataset_path else workdir / "dataset"
  ds = open_dataset(cfg, dataset_path, collect_missing=collect_missing, progress=progress)
  # Once the dataset is read: the models' rod is read back from this file
  # (benchmark.check_model_rod), which a refused run must leave as it was.
  cli.write_config(cfg, workdir)
  splits = ds.splits(cfg.data.split, cfg.data.split_seed)
  stats = ds.stats(splits["train"])
  train = state_pairs(ds, splits["train"])
  val = state_pairs(ds, splits["val"])
  test = state_pairs(ds, splits["test"])
  tcfg = cfg.transformers
  results = {"provenance": provenance(), "preset": cfg.name,
             "dataset": {"path": str(dataset_path), "id": ds.manifest["dataset_id"],
                         "train_states": len(train[0]), "val_states": len(val[0]),
                         "test_states": len(test[0])},
             "definitions": DEFINITIONS, "models": {}}
  trained = {}
  cpu = jax.devices("cpu")[0]
  for name in tcfg.models:
    model = representation.build(name, tcfg, stats["keypoints"], stats["wrench"])
    params = model.init(jax.random.PRNGKey(tcfg.train.seed))
    x, y = _io(name, *train)
    xv, yv = _io(name, *val)
    result = fit(model.loss, params, {"x": x, "y": y}, {"x": xv, "y": yv}, tcfg.train,
                 workdir / name, card=model.card(), progress=progress, desc=name)
    model, params = load_model(workdir / name)  # the best checkpoint, as a user would
    xt, yt = _io(name, *test)
    entry = metrics(name, predict_batched(model, params, xt), yt)
    entry.update(_compare(name, entry))
    entry["inference"] = {
        "default_device": time_single(model, params, xt, jax.devices()[0], tcfg.bench_calls,
                                      tcfg.bench_budget_s),
        "cpu": time_single(model, params, xt, cpu, tcfg.bench_calls, tcfg.bench_budget_s)}
    entry["training"] = {"steps": tcfg.train.steps, "best_step": result.best_step,
                         "best_val_loss": result.best_val, "resumed_from": result.resumed_from,
                         "train_s": result.train_s, "steps_per_s": result.steps_per_s,
                         "n_params": int(sum(np.size(p)
                                             for p in jax.tree_util.tree_leaves(params)))}
    results["models"][name] = entry
    trained[name] = (model, params)
    write_json(workdir / "transformers.json", results)
  plot_cases(ds, splits["test"], trained, workdir / "transformers_cases.png")
  return results
