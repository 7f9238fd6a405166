"""Robustness curves: the strategies' success against each perturbation's level, and a soak
count of every episode that went wrong.

Each entry of ``control.robustness.levels`` names one perturbation at one level
(``"keypoint_noise_mm=5"``, ``"occluded_keypoints=3"``, ``"occluded_keypoints=3/force"``,
``"stiffness_scale=2"``, ...; ``"none"`` is the unperturbed reference). Every strategy of
``control.robustness.strategies`` runs under every level on the chosen suites in the MJX
simulator, as one program: the levels are traced rows of
:mod:`dlom_jax.control.perturbations`, one per setting. Occlusions hide a contiguous run in
the middle of the rod. The suffix ``/interpolate``, ``/force`` or ``/f2pt`` sets how
missing keypoints are filled (default ``hold``, the last measured values): ``force`` is the
static shape at the measured wrench agreed with the visible keypoints, ``f2pt`` the
moving-rod F2PT's shape at it, where the wrench is what keeps the controller informed.

:func:`robustness_curves` writes ``robustness.json`` (``curves``: strategy, perturbation,
level, estimate and each suite's summaries, with the peak clamp force of each episode's
true wrench; ``soak``: the episodes that became unstable or non-finite, each named) and
``robustness.png``. The run saves its state after each segment and resumes.
``python -m experiments.robustness`` is its command line.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import statistics
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from dlom_jax import cli, config as config_lib
from dlom_jax.config import PerturbConfig
from dlom_jax.config.schema import ESTIMATES
from dlom_jax.control import metrics, tasks as tasks_lib
from dlom_jax.control.benchmark import ABSENT_DEFAULTS, episodes_fingerprint, load_study_inputs
from dlom_jax.control.perturbations import middle_run_start, stack_perturbations
from dlom_jax.control.strategies import (Models, episodes_program, policy_inputs,
                                         run_episodes, run_policy_episode, stack_settings,
                                         strategy_setting, to_numpy)
from dlom_jax.sim import DLOEnv
from dlom_jax.utils import provenance, save_figure, write_json

# A level's name (config.schema.PERTURBATION_NAMES) -> the PerturbConfig field it sets
# (occluded_keypoints: a run of that many keypoints in the middle of the rod).
PERTURBATIONS = {"keypoint_noise_mm": "keypoint_sigma_mm", "dropout": "dropout",
                 "occluded_keypoints": "occlusion_length", "delay": "delay",
                 "stiffness_scale": "stiffness_scale", "damping_scale": "damping_scale",
                 "wrench_noise": "wrench_sigma"}

INTEGER_LEVELS = {"occluded_keypoints": "keypoints", "delay": "control steps"}


@dataclasses.dataclass(frozen=True)
class Level:
  """One perturbation at one level, with the fill of missing keypoints."""

  perturbation: str  # a key of PERTURBATIONS, or "none"
  level: float
  estimate: str = "hold"

  @property
  def label(self) -> str:
    if self.perturbation == "none":
      return "none"
    return (f"{self.perturbation}={self.level:g}"
            + ("" if self.estimate == "hold" else f"/{self.estimate}"))

  def config(self, n_keypoints: int, seed: int = 0) -> PerturbConfig:
    """The PerturbConfig of this level on a rod of ``n_keypoints``."""
    if self.perturbation == "none":
      return PerturbConfig(seed=seed, estimate=self.estimate)
    field = PERTURBATIONS[self.perturbation]
    if field == "occlusion_length":
      k = int(self.level)
      return PerturbConfig(occlusion_length=k,
                           occlusion_start=middle_run_start(n_keypoints, k),
                           estimate=self.estimate, seed=seed)
    if field == "wrench_sigma":  # one level for all three: N, N and (times 0.1 m) N m
      value = (self.level, self.level, 0.1 * self.level)
    elif field == "delay":
      value = int(self.level)
    else:
      value = float(self.level)
    return dataclasses.replace(PerturbConfig(seed=seed, estimate=self.estimate),
                               **{field: value})


def parse_level(text: str) -> Level:
  """``"occluded_keypoints=3/force"`` -> Level("occluded_keypoints", 3.0, "force")."""
  body, _, estimate = text.partition("/")
  estimate = estimate or "hold"
  if estimate not in ESTIMATES:
    raise ValueError(f"level {text!r}: estimate {estimate!r}, choose one of {ESTIMATES}")
  if body == "none":
    return Level("none", 0.0, estimate)
  name, eq, value = body.partition("=")
  if name not in PERTURBATIONS or not eq:
    raise ValueError(f"level {text!r}: write NAME=VALUE[/ESTIMATE] with NAME one of "
                     f"{sorted(PERTURBATIONS)}, or none")
  try:
    level = float(value)
  except ValueError:
    raise ValueError(f"level {text!r}: {value!r} is not a number") from None
  if name in INTEGER_LEVELS and level != int(level):
    raise ValueError(f"level {text!r}: {name} counts {INTEGER_LEVELS[name]}, a whole number")
  return Level(name, level, estimate)


def robustness_curves(cfg: config_lib.Config, workdir: str | Path, tasks_path: str | Path,
                      transformers_dir=None, dynamics_dir=None, static_dir=None,
                      log=print) -> dict:
  """Runs every strategy under every level and writes ``robustness.json`` and
  ``robustness.png`` to ``workdir``; returns the results. The models default to the
  preset's; ``static_dir``: the equilibrium-trained P2FT and F2PT (``hybrid_static``);
  ``control.robustness.ppo``: a PPO run whose newest policy joins as ``rl``."""
  rc = cfg.control.robustness
  needs_static = any(strategy_setting(n, cfg.control).planner == "static"
                     for n in rc.strategies)
  models, suites, dirs = load_study_inputs(cfg, tasks_path, rc.suites, rc.large_only,
                                           needs_static, transformers_dir, dynamics_dir,
                                           static_dir)
  policy = None
  if rc.ppo:
    from dlom_jax.rl import ppo
    policy = ppo.load_policy(rc.ppo, cfg)
    dirs = {**(dirs or {}), "ppo": str(ppo.latest_checkpoint(rc.ppo))}
  return run_curves(cfg, workdir, models, suites, dirs, log, policy=policy)


def run_curves(cfg: config_lib.Config, workdir: str | Path, models: Models,
               suites: dict[str, tasks_lib.TaskSuite], model_dirs: dict | None = None,
               log=print, policy=None) -> dict:
  """:func:`robustness_curves` on loaded ``models`` and ``suites`` (name -> TaskSuite).
  ``policy(observation) -> u``, a learned policy (the RL baseline,
  :func:`dlom_jax.control.strategies.run_policy_episode`), adds the strategy ``rl`` under
  every level, on the same tasks and draws."""
  workdir = Path(workdir)
  cc, rc = cfg.control, cfg.control.robustness
  if cc.max_tension_sweep:
    raise ValueError(f"control.max_tension_sweep={cc.max_tension_sweep}: the robustness run "
                     "takes one guard, control.max_tension; run it once per guard")
  cli.write_config(cfg, workdir)
  env = DLOEnv(cfg.sim)
  k = cfg.sim.n_keypoints
  levels = [parse_level(t) for t in rc.levels]
  rows = [(name, lv) for name in rc.strategies for lv in levels]
  settings_rows = len(rows)  # the MPC's; the policy's rows join below
  if not rows and policy is None:
    raise ValueError("control.robustness.strategies=(): no MPC strategy and no policy to run; "
                     "name strategies or control.robustness.ppo")
  joined = tasks_lib.join_suites(suites)
  resume = workdir / "episodes.resume.npz"
  keys = ("rmse", "keypoints", "actions", "wrench", "unstable")
  out, row_metrics, invocations, wall = {}, [], [], 0.0
  if rows:
    settings = [dataclasses.replace(strategy_setting(name, cc, rc.solver),
                                    label=f"{name}|{lv.label}") for name, lv in rows]
    perturb = stack_perturbations([lv.config(k, rc.seed) for _, lv in rows], k)
    program = episodes_program(env, models, settings, n_steps=cc.n_steps,
                               segment_steps=cc.segment_steps,
                               remat=cc.remat, unroll=cc.unroll,
                               projection_gradient=cc.projection_gradient)
    h = hashlib.sha256(episodes_fingerprint(settings, joined, cfg, models).encode())
    h.update(json.dumps([config_lib.to_dict(lv.config(k, rc.seed)) for _, lv in rows],
                        sort_keys=True).encode())
    t0 = time.perf_counter()
    # Only what the curves read: the measured keypoints, kept too, would double the resume
    # file.
    out, invocations = run_episodes(program, joined.start_states(env),
                                    jnp.asarray(joined.target_keypoints),
                                    stack_settings(settings), resume=resume,
                                    fingerprint=h.hexdigest(), log=log, perturb=perturb,
                                    outputs=("rmse", "keypoints", "actions", "wrench",
                                             "predicted"))
    wall = time.perf_counter() - t0
    m = metrics.episode_metrics(out["rmse"], out["keypoints"], out["actions"],
                                joined.start_keypoints[None], cfg.sim, cc, out["unstable"],
                                out["predicted"], out["wrench"])
    row_metrics = [{key: v[s] for key, v in m.items()} for s in range(len(rows))]
    out = {key: out[key] for key in keys}
  if policy is not None:  # one vmapped program: every level, every task
    levels_only = stack_perturbations([lv.config(k, rc.seed) for lv in levels], k)
    episode = lambda lv, s, t, i: run_policy_episode(env, policy, s, t, cc.n_steps,
                                                     perturb=lv, task=i,
                                                     learned_shape=models.learned_shape,
                                                     **policy_inputs(cfg.ppo))
    t1 = time.perf_counter()
    rl = to_numpy(jax.jit(jax.vmap(lambda lv: jax.vmap(episode, (None, 0, 0, 0))(
        lv, joined.start_states(env), jnp.asarray(joined.target_keypoints),
        jnp.arange(len(joined)))))(levels_only))
    wall += time.perf_counter() - t1
    m = metrics.episode_metrics(rl["rmse"], rl["keypoints"], rl["actions"],
                                joined.start_keypoints[None], cfg.sim, cc, rl["unstable"],
                                wrench=rl["wrench"])
    row_metrics += [{key: v[s] for key, v in m.items()} for s in range(len(levels))]
    rows = rows + [("rl", lv) for lv in levels]
    out = {key: np.concatenate([out[key], rl[key]]) if out else rl[key] for key in keys}
  slices = tasks_lib.suite_slices(suites)
  curves = []
  for s, (name, lv) in enumerate(rows):
    entry = {"strategy": name, "perturbation": lv.perturbation, "level": lv.level,
             "estimate": lv.estimate, "label": lv.label,
             "perturb": config_lib.to_dict(lv.config(k, rc.seed))}
    curves.append({**entry, **suite_outcomes(row_metrics[s], suites, slices)})
  finite = np.isfinite(out["rmse"]).all(axis=-1)
  bad = out["unstable"] | ~finite
  steady = [x for inv in invocations for x in inv[1:]]
  results = {
      "provenance": provenance(), "preset": cfg.name, "robustness": config_lib.to_dict(rc),
      "max_tension": cc.max_tension, "hold_tol": cc.hold_tol, "n_steps": cc.n_steps,
      "projection_gradient": cc.projection_gradient,
      "success_tol": cc.success_tol, "success_hold_steps": cc.success_hold_steps,
      "suites": {n: {"n_tasks": len(s), "n_large": int(s.large.sum()), "digest": s.digest()}
                 for n, s in suites.items()},
      "models": model_dirs, "curves": curves,
      "soak": {"episodes": int(bad.size), "unstable": int(out["unstable"].sum()),
               "non_finite": int((~finite).sum()),
               "programs": int(bool(settings_rows)) + int(policy is not None),
               "flagged": [{"strategy": rows[s][0], "level": rows[s][1].label,
                            **_suite_task(slices, int(b))} for s, b in np.argwhere(bad)]},
      "timing": {"wall_s": wall, "segment_s": invocations,
                 "ms_per_control_step": (1e3 * statistics.median(steady) / cc.segment_steps
                                         if steady else None),
                 "episodes": int(bad.size)},
      "definitions": {
          "max_tension": "the MPC strategies' tension guard (N; 0: off); the learned "
                         "policy's episodes (strategy rl) have none",
          "hold_tol": "the MPC strategies' hold on the target (m; 0: off): the command is "
                      "zero while the measured shape error is below it; the policy has none",
          "level": "the perturbation's level: keypoint_noise_mm, the noise's standard "
                   "deviation per coordinate (mm); occluded_keypoints, a contiguous run of "
                   "that many keypoints missing in the middle of the rod; stiffness_scale and "
                   "damping_scale, the plant rod's over the training rod's; delay, control "
                   "steps; wrench_noise, N on Fx and Fy (a tenth of it in N m on Mz); dropout, "
                   "the probability that a keypoint is missing",
          "estimate": "how missing keypoints are filled: hold (last measured), interpolate "
                      "(the visible ones), force (the static shape at the measured wrench, "
                      "agreed with the visible ones), f2pt (the same with the moving-rod "
                      "F2PT's shape at the measured wrench)",
          "peak_clamp_force_n": "per episode, the largest |[Fx, Fy]| of the true clamp wrench "
                                "over its control steps (N); median and max over the tasks "
                                "(stable episodes)",
          "episodes": "per suite, each task's own success, held success, final RMSE (mm) "
                      "and peak clamp force (N), in the suite's task order; null where "
                      "the episode became unstable",
          "soak": "every episode whose simulator became unstable or whose RMSE became "
                  "non-finite, named; none is dropped from the rates (they count as failures)"}}
  write_json(workdir / "robustness.json", results)
  plot_curves(results, workdir / "robustness.png")
  if settings_rows:  # a policy-only run leaves another run's resume file alone
    resume.unlink(missing_ok=True)
  return results


# The per-episode outcomes each curve keeps (metrics.episode_metrics' names).
EPISODE_KEYS = ("success", "held_success", "final_rmse_mm", "peak_clamp_force_n")


def suite_outcomes(m: dict, suites: dict[str, tasks_lib.TaskSuite],
                   slices: dict[str, slice]) -> dict:
  """Per-episode metrics ``m`` (``metrics.episode_metrics`` over the joined suites, cut by
  ``slices``, :func:`dlom_jax.control.tasks.suite_slices`) as each suite's summary under
  its name, and ``episodes``: each task's own outcome, in the suite's task order, what a summary
  cannot say (which tasks a perturbation costs, whether two strategies ran one episode)."""
  out = {suite: metrics.summarise({k: v[sl] for k, v in m.items()}, suites[suite].large)
         for suite, sl in slices.items()}
  out["episodes"] = {suite: {k: [_value(x) for x in m[k][sl]] for k in EPISODE_KEYS if k in m}
                     for suite, sl in slices.items()}
  return out


def _value(x) -> bool | float | None:
  """One episode's metric for JSON: a bool, a float rounded to 5 significant digits, or
  None for NaN (an unstable episode's error and force)."""
  if isinstance(x, (bool, np.bool_)):
    return bool(x)
  return None if not np.isfinite(x) else float(f"{float(x):.5g}")


def _suite_task(slices: dict[str, slice], b: int) -> dict:
  """A task's place in the joined batch as its suite and index there."""
  for name, sl in slices.items():
    if sl.start <= b < sl.stop:
      return {"suite": name, "task": b - sl.start}
  raise IndexError(f"task {b} lies in no suite of {list(slices)}")


# Line style and marker of each fill of missing keypoints, so that the occlusion panel
# tells the fills apart within one strategy's colour.
ESTIMATE_STYLES = {"hold": ("-", "o"), "interpolate": ("-.", "s"), "force": ("--", "^"),
                   "f2pt": (":", "D")}


def is_results(results) -> bool:
  """Whether ``results`` (a parsed JSON file) is a robustness.json: a dict with its
  ``curves`` and ``suites``."""
  return isinstance(results, dict) and bool(results.get("curves")) and bool(results.get("suites"))


# What every part of a merged file must share: the episodes' definitions and the levels.
_SHARED = ("preset", "max_tension", "hold_tol", "n_steps", "success_tol", "success_hold_steps",
           "suites", "projection_gradient")
_SHARED_LEVELS = ("levels", "seed", "suites", "large_only")


def merge_runs(parts: list[dict]) -> dict:
  """One robustness.json from runs of the same levels and tasks with other strategies
  (e.g. the MPC strategies in one call and the PPO policy, ``strategies=()``, in another).

  The curves are the parts' in order, each part's provenance and timing kept under
  ``parts``; the soak adds up, and says how many programs it spans. Refuses parts of other
  presets, suite sizes, levels, seeds, success definitions, tension guards or holds, MPC
  parts with other solvers, a strategy that two parts ran, and models that two parts name
  differently. Each suite's ``digest`` (:meth:`TaskSuite.digest`) must be the same in every
  part that has one, so parts of other task files are refused; a part written before the
  digest is checked on its suite sizes alone.
  """
  if len(parts) < 2:
    raise ValueError(f"{len(parts)} part(s): a merge needs at least two")
  for i, p in enumerate(parts):
    if not is_results(p):
      raise ValueError(f"part {i}: not a robustness.json (no 'curves' and 'suites')")
  first = parts[0]
  for i, p in enumerate(parts[1:], 1):
    for key in _SHARED:
      a, b = p.get(key, ABSENT_DEFAULTS.get(key)), first.get(key, ABSENT_DEFAULTS.get(key))
      if key == "suites":  # the sizes here; the digests, over all parts, below
        a, b = _without_digests(a), _without_digests(b)
      if a != b:
        raise ValueError(f"part {i} differs in {key}: {a!r}, part 0 {b!r}")
    for key in _SHARED_LEVELS:
      if p["robustness"].get(key) != first["robustness"].get(key):
        raise ValueError(f"part {i} differs in control.robustness.{key}: "
                         f"{p['robustness'].get(key)!r}, part 0 {first['robustness'].get(key)!r}")
  digests = tasks_lib.same_tasks([p["suites"] for p in parts])
  solvers = {p["robustness"]["solver"] for p in parts if p["robustness"]["strategies"]}
  if len(solvers) > 1:
    raise ValueError(f"the MPC parts ran other solvers: {sorted(solvers)}")
  seen, models = {}, {}
  for i, p in enumerate(parts):
    for name in dict.fromkeys(c["strategy"] for c in p["curves"]):
      if seen.setdefault(name, i) != i:
        raise ValueError(f"strategy {name!r} is in part {seen[name]} and part {i}")
    for key, value in (p.get("models") or {}).items():
      if value is not None and models.setdefault(key, value) != value:
        raise ValueError(f"parts name other {key} models: {models[key]!r} and {value!r}")
  rc = dict(first["robustness"])
  rc["strategies"] = [s for p in parts for s in p["robustness"]["strategies"]]
  rc["ppo"] = next((p["robustness"]["ppo"] for p in parts if p["robustness"].get("ppo")), "")
  soaks = [p["soak"] for p in parts]
  here = provenance()
  return {
      "provenance": {"merged": True, **{k: here[k] for k in ("command", "commit", "date")},
                     "parts": [p["provenance"] for p in parts]},
      **{key: first.get(key, ABSENT_DEFAULTS.get(key)) for key in _SHARED}, "robustness": rc,
      "suites": {name: {**entry, **({"digest": digests[name]} if name in digests else {})}
                 for name, entry in _without_digests(first["suites"]).items()},
      "models": models,
      "curves": [c for p in parts for c in p["curves"]],
      "soak": {"episodes": sum(s["episodes"] for s in soaks),
               "unstable": sum(s["unstable"] for s in soaks),
               "non_finite": sum(s["non_finite"] for s in soaks),
               "flagged": [f for s in soaks for f in s["flagged"]],
               "programs": sum(_programs(p) for p in parts)},
      "timing": {"parts": [p["timing"] for p in parts]},
      "definitions": {k: v for p in parts for k, v in p["definitions"].items()}}


def _without_digests(suites: dict | None) -> dict | None:
  if suites is None:
    return None
  return {n: {k: v for k, v in s.items() if k != "digest"} for n, s in suites.items()}


def _programs(results: dict) -> int:
  """How many programs a robustness.json's episodes ran in: its soak says so; a file from
  before that ran its MPC strategies in one and its policy, if any, in another."""
  if "programs" in results["soak"]:
    return results["soak"]["programs"]
  mpc = any(c["strategy"] != "rl" for c in results["curves"])
  return int(mpc) + int(any(c["strategy"] == "rl" for c in results["curves"]))


def plot_curves(results: dict, path: Path) -> None:
  """Draws :func:`curves_figure` of ``results`` (robustness.json's contents) to ``path``."""
  save_figure(curves_figure(results), path)


def curves_figure(results: dict):
  """One panel per perturbation: large-task success against the level, one line per
  strategy (colour) and estimate (style, :data:`ESTIMATE_STYLES`), held success thin with
  hollow markers; the unperturbed run is each curve's first
  point where the perturbation's zero is its level. One legend, below the panels where it
  hides no point, names every line of every panel (an estimate other than hold appears
  only in the panels of its perturbation). A file without the unperturbed run says so in
  each panel's title, since its curves then have no anchor."""
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  curves = results["curves"]
  suite = next(iter(results["suites"]))
  kinds = [p for p in dict.fromkeys(c["perturbation"] for c in curves) if p != "none"]
  zero = {"stiffness_scale": 1.0, "damping_scale": 1.0}
  panel_h = 3.6  # inches, the panels' height; the legend's rows go below them
  fig, axes = plt.subplots(1, max(1, len(kinds)), figsize=(4.0 * max(1, len(kinds)), panel_h),
                           squeeze=False)
  strategies = list(dict.fromkeys(c["strategy"] for c in curves))
  colours = dict(zip(strategies, plt.cm.tab10.colors))
  for ax, kind in zip(axes[0], kinds):
    for strategy in strategies:
      base = [c for c in curves if c["strategy"] == strategy and c["perturbation"] == "none"]
      for estimate in dict.fromkeys(c["estimate"] for c in curves if c["perturbation"] == kind):
        pts = [(zero.get(kind, 0.0), c) for c in base] + [
            (c["level"], c) for c in curves if (c["strategy"], c["perturbation"],
                                                c["estimate"]) == (strategy, kind, estimate)]
        pts = sorted((x, c[suite]["large"]) for x, c in pts if "large" in c[suite])
        if not pts:
          continue
        x = [p[0] for p in pts]
        ls, marker = ESTIMATE_STYLES.get(estimate, ("-", "o"))
        ax.plot(x, [100 * p[1]["success_rate"] for p in pts], ls=ls, marker=marker,
                color=colours[strategy], label=f"{strategy} ({estimate})")
        ax.plot(x, [100 * p[1].get("held_success_rate", np.nan) for p in pts], ls=ls,
                marker=marker, mfc="none", color=colours[strategy], lw=0.6, alpha=0.6)
    if kind in INTEGER_LEVELS:  # a count: ticks at the levels run, not between them
      ax.set_xticks(sorted({float(x) for line in ax.get_lines() for x in line.get_xdata()}))
    ax.axhline(80, color="k", lw=0.5, ls=":")
    ax.set(xlabel=kind, ylabel=f"{suite} large-task success (%)", ylim=(0, 102))
    if not any(c["perturbation"] == "none" for c in curves):
      ax.set_title("no unperturbed run in this file", fontsize=8)
  lines = {}
  for ax in axes[0]:
    for line in ax.get_lines():
      if not line.get_label().startswith("_"):
        lines.setdefault(line.get_label(), line)
  ncol = min(len(lines), 2 * max(1, len(kinds))) or 1
  below = 0.3 + 0.17 * -(-len(lines) // ncol)  # inches: the legend's title and rows
  fig.set_figheight(panel_h + below)
  fig.legend(list(lines.values()), list(lines), loc="lower center", ncol=ncol, fontsize=7,
             title="thin, hollow: held success", title_fontsize=7, frameon=False)
  fig.tight_layout(rect=(0, below / (panel_h + below), 1, 1))
  return fig
