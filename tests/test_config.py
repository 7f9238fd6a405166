"""Presets, overrides and the config round trip."""

import pytest

from dlom_jax import config
from dlom_jax.config import ConfigError


@pytest.mark.parametrize("name", sorted(config.PRESETS))
def test_presets_validate(name):
  cfg = config.get_preset(name).validate()
  assert cfg.name == name


def test_overrides_are_typed():
  cfg = config.apply_overrides(config.get_preset("paper"),
                               ["--sim.n_capsules=20", "--sim.timestep", "0.005",
                                "--sim.u_max=0.02,0.02,0.1", "--sim.implicit_damping=false",
                                "--seed=3"])
  assert cfg.sim.n_capsules == 20 and cfg.sim.timestep == 0.005 and cfg.seed == 3
  assert cfg.sim.u_max == (0.02, 0.02, 0.1) and cfg.sim.implicit_damping is False


@pytest.mark.parametrize("args,needle", [
    (["--sim.n_capsule=3"], "unknown field 'n_capsule'"),
    (["--sim.n_capsules=three"], "not a valid int"),
    (["--sim.u_max=1,2"], "expected 3"),
    (["--sim=3"], "is a section"),
    (["sim.n_capsules=3"], "--section.field=value"),
    # A value left out of a list is named, not skipped.
    (["--sim.u_max=0.05,,0.05,0.2"], "sim.u_max='0.05,,0.05,0.2': an empty item"),
    (["--control.strategies=hybrid,,p_mpc"], "an empty item in the comma-separated list"),
    (["--control.strategies=hybrid,"], "control.strategies='hybrid,': an empty item"),
])
def test_bad_overrides_name_the_value(args, needle):
  with pytest.raises(ConfigError, match=needle):
    config.apply_overrides(config.get_preset("test"), args)


def test_unknown_preset():
  with pytest.raises(ConfigError, match="preset='laptop'"):
    config.get_preset("laptop")


def test_round_trip():
  cfg = config.get_preset("quick")
  assert config.from_dict(config.Config, config.to_dict(cfg)) == cfg


def test_derived_physics():
  sim = config.get_preset("paper").sim
  # k = E I / l_seg with I = pi d^4 / 64: 1e7 * 3.068e-11 / 0.025.
  assert sim.bending_stiffness == pytest.approx(0.012272, rel=1e-4)
  assert sim.relaxation_time == pytest.approx(4.074, rel=1e-3)
  assert sim.n_substeps == 10


@pytest.mark.parametrize("args,needle", [
    (["--bench.scaling_data_factor=0"], "bench.scaling_data_factor=0: must be positive"),
    (["--bench.scaling_sweep_segments=-1"], "bench.scaling_sweep_segments=-1: must be non-neg"),
    (["--ppo.max_grad_norm=-1"], "ppo.max_grad_norm=-1.0: must be >= 0"),
    (["--control.max_tension=-1"], "control.max_tension=-1.0: must be >= 0"),
    (["--control.max_tension_sweep=1,1"], r"control.max_tension_sweep=\(1.0, 1.0\): each >= 0, "
                                          "once"),
    (["--control.max_tension=1", "--control.max_tension_sweep=1"],
     r"not control.max_tension \(1\)"),
    (["--control.unroll=0"], "control.unroll=0: must be positive"),
    (["--control.hold_tol=-0.005"], "control.hold_tol=-0.005: >= 0"),
    (["--control.tasks.n_large=-1"], "control.tasks.n_large=-1: a number of tasks"),
    (["--control.strategies="], r"control.strategies=\(\): need at least one strategy"),
    (["--dynamics.models="], r"dynamics.models=\(\): name at least one model"),
    (["--transformers.models=p2ft,p2ft"], r"transformers.models=\('p2ft', 'p2ft'\): name at"),
    (["--statics.models="], r"statics.models=\(\): name at least one model"),
    (["--control.success_tol=-0.01"], "control.success_tol=-0.01: must be positive"),
    (["--transformers.vit_heads=0"], "transformers.vit_heads=0: must be positive"),
    (["--sim.control_dt=inf"], "sim.control_dt=inf: must be finite"),
    (["--sim.length=inf"], "sim.length=inf: must be finite"),
    (["--ppo.discounting=nan"], "ppo.discounting=nan: must be finite"),
    (["--ppo.discounting=1.5"], r"ppo.discounting=1.5: must lie in \(0, 1\]"),
    (["--sim.iterations=0"], "sim.iterations=0: must be positive"),
    (["--transformers.train.val_samples=0"],
     "transformers.train.val_samples=0: need at least one validation sample"),
    (["--sim.reset_bend=0.2"], "sim.reset_bend=0.2: an arc this flat"),
    (["--control.perturb.seed=-2"], "control.perturb.seed=-2: must be >= 0"),
])
def test_impossible_settings_are_refused(args, needle):
  with pytest.raises(ConfigError, match=needle):
    config.apply_overrides(config.get_preset("paper"), args).validate()


