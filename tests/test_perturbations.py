"""The closed loop's perturbations: sensing noise, missing keypoints, wrench bias, actuation
delay and a test rod unlike the training rod (dlom_jax.control.perturbations)."""

import dataclasses
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dlom_jax import config
from dlom_jax.config import ConfigError, PerturbConfig
from dlom_jax.control import perturbations as pt
from dlom_jax.control.closed_loop import ModelPlant, Observation, SimPlant, episode_init
from dlom_jax.sim import statics

PRETRAINED = Path(__file__).resolve().parent.parent / "pretrained" / "test" / "dynamics"
MAX_TENSION = 0.5  # N: far above the test rod's clamp force, so only a biased wrench trips it
# The rows of one perturbed program; every test reads its own.
ROWS = {
    "off": PerturbConfig(),
    "noise": PerturbConfig(keypoint_sigma_mm=2.0, wrench_sigma=(1e-3, 2e-3, 1e-4)),
    "noise_seed1": PerturbConfig(keypoint_sigma_mm=2.0, seed=1),
    "occlusion": PerturbConfig(occlusion_start=2, occlusion_length=2),
    "occlusion_force": PerturbConfig(occlusion_start=2, occlusion_length=2, estimate="force"),
    "occlusion_f2pt": PerturbConfig(occlusion_start=2, occlusion_length=2, estimate="f2pt"),
    "dropout": PerturbConfig(dropout=0.5),
    "bias": PerturbConfig(wrench_bias=(0.6, -0.8, 0.003)),  # |F| = 1 N > MAX_TENSION
    "delay1": PerturbConfig(delay=1),
    "delay2": PerturbConfig(delay=2),
    "rod": PerturbConfig(stiffness_scale=2.0, damping_scale=0.5),
    "bias_unguarded": PerturbConfig(wrench_bias=(0.6, -0.8, 0.003)),  # its setting's guard off
    "hold": PerturbConfig(),  # its setting holds on the target below HOLD_TOL
}
HOLD_TOL = 1.0  # m: every shape of the test rod is within it, so the loop never moves
NAMES = list(ROWS)


# ------------------------------------------------------------------ config and bad input
@pytest.mark.parametrize("args,needle", [
    (["--control.perturb.keypoint_sigma_mm=-1"], "control.perturb.keypoint_sigma_mm=-1.0: must"),
    (["--control.perturb.dropout=1.5"], "control.perturb.dropout=1.5: a probability"),
    (["--control.perturb.occlusion_length=6"],
     "control.perturb.occlusion_length=6: longer than the rod's sim.n_keypoints=5"),
    (["--control.perturb.occlusion_start=4", "--control.perturb.occlusion_length=2"],
     "control.perturb.occlusion_start=4: with occlusion_length=2 the occlusion runs past"),
    (["--control.perturb.occlusion_start=-1"], "control.perturb.occlusion_start=-1: must be >= 0"),
    (["--control.perturb.wrench_sigma=0,-0.1,0"], "control.perturb.wrench_sigma=(0.0, -0.1, 0.0)"),
    (["--control.perturb.delay=3"], "control.perturb.delay=3: control steps: must be one of 0..2"),
    (["--control.perturb.stiffness_scale=0"], "control.perturb.stiffness_scale=0.0: a multiplier"),
    (["--control.perturb.damping_scale=-2"], "control.perturb.damping_scale=-2.0: a multiplier"),
    (["--control.perturb.estimate=guess"], "control.perturb.estimate='guess': choose one of"),
])
def test_bad_levels_are_refused_by_name(args, needle):
  with pytest.raises(ConfigError, match=needle.replace("(", r"\(").replace(")", r"\)")):
    config.apply_overrides(config.get_preset("test"), args).validate()


def test_levels_come_from_the_command_line_and_are_off_by_default():
  cfg = config.get_preset("test")
  assert not cfg.control.perturb.active and not PerturbConfig(seed=3).active
  # An estimate with nothing missing to fill changes nothing either.
  assert not PerturbConfig(estimate="force").active
  assert PerturbConfig(dropout=0.1, estimate="force") != PerturbConfig(dropout=0.1)
  cfg = config.apply_overrides(cfg, ["--control.perturb.keypoint_sigma_mm=0.5",
                                     "--control.perturb.wrench_bias=0.1,0,0.002",
                                     "--control.perturb.delay=1"]).validate()
  assert cfg.control.perturb.active and cfg.control.perturb.wrench_bias == (0.1, 0.0, 0.002)
  assert config.from_dict(config.Config, config.to_dict(cfg)) == cfg
  levels = pt.stack_perturbations([PerturbConfig(), cfg.control.perturb], 5)
  assert levels.keypoint_sigma.shape == (2,) and levels.wrench_bias.shape == (2, 3)
  np.testing.assert_allclose(levels.keypoint_sigma, [0.0, 5e-4])  # mm -> m
  with pytest.raises(ConfigError, match=r"perturbations\[1\].delay=5"):
    pt.stack_perturbations([PerturbConfig(), PerturbConfig(delay=5)], 5)
  with pytest.raises(ConfigError, match=r"perturbations\[0\].occlusion_length=7: longer"):
    pt.stack_perturbations([PerturbConfig(occlusion_length=7)], 5)
  with pytest.raises(TypeError, match="perturbations.0. is a dict"):
    pt.stack_perturbations([{"delay": 1}], 5)


def test_a_learned_model_plant_refuses_a_test_rod():
  plant = ModelPlant(None, None, (0.05, 0.05, 0.2))
  assert plant.with_rod(jnp.asarray(1.0), 1.0) is plant
  with pytest.raises(ValueError, match=r"stiffness_scale=2.0: the learned model as the plant"):
    plant.with_rod(jnp.asarray(2.0), 1.0)


# ------------------------------------------------------------------ the sensing, pure
def _observation(k=5):
  kp = jnp.stack([jnp.linspace(0, 0.8, k), jnp.linspace(0, 0.3, k)], axis=-1)
  return Observation(kp, jnp.array([0.8, 0.3, 0.5]), jnp.array([0.01, -0.02, 0.003]),
                     jnp.array([0.01, 0.0, -0.1]))


def _measure_many(row, n=4000, seen=True):
  """``n`` measurements of one observation under independent keys: (keypoints, wrench)."""
  obs = _observation()
  levels = pt.perturbation(row, 5)
  held = jnp.full_like(obs.keypoints, -7.0) if seen else None  # a value the rod never has
  one = lambda key: pt.measure(levels, key, obs, held)[0]
  out = jax.jit(jax.vmap(one))(jax.random.split(jax.random.PRNGKey(0), n))
  return obs, np.asarray(out.keypoints), np.asarray(out.wrench)


def test_keypoint_and_wrench_noise_have_the_requested_standard_deviation():
  row = PerturbConfig(keypoint_sigma_mm=1.5, wrench_sigma=(1e-3, 2e-3, 5e-4))
  obs, kp, wrench = _measure_many(row)
  err = kp - np.asarray(obs.keypoints)
  np.testing.assert_allclose(err.std(axis=0), 1.5e-3, rtol=0.05)  # each coordinate
  assert abs(err.mean()) < 3e-5
  np.testing.assert_allclose((wrench - np.asarray(obs.wrench)).std(axis=0), row.wrench_sigma,
                             rtol=0.05)
  # Off: the true values, bit for bit.
  obs, kp, wrench = _measure_many(PerturbConfig(), n=8)
  assert (kp == np.asarray(obs.keypoints)).all() and (wrench == np.asarray(obs.wrench)).all()


