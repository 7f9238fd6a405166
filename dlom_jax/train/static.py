"""P2FT and F2PT for the static map: trained on the equilibrium dataset, measured three ways.

The planner maps target shapes to wrenches and interpolated wrenches back to shapes
through static equilibria, where the wrench is an exact coordinate of the shape (the
discrete elastica, :mod:`dlom_jax.sim.statics`). :func:`train_static` trains the
paper's two MLPs (``p2ft``, ``f2pt``: the sizes of ``transformers.p2ft_hidden`` and
``f2pt_hidden``) and a wider F2PT (``f2pt_wide``, ``statics.wide_hidden``) on the
training split of an equilibrium dataset (:mod:`dlom_jax.data.equilibria`) with the
shared loop (:func:`dlom_jax.train.fit`), and writes ``transformers_static.json`` with
their errors on

* ``heldout_equilibria``: the dataset's own test split;
* ``task_equilibria``: the committed task suites' start and target equilibria (MJX's
  settled states, drawn from other seeds);
* ``moving_test_split``: the states of the trajectory dataset's test split, the paper's
  measure (with the viscous part of the wrench that the static map does not see),

beside the same errors of the committed moving-data P2FT/F2PT and of the exact map, and
``transformers_static_cases.png``, true against predicted static shapes. Each model's
card records ``trained_on: equilibria`` and the range of its training inputs, outside
which it refuses to predict (:class:`dlom_jax.models.representation.RepresentationModel`).
``python -m experiments.train_static`` is its command line.
"""

from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from dlom_jax import cli, config as config_lib
from dlom_jax.data.dataset import DatasetError, FieldStats, load_dataset
from dlom_jax.models import representation
from dlom_jax.models.layers import MLP
from dlom_jax.sim import statics
from dlom_jax.train.representation import metrics, predict_batched, state_pairs
from dlom_jax.train.trainer import fit
from dlom_jax.utils import differences, display_path, provenance, save_figure, write_json

# The paper's figures (Simulation Results, Representation Transformers), for its F2PT and
# P2FT on its (moving) data.
PAPER = {"p2ft": {"mae": [1.73e-3, 1.91e-3, 3.52e-4]}, "f2pt": {"keypoint_error_mm": 9.72}}
# The goals on held-out equilibria: F2PT within 2 mm, P2FT within 5% of the mean |W|.
GOALS = {"f2pt_keypoint_error_mm": 2.0, "p2ft_mae_over_mean_abs": 0.05}
DEFINITIONS = {
    "keypoint_error_mm": "F2PT: mean Euclidean distance between predicted and true keypoints "
                         "(all 11, the clamped one included, as the paper's), in mm",
    "mae": "P2FT: mean absolute error of [Fx (N), Fy (N), Mz (N m)]",
    "mae_over_mean_abs": "P2FT: mae over the set's mean |Fx|, |Fy|, |Mz|",
    "heldout_equilibria": "the equilibrium dataset's test split (equilibria.split)",
    "task_equilibria": "the task suites' start and target equilibria (their own seeds)",
    "moving_test_split": "every state of the trajectory dataset's test split, as the paper "
                         "measures; the wrench of a moving rod has a viscous part the static "
                         "map does not see",
    "exact": "the exact static map (dlom_jax.sim.statics): keypoints from the wrench by the "
             "discrete elastica, and the wrench from the keypoints by least squares",
    "moving": "the committed P2FT/F2PT trained on the trajectory dataset",
}