@pytest.mark.parametrize("args,needle", [
    (["--control.sweep_waypoints=0,4"], "control.sweep_waypoints=(0, 4): need at least one value"),
    (["--control.sweep_grad_steps=0"], "control.sweep_grad_steps=(0,)"),
    (["--control.sweep_learning_rates=-0.1"], "control.sweep_learning_rates=(-0.1,)"),
    (["--control.solvers=adam:0.01,lbfgs:1"], "'lbfgs:1': write optimizer:learning_rate"),
    (["--control.solvers=adam:0.01,adam:0.01"], "lists a solver twice"),
    (["--control.suites=paper,papr"], "control.suites=('paper', 'papr'): must name paper"),
    (["--control.suites=paper,paper"], "control.suites=('paper', 'paper')"),
    (["--control.handover.steps=0"], "control.handover.steps=0: must be positive"),
    (["--control.handover.solver=adom:0.01"], "control.handover.solver='adom:0.01': write "
                                              "optimizer:value"),
    (["--control.robustness.suites=papr"], "control.robustness.suites=('papr',): must name"),
    # A string's number is checked too: an infinite rate turns every plan into NaNs.
    (["--control.solvers=sgd:inf"], "'sgd:inf': write optimizer:learning_rate"),
    (["--control.study.grid=adam:1e999@2"], "'adam:1e999@2': write optimizer:value@budget"),
    (["--control.handover.solver=adam:nan"], "control.handover.solver='adam:nan': write"),
])
def test_bad_sweeps_and_solvers_are_refused(args, needle):
  with pytest.raises(ConfigError, match=needle.replace("(", r"\(").replace(")", r"\)")):
    config.apply_overrides(config.get_preset("paper"), args).validate()


def test_stored_configs_with_unknown_fields_are_refused():
  data = config.to_dict(config.get_preset("test"))
  data["control"]["tasks"]["n_extendd"] = 3
  with pytest.raises(ConfigError,
                     match=r"control.tasks.TasksConfig: unknown field\(s\) \['n_extendd'\]"):
    config.from_dict(config.Config, data)


def test_a_mistyped_command_flag_is_named(capsys):
  from dlom_jax import cli

  def flags(parser):
    parser.add_argument("--no-bench", action="store_true")
  with pytest.raises(SystemExit):
    cli.parse("test", ["--preset=test", "--no-bnech"], add_arguments=flags)
  err = capsys.readouterr().err
  assert "unrecognized flag '--no-bnech'" in err and "--no-bench" in err
  with pytest.raises(SystemExit):
    cli.parse("test", ["--preset=test", "--sim.implicit_damping=ture"], add_arguments=flags)
  assert "sim.implicit_damping='ture': not a valid bool" in capsys.readouterr().err


def test_help_keeps_the_docstrings_usage_lines(capsys):
  from dlom_jax import cli

  doc = ("What it does.\n\n    python -m experiments.x extract --states FILE\n"
         "    python -m experiments.x --states FILE\n")
  with pytest.raises(SystemExit):
    cli.parse(doc, ["--help"], subcommand="extract")
  out = capsys.readouterr().out
  assert "\n    python -m experiments.x extract --states FILE\n" in out
  assert out.splitlines()[0].startswith("usage: ") and " extract [-h]" in out.splitlines()[0]