def test_occlusion_hides_exactly_the_requested_contiguous_run():
  for start, length in ((0, 1), (1, 3), (3, 2), (0, 5), (2, 0)):
    obs, kp, _ = _measure_many(PerturbConfig(occlusion_start=start, occlusion_length=length),
                               n=16)
    held = (kp == -7.0).all(axis=-1)  # (n, K)
    want = np.zeros(5, bool)
    want[start:start + length] = True
    assert (held == want).all(), (start, length, held[0])
    assert (kp[:, ~want] == np.asarray(obs.keypoints)[~want]).all()
  # The episode's first view shows the whole rod, so every keypoint has a value to hold.
  _, kp, _ = _measure_many(PerturbConfig(occlusion_start=1, occlusion_length=3), n=4, seen=False)
  assert (kp != -7.0).all()


def test_dropout_misses_keypoints_at_the_requested_rate_and_holds_them():
  for p in (0.1, 0.5):
    obs, kp, _ = _measure_many(PerturbConfig(dropout=p))
    missing = (kp == -7.0).all(axis=-1)
    seen = (kp == np.asarray(obs.keypoints)).all(axis=-1)
    assert (missing ^ seen).all()  # a keypoint is either measured or held
    # 20,000 Bernoulli draws: the rate's standard error is at most 0.0036.
    assert abs(missing.mean() - p) < 0.015, (p, missing.mean())
    assert abs(missing.mean(axis=0) - p).max() < 0.04  # every keypoint alike
    # Independent per keypoint: no correlation between neighbours.
    assert abs(np.corrcoef(missing[:, 1], missing[:, 2])[0, 1]) < 0.05


def test_wrench_bias_shifts_the_measured_wrench_by_exactly_the_bias():
  row = PerturbConfig(wrench_bias=(0.25, -0.5, 0.125))
  obs, kp, wrench = _measure_many(row, n=4)
  np.testing.assert_array_equal(wrench, np.broadcast_to(
      np.asarray(obs.wrench) + np.float32(row.wrench_bias), wrench.shape))
  np.testing.assert_array_equal(kp, np.broadcast_to(obs.keypoints, kp.shape))


def test_delay_executes_each_command_the_given_steps_later():
  commands = jnp.arange(1.0, 8.0)[:, None] * jnp.array([1.0, -1.0, 0.5])  # (7, 3), distinct

  def executed(delay):
    def step(pending, u):
      done, pending = pt.delay_command(pending, u, delay)
      return pending, done
    return jax.lax.scan(step, jnp.zeros((pt.MAX_DELAY, 3)), commands)[1]

  run = jax.jit(executed)
  for d in range(pt.MAX_DELAY + 1):
    got = np.asarray(run(jnp.asarray(d)))
    np.testing.assert_array_equal(got[:d], 0.0)  # nothing arrives before the first command
    np.testing.assert_array_equal(got[d:], np.asarray(commands)[:len(commands) - d])


def test_missing_keypoints_are_filled_from_the_visible_ones_and_from_the_force():
  sim = config.get_preset("test").sim
  wrench = jnp.array([0.0, 1e-3, 2e-4])  # a bent rod at rest
  true = statics.keypoints_from_wrench(sim, wrench)
  obs = Observation(true, jnp.zeros(3), wrench, jnp.zeros(3))
  static = lambda w: statics.keypoints_from_wrench(sim, w)
  stale = jnp.full_like(true, -7.0)
  tail = PerturbConfig(occlusion_start=3, occlusion_length=2)  # the grasped end's two
  fills = {e: pt.measure(pt.perturbation(dataclasses.replace(tail, estimate=e), 5),
                         jax.random.PRNGKey(0), obs, stale, static)[0].keypoints
           for e in config.schema.ESTIMATES}
  np.testing.assert_array_equal(fills["hold"][3:], stale[3:])
  # Vision alone holds the last visible keypoint past it; the force knows the bent tail.
  np.testing.assert_array_equal(fills["interpolate"][3:], jnp.stack([true[2]] * 2))
  np.testing.assert_allclose(fills["force"], true, atol=1e-6)
  for e in fills:  # the visible keypoints stay as measured
    np.testing.assert_array_equal(fills[e][:3], true[:3])
  # Between visible neighbours the residual is interpolated along the rod: on a straight,
  # evenly spaced line, interpolation alone is exact; an offset reference is corrected.
  line = jnp.stack([jnp.linspace(0, 0.8, 5), jnp.linspace(0, 0.4, 5)], axis=-1)
  missing = jnp.array([False, True, True, False, False])
  np.testing.assert_allclose(pt.fill_missing(line, missing), line, atol=1e-7)
  np.testing.assert_allclose(pt.fill_missing(line, missing, line + 0.01), line, atol=1e-7)
  np.testing.assert_allclose(pt.fill_missing(line, jnp.ones(5, bool), line + 0.01), line + 0.01)
  # A wrench bias moves the force estimate: the fill trusts the sensor it is given.
  biased = pt.measure(pt.perturbation(dataclasses.replace(tail, estimate="force",
                                                          wrench_bias=(0.0, 5e-4, 0.0)), 5),
                      jax.random.PRNGKey(0), obs, stale, static)[0].keypoints
  assert np.abs(np.asarray(biased[3:] - true[3:])).max() > 1e-3
  # A shape map of another keypoint count (an F2PT of another rod) is refused by name.
  with pytest.raises(ValueError, match=r"shape \(7, 2\) for a rod measured as \(5, 2\)"):
    pt.measure(pt.perturbation(dataclasses.replace(tail, estimate="f2pt"), 5),
               jax.random.PRNGKey(0), obs, stale, static, lambda w: jnp.zeros((7, 2)))
  # The learned model as the plant senses no wrench: no shape from force there.
  plant = ModelPlant(None, None, (0.05, 0.05, 0.2))
  with pytest.raises(ValueError, match="estimate='force': this plant senses no wrench"):
    episode_init(plant, (true[None], jnp.zeros((0, 3)), jnp.zeros(3)), 1, 4,
                 perturb=pt.perturbation(dataclasses.replace(tail, estimate="force"), 5))


