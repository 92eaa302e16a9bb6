"""Headless, batched MuJoCo rendering with fast settings: `BatchRenderer(model, image_size,
cameras).render(datas) -> {camera: uint8[N, H, W, 3]}`, upright images as R3M rendered them.
"""

from __future__ import annotations

import os
from typing import Sequence

import mujoco
import numpy as np

GL_FIX = (
  "MuJoCo could not create an offscreen OpenGL context (MUJOCO_GL={gl!r}): {err}\n"
  "Fix: headless EGL needs `apt-get install libegl1` (plus a Mesa or NVIDIA EGL driver) and "
  "MUJOCO_GL=egl; software OSMesa needs `apt-get install libosmesa6` and MUJOCO_GL=osmesa "
  "PYOPENGL_PLATFORM=osmesa. Set them before Python imports mujoco, or use render=False."
)


class GLUnavailableError(RuntimeError):
  """No headless OpenGL backend could be initialised."""


def fast_render_settings(model: mujoco.MjModel, image_size: int) -> None:
  """Fast offscreen settings on `model` (in place); must precede creating the renderer.

  Args:
    model: the `mujoco.MjModel`; multisampling off, offscreen buffer grown to the image size.
    image_size: rendered side.

  Returns:
    None.
  """
  model.vis.quality.offsamples = 0
  model.vis.global_.offwidth = max(int(model.vis.global_.offwidth), int(image_size))
  model.vis.global_.offheight = max(int(model.vis.global_.offheight), int(image_size))


def _osmesa_renderer(model, size):
  """Last resort: OSMesa context when the configured backend failed (needs libosmesa6)."""
  from mujoco.osmesa import GLContext  # pylint: disable=import-outside-toplevel
  from mujoco.rendering.classic import renderer as renderer_mod  # pylint: disable=import-outside-toplevel

  saved = renderer_mod.gl_context.GLContext
  renderer_mod.gl_context.GLContext = GLContext
  try:
    return mujoco.Renderer(model, height=size, width=size)
  finally:
    renderer_mod.gl_context.GLContext = saved


def make_renderer(model: mujoco.MjModel, image_size: int) -> mujoco.Renderer:
  """A `mujoco.Renderer` with the fast settings (`fast_render_settings`, shadows and reflections
  off).

  Args:
    model: the `mujoco.MjModel`.
    image_size: rendered side.

  Returns:
    The renderer; GLUnavailableError saying how to fix a missing GL backend.
  """
  fast_render_settings(model, image_size)
  gl = os.environ.get("MUJOCO_GL", "")
  try:
    r = mujoco.Renderer(model, height=int(image_size), width=int(image_size))
  except Exception as e:  # pylint: disable=broad-except
    if gl == "osmesa":
      raise GLUnavailableError(GL_FIX.format(gl=gl, err=e)) from e
    try:
      r = _osmesa_renderer(model, int(image_size))
    except Exception as e2:  # pylint: disable=broad-except
      raise GLUnavailableError(GL_FIX.format(gl=gl, err=f"{e}; OSMesa fallback: {e2}")) from e
  r.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
  r.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
  return r


class BatchRenderer:
  """Renders N `MjData` of one model from several cameras with ONE `mujoco.Renderer` (one GL
  context, used from the thread that created it).

  Fast settings (`make_renderer`): shadows and reflections off, no offscreen multisampling,
  offscreen buffer grown to the image size. `mujoco.Renderer.render` already flips OpenGL's
  bottom-first buffer vertically, which is R3M's (mujoco-py + ``img[::-1]``) upright image;
  ``extra_flip=True`` flips once more. MUJOCO_GL must name the GL backend before mujoco is first
  imported (`vipro_jax.envs` defaults it to "egl"); `GLUnavailableError` says how to fix a
  missing one.
  """

  def __init__(
    self, model: mujoco.MjModel, image_size: int, cameras: Sequence[str], extra_flip: bool = False
  ):
    self.model = model
    self.image_size = int(image_size)
    self.cameras = tuple(cameras)
    self.extra_flip = bool(extra_flip)
    valid = [model.camera(i).name for i in range(model.ncam)]
    bad = [c for c in self.cameras if c not in valid]
    if bad:
      raise ValueError(f"camera(s) {bad} not in the model; model cameras: {valid}")
    self._cam_ids = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, c) for c in self.cameras]
    self._renderer = make_renderer(model, self.image_size)

  def render(self, datas: Sequence[mujoco.MjData]) -> dict[str, np.ndarray]:
    """Renders every camera of every env.

    Args:
      datas: N forward-computed `mujoco.MjData` of the renderer's model.

    Returns:
      ``{camera: uint8[N, S, S, 3]}``; RuntimeError after `close`.
    """
    if self._renderer is None:
      raise RuntimeError("BatchRenderer is closed")
    n, s = len(datas), self.image_size
    out = {c: np.empty((n, s, s, 3), np.uint8) for c in self.cameras}
    r = self._renderer
    for i, d in enumerate(datas):
      for c, cid in zip(self.cameras, self._cam_ids):
        r.update_scene(d, camera=cid)
        r.render(out=out[c][i])
        if self.extra_flip:
          out[c][i] = out[c][i, ::-1]
    return out

  def close(self) -> None:
    if self._renderer is not None:
      self._renderer.close()
      self._renderer = None

  def __del__(self):
    try:
      self.close()
    except Exception:  # pylint: disable=broad-except
      pass


def pose_for_render(
  model: mujoco.MjModel,
  datas: Sequence[mujoco.MjData],
  fields: dict[str, np.ndarray],
  state: dict[str, np.ndarray],
) -> None:
  """Poses each render `MjData` as env i of a batch (kinematics only, no dynamics).

  Args:
    model: the shared host model; its per-episode fields are restored before returning.
    datas: one render `MjData` per env.
    fields: per-episode model fields {name: [N, ...]} (env i's row is set while posing env i).
    state: {"qpos", "mocap_pos", "mocap_quat": [N, ...]} of the batch.
  """
  base = {f: getattr(model, f).copy() for f in fields}
  try:
    for i, rd in enumerate(datas):
      for f, v in fields.items():
        getattr(model, f)[:] = v[i]
      for f in ("qpos", "mocap_pos", "mocap_quat"):
        getattr(rd, f)[:] = state[f][i]
      # Positions, then the centres of mass and cameras (targetbody cameras aim at a subtree
      # com): everything the renderer reads, without the dynamics of mj_forward.
      mujoco.mj_kinematics(model, rd)
      mujoco.mj_comPos(model, rd)
      mujoco.mj_camlight(model, rd)
  finally:
    for f, v in base.items():
      getattr(model, f)[:] = v
