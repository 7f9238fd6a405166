"""Every experiment is a thin command line: it starts, parses its flags and refuses bad ones."""

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
EXPERIMENTS = sorted(p.stem for p in (ROOT / "experiments").glob("*.py") if p.stem != "__init__")


def test_every_experiment_module_is_listed_here():
  assert len(EXPERIMENTS) >= 14 and "reproduce" in EXPERIMENTS


@pytest.mark.parametrize("name", EXPERIMENTS)
def test_experiment_prints_its_usage(name):
  out = subprocess.run([sys.executable, "-m", f"experiments.{name}", "--help"], cwd=ROOT,
                       capture_output=True, text=True, timeout=300)
  assert out.returncode == 0, out.stderr[-2000:]
  # These two read their config from their inputs (the results merged, the dataset).
  assert "usage:" in out.stdout and ("--preset" in out.stdout
                                     or name in ("merge_shape_control", "occlusion_fill"))


def test_a_mistyped_flag_of_an_experiment_is_an_error_that_names_it():
  out = subprocess.run([sys.executable, "-m", "experiments.shape_control", "--preset=test",
                        "--bench-onyl"], cwd=ROOT, capture_output=True, text=True, timeout=300)
  assert out.returncode == 2
  assert "unrecognized flag '--bench-onyl'" in out.stderr and "--bench-only" in out.stderr


def test_a_saved_figure_names_the_run_that_drew_it(tmp_path, monkeypatch):
  import json

  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt
  from PIL import Image

  from dlom_jax.utils import save_figure
  monkeypatch.setenv("DLOM_JAX_COMMIT", "abc1234")
  fig, ax = plt.subplots()
  ax.plot([0, 1])
  save_figure(fig, tmp_path / "f.png")
  meta = json.loads(Image.open(tmp_path / "f.png").text["Description"])
  assert meta["commit"] == "abc1234" and meta["command"].startswith("python")
  assert "backend" in meta["device"] and meta["date"]