def test_only_the_estimates_a_row_can_use_are_computed():
  """A shape map no row uses is never called (it would cost every step for nothing), and a
  row naming an estimate its levels do not compute is refused, not shown the held values."""
  sim = config.get_preset("test").sim
  wrench = jnp.array([0.0, 1e-3, 2e-4])
  true = statics.keypoints_from_wrench(sim, wrench)
  obs = Observation(true, jnp.zeros(3), wrench, jnp.zeros(3))

  def never(_):
    raise AssertionError("a shape map no row uses was computed")

  tail = PerturbConfig(occlusion_start=3, occlusion_length=2)
  rows = [PerturbConfig(keypoint_sigma_mm=1.0, estimate="f2pt"),  # nothing goes missing
          dataclasses.replace(tail, estimate="interpolate")]
  levels = pt.stack_perturbations(rows, 5)
  assert levels.estimates == ("interpolate",)
  assert pt.stack_perturbations(rows[:1], 5).estimates == ()
  assert pt.stack_perturbations([PerturbConfig(dropout=0.2, estimate="force")], 5).estimates == (
      "force",)
  row = jax.tree_util.tree_map(lambda x: x[1], levels)
  got = pt.measure(row, jax.random.PRNGKey(0), obs, jnp.zeros_like(true), never, never)[0]
  np.testing.assert_array_equal(got.keypoints[3:], jnp.stack([true[2]] * 2))
  force = row.replace(estimate=jnp.asarray(config.schema.ESTIMATES.index("force")))
  with pytest.raises(ValueError, match=r"estimate='force' is not among the estimates these "
                                       r"levels compute \(Perturbation.estimates=\('interp"):
    pt.check_computed(force)
  pt.check_computed(jax.tree_util.tree_map(lambda x: x[0], levels))  # its f2pt misses nothing
  # Under a trace no check can read the levels: the fill not computed shows NaN where
  # keypoints are missing (a non-finite episode), never another fill's values.
  traced = jax.jit(lambda lv: pt.measure(lv, jax.random.PRNGKey(0), obs, jnp.zeros_like(true),
                                         never, never)[1])(force)
  assert np.isnan(np.asarray(traced[3:])).all()
  np.testing.assert_array_equal(traced[:3], true[:3])


def test_the_fill_errors_measure_each_estimate_against_the_truth():
  """On a rod at rest the static map is the truth: the force estimate's error is nil and
  vision alone's is not; a learned map that knows the shape is scored as exact too."""
  sim = config.get_preset("test").sim
  wrench = jnp.array([[0.0, 1e-3, 2e-4], [0.0, -5e-4, -1e-4]])
  true = np.asarray(statics.keypoints_from_wrench(sim, wrench))
  occluded = np.array([False, True, True, False, False])

  class Oracle:  # a learned F2PT that knows the shape
    def predict(self, params, w):  # flat, as an F2PT's output is
      return statics.keypoints_from_wrench(sim, w).reshape(len(w), -1)

  errors = pt.occlusion_fill_errors(sim, true, wrench, occluded, (Oracle(), None))
  assert set(errors) == {"interpolate", "force", "static_map", "f2pt", "f2pt_alone"}
  for name in ("force", "static_map", "f2pt", "f2pt_alone"):
    assert errors[name].shape == (2,) and errors[name].max() < 1e-3, name
  assert errors["interpolate"].min() > 1.0  # mm: a bent rod is no straight line
  # A biased wrench moves both force estimates off the truth.
  off = pt.occlusion_fill_errors(sim, true, wrench + jnp.array([0.0, 3e-4, 0.0]), occluded)
  assert off["static_map"].min() > 1.0 and off["force"].min() > 1.0
  with pytest.raises(ValueError, match=r"occluded \[1, 1, 1, 1, 1\]"):
    pt.occlusion_fill_errors(sim, true, wrench, np.ones(5, bool))
  with pytest.raises(ValueError, match=r"wrench \(3,\)"):
    pt.occlusion_fill_errors(sim, true, wrench[0], occluded)


# ------------------------------------------------------------------ in the closed loop
@pytest.fixture(scope="module")
def tasks(env, jit_reset, jit_rollout):
  """Two tasks from the reset arc, to where known actions take the rod; the second pulls
  the gripper away from the clamp."""
  start = jit_reset()
  moves = [jnp.array([-0.03, 0.02, 0.1]), jnp.array([0.0, 0.04, 0.2])]
  targets = jnp.stack([jit_rollout(start, jnp.tile(u, (4, 1)))[0].keypoints for u in moves])
  starts = jax.tree_util.tree_map(lambda x: jnp.stack([x] * 2), start)
  return start, starts, targets


@pytest.fixture(scope="module")
def episodes(env, tasks, test_cfg):
  """The committed tiny EA-PE-GAT's position-only MPC on the tasks under every row of ROWS
  (one perturbed program), and the same settings in the unperturbed program."""
  from dlom_jax.control import (Models, episodes_program, run_episodes, stack_settings,
                                strategy_setting)
  from dlom_jax.data.dataset import FieldStats
  from dlom_jax.models import dynamics, representation
  k = test_cfg.sim.n_keypoints
  model, params = dynamics.load_model(PRETRAINED / "ea_pe_gat")
  kp = FieldStats(np.zeros((k, 2), np.float32) + 0.1, np.ones((k, 2), np.float32) * 0.2)
  wr = FieldStats(np.zeros(3, np.float32), np.array([0.01, 0.01, 0.005], np.float32))
  nets = []
  for name in ("p2ft", "f2pt"):  # the planner's maps (unused with one waypoint)
    m = representation.build(name, test_cfg.transformers, kp, wr)
    nets += [m, m.init(jax.random.PRNGKey(1))]
  models = Models(model, params, *nets)
  _, starts, targets = tasks
  # The guard and the hold are each setting's own: one row runs with the guard off, one
  # holds, in the same program.
  settings = [dataclasses.replace(strategy_setting("p_mpc_short", test_cfg.control),
                                  max_tension=0.0 if name == "bias_unguarded" else MAX_TENSION,
                                  hold_tol=HOLD_TOL if name == "hold" else 0.0)
              for name in ROWS]
  hyper = stack_settings(settings)
  build = lambda: episodes_program(env, models, settings, n_steps=6)
  plain, _ = run_episodes(build(), starts, targets, hyper)
  program = build()
  levels = pt.stack_perturbations(list(ROWS.values()), k)
  out, _ = run_episodes(program, starts, targets, hyper, perturb=levels)
  rerun = lambda: run_episodes(program, starts, targets, hyper, perturb=levels)[0]
  return {"plain": plain, "out": out, "rerun": rerun, "program": program, "hyper": hyper,
          "levels": levels, "models": models, "starts": starts, "env": env}


def row(out, name):
  return {k: v[NAMES.index(name)] for k, v in out.items()}


def test_with_every_level_off_the_episode_is_the_unperturbed_one(episodes):
  off, plain = row(episodes["out"], "off"), episodes["plain"]
  for key in plain:
    np.testing.assert_array_equal(off[key], plain[key][0], err_msg=key)  # bit for bit
  np.testing.assert_array_equal(off["measured_keypoints"], off["keypoints"])
  np.testing.assert_array_equal(off["measured_wrench"], off["wrench"])
  # Executed as sent, up to the workspace projection's rounding.
  np.testing.assert_allclose(off["commands"], plain["actions"][0], atol=1e-6)
  assert not episodes["out"]["unstable"].any()
  # The perturbed rows do change the episodes.
  for name in ("noise", "occlusion", "dropout", "delay1", "rod"):
    assert not np.array_equal(row(episodes["out"], name)["rmse"], off["rmse"]), name


