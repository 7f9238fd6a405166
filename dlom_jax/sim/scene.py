"""MJCF scene of the planar rod, generated from a :class:`SimConfig`.

Kinematic tree: world -> ``clamp`` (fixed at the origin, carries the force/torque
site) -> ``seg0`` -> ... -> ``seg{N-1}``. Every capsule hangs on a hinge about z
with stiffness k = E I / l_seg, so the first hinge is the clamped end's bending
spring. The free end is welded to the body ``ee`` (the end-effector): a heavy body on planar
joints (slide x, slide y, hinge theta) with deadbeat velocity servos (kv = mass /
timestep), so within one physics step it moves at exactly the commanded velocity and
the rod's reaction cannot deflect it. Two simpler drives were tried and rejected: a
mocap body has no velocity in MuJoCo, so the weld damps the rod tip's absolute
velocity and the clamp reads a spurious wrench of order speed / timestep; a stiff
position servo accelerates the end-effector every substep, and those accelerations
reach the clamp's sensor through the rod's armature. MJX ignores plugins,
hence hinges rather than MuJoCo's cable plugin. Contacts are off: the rod lives in a
plane with nothing to touch, and adjacent capsules overlap.
"""

from __future__ import annotations

import mujoco
import numpy as np

from dlom_jax.config import SimConfig

_INTEGRATORS = {"euler": "Euler", "implicitfast": "implicitfast", "rk4": "RK4"}


def scene_xml(cfg: SimConfig) -> str:
  """Returns the MJCF text of the rod scene (straight along +x at reset)."""
  cfg.validate()
  seg = cfg.segment_length
  radius = cfg.diameter / 2
  flags = "" if cfg.implicit_damping else ' eulerdamp="disable"'
  bodies_open, bodies_close = [], []
  for i in range(cfg.n_capsules):
    pos = "0 0 0" if i == 0 else f"{seg:.17g} 0 0"
    bodies_open.append(
        f'<body name="seg{i}" pos="{pos}">'
        f'<joint name="bend{i}"/>'
        f'<geom name="cap{i}" fromto="0 0 0 {seg:.17g} 0 0"/>'
    )
    bodies_close.append("</body>")
  tip_site = f'<site name="tip" pos="{seg:.17g} 0 0"/>'
  chain = "".join(bodies_open) + tip_site + "".join(bodies_close)
  solref = " ".join(f"{v:.17g}" for v in cfg.weld_solref)
  solimp = " ".join(f"{v:.17g}" for v in cfg.weld_solimp)
  kv = EE_MASS / cfg.timestep  # deadbeat: v reaches the command in one Euler step
  free = 'stiffness="0" damping="0" armature="0"'
  return f"""<mujoco model="dlo_rod">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{cfg.timestep:.17g}" integrator="{_INTEGRATORS[cfg.integrator]}"
          solver="{cfg.solver.capitalize() if cfg.solver == 'newton' else 'CG'}"
          iterations="{cfg.iterations}" ls_iterations="{cfg.ls_iterations}"
          gravity="0 0 0">
    <flag contact="disable"{flags}/>
  </option>
  <default>
    <joint type="hinge" axis="0 0 1" stiffness="{cfg.bending_stiffness:.17g}"
           damping="{cfg.joint_damping:.17g}" armature="{cfg.armature:.17g}"/>
    <geom type="capsule" size="{radius:.17g}" density="{cfg.density:.17g}"
          contype="0" conaffinity="0"/>
  </default>
  <worldbody>
    <body name="clamp" pos="0 0 0">
      <site name="ft_sensor" pos="0 0 0"/>
      {chain}
    </body>
    <body name="ee" pos="{cfg.length:.17g} 0 0">
      <joint name="ee_x" type="slide" axis="1 0 0" {free}/>
      <joint name="ee_y" type="slide" axis="0 1 0" {free}/>
      <joint name="ee_theta" type="hinge" axis="0 0 1" {free}/>
      <inertial pos="0 0 0" mass="{EE_MASS}" diaginertia="{EE_MASS} {EE_MASS} {EE_MASS}"/>
      <site name="ee" pos="0 0 0"/>
    </body>
  </worldbody>
  <actuator>
    <velocity name="ee_x_vel" joint="ee_x" kv="{kv:.17g}"/>
    <velocity name="ee_y_vel" joint="ee_y" kv="{kv:.17g}"/>
    <velocity name="ee_theta_vel" joint="ee_theta" kv="{kv:.17g}"/>
  </actuator>
  <equality>
    <weld name="grasp" body1="seg{cfg.n_capsules - 1}" body2="ee"
          anchor="0 0 0"
          solref="{solref}" solimp="{solimp}"/>
  </equality>
  <sensor>
    <force name="clamp_force" site="ft_sensor"/>
    <torque name="clamp_torque" site="ft_sensor"/>
  </sensor>
</mujoco>
"""


# The end-effector's mass (kg) and rotational inertia (kg m^2): against the rod's
# ~0.01 N the velocity error it picks up in one step is ~1e-7 m/s.
EE_MASS = 100.0


def build_model(cfg: SimConfig) -> mujoco.MjModel:
  """Compiles the scene for C MuJoCo."""
  return mujoco.MjModel.from_xml_string(scene_xml(cfg))


def keypoint_weights(cfg: SimConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
  """Interpolation of evenly spaced keypoints from the N+1 capsule end points.

  Returns (lo, hi, frac), each (n_keypoints,): keypoint k = (1-frac) P[lo] + frac P[hi]
  where P (N+1, 2) are the capsule ends from the clamp to the tip. Both rod ends are
  keypoints. Capsules are straight, so the interpolation is exact.
  """
  s = np.linspace(0.0, cfg.n_capsules, cfg.n_keypoints)  # arc length in segments
  lo = np.minimum(np.floor(s + 1e-9).astype(np.int32), cfg.n_capsules - 1)
  frac = s - lo
  return lo, lo + 1, frac.astype(np.float32)
