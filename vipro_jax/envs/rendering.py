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


def simplify_visual_meshes(model: mujoco.MjModel, cell: float) -> tuple[int, int]:
  """Vertex-clusters, in place, the meshes that only non-colliding geoms use (faster renders).

  Vertices falling in one cube of side `cell` (metres, in the mesh's frame) merge into the first of
  them; faces that collapse or repeat are dropped. Only the face lists shrink (vertices, normals
  and texture coordinates are kept and re-indexed), so the model keeps its sizes and physics: a
  mesh used by any colliding geom is left alone, and masses and inertias were fixed at compile
  time. Applying it twice with the same cell changes nothing more. Software OpenGL (no GPU) spends
  most of a small render on triangles: at 64 px an 8 mm cell halves a Franka Kitchen frame's time.

  Args:
    model: the `mujoco.MjModel` (changed in place; create renderers after this call).
    cell: the cluster size in metres (> 0).

  Returns:
    (faces before, faces after) over the simplified meshes.
  """
  if not cell > 0:
    raise ValueError(f"simplify_visual_meshes: cell must be > 0 metres, got {cell}")
  colliding: dict[int, bool] = {}
  for g in range(model.ngeom):
    if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH:
      mid = int(model.geom_dataid[g])
      col = bool(model.geom_contype[g] or model.geom_conaffinity[g])
      colliding[mid] = colliding.get(mid, False) or col
  before = after = 0
  for mid, col in sorted(colliding.items()):
    if col:
      continue
    va, nv = int(model.mesh_vertadr[mid]), int(model.mesh_vertnum[mid])
    fa, nf = int(model.mesh_faceadr[mid]), int(model.mesh_facenum[mid])
    faces = model.mesh_face[fa : fa + nf].astype(np.int64)
    key = np.floor(model.mesh_vert[va : va + nv] / cell).astype(np.int64)
    _, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
    rep = first[inverse.ravel()]
    new = rep[faces]
    keep = (new[:, 0] != new[:, 1]) & (new[:, 1] != new[:, 2]) & (new[:, 0] != new[:, 2])
    new = new[keep]
    _, uniq = np.unique(np.sort(new, axis=1), axis=0, return_index=True)
    new = new[np.sort(uniq)]
    k = len(new)
    # Each kept vertex takes the normal (and texture coordinate) one of its face corners had.
    corner_of = np.zeros(nv, np.int64)
    corner_of[faces.ravel()] = model.mesh_facenormal[fa : fa + nf].ravel()
    model.mesh_facenormal[fa : fa + k] = corner_of[new]
    if model.mesh_texcoordadr[mid] >= 0:
      corner_of[faces.ravel()] = model.mesh_facetexcoord[fa : fa + nf].ravel()
      model.mesh_facetexcoord[fa : fa + k] = corner_of[new]
    model.mesh_face[fa : fa + k] = new
    model.mesh_facenum[mid] = k
    before, after = before + nf, after + k
  return before, after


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
  ``extra_flip=True`` flips once more. ``mesh_cell > 0`` simplifies the model's visual-only meshes
  first (`simplify_visual_meshes`; off by default). MUJOCO_GL must name the GL backend before
  mujoco is first imported (`vipro_jax.envs` defaults it to "egl"); `GLUnavailableError` says how
  to fix a missing one.
  """

  def __init__(
    self,
    model: mujoco.MjModel,
    image_size: int,
    cameras: Sequence[str],
    extra_flip: bool = False,
    mesh_cell: float = 0.0,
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
    if mesh_cell:
      simplify_visual_meshes(model, float(mesh_cell))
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