def test_the_loop_measures_through_the_noise_reproducibly(episodes):
  out = episodes["out"]
  err = {n: row(out, n)["measured_keypoints"] - row(out, n)["keypoints"] for n in
         ("noise", "noise_seed1")}
  # Each task and each seed draws its own noise; the same seed draws it again.
  assert not np.allclose(err["noise"][0], err["noise"][1], atol=1e-4)
  assert not np.allclose(err["noise"], err["noise_seed1"], atol=1e-4)
  # 120 draws per row: the estimate of sigma is within 30% at 4 standard errors.
  for n, e in err.items():
    assert abs(e.std() - 2e-3) < 6e-4, (n, e.std())
  w = row(out, "noise")
  ratio = (w["measured_wrench"] - w["wrench"]).std(axis=(0, 1)) / ROWS["noise"].wrench_sigma
  assert ((0.4 < ratio) & (ratio < 2.0)).all(), ratio  # 12 draws each
  again = episodes["rerun"]()
  for key in out:
    np.testing.assert_array_equal(again[key], out[key], err_msg=key)


def test_the_loop_holds_occluded_and_dropped_keypoints(episodes, tasks):
  start = np.asarray(tasks[0].keypoints)
  occ = row(episodes["out"], "occlusion")
  run = np.zeros(5, bool)
  run[2:4] = True
  # The occluded run shows its first view, the start's true shape, all episode long.
  np.testing.assert_array_equal(occ["measured_keypoints"][:, :, run],
                                np.broadcast_to(start[run], (2, 6, 2, 2)))
  np.testing.assert_array_equal(occ["measured_keypoints"][:, :, ~run], occ["keypoints"][:, :, ~run])
  assert (np.abs(occ["keypoints"][:, -1, run] - start[run]) > 1e-3).any()  # the rod moved
  drop = row(episodes["out"], "dropout")
  measured, true = drop["measured_keypoints"], drop["keypoints"]
  before = np.concatenate([np.broadcast_to(start, (2, 1, 5, 2)), measured[:, :-1]], axis=1)
  seen = (measured == true).all(-1)
  held = (measured == before).all(-1)
  assert (seen | held).all()  # each keypoint is measured or holds its last measurement
  moving = (np.abs(true - before) > 1e-6).any(-1)
  assert (held & moving).any() and (seen & moving).any()


def test_the_loop_fills_occluded_keypoints_from_the_measured_wrench(episodes, test_cfg):
  run = np.zeros(5, bool)
  run[2:4] = True
  r = row(episodes["out"], "occlusion_force")
  np.testing.assert_array_equal(r["measured_keypoints"][:, :, ~run], r["keypoints"][:, :, ~run])
  static = statics.keypoints_from_wrench(test_cfg.sim, jnp.asarray(r["measured_wrench"]))
  want = jax.vmap(jax.vmap(lambda kp, ref: pt.fill_missing(kp, jnp.asarray(run), ref)))(
      jnp.asarray(r["measured_keypoints"]), static)
  np.testing.assert_allclose(r["measured_keypoints"], want, atol=1e-6)
  # Not the held first view: the estimate follows the sensed wrench as the rod moves.
  held = row(episodes["out"], "occlusion")["measured_keypoints"]
  assert np.abs(r["measured_keypoints"][:, 1:, run] - held[:, 1:, run]).max() > 1e-3


def test_the_loop_fills_occluded_keypoints_from_the_learned_f2pt(episodes):
  """The ``f2pt`` estimate is the moving-rod F2PT's shape at the measured wrench, agreed
  with the visible keypoints; a plant given no F2PT refuses it."""
  run = np.zeros(5, bool)
  run[2:4] = True
  r = row(episodes["out"], "occlusion_f2pt")
  np.testing.assert_array_equal(r["measured_keypoints"][:, :, ~run], r["keypoints"][:, :, ~run])
  models = episodes["models"]
  learned = jax.vmap(jax.vmap(models.learned_shape))(jnp.asarray(r["measured_wrench"]))
  want = jax.vmap(jax.vmap(lambda kp, ref: pt.fill_missing(kp, jnp.asarray(run), ref)))(
      jnp.asarray(r["measured_keypoints"]), learned)
  np.testing.assert_allclose(r["measured_keypoints"], want, atol=1e-6)
  force = row(episodes["out"], "occlusion_force")["measured_keypoints"]
  assert np.abs(r["measured_keypoints"][:, :, run] - force[:, :, run]).max() > 1e-3
  start = jax.tree_util.tree_map(lambda x: x[0], episodes["starts"])
  with pytest.raises(ValueError, match="estimate='f2pt': this plant was given no learned F2PT"):
    episode_init(SimPlant(episodes["env"]), start, 3, 3,
                 perturb=pt.perturbation(ROWS["occlusion_f2pt"], 5))


def test_the_loop_and_its_tension_guard_read_the_biased_wrench(episodes, tasks, test_cfg):
  bias = row(episodes["out"], "bias")
  np.testing.assert_array_equal(bias["measured_wrench"],
                                bias["wrench"] + np.float32(ROWS["bias"].wrench_bias))
  np.testing.assert_array_equal(bias["measured_keypoints"], bias["keypoints"])
  # The biased force reads 1 N: the guard stops every command's pull away from the clamp.
  def outward(r):
    start = np.asarray(tasks[0].ee_pose)[:2]
    poses = start + test_cfg.sim.control_dt * np.cumsum(r["actions"][..., :2], axis=-2)
    before = np.concatenate([np.broadcast_to(start, (2, 1, 2)), poses[:, :-1]], axis=1)
    radial = before / np.linalg.norm(before, axis=-1, keepdims=True)
    return np.sum(r["commands"][..., :2] * radial, axis=-1)
  assert outward(bias).max() < 1e-6
  assert outward(row(episodes["out"], "off"))[1].max() > 1e-3  # unbiased, it pulls
  # The same bias in the same program, its setting unguarded: the pull goes through.
  unguarded = row(episodes["out"], "bias_unguarded")
  np.testing.assert_array_equal(unguarded["measured_wrench"], unguarded["wrench"]
                                + np.float32(ROWS["bias_unguarded"].wrench_bias))
  assert outward(unguarded)[1].max() > 1e-3


def test_the_loop_holds_still_on_the_target_below_hold_tol(episodes, tasks):
  from dlom_jax.control import run_episodes
  off, held = row(episodes["out"], "off"), row(episodes["out"], "hold")
  assert np.abs(off["commands"]).max() > 1e-3  # without the hold the MPC moves
  np.testing.assert_array_equal(held["commands"], 0.0)
  # (Hybrid holds on its last waypoint only: tests/test_control.py.)
  np.testing.assert_allclose(held["keypoints"], np.broadcast_to(
      np.asarray(episodes["starts"].keypoints)[:, None], held["keypoints"].shape), atol=1e-5)
  # A band the first task reaches after three steps (traced: the compiled program again):
  # it moves as without the hold until the measured error is inside, then stands still.
  _, starts, targets = tasks
  before = np.concatenate([[float(np.sqrt(np.mean(np.sum(np.square(
      np.asarray(starts.keypoints[0]) - np.asarray(targets[0])), -1))))], off["rmse"][0, :-1]])
  tol = float(off["rmse"][0, 2]) + 1e-7
  first = int(np.argmax(before < tol))
  assert 0 < first <= 3
  hyper = episodes["hyper"].replace(hold_tol=episodes["hyper"].hold_tol.at[NAMES.index("hold")]
                                    .set(tol))
  again = run_episodes(episodes["program"], episodes["starts"], targets, hyper,
                       perturb=episodes["levels"])[0]
  again = {k: v[NAMES.index("hold")] for k, v in again.items()}
  np.testing.assert_array_equal(again["commands"][0, :first], off["commands"][0, :first])
  np.testing.assert_array_equal(again["commands"][0, first], 0.0)


