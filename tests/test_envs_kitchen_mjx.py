"""MJX parity of the adapted kitchen model (slow: jit(mjx.step) compiles ~270 s on a 2-core CPU).

Run: ``pytest tests/test_envs_kitchen_mjx.py -m slow -q``. Same start (KitchenTask.reset, seed 0)
and the same expert actions on native MuJoCo and MJX, both on `KitchenTask.build_spec(for_mjx=True)`;
the action map is `kitchen.velocity_action_to_ctrl` on both sides.
"""

import mujoco
import numpy as np
import pytest

from vipro_jax.envs import kitchen as K
from vipro_jax.envs.kitchen_expert import make_kitchen_expert

ENV_STEPS = 2


@pytest.mark.slow
def test_mjx_matches_native_on_adapted_model():
  import jax
  import jax.numpy as jnp
  from mujoco import mjx

  core = K.KitchenTask("sdoor_open")
  model = core.build_spec(for_mjx=True).compile()
  data = mujoco.MjData(model)
  core.reset(model, data, 0)
  expert = make_kitchen_expert("sdoor_open")
  expert.reset(model, data, 0)
  mx = mjx.put_model(model)
  dx = mjx.put_data(model, data)
  step = jax.jit(mjx.step)
  lo, hi = jnp.asarray(core.ctrl_low), jnp.asarray(core.ctrl_high)
  for _ in range(ENV_STEPS):
    action = expert.act(model, data)
    core.set_action(model, data, action)
    ctrl = K.velocity_action_to_ctrl(dx.qpos[:9], jnp.asarray(action), lo, hi, core.dt, xp=jnp)
    np.testing.assert_allclose(np.asarray(ctrl), data.ctrl, atol=1e-5)
    dx = dx.replace(ctrl=ctrl)
    for _ in range(core.frame_skip):
      dx = step(mx, dx)
    mujoco.mj_step(model, data, nstep=core.frame_skip)
    np.testing.assert_allclose(np.asarray(dx.qpos), data.qpos, atol=1e-3)
    tracked = np.asarray(dx.qpos)[core.tracked_qpos_adr]
    assert bool(K.solved_from_qpos(tracked, core.goal, core.tolerance)) == core.solved(model, data)