def equilibrium_pairs(ds, indices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
  """Flat keypoints (N, 2K) and wrenches (N, 3) of the equilibria ``indices``."""
  kp = ds["keypoints"][indices]
  return (kp.reshape(len(kp), -1).astype(np.float32), ds["wrench"][indices].astype(np.float32))


def build_static(name: str, cfg: config_lib.Config, keypoint_stats: FieldStats,
                 wrench_stats: FieldStats, x_range: tuple) -> representation.RepresentationModel:
  """The static model ``name`` (one of config.STATIC_MODELS) with the training split's
  statistics and input range."""
  if name == "f2pt_wide":
    base = representation.build("f2pt", cfg.transformers, keypoint_stats, wrench_stats)
    base = representation.RepresentationModel(
        "f2pt", MLP(cfg.statics.wide_hidden, base.net.out), base.x_stats, base.y_stats)
  else:
    base = representation.build(name, cfg.transformers, keypoint_stats, wrench_stats)
  return representation.RepresentationModel(base.name, base.net, base.x_stats, base.y_stats,
                                            base.diffusion, x_range=x_range,
                                            trained_on="equilibria")


def _evaluate(kind: str, predict, x: np.ndarray, y: np.ndarray) -> dict:
  pred = predict(x)
  entry = metrics(kind, pred, y)
  if kind == "p2ft":
    entry["mae_over_mean_abs"] = (np.asarray(entry["mae"]) / np.abs(y).mean(0)).tolist()
  else:  # a few shapes near a fold can dominate the mean: the median and tail beside it
    per = 1e3 * np.linalg.norm((pred - y).reshape(len(y), -1, 2), axis=-1).mean(-1)
    entry["keypoint_error_mm_median"] = float(np.median(per))
    entry["keypoint_error_mm_p90"] = float(np.percentile(per, 90))
  return {**entry, "n": int(len(x))}


def _exact(kind: str, sim):
  if kind == "p2ft":
    fn = jax.jit(lambda x: statics.wrench_from_keypoints(sim, x.reshape(x.shape[0], -1, 2)))
  else:
    fn = jax.jit(lambda w: statics.keypoints_from_wrench(sim, w).reshape(w.shape[0], -1))
  return lambda x: np.concatenate([np.asarray(fn(jnp.asarray(x[i:i + 4096])))
                                   for i in range(0, len(x), 4096)])


def train_static(cfg: config_lib.Config, workdir: str | Path, equilibria_path: str | Path,
                 tasks_path: str | Path | None = None, moving_dataset: str | Path | None = None,
                 moving_models: str | Path | None = None, progress: bool = True) -> dict:
  """Trains ``statics.models`` on the equilibria at ``equilibria_path`` (which must exist)
  and writes ``transformers_static.json`` and ``transformers_static_cases.png``.

  ``tasks_path`` (a task file), ``moving_dataset`` (a trajectory dataset) and
  ``moving_models`` (a directory with the moving-data p2ft/ and f2pt/) add the other
  evaluation sets and the comparison rows; each that is not given is left out.
  """
  from dlom_jax.control.benchmark import load_pair
  from dlom_jax.control.tasks import load_suites

  workdir = Path(workdir)
  ds = load_dataset(equilibria_path)
  if ds.kind != "equilibria":
    raise DatasetError(f"{equilibria_path}: a dataset of {ds.kind}; train_static needs one of "
                       "equilibria (python -m experiments.collect_equilibria)")
  # The equilibria are this rod's: a model of another rod's static map would be scored
  # against this rod's exact map and tasks under this preset's name.
  # ds.config fills the defaults of fields added since the dataset was written.
  diffs = differences(config_lib.as_saved(ds.config.sim), config_lib.as_saved(cfg.sim), "sim")
  if diffs:
    raise DatasetError(f"{equilibria_path}: equilibria of another rod than this run's "
                       f"(first difference, dataset vs ours: {diffs[0]}); pass the matching "
                       "--preset and overrides, or another dataset")
  # Every input is read before the training, which a bad path named after it would waste.
  pair = load_pair(moving_models, sim=cfg.sim) if moving_models else None
  cli.write_config(cfg, workdir)
  splits = ds.splits()
  stats = ds.stats(splits["train"])
  train, val, test = (equilibrium_pairs(ds, splits[k]) for k in ("train", "val", "test"))
  sets = {"heldout_equilibria": test}
  if tasks_path:
    suites = load_suites(tasks_path, cfg)
    kp = np.concatenate([np.concatenate([s.start_keypoints, s.target_keypoints])
                         for s in suites.values()])
    wr = np.concatenate([np.concatenate([s.start_wrench, s.target_wrench])
                         for s in suites.values()])
    sets["task_equilibria"] = (kp.reshape(len(kp), -1).astype(np.float32), wr.astype(np.float32))
  if moving_dataset:
    moving = load_dataset(moving_dataset)
    sets["moving_test_split"] = state_pairs(moving, moving.splits()["test"])
  results = {"provenance": provenance(), "preset": cfg.name,
             "dataset": {"equilibria": display_path(equilibria_path),
                         "id": ds.manifest["dataset_id"],
                         **{f"{k}_equilibria": int(len(v)) for k, v in splits.items()}},
             "sets": {k: int(len(v[0])) for k, v in sets.items()},
             "tasks": display_path(tasks_path) if tasks_path else None,
             "moving_dataset": display_path(moving_dataset) if moving_dataset else None,
             "definitions": DEFINITIONS, "paper": PAPER, "goals": GOALS, "models": {}}
  predictors = {}
  for name in cfg.statics.models:
    kind = "p2ft" if name.startswith("p2ft") else "f2pt"
    x, y = train if kind == "p2ft" else train[::-1]
    xv, yv = val if kind == "p2ft" else val[::-1]
    x_range = (x.min(0).tolist(), x.max(0).tolist())
    model = build_static(name, cfg, stats["keypoints"], stats["wrench"], x_range)
    params = model.init(jax.random.PRNGKey(cfg.statics.train.seed))
    result = fit(model.loss, params, {"x": x, "y": y}, {"x": xv, "y": yv}, cfg.statics.train,
                 workdir / name, card=model.card(), progress=progress, desc=name)
    model, params = representation.load_model(workdir / name)  # as a user would
    # Jitted, so the range check (for concrete inputs) stays out: the other sets may leave it.
    predictors[name.replace(kind, kind + "_static")] = (
        kind, lambda v, m=model, p=params: predict_batched(m, p, v))
    results["models"][name.replace(kind, kind + "_static")] = {
        "training": {"steps": cfg.statics.train.steps, "best_step": result.best_step,
                     "best_val_loss": result.best_val, "train_s": result.train_s,
                     "steps_per_s": result.steps_per_s,
                     "n_params": int(sum(np.size(p) for p in jax.tree_util.tree_leaves(params)))},
        "checkpoint": display_path(workdir / name)}
  if pair is not None:
    predictors["p2ft_moving"] = ("p2ft", lambda v: predict_batched(pair.p2ft, pair.p2ft_params, v))
    predictors["f2pt_moving"] = ("f2pt", lambda v: predict_batched(pair.f2pt, pair.f2pt_params, v))
    results["moving_models"] = display_path(moving_models)
  predictors["p2ft_exact"] = ("p2ft", _exact("p2ft", cfg.sim))
  predictors["f2pt_exact"] = ("f2pt", _exact("f2pt", cfg.sim))
  for label, (kind, predict) in predictors.items():
    entry = results["models"].setdefault(label, {})
    for set_name, (kp, wr) in sets.items():
      x, y = (kp, wr) if kind == "p2ft" else (wr, kp)
      entry[set_name] = _evaluate(kind, predict, x, y)
    write_json(workdir / "transformers_static.json", results)
  f2pt = results["models"].get("f2pt_static", {}).get("heldout_equilibria")
  p2ft = results["models"].get("p2ft_static", {}).get("heldout_equilibria")
  results["goals_met"] = {
      "f2pt": None if f2pt is None else f2pt["keypoint_error_mm"] <= GOALS[
          "f2pt_keypoint_error_mm"],
      "p2ft": None if p2ft is None else max(p2ft["mae_over_mean_abs"]) <= GOALS[
          "p2ft_mae_over_mean_abs"]}
  write_json(workdir / "transformers_static.json", results)
  plot_static_cases(sets, predictors, workdir / "transformers_static_cases.png")
  return results


def plot_static_cases(sets: dict, predictors: dict, path: Path, per_set: int = 3) -> None:
  """True against predicted shapes (every F2PT) for a few equilibria of each static set."""
  import matplotlib

  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  static_sets = [k for k in ("heldout_equilibria", "task_equilibria") if k in sets]
  f2pts = [(label, predict) for label, (kind, predict) in predictors.items() if kind == "f2pt"]
  rng = np.random.default_rng(0)
  cases = [(s, i) for s in static_sets
           for i in rng.choice(len(sets[s][0]), min(per_set, len(sets[s][0])), replace=False)]
  fig, axes = plt.subplots(1, len(cases), figsize=(3.4 * len(cases), 3.6), squeeze=False)
  for ax, (set_name, i) in zip(axes[0], cases):
    kp, wr = sets[set_name][0][i].reshape(-1, 2), sets[set_name][1][i:i + 1]
    ax.plot(*kp.T, "ko-", ms=3, lw=2, label="true")
    for j, (label, predict) in enumerate(f2pts):
      shape = np.asarray(predict(wr))[0].reshape(-1, 2)
      err = 1e3 * np.linalg.norm(shape - kp, axis=-1).mean()
      ax.plot(*shape.T, "--", color=f"C{j}", lw=1.2, label=f"{label} ({err:.1f} mm)")
    ax.set(aspect="equal", title=f"{set_name.split('_')[0]} #{i}")
    ax.legend(fontsize=6)
  fig.tight_layout()
  save_figure(fig, path)