def test_a_program_without_a_guarded_setting_refuses_a_guard(env, episodes, test_cfg):
  from dlom_jax.control import episodes_program, stack_settings, strategy_setting
  plain = [strategy_setting("p_mpc_short", test_cfg.control)]
  program = episodes_program(env, episodes["models"], plain, n_steps=6)
  guarded = stack_settings([dataclasses.replace(plain[0], max_tension=1.0)])
  with pytest.raises(ValueError, match=r"max_tension=\[1.0\]: this program was built with no "
                                       "guarded setting"):
    program.segment(None, None, guarded)
  holding = stack_settings([dataclasses.replace(plain[0], hold_tol=0.5)])
  with pytest.raises(ValueError, match=r"hold_tol=\[0.5\]: this program was built with no "
                                       "holding setting"):
    program.segment(None, None, holding)


def test_the_loop_executes_each_command_delay_steps_later(episodes):
  for d in (1, 2):
    r = row(episodes["out"], f"delay{d}")
    np.testing.assert_array_equal(r["actions"][:, :d], 0.0)
    np.testing.assert_allclose(r["actions"][:, d:], r["commands"][:, :-d], atol=1e-6)
    assert not np.allclose(r["actions"], r["commands"], atol=1e-5)  # shifted, not as sent
  off = row(episodes["out"], "off")
  np.testing.assert_allclose(off["actions"], off["commands"], atol=1e-6)


def test_a_wrong_number_of_rows_or_a_fill_not_computed_is_refused(episodes, tasks):
  _, starts, targets = tasks
  with pytest.raises(ValueError, match=rf"leading shape \(2,\): the program runs {len(ROWS)} sett"):
    episodes["program"].init(starts, targets, episodes["hyper"],
                             pt.stack_perturbations([PerturbConfig()] * 2, 5))
  levels = episodes["levels"]
  assert levels.estimates == ("hold", "force", "f2pt")
  edited = levels.replace(estimate=jnp.full_like(
      levels.estimate, config.schema.ESTIMATES.index("interpolate")))
  with pytest.raises(ValueError, match="estimate='interpolate' is not among the estimates"):
    episodes["program"].init(starts, targets, episodes["hyper"], edited)


# ------------------------------------------------------------------ the test rod
@pytest.fixture(scope="module")
def rods(env):
  """The loop's plant with each row's test rod, stepped through commands (R, T, 3) from
  one start: per-step true keypoints (R, T, K, 2) and wrenches (R, T, 3)."""
  plant = SimPlant(env)

  def run(levels, start, commands):
    rod = plant.with_rod(levels.stiffness_scale, levels.damping_scale)

    def step(state, u):
      state, obs = rod.step(state, u)
      return state, (obs.keypoints, obs.wrench)
    return jax.lax.scan(step, rod.start(start), commands)[1]

  return jax.jit(jax.vmap(run, in_axes=(0, None, 0)))


N_ROD_STEPS = 60
MOVE = jnp.array([0.0, 0.04, 0.2])


def _move_then_hold(n_move=4):
  u = jnp.concatenate([jnp.tile(MOVE, (n_move, 1)), jnp.zeros((N_ROD_STEPS - n_move, 3))])
  return jnp.stack([u] * 3)


def test_stiffness_scale_changes_the_rod_as_the_static_map_says(rods, jit_reset, test_cfg):
  """At rest every hinge carries k q_i = -Mz + x_i Fy - y_i Fx: at one gripper pose a rod s
  times as stiff settles to the same shape, held by s times the wrench, and the static map
  gives that shape's turning from the wrench with stiffness s k, not k."""
  scales = np.array([0.5, 1.0, 2.0])
  sim, k = test_cfg.sim, test_cfg.sim.bending_stiffness
  # Damped near critically for each stiffness, so that 5.6 s of holding settle the rod.
  crit = 2 * np.sqrt(scales * k * sim.armature) / sim.joint_damping
  levels = pt.stack_perturbations([PerturbConfig(stiffness_scale=float(s), damping_scale=float(c))
                                   for s, c in zip(scales, crit)], 5)
  kp, wrench = map(np.asarray, rods(levels, jit_reset(), _move_then_hold()))
  assert np.abs(kp[:, -1] - kp[:, -2]).max() < 1e-5  # at rest
  shape, held = kp[:, -1].astype(np.float64), wrench[:, -1].astype(np.float64)
  np.testing.assert_allclose(shape, np.broadcast_to(shape[1], shape.shape), atol=5e-5)
  np.testing.assert_allclose(held, scales[:, None] * held[1], rtol=1e-2)
  # The test preset's 5 keypoints are the 4 capsules' ends: the hinges and their angles.
  chords = np.diff(shape, axis=1)
  headings = np.arctan2(chords[..., 1], chords[..., 0])
  q = np.diff(headings, prepend=0.0, axis=-1)
  for s, x, w, h, qi in zip(scales, shape, held, headings, q):
    moment = -w[2] + x[:-1, 0] * w[1] - x[:-1, 1] * w[0]
    np.testing.assert_allclose(s * k * qi, moment, atol=0.02 * np.abs(moment).max())
    turning = np.asarray(statics.static_chain(sim, w, s * k).headings)
    assert np.abs(turning - h).max() < 0.06, s
    if s != 1:
      assert np.abs(np.asarray(statics.static_chain(sim, w, k).headings) - h).max() > 0.5, s


def test_damping_scale_scales_the_viscous_wrench(rods, jit_reset):
  """While the gripper drags the rod the clamp carries the hinges' damping torques, which
  dwarf their bending moments on the test preset's rod (damping / stiffness = 40 s): the
  wrench during the move scales with the damping."""
  scales = np.array([0.5, 1.0, 2.0])
  levels = pt.stack_perturbations([PerturbConfig(damping_scale=float(c)) for c in scales], 5)
  wrench = np.asarray(rods(levels, jit_reset(), _move_then_hold())[1])[:, :4]  # moving
  np.testing.assert_allclose(wrench, scales[:, None, None] * wrench[1], rtol=0.12)


def test_the_loops_plant_is_the_rows_test_rod(episodes, rods, tasks, env):
  """The loop's first six steps, replayed in the test rod of each row: the same shapes."""
  names = ["off", "rod", "bias"]  # no delay: the commands are executed as sent
  idx = [NAMES.index(n) for n in names]
  start = tasks[0]
  levels = jax.tree_util.tree_map(lambda x: x[np.asarray(idx)], episodes["levels"])
  out = episodes["out"]
  for b in range(2):
    commands = np.zeros((3, N_ROD_STEPS, 3), np.float32)
    commands[:, :6] = out["commands"][idx, b]
    kp, wrench = map(np.asarray, rods(levels, start, jnp.asarray(commands)))
    np.testing.assert_allclose(kp[:, :6], out["keypoints"][idx, b], atol=1e-6)
    np.testing.assert_allclose(wrench[:, :6], out["wrench"][idx, b], atol=1e-6)
  # The start's measured wrench is the stiffer rod's: twice the training rod's.
  stiffer = jax.tree_util.tree_map(lambda x: x[NAMES.index("rod")], episodes["levels"])
  carry = episode_init(SimPlant(env), start, 3, 3, perturb=stiffer)
  np.testing.assert_allclose(carry.obs.wrench, 2 * np.asarray(start.wrench), rtol=1e-6)


