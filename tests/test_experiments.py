"""Every experiment is a thin command line: it starts, parses its flags and refuses bad ones."""

import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
EXPERIMENTS = sorted(p.stem for p in (ROOT / "experiments").glob("*.py") if p.stem != "__init__")


def test_every_experiment_module_is_documented():
  """A user finds each command in the README or docs/: none is an unlisted script."""
  text = "\n".join(p.read_text() for p in [ROOT / "README.md", *(ROOT / "docs").glob("*.md")])
  missing = [n for n in EXPERIMENTS if not re.search(rf"python -m experiments\.{n}\b", text)]
  assert len(EXPERIMENTS) >= 14 and not missing, missing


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


def test_provenance_names_the_commit_a_run_started_from(monkeypatch):
  """A commit made while a long run works does not become the run's: its results name the
  code it imported, and the checkout's new commit beside it."""
  from dlom_jax import utils
  monkeypatch.delenv("DLOM_JAX_COMMIT", raising=False)
  monkeypatch.setattr(utils, "_COMMIT_AT_IMPORT", "aaa1111")
  monkeypatch.setattr(utils, "git_commit", lambda: "bbb2222")
  prov = utils.provenance()
  assert prov["commit"] == "aaa1111" and prov["commit_at_write"] == "bbb2222"
  monkeypatch.setattr(utils, "git_commit", lambda: "aaa1111")
  assert "commit_at_write" not in utils.provenance()


def test_a_new_module_git_does_not_track_makes_the_commit_dirty(tmp_path):
  """A module or checkpoint not yet added changes what a run computes, so the run's commit
  says so; a results file or a stray note does not."""
  from dlom_jax import utils

  def git(*args):
    subprocess.run(["git", *args], cwd=tmp_path, check=True, capture_output=True)
  git("init", "-q")
  (tmp_path / "dlom_jax").mkdir()
  (tmp_path / "dlom_jax" / "a.py").write_text("x = 1\n")
  git("add", ".")
  git("-c", "user.name=t", "-c", "user.email=t@t", "commit", "-qm", "a")
  head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=tmp_path, capture_output=True,
                        text=True, check=True).stdout.strip()
  (tmp_path / "notes.txt").write_text("scratch\n")
  (tmp_path / "results").mkdir()
  (tmp_path / "results" / "r.json").write_text("{}\n")
  assert utils._commit_of(tmp_path) == head
  (tmp_path / "dlom_jax" / "b.py").write_text("y = 2\n")
  assert utils._commit_of(tmp_path) == head + "-dirty"
  (tmp_path / "dlom_jax" / "b.py").unlink()
  (tmp_path / "dlom_jax" / "a.py").write_text("x = 2\n")
  assert utils._commit_of(tmp_path) == head + "-dirty"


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


def test_a_merge_never_overwrites_one_of_its_parts(tmp_path):
  """Merging into the directory of a part would replace that part's results with the
  merge: refused, and the part is left as it was."""
  from experiments import merge_shape_control, robustness
  part = tmp_path / "shape_control.json"
  part.write_text("{}")
  with pytest.raises(SystemExit, match="would overwrite its part"):
    merge_shape_control.main([str(part), str(tmp_path / "b.json"), "--workdir", str(tmp_path)])
  part = tmp_path / "robustness.json"
  part.write_text("{}")
  with pytest.raises(SystemExit, match="would overwrite one of its --merge parts"):
    robustness.main(["--preset=test", "--merge", str(part), str(tmp_path / "b.json"),
                     "--workdir", str(tmp_path)])
  assert part.read_text() == (tmp_path / "shape_control.json").read_text() == "{}"


def test_flags_a_command_would_ignore_are_refused(tmp_path, monkeypatch):
  """A flag that the command would parse and then not use is an error that names it:
  --steps beside --loop, --workdir for the subcommands whose output is --states, a bad
  --demo-before record (read only after every measurement before), and a report asked of
  a results directory that does not exist (it was created, empty)."""
  import os
  from experiments import plan_headroom, reproduce
  monkeypatch.setenv("XLA_FLAGS", os.environ.get("XLA_FLAGS", ""))  # reproduce sets its own
  with pytest.raises(SystemExit, match="--steps=7 with --loop=5"):
    plan_headroom.main(["--states", "x.npz", "--loop", "5", "--steps", "7"])
  with pytest.raises(SystemExit, match="starts: --workdir .* is not used; --states names"):
    plan_headroom.main(["starts", "--tasks", "t.npz", "--states", "s.npz",
                        "--workdir", str(tmp_path)])
  from experiments import bench_perf
  with pytest.raises(SystemExit, match="--demo-before .*none.json: not a readable stage record"):
    bench_perf.main(["--summarise", str(tmp_path / "perf.json"),
                     "--demo-before", str(tmp_path / "none.json")])
  with pytest.raises(SystemExit, match="--stages=',' names no stage"):
    reproduce.main(["--stages", ",", "--workdir", str(tmp_path / "none")])
  with pytest.raises(SystemExit, match="no such directory of results to report on"):
    reproduce.main(["--stages", "report", "--workdir", str(tmp_path / "none")])
  assert not (tmp_path / "none").exists()
