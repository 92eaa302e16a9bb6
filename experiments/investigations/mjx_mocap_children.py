"""Smallest reproduction: MJX 3.11 does not move the children of a mocap body with it.

A mocap body with one child body (and a grandchild on a slide joint) is moved through
``data.mocap_pos``; native `mj_kinematics` carries the child along, `mjx.kinematics` leaves it at
the pose composed from ``model.body_pos`` (it overwrites only the mocap body's own pose after the
tree pass). Run: ``python -m experiments.investigations.mjx_mocap_children``.
"""

from __future__ import annotations

import mujoco
import numpy as np

XML = """
<mujoco>
  <worldbody>
    <body name="base" mocap="true" pos="0 0 0">
      <geom type="box" size=".1 .1 .1"/>
      <body name="child" pos="0 0.5 0">
        <geom type="sphere" size=".05"/>
        <body name="slider" pos="0 0 0.2">
          <joint name="slide" type="slide" axis="1 0 0"/>
          <geom type="sphere" size=".02" mass="0.1"/>
        </body>
      </body>
    </body>
  </worldbody>
</mujoco>
"""


def child_positions(shift=(0.3, -0.1, 0.0)):
  """Body positions after moving the mocap body, native MuJoCo vs MJX kinematics.

  Args:
    shift: the mocap body's new position f[3], metres.

  Returns:
    ``(body names, native xpos f64[nbody, 3], MJX xpos f[nbody, 3])``.
  """
  from mujoco import mjx

  model = mujoco.MjModel.from_xml_string(XML)
  data = mujoco.MjData(model)
  data.mocap_pos[0] = np.asarray(shift, float)
  mujoco.mj_kinematics(model, data)
  dx = mjx.kinematics(mjx.put_model(model), mjx.put_data(model, data))
  names = [model.body(i).name for i in range(model.nbody)]
  return names, data.xpos.copy(), np.asarray(dx.xpos)


def main():
  """Prints each body's native and MJX position after the mocap move.

  Returns:
    None.
  """
  names, native, mjx_xpos = child_positions()
  for name, a, b in zip(names, native, mjx_xpos):
    print(f"{name:8s} native {np.round(a, 3)}  mjx {np.round(b, 3)}")


if __name__ == "__main__":
  main()
