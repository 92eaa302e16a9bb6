"""MJX parity on the kitchen's MJX scene (slow: minutes of jit(mjx.step) compile on a 2-core CPU).

Run: ``pytest tests/test_envs_kitchen_mjx.py -m slow -q``. Same start (KitchenTask.reset, seed 0)
and the same expert actions on native MuJoCo and MJX, both on `KitchenTask.build_spec(for_mjx=True)`
(the task's scene); the action map is `kitchen.velocity_action_to_ctrl` on both sides.
"""

import mujoco
import numpy as np
import pytest

from vipro_jax.envs.kitchen import core as K
from vipro_jax.envs.kitchen.expert import make_kitchen_expert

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


@pytest.mark.slow
def test_kitchen_mjx_matches_native_expert_episode():
  """Whole expert episode (50 steps x 40 substeps) through the env API: the native expert's
  actions (it reads the native state) replayed open loop in MJX; states stay close and the
  success flags agree (docs/measurements.md records the measured errors and wall time)."""
  import time

  import vipro_jax.envs as E
  from vipro_jax.envs import experts

  t0 = time.time()
  # both backends on the task's MJX scene (the native default is the stock model)
  kw = dict(num_envs=1, render=False)
  nat = E.make("kitchen", "sdoor_open", core_kwargs={"for_mjx": True}, **kw)
  mj = E.make("kitchen", "sdoor_open", backend="mjx", **kw)
  expert = experts.make_expert("kitchen", "sdoor_open", env=nat)
  o_n, o_m = nat.reset([0]), mj.reset([0])
  expert.reset(o_n)
  np.testing.assert_allclose(o_m["state"], o_n["state"], atol=1e-6)
  errs, flags = [], []
  for _ in range(K.HORIZON):
    a = expert(o_n)
    o_n, _, _, i_n = nat.step(a)
    o_m, _, _, i_m = mj.step(a)
    errs.append(np.abs(o_n["state"][:, :30] - o_m["state"][:, :30]).max())  # qpos part
    flags.append((bool(i_n["success"][0]), bool(i_m["success"][0])))
  nat.close()
  mj.close()
  errs = np.array(errs)
  print(
    f"kitchen sdoor_open MJX vs native: max qpos error {errs.max():.2e} (step "
    f"{int(errs.argmax())}), final {errs[-1]:.2e}; {time.time() - t0:.0f} s; per step "
    f"{np.array2string(errs, precision=1)}; success flags {flags[-1]}"
  )
  assert flags[-1] == (True, True), flags
  assert errs.max() < 5e-2, errs
  assert np.mean([n == m for n, m in flags]) > 0.95