# ------------------------------------------------------------------ the benchmark's wiring
def test_the_benchmark_perturbs_its_episodes_only_when_a_level_is_on(monkeypatch, test_cfg):
  from types import SimpleNamespace
  from dlom_jax.control import benchmark, tasks as tasks_lib
  from dlom_jax.control.strategies import strategy_setting

  class Suite:  # one task of zeros: what run_settings and its fingerprint read
    target_keypoints = np.zeros((1, 5, 2), np.float32)
    start_states = staticmethod(lambda env: None)
    __len__ = lambda self: 1
    def __getattr__(self, name):
      assert name in tasks_lib.ARRAYS, name
      return np.zeros(1)

  calls = []
  def fake_run(program, starts, targets, hyper, resume=None, fingerprint="", log=None,
               devices=None, perturb=None):
    calls.append((fingerprint, perturb))
    return {"unstable": np.zeros((2, 1), bool)}, [[1.0]]
  monkeypatch.setattr(benchmark, "episodes_program", lambda *a, **k: SimpleNamespace(
      segment_steps=3))
  monkeypatch.setattr(benchmark, "run_episodes", fake_run)
  settings = [strategy_setting(n, test_cfg.control) for n in ("hybrid", "p_mpc")]
  models = SimpleNamespace(dynamics_params={"w": np.ones(2)}, p2ft_params={"w": np.ones(1)},
                           f2pt_params={"w": np.ones(1)}, static=None)
  with_perturb = lambda **kw: dataclasses.replace(test_cfg, control=dataclasses.replace(
      test_cfg.control, perturb=PerturbConfig(**kw)))
  for cfg in (test_cfg, with_perturb(seed=4), with_perturb(delay=1)):
    benchmark.run_settings(None, models, settings, Suite(), cfg, devices=[None])
  (off, none), (seed_only, none2), (on, rows) = calls
  assert none is None and none2 is None and off == seed_only  # off: today's run and resume
  assert on != off and rows.delay.tolist() == [1, 1]  # one row per setting
  with pytest.raises(ValueError, match="parts differ in perturb"):
    benchmark.merge_results([{"preset": "paper"}, {"preset": "paper",
                                                   "perturb": config.to_dict(ROWS["bias"])}])


def _centroid_policy(k):
  """A stand-in for a learned policy: move the rod's centroid toward the target's."""
  def policy(obs):
    here = obs[:2 * k].reshape(k, 2).mean(0)
    goal = obs[2 * k:4 * k].reshape(k, 2).mean(0)
    return jnp.concatenate([10.0 * (goal - here), jnp.zeros(1)])
  return policy


