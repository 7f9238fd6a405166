"""Shared fixtures: one environment of the test preset and its compiled functions.

MJX compiles slowly on a CPU, so every test reuses the same jitted step/reset and
XLA's persistent compilation cache keeps them across runs.
"""

import os

# Cheaper LLVM passes shorten compiles; --xla_backend_optimization_level=0 would not
# help much more and makes the compiled physics run far slower.
os.environ.setdefault("XLA_FLAGS", "--xla_llvm_disable_expensive_passes=true")

import jax  # noqa: E402
import pytest  # noqa: E402

# Two CPU devices, so that sharded programs (data collection) are tested against
# unsharded ones. Everything else runs on the first device as before.
jax.config.update("jax_num_cpu_devices", 2)

from dlom_jax.utils import enable_compilation_cache  # noqa: E402

enable_compilation_cache()


@pytest.fixture(scope="session")
def test_cfg():
  from dlom_jax.config import get_preset
  return get_preset("test")


@pytest.fixture(scope="session")
def untrained_dynamics(test_cfg):
  """(a fresh EA-PE-GAT of the test preset, its parameters): for tests of the rollout and
  the MPC that need a model's shapes and derivatives, not its accuracy."""
  from dlom_jax.models import dynamics
  stats = dynamics.DynamicsStats(0.003, (0.02, 0.02, 0.08))
  model = dynamics.build("ea_pe_gat", test_cfg.dynamics, stats, test_cfg.sim.n_keypoints,
                         test_cfg.sim.control_dt)
  return model, model.init(jax.random.PRNGKey(0))


@pytest.fixture(scope="session")
def env(test_cfg):
  from dlom_jax.sim import DLOEnv
  return DLOEnv(test_cfg.sim)


@pytest.fixture(scope="session")
def jit_reset(env):
  return jax.jit(env.reset)


@pytest.fixture(scope="session")
def jit_step(env):
  return jax.jit(env.step)


@pytest.fixture(scope="session")
def jit_rollout(env):
  return jax.jit(env.rollout)


@pytest.fixture(scope="session")
def batched_rollout(env):
  return jax.jit(jax.vmap(env.rollout))
