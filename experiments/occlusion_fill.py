"""Shape from force against vision alone, for keypoints the camera misses (issue 25).

    python -m experiments.occlusion_fill --dataset DIR [--transformers DIR] [--occluded 3]
        [--max-frames 20000] [--workdir DIR]

On frames of a collected dataset's test split (rods in motion), hides ``--occluded``
keypoints in the middle of the rod, as the robustness run does, and measures how far each
estimate of them lies from the truth: the visible keypoints alone (``interpolate``), the
exact static shape at the sensed wrench corrected by the visible keypoints (``force``, the
closed loop's estimate) or alone (``static_map``), and with ``--transformers`` the same
with that run's learned F2PT (``f2pt``, ``f2pt_alone``), over all frames and by the rod's
speed. Writes ``DIR/occlusion_fill.json``
(:func:`dlom_jax.control.perturbations.occlusion_fill_study`).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from dlom_jax.control.perturbations import occlusion_fill_study
from dlom_jax.utils import provenance, write_json


def main(argv=None) -> None:
  parser = argparse.ArgumentParser(prog="python -m experiments.occlusion_fill",
                                   description=__doc__,
                                   formatter_class=argparse.RawDescriptionHelpFormatter)
  parser.add_argument("--dataset", required=True, help="a collected dataset's directory")
  parser.add_argument("--transformers", help="a transformers run's directory (its f2pt/)")
  parser.add_argument("--occluded", type=int, default=3, help="keypoints hidden mid-rod")
  parser.add_argument("--max-frames", type=int, default=20000)
  parser.add_argument("--workdir", default="runs/occlusion_fill")
  args = parser.parse_args(argv)
  out = occlusion_fill_study(args.dataset, args.occluded, args.transformers, args.max_frames)
  out["provenance"] = provenance()
  path = Path(args.workdir) / "occlusion_fill.json"
  write_json(path, out)
  for name, e in out["all"].items():
    by_speed = ", ".join(f"{b[name]['median_mm']:.1f}" for b in out["by_speed"])
    print(f"{name}: median {e['median_mm']:.1f} mm (by speed quartile {by_speed})")
  print(f"wrote {path}")


if __name__ == "__main__":
  main()