def test_robustness_curves_run_every_level_in_one_program_and_count_the_soak(
    env, tasks, test_cfg, tmp_path, monkeypatch):
  """The robustness run's rows are its levels' perturbations: its unperturbed row is the
  unperturbed episode, each perturbed row differs, and every episode is in the soak count:
  one that went unstable is named, not dropped."""
  from dlom_jax.control import Models, episodes_program, run_episodes, stack_settings
  from dlom_jax.control import robustness, strategy_setting
  from dlom_jax.control.tasks import TaskSuite
  from dlom_jax.data.dataset import FieldStats
  from dlom_jax.models import dynamics, representation
  k = test_cfg.sim.n_keypoints
  model, params = dynamics.load_model(PRETRAINED / "ea_pe_gat")
  kp = FieldStats(np.zeros((k, 2), np.float32) + 0.1, np.ones((k, 2), np.float32) * 0.2)
  wr = FieldStats(np.zeros(3, np.float32), np.array([0.01, 0.01, 0.005], np.float32))
  nets = []
  for name in ("p2ft", "f2pt"):
    m = representation.build(name, test_cfg.transformers, kp, wr)
    nets += [m, m.init(jax.random.PRNGKey(1))]
  models = Models(model, params, *nets)
  start, starts, targets = tasks
  n = len(targets)
  rmse = np.sqrt(np.mean(np.sum((np.asarray(targets) - np.asarray(start.keypoints)) ** 2, -1), -1))
  suite = TaskSuite("paper", np.asarray(starts.data.qpos), np.asarray(starts.data.qvel),
                    np.asarray(starts.ee_pose), np.asarray(starts.keypoints),
                    np.asarray(starts.wrench), np.asarray(targets), np.zeros((n, 3), np.float32),
                    np.zeros((n, 3), np.float32), np.ones(n, bool), rmse.astype(np.float32))
  policy = _centroid_policy(k)
  real_run = robustness.run_episodes

  def tearing(*args, **kwargs):  # the last row's second task tears its weld
    out, invocations = real_run(*args, **kwargs)
    assert not out["unstable"].any()
    out["unstable"] = out["unstable"].copy()
    out["unstable"][-1, 1] = True
    return out, invocations
  monkeypatch.setattr(robustness, "run_episodes", tearing)
  out = robustness.run_curves(test_cfg, tmp_path, models, {"paper": suite}, policy=policy)
  rc = test_cfg.control.robustness
  assert out["soak"]["unstable"] == 1 and out["soak"]["non_finite"] == 0
  assert out["soak"]["flagged"] == [{"strategy": "p_mpc_short", "level": rc.levels[-1],
                                     "suite": "paper", "task": 1}]
  torn = out["curves"][len(rc.levels) - 1]["paper"]["all"]
  assert torn["unstable_episodes"] == 1 and torn["success_rate"] <= 0.5  # a failure
  # Each curve keeps every task's own outcome, the torn one's error and force as null.
  for c in out["curves"]:
    each = c["episodes"]["paper"]
    assert np.mean(each["success"]) == pytest.approx(c["paper"]["all"]["success_rate"])
    assert np.mean(each["held_success"]) == pytest.approx(
        c["paper"]["all"]["held_success_rate"])
    assert max(x for x in each["peak_clamp_force_n"] if x is not None) == pytest.approx(
        c["paper"]["all"]["peak_clamp_force_n_max"], rel=1e-4)
  torn_each = out["curves"][len(rc.levels) - 1]["episodes"]["paper"]
  assert torn_each["success"][1] is False and torn_each["final_rmse_mm"][1] is None
  assert [(c["strategy"], c["label"]) for c in out["curves"]] == (
      [("p_mpc_short", lv) for lv in rc.levels] + [("rl", lv) for lv in rc.levels])
  # The policy's unperturbed row is its plain episode; its noisy row differs.
  from dlom_jax.control import run_policy_episode
  plain_rl = jax.vmap(lambda s, t: run_policy_episode(env, policy, s, t, test_cfg.control.n_steps))(
      starts, targets)
  rl = [c for c in out["curves"] if c["strategy"] == "rl"]
  assert rl[0]["paper"]["all"]["final_rmse_mm_mean"] == pytest.approx(
      1e3 * float(plain_rl["rmse"][:, -1].mean()), abs=1e-4)
  assert rl[1]["paper"]["all"]["final_rmse_mm_mean"] != pytest.approx(
      rl[0]["paper"]["all"]["final_rmse_mm_mean"], abs=1e-4)
  # With no MPC strategy named, the policy's curves alone: the same episodes, same draws.
  alone_cfg = dataclasses.replace(test_cfg, control=dataclasses.replace(
      test_cfg.control, robustness=dataclasses.replace(rc, strategies=(), ppo="a run")))
  alone_cfg.validate()
  alone = robustness.run_curves(alone_cfg, tmp_path / "rl", models, {"paper": suite},
                                policy=policy)
  assert [c["episodes"] for c in alone["curves"]] == [c["episodes"] for c in rl]
  assert alone["soak"]["episodes"] == len(rc.levels) * n
  # Runs of the same levels with other strategies merge into one file (the MPC in one
  # call, the policy in another); a strategy in two parts, or other levels, is refused.
  full = json.loads((tmp_path / "robustness.json").read_text())
  assert full["soak"]["programs"] == 2  # the MPC's program and the policy's
  # An MPC part as the default run's is: no policy, no count of programs (it predates it).
  mpc = {**full, "curves": [c for c in full["curves"] if c["strategy"] != "rl"],
         "robustness": {**full["robustness"], "ppo": ""},
         "soak": {k: v for k, v in full["soak"].items() if k != "programs"}
         | {"episodes": len(rc.levels) * n}}
  part = json.loads((tmp_path / "rl" / "robustness.json").read_text())
  from experiments import robustness as robustness_main
  (tmp_path / "mpc.json").write_text(json.dumps(mpc))
  robustness_main.main(["--merge", str(tmp_path / "mpc.json"),
                        str(tmp_path / "rl" / "robustness.json"),
                        "--workdir", str(tmp_path / "merged")])
  merged = json.loads((tmp_path / "merged" / "robustness.json").read_text())
  assert [(c["strategy"], c["label"], c["episodes"]) for c in merged["curves"]] == [
      (c["strategy"], c["label"], c["episodes"]) for c in full["curves"]]
  assert (merged["soak"]["episodes"], merged["soak"]["unstable"], merged["soak"]["programs"]) == (
      2 * len(rc.levels) * n, 1, 2)
  assert merged["robustness"]["strategies"] == ["p_mpc_short"]
  assert merged["robustness"]["ppo"] == part["robustness"]["ppo"] == "a run"
  assert [q["command"] for q in merged["provenance"]["parts"]] == [
      full["provenance"]["command"], part["provenance"]["command"]]
  assert (tmp_path / "merged" / "robustness.png").exists()
  from dlom_jax.report import _robustness_lines
  assert f"of {2 * len(rc.levels) * n} episodes in 2 programs" in "\n".join(
      _robustness_lines(merged, ""))
  with pytest.raises(ValueError, match="strategy 'rl' is in part 0 and part 1"):
    robustness.merge_runs([full, part])
  # The tasks must be the same, bit for bit: another draw of the same size is refused; a
  # part from before the digest is checked on its sizes alone.
  assert part["suites"]["paper"]["digest"] == suite.digest() == full["suites"]["paper"]["digest"]
  redrawn = {**part, "suites": {"paper": {**part["suites"]["paper"],
                                          "digest": suite.take(np.arange(n)[::-1]).digest()}}}
  with pytest.raises(ValueError, match="part 1 ran other paper tasks than part 0"):
    robustness.merge_runs([mpc, redrawn])
  undigested = {**mpc, "suites": {"paper": {k: v for k, v in mpc["suites"]["paper"].items()
                                            if k != "digest"}}}
  assert robustness.merge_runs([undigested, part])["suites"] == full["suites"]  # digest kept
  # The digests are compared over all parts, not only with the first.
  later = {**redrawn, "curves": [{**c, "strategy": "other"} for c in redrawn["curves"]]}
  with pytest.raises(ValueError, match="part 2 ran other paper tasks than part 1"):
    robustness.merge_runs([undigested, part, later])
  other = {**part, "robustness": {**part["robustness"], "levels": ["none"]}}
  with pytest.raises(ValueError, match="part 1 differs in control.robustness.levels"):
    robustness.merge_runs([mpc, other])
  with pytest.raises(SystemExit, match="--merge .*mpc.json: not a robustness.json"):
    (tmp_path / "mpc.json").write_text("{}")
    robustness_main.main(["--merge", str(tmp_path / "mpc.json"), str(tmp_path / "mpc.json"),
                          "--workdir", str(tmp_path / "merged")])
  with pytest.raises(config.ConfigError, match="none only with control.robustness.ppo"):
    dataclasses.replace(rc, strategies=()).validate()
  with pytest.raises(ValueError, match="no MPC strategy and no policy"):
    robustness.run_curves(alone_cfg, tmp_path / "none", models, {"paper": suite})
  swept = dataclasses.replace(test_cfg, control=dataclasses.replace(test_cfg.control,
                                                                    max_tension_sweep=(1.0,)))
  with pytest.raises(ValueError, match=r"max_tension_sweep=\(1.0,\): the robustness run takes"):
    robustness.run_curves(swept, tmp_path / "none", models, {"paper": suite}, policy=policy)
  out["curves"] = out["curves"][:len(rc.levels)]  # the MPC's rows, checked below
  occl = out["curves"][2]
  assert (occl["perturbation"], occl["level"], occl["estimate"]) == ("occluded_keypoints", 2,
                                                                     "force")
  assert occl["perturb"]["occlusion_length"] == 2 and occl["perturb"]["occlusion_start"] == 1
  assert out["soak"]["episodes"] == 2 * len(rc.levels) * n  # the policy's episodes too
  assert (tmp_path / "robustness.png").exists()
  # The reference row is the unperturbed episode.
  cc = test_cfg.control
  plain = [strategy_setting("p_mpc_short", cc, rc.solver)]
  ref, _ = run_episodes(episodes_program(env, models, plain, n_steps=cc.n_steps,
                                         segment_steps=cc.segment_steps),
                        starts, targets, stack_settings(plain))
  none = out["curves"][0]["paper"]["all"]["final_rmse_mm_mean"]
  assert none == pytest.approx(1e3 * ref["rmse"][0, :, -1].mean(), abs=1e-4)
  noisy = out["curves"][1]["paper"]["all"]["final_rmse_mm_mean"]
  assert noisy != pytest.approx(none, abs=1e-4)
  with pytest.raises(ValueError, match="'occluded=3'"):
    robustness.parse_level("occluded=3")
  with pytest.raises(ValueError, match="'delay=1.5': delay counts control steps"):
    robustness.parse_level("delay=1.5")
  from dlom_jax.report import _robustness_lines
  text = "\n".join(_robustness_lines(json.loads((tmp_path / "robustness.json").read_text()), ""))
  assert "| p_mpc_short | occluded_keypoints=2/force |" in text and "of 12 episodes" in text
  assert "| rl | none |" in text
  # In results/, another run beside robustness.json has a section of its own, which says
  # when its tension guard was on.
  guarded = {**json.loads((tmp_path / "robustness.json").read_text()), "max_tension": 1.0,
             "hold_tol": 0.005}
  (tmp_path / "robustness_guard.json").write_text(json.dumps(guarded))
  (tmp_path / "robustness_notes.json").write_text("{}")  # not a run's: named, not read
  from dlom_jax.report import report
  text = report(test_cfg, tmp_path)
  assert "`robustness_notes.json`\n\nNot a robustness run's file" in text
  assert "![robustness](robustness.png)" in text
  other = text.split("### Robustness, another run: `robustness_guard.json`")[1]
  assert "With the tension guard on (control.max_tension = 1 N)." in other
  assert "With the hold on the target on (control.hold_tol = 5 mm)." in other
  assert "control.hold_tol" not in text.split("### Robustness, another run")[0]
  assert "| p_mpc_short | occluded_keypoints=2/force |" in other and "![" not in other


