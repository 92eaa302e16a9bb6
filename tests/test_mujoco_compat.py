"""vipro_jax.envs.metaworld.mujoco_compat: metaworld's weld reset on this mujoco, patched only where
needed."""

import mujoco
import numpy as np
import pytest

from vipro_jax.envs.metaworld import core as M
from vipro_jax.envs.metaworld import mujoco_compat

# What metaworld 3.0.0's reset_mocap_welds writes into each weld row (anchor, relpose, torquescale).
METAWORLD_WELD = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 5.0]

needs_shim = pytest.mark.skipif(
  not mujoco_compat.needed(), reason=f"mujoco {mujoco.__version__}: metaworld's weld rows fit"
)


def _weld_rows(model) -> np.ndarray:
  return model.eq_data[model.eq_type == mujoco.mjtEq.mjEQ_WELD]


def test_metaworld_env_builds_with_metaworlds_weld():
  env = M.make_reference_env("drawer-open")
  rows = _weld_rows(env.model)
  assert rows.shape == (1, mujoco.mjNEQDATA)
  np.testing.assert_array_equal(rows[:, : mujoco_compat.METAWORLD_NEQDATA], [METAWORLD_WELD])
  # Beyond metaworld's 11: zero, i.e. its relpose is never recomputed from qpos0.
  np.testing.assert_array_equal(rows[:, mujoco_compat.METAWORLD_NEQDATA :], 0.0)
  M.reference_reset(env, 0)
  obs, *_ = env.step(np.zeros(4))
  assert np.all(np.isfinite(obs))


def test_task_core_bind_keeps_metaworlds_weld():
  task = M.MetaWorldTask("drawer-open")
  model = task.build_spec().compile()
  # As compiled, the relpose is the one at qpos0; bind writes metaworld's identity relpose.
  assert not np.allclose(_weld_rows(model)[0, : mujoco_compat.METAWORLD_NEQDATA], METAWORLD_WELD)
  task.bind(model, mujoco.MjData(model))
  np.testing.assert_array_equal(
    _weld_rows(model)[:, : mujoco_compat.METAWORLD_NEQDATA], [METAWORLD_WELD]
  )


@pytest.mark.skipif(mujoco_compat.needed(), reason="this mujoco needs the patch")
def test_no_op_where_not_needed():
  from metaworld.sawyer_xyz_env import SawyerMocapBase

  assert mujoco_compat.patch_metaworld() is False
  assert SawyerMocapBase.reset_mocap_welds is mujoco_compat.metaworld_reset_mocap_welds()
  assert "reset_mocap_welds" not in mujoco_compat._ORIGINAL


@needs_shim
def test_patch_is_idempotent():
  from metaworld.sawyer_xyz_env import SawyerMocapBase

  assert mujoco_compat.patch_metaworld() is True
  patched = SawyerMocapBase.reset_mocap_welds
  assert mujoco_compat.patch_metaworld() is True
  assert SawyerMocapBase.reset_mocap_welds is patched
  assert patched is not mujoco_compat.metaworld_reset_mocap_welds()


@needs_shim
def test_shim_still_needed():
  """Fails once metaworld's own weld reset works on this mujoco: then delete mujoco_compat."""
  env = M.make_reference_env("drawer-open")
  with pytest.raises(ValueError):
    mujoco_compat.metaworld_reset_mocap_welds()(env)
