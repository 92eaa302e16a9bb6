"""metaworld 3.0.0 on MuJoCo builds whose `eq_data` rows are wider than metaworld's 11 numbers.

`patch_metaworld()` makes metaworld's weld reset width-aware; it changes nothing on mujoco 3.x.
"""

from __future__ import annotations

import mujoco

# Numbers per `eq_data` row that metaworld 3.0.0's `reset_mocap_welds` writes (mujoco 3.x's width).
METAWORLD_NEQDATA = 11


def needed() -> bool:
  """Whether this mujoco's `eq_data` rows differ in width from what metaworld writes.

  Returns:
    True on mujoco 4.x (12 numbers: the 12th marks a weld whose relpose is computed from qpos0).
  """
  return mujoco.mjNEQDATA != METAWORLD_NEQDATA


class _NarrowModel:
  """A model whose `eq_data` is the first 11 columns (a view: writes reach the real model)."""

  def __init__(self, model):
    self._model = model
    self.eq_data = model.eq_data[:, :METAWORLD_NEQDATA]

  def __getattr__(self, name):
    return getattr(self._model, name)


class _EnvView:
  def __init__(self, model):
    self.model = _NarrowModel(model)


def _reset_mocap_welds(self) -> None:
  """metaworld's own `reset_mocap_welds` on the first 11 numbers of each weld row; the rest set to
  0, so the relpose metaworld wrote stands (never recomputed from qpos0)."""
  model = self.model
  _ORIGINAL["reset_mocap_welds"](_EnvView(model))
  if model.nmocap > 0 and model.eq_data is not None:
    welds = model.eq_type == mujoco.mjtEq.mjEQ_WELD
    model.eq_data[welds, METAWORLD_NEQDATA:] = 0.0


_ORIGINAL: dict = {}


def metaworld_reset_mocap_welds():
  """metaworld's own (unpatched) `SawyerMocapBase.reset_mocap_welds`.

  Returns:
    The function, `f(env)`.
  """
  from metaworld.sawyer_xyz_env import SawyerMocapBase

  return _ORIGINAL.get("reset_mocap_welds", SawyerMocapBase.reset_mocap_welds)


def patch_metaworld() -> bool:
  """Makes `metaworld.sawyer_xyz_env.SawyerMocapBase.reset_mocap_welds` width-aware where
  `needed()`; idempotent.

  Returns:
    Whether the patch is in place (False: this mujoco needs none, metaworld left untouched).
  """
  if not needed():
    return False
  from metaworld.sawyer_xyz_env import SawyerMocapBase

  if "reset_mocap_welds" not in _ORIGINAL:
    _ORIGINAL["reset_mocap_welds"] = SawyerMocapBase.reset_mocap_welds
    SawyerMocapBase.reset_mocap_welds = _reset_mocap_welds
  return True