def test_a_policy_runs_under_the_same_perturbations(env, tasks, test_cfg):
  """The RL baseline's episodes (run_policy_episode) take the same levels: off, the episode
  of today bit for bit; on, the policy acts on what it measured and the test rod moves."""
  from dlom_jax.control import run_policy_episode
  k = test_cfg.sim.n_keypoints
  _, starts, targets = tasks

  policy = _centroid_policy(k)
  names = ("off", "noise", "occlusion", "delay1", "rod")
  levels = pt.stack_perturbations([ROWS[n] for n in names], k)
  episode = lambda lv, s, t, i: run_policy_episode(env, policy, s, t, 5, perturb=lv, task=i)
  out = jax.jit(jax.vmap(lambda lv: jax.vmap(episode, (None, 0, 0, 0))(
      lv, starts, targets, jnp.arange(2))))(levels)
  plain = jax.jit(jax.vmap(lambda s, t: run_policy_episode(env, policy, s, t, 5)))(
      starts, targets)
  for key in plain:
    np.testing.assert_array_equal(out[key][0], plain[key], err_msg=key)
  for i, name in enumerate(names[1:], 1):
    assert not np.array_equal(out["rmse"][i], out["rmse"][0]), name
  # One step of delay: the gripper holds still until the first command arrives, then
  # executes each one a step late (the rod differs, so only the first is compared).
  delayed = out["actions"][names.index("delay1")]
  np.testing.assert_array_equal(delayed[:, 0], 0.0)
  np.testing.assert_allclose(delayed[:, 1], plain["actions"][:, 0], atol=1e-6)
  assert not out["unstable"].any()


def test_a_policy_with_the_known_clamped_keypoint_reads_it_clean_under_noise(
    env, tasks, test_cfg):
  """``ppo.known_clamped_keypoint``: the policy's keypoint 0 is the target's, the clamped
  end, which every shape of the rod shares (so nothing changes without noise); under
  keypoint noise a policy that steers by that keypoint alone then sees none of it and holds
  still, where the measured one would move it."""
  from dlom_jax.control import run_policy_episode
  from dlom_jax.control.strategies import policy_inputs, policy_observation
  _, starts, targets = tasks
  np.testing.assert_allclose(starts.keypoints[:, 0], targets[:, 0], atol=1e-7)

  def by_clamp(obs):  # steers by keypoint 0's offset from the target's
    return jnp.concatenate([100.0 * (obs[:2] - obs[2 * k:2 * k + 2]), jnp.zeros(1)])

  k = test_cfg.sim.n_keypoints
  noise = pt.stack_perturbations([PerturbConfig(keypoint_sigma_mm=5.0)], k)
  lv = jax.tree_util.tree_map(lambda x: x[0], noise)
  start = jax.tree_util.tree_map(lambda x: x[0], starts)
  # One compile: the measured keypoint's contrast is the policy on a noisy observation.
  known = jax.jit(lambda s, t: run_policy_episode(
      env, by_clamp, s, t, 3, perturb=lv, known_clamp=True))(start, targets[0])
  np.testing.assert_allclose(known["actions"], 0.0, atol=1e-4)

  obs = Observation(keypoints=start.keypoints + 0.005, ee_pose=start.ee_pose,
                    wrench=start.wrench, applied_u=jnp.zeros(3))
  assert (np.abs(by_clamp(policy_observation(obs, targets[0]))[:2]) > 0.1).all()  # it moves
  row = policy_observation(obs, targets[0], known_clamp=True)
  np.testing.assert_array_equal(by_clamp(row), 0.0)
  np.testing.assert_array_equal(row[:2], targets[0, 0])
  np.testing.assert_array_equal(row[2:2 * k], (start.keypoints + 0.005)[1:].reshape(-1))
  with pytest.raises(ValueError, match="known_clamp=True with clamped_keypoint=False"):
    policy_observation(obs, targets[0], clamped_keypoint=False, known_clamp=True)
  ppo = dataclasses.replace(test_cfg.ppo, known_clamped_keypoint=True)
  assert policy_inputs(ppo)["known_clamp"] is True
  with pytest.raises(ConfigError, match="ppo.known_clamped_keypoint=True"):
    dataclasses.replace(ppo, observe_clamped_keypoint=False).validate()


def test_the_figures_legend_names_a_fill_drawn_only_beside_the_first_panel(tmp_path):
  """The force fill's line is drawn only in the occlusion panel; the one legend still
  names it, and hides no panel. --replot redraws the figure from the JSON and refuses a
  file without curves."""
  from dlom_jax.control.robustness import curves_figure
  from experiments import robustness as cmd

  def entry(perturbation, level, estimate="hold"):
    return {"strategy": "p_mpc_short", "perturbation": perturbation, "level": level,
            "estimate": estimate,
            "extended": {"large": {"success_rate": 0.8, "held_success_rate": 0.7}}}
  results = {"suites": {"extended": {}}, "curves": [
      entry("none", 0.0), entry("keypoint_noise_mm", 5.0), entry("occluded_keypoints", 3.0),
      entry("occluded_keypoints", 3.0, "force"), entry("occluded_keypoints", 3.0, "f2pt"),
      entry("occluded_keypoints", 3.0, "interpolate")]}
  import matplotlib.pyplot as plt
  fig = curves_figure(results)
  fig.canvas.draw()
  (box,) = fig.legends
  legend = [t.get_text() for t in box.get_texts()]
  renderer = fig.canvas.get_renderer()
  assert not any(box.get_window_extent(renderer).overlaps(ax.get_window_extent(renderer))
                 for ax in fig.axes)
  assert not any(ax.get_title() for ax in fig.axes)  # the unperturbed run is in the file
  assert list(fig.axes[1].get_xticks()) == [0.0, 3.0]  # a count: ticks at its levels
  # Within one strategy's colour, each fill has its own line style and marker.
  styles = {line.get_label(): (line.get_linestyle(), line.get_marker())
            for line in fig.axes[1].get_lines() if not line.get_label().startswith("_")}
  plt.close(fig)
  unanchored = curves_figure({**results, "curves": results["curves"][1:]})
  assert all(ax.get_title() == "no unperturbed run in this file" for ax in unanchored.axes)
  plt.close(unanchored)
  assert legend == ["p_mpc_short (hold)", "p_mpc_short (force)", "p_mpc_short (f2pt)",
                    "p_mpc_short (interpolate)"]
  assert len(set(styles.values())) == 4, styles
  path = tmp_path / "robustness.json"
  path.write_text(json.dumps(results))
  cmd.main(["--replot", str(path)])
  assert (tmp_path / "robustness.png").stat().st_size > 0
  path.write_text("{}")
  with pytest.raises(SystemExit, match="no 'curves' and 'suites'"):
    cmd.main(["--replot", str(path)])
