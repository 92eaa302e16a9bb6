"""Kitchen sdoor_open grasp, MJX vs native MuJoCo, from restored states around the first
finger-handle contact (no whole episodes): contact lists, constraint rows and forces of one
forward pass, and short replays of the native controls.

Run: ``python -m experiments.investigations.kitchen_mjx_grasp --mode=forward|replay
[--variant=NAME] [--x64]`` (one jit(scan(mjx.step)) compile per variant and dtype; set
KITCHEN_JAX_CACHE=DIR to keep compiled executables across runs). `--variant` edits the adapted
model the same way on BOTH engines (`VARIANTS`); the native expert drives the native engine and
MJX steps from its states (forward) or replays its controls open loop (replay).
"""

from __future__ import annotations

import os
import time

import mujoco
import numpy as np

from vipro_jax.envs.kitchen import core as K
from vipro_jax.envs.kitchen.expert import make_kitchen_expert

TASK = "sdoor_open"
STATE_SPEC = mujoco.mjtState.mjSTATE_INTEGRATION


def _finger_and_handle_geoms(model):
  def collidable(g):
    return model.geom_contype[g] != 0 or model.geom_conaffinity[g] != 0

  def body(g):
    return model.body(model.geom_bodyid[g]).name

  fingers = [
    g
    for g in range(model.ngeom)
    if collidable(g) and body(g) in ("panda0_leftfinger", "panda0_rightfinger")
  ]
  handle = [g for g in range(model.ngeom) if collidable(g) and body(g) == "slidelink"]
  return set(fingers), set(handle)


def _set_condim(spec, bodies, condim):
  for g in spec.geoms:
    if g.parent.name in bodies and (g.contype or g.conaffinity):
      g.condim = condim


def _grasp_collisions_only(spec):
  """Collisions only between the finger pads and the slide door (a fast-compiling reduction)."""
  keep = {"panda0_leftfinger", "panda0_rightfinger", "slidelink"}
  for g in spec.geoms:
    if g.parent.name not in keep:
      g.contype = 0
      g.conaffinity = 0


# Model edits tried on both engines: name -> function(spec) (spec already adapted for MJX).
VARIANTS = {
  "base": lambda spec: None,
  "elliptic": lambda spec: setattr(spec.option, "cone", mujoco.mjtCone.mjCONE_ELLIPTIC),
  "grasp_only": _grasp_collisions_only,
  "finger_condim3": lambda spec: _set_condim(spec, ("panda0_leftfinger", "panda0_rightfinger"), 3),
  "finger_condim4": lambda spec: _set_condim(spec, ("panda0_leftfinger", "panda0_rightfinger"), 4),
}


def build_model(variant: str = "base"):
  """The MJX-adapted kitchen model of `TASK` with one `VARIANTS` change applied.

  Args:
    variant: a `VARIANTS` key (KeyError otherwise).

  Returns:
    ``(core, model)``: the `KitchenTask` and the compiled `mujoco.MjModel`.
  """
  core = K.KitchenTask(TASK)
  spec = core.build_spec(for_mjx=True)
  VARIANTS[variant](spec)
  model = spec.compile()
  return core, model


def record_native(model, core, seed: int, t_from: int, t_to: int):
  """Native expert episode, states kept around the grasp.

  Args:
    model: the kitchen model (`build_model`).
    core: its `KitchenTask`, bound to `model`.
    seed: the reset seed.
    t_from: first env step whose substep states are kept.
    t_to: last env step whose substep states are kept.

  Returns:
    ``(states, slide)``: ``{(t, s): (state, ctrl)}`` for env steps t_from..t_to (the
    `STATE_SPEC` state before substep s of env step t, the ctrl in force during it) and the task
    joint's value f64[HORIZON] after each env step.
  """
  data = mujoco.MjData(model)
  core.reset(model, data, seed)
  expert = make_kitchen_expert(TASK)
  expert.reset(model, data, seed)
  size = mujoco.mj_stateSize(model, STATE_SPEC)
  states, slide = {}, []
  for t in range(K.HORIZON):
    core.set_action(model, data, expert.act(model, data))
    for s in range(core.frame_skip):
      if t_from <= t <= t_to:
        st = np.empty(size)
        mujoco.mj_getState(model, data, st, STATE_SPEC)
        states[(t, s)] = (st, data.ctrl.copy())
      mujoco.mj_step(model, data)
    slide.append(float(data.qpos[core.tracked_qpos_adr[core.task_index]]))
  return states, np.array(slide)


def restore(model, st):
  """A fresh `mujoco.MjData` holding a state of `record_native`.

  Args:
    model: the model the state came from.
    st: f64[state size] `STATE_SPEC` state.

  Returns:
    The data (not forward-computed).
  """
  data = mujoco.MjData(model)
  mujoco.mj_setState(model, data, st, STATE_SPEC)
  return data


def native_contacts(model, data, fingers, handle):
  """Finger-handle contacts of `data` (call after mj_forward).

  Args:
    model: the kitchen model.
    data: its data, forward-computed.
    fingers: geom ids of the fingers.
    handle: geom ids of the handle.

  Returns:
    One dict per contact: geom, dist, pos, normal, dim, force f64[6] (contact frame) and
    efc_adr.
  """
  out = []
  for i in range(data.ncon):
    c = data.contact[i]
    g = (int(c.geom1), int(c.geom2))
    if not ((g[0] in fingers and g[1] in handle) or (g[1] in fingers and g[0] in handle)):
      continue
    f = np.zeros(6)
    mujoco.mj_contactForce(model, data, i, f)
    out.append(
      dict(
        geom=g,
        dist=float(c.dist),
        pos=c.pos.copy(),
        normal=c.frame[:3].copy(),
        dim=int(c.dim),
        force=f,
        efc_adr=int(c.efc_address),
      )
    )
  return out


def _jax_setup(x64: bool):
  os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
  import jax

  if x64:
    jax.config.update("jax_enable_x64", True)
  cache = os.environ.get("KITCHEN_JAX_CACHE")
  if cache:  # reuse compiled executables across runs of this script
    jax.config.update("jax_compilation_cache_dir", cache)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
  if os.environ.get("KITCHEN_EXPLAIN_CACHE_MISSES"):
    jax.config.update("jax_explain_cache_misses", True)
  return jax


def make_probe(jax, mjx):
  """jit(scan) of one mjx.step per input row. Row k's step starts from the native state k when
  use_native[k] (single-step comparison from the same state) else from the previous MJX result
  (open-loop replay), always with the native ctrl k.

  Args:
    jax: the configured jax module (`_jax_setup`).
    mjx: the ``mujoco.mjx`` module.

  Returns:
    The jitted ``probe(m, d0, qpos, qvel, act, warm, ctrl, use_native)`` returning per row the
    MJX step's qpos, qvel, qacc, qfrc_constraint, contact dist/pos/normal, efc_force, efc_D and
    solver iterations (each with a leading row axis).
  """
  import jax.numpy as jnp

  def probe(m, d0, qpos, qvel, act, warm, ctrl, use_native):
    def body(d, x):
      q, v, a, w, u, nat = x
      d = d.replace(
        qpos=jnp.where(nat, q, d.qpos),
        qvel=jnp.where(nat, v, d.qvel),
        act=jnp.where(nat, a, d.act),
        qacc_warmstart=jnp.where(nat, w, d.qacc_warmstart),
        ctrl=u,
      )
      # mjx.step widens some integer fields under x64: keep the carry's dtypes
      out = jax.tree.map(lambda new, old: new.astype(old.dtype), mjx.step(m, d), d)
      c = out._impl.contact
      rec = dict(
        qpos=out.qpos,
        qvel=out.qvel,
        qacc=out.qacc,
        qfrc_constraint=out.qfrc_constraint,
        dist=c.dist,
        pos=c.pos,
        normal=c.frame[:, 0],
        efc_force=out._impl.efc_force,
        efc_D=out._impl.efc_D,
        niter=out._impl.solver_niter,
      )
      return out, rec

    return jax.lax.scan(body, d0, (qpos, qvel, act, warm, ctrl, use_native))[1]

  return jax.jit(probe)


def _native_rows(model, states, keys):
  """Native state fields (qpos, qvel, act, qacc_warmstart) and ctrl of each key, stacked."""
  rows = {f: [] for f in ("qpos", "qvel", "act", "qacc_warmstart", "ctrl")}
  for k in keys:
    d = restore(model, states[k][0])
    for f in ("qpos", "qvel", "act", "qacc_warmstart"):
      rows[f].append(np.array(getattr(d, f)))
    rows["ctrl"].append(states[k][1])
  return {f: np.stack(v) for f, v in rows.items()}


def mjx_contact_layout(model):
  """Geom pair of every slot of MJX's contact arrays after `mjx.collision`, rebuilt on the host in
  the collision driver's order (groups by function key, repeated by the function's contact count,
  then gathered by condim). put_data's `contact.geom` cannot be used for this: it holds the native
  contact list, padded, until the first MJX collision pass overwrites it.

  Args:
    model: the host `mujoco.MjModel`.

  Returns:
    ``(layout, dims)``: the geom pair of each contact slot and int[slots] their condims.
  """
  from mujoco.mjx._src import collision_driver as cd

  by_dim = {}
  for key, pairs in cd._geom_groups(model).items():
    ncon = cd._COLLISION_FUNC[key.types].ncon
    geoms = [(int(g1), int(g2)) for g1, g2, _ in pairs for _ in range(ncon)]
    by_dim.setdefault(key.condim, []).extend(geoms)
  layout = sum((by_dim[c] for c in sorted(by_dim)), [])
  dims = sum(([c] * len(by_dim[c]) for c in sorted(by_dim)), [])
  return layout, np.asarray(dims)


def _mjx_finger_contacts(model, fingers, handle):
  """(slot, geom pair, efc address, dim) of every finger-handle slot of MJX's contact layout."""
  from mujoco.mjx._src import constraint

  layout, dims = mjx_contact_layout(model)
  efc_type = constraint.make_efc_type(model, dims)
  efc_address = constraint.make_efc_address(model, dims, efc_type)
  out = []
  for i, g in enumerate(layout):
    if (g[0] in fingers and g[1] in handle) or (g[1] in fingers and g[0] in handle):
      out.append((i, g, int(efc_address[i]), int(dims[i])))
  return out


def main(argv):
  """Prints the MJX-vs-native comparison around the first finger-handle contact.

  Args:
    argv: absl's leftover arguments (unused).
  """
  del argv
  jax = _jax_setup(FLAGS.x64)
  from mujoco import mjx

  core, model = build_model(FLAGS.variant)
  core.bind(model)
  fingers, handle = _finger_and_handle_geoms(model)
  t0 = time.time()
  states, slide = record_native(model, core, FLAGS.seed, FLAGS.t_from, FLAGS.t_to)
  print(
    f"variant {FLAGS.variant}: native slide after env steps {FLAGS.t_from}..{FLAGS.t_to + 3}: "
    f"{np.round(slide[FLAGS.t_from : FLAGS.t_to + 4], 4)}; final {slide[-1]:.4f} "
    f"({time.time() - t0:.1f} s)",
    flush=True,
  )
  key0 = (FLAGS.t_from, FLAGS.s_from)
  keys = sorted(k for k in states if k >= key0)[: FLAGS.num + 1]
  n = len(keys) - 1  # row k steps from state k; state k+1 is its native result
  rows = _native_rows(model, states, keys)
  use_native = np.zeros(n, bool)
  use_native[:] = FLAGS.mode == "forward"
  use_native[0] = True
  mx = mjx.put_model(model)
  d0 = restore(model, states[key0][0])
  d0.ctrl[:] = states[key0][1]
  dx0 = mjx.put_data(model, d0)
  dt = dx0.qpos.dtype
  probe = make_probe(jax, mjx)
  t1 = time.time()
  out = probe(
    mx,
    dx0,
    *(np.asarray(rows[f][:n], dt) for f in ("qpos", "qvel", "act", "qacc_warmstart", "ctrl")),
    use_native,
  )
  out = jax.device_get(out)
  print(
    f"jit(scan(mjx.step)) over {n} substeps, compile + run: {time.time() - t1:.0f} s", flush=True
  )
  slots = _mjx_finger_contacts(model, fingers, handle)
  layout, _ = mjx_contact_layout(model)
  assert len(layout) == out["dist"].shape[1], (len(layout), out["dist"].shape)
  if FLAGS.save:
    np.savez(FLAGS.save, keys=np.asarray(keys), **out)
  print(f"MJX contact slots: {len(layout)}, finger-handle slots: {len(slots)}", flush=True)
  # the slide joint's qpos address (= its dof address: the kettle's free joint comes last)
  sa = int(core.tracked_qpos_adr[core.task_index])
  for r in range(n):
    k, k1 = keys[r], keys[r + 1]
    q_next = rows["qpos"][r + 1]
    err = np.abs(out["qpos"][r] - q_next).max()
    if FLAGS.mode == "replay":
      if k1[1] == 0 or r < 3 or r % 10 == 0:
        print(
          f"after {r + 1} substeps (-> env step {k1[0]} substep {k1[1]}): max |qpos mjx-native| "
          f"{err:.3e}; slide native {q_next[sa]:.4f} mjx {out['qpos'][r][sa]:.4f}; fingers native "
          f"{np.round(q_next[7:9], 4)} mjx {np.round(out['qpos'][r][7:9], 4)}",
          flush=True,
        )
      continue
    if r % FLAGS.stride:
      continue
    dn = restore(model, states[k][0])
    dn.ctrl[:] = states[k][1]
    mujoco.mj_forward(model, dn)
    nc = native_contacts(model, dn, fingers, handle)
    xc = [sl for sl in slots if out["dist"][r][sl[0]] < 0]
    active = [layout[i] for i in np.nonzero(out["dist"][r] < 0)[0]]
    print(
      f"\n== from native state before env step {k[0]} substep {k[1]}: native ncon {dn.ncon} nefc "
      f"{dn.nefc}; finger-handle contacts native {len(nc)} mjx {len(xc)}; |qacc mjx-native| "
      f"arm+fingers {np.abs(out['qacc'][r][:9] - dn.qacc[:9]).max():.3e}, slide "
      f"{out['qacc'][r][sa] - dn.qacc[sa]:+.3e} (native {dn.qacc[sa]:.3f}); qpos after one substep "
      f"{err:.3e}; solver iterations native {dn.solver_niter[0]} mjx {int(out['niter'][r])}; "
      f"all active MJX contacts {active}",
      flush=True,
    )
    for c in nc:
      rws = slice(c["efc_adr"], c["efc_adr"] + 2 * (c["dim"] - 1))
      print(
        f"  native {c['geom']} dim {c['dim']} dist {c['dist']:+.5f} pos {np.round(c['pos'], 4)} n "
        f"{np.round(c['normal'], 3)} f_n {dn.efc_force[rws].sum():.3f} efc_D {dn.efc_D[rws][0]:.1f}"
      )
    for i, g, adr, dim in xc:
      rws = slice(adr, adr + 2 * (dim - 1))
      print(
        f"  mjx    {g} dim {dim} dist {out['dist'][r][i]:+.5f} pos {np.round(out['pos'][r][i], 4)} "
        f"n {np.round(out['normal'][r][i], 3)} f_n {out['efc_force'][r][rws].sum():.3f} efc_D "
        f"{out['efc_D'][r][adr]:.1f}"
      )
    qfc = out["qfrc_constraint"][r]
    print(
      f"  qfrc_constraint fingers native {np.round(dn.qfrc_constraint[7:9], 3)} mjx "
      f"{np.round(qfc[7:9], 3)}; slide native {dn.qfrc_constraint[sa]:.3f} mjx {qfc[sa]:.3f}"
    )


if __name__ == "__main__":
  from absl import app, flags

  FLAGS = flags.FLAGS
  flags.DEFINE_enum("mode", "forward", ["forward", "replay"], "what to compare")
  flags.DEFINE_string("variant", "base", f"model edit, one of {list(VARIANTS)}")
  flags.DEFINE_bool("x64", False, "float64 in JAX")
  flags.DEFINE_integer("seed", 0, "episode seed")
  flags.DEFINE_integer("t_from", 22, "first env step recorded")
  flags.DEFINE_integer("t_to", 25, "last env step recorded")
  flags.DEFINE_integer("s_from", 30, "substep of t_from to start at")
  flags.DEFINE_integer("num", 120, "substeps (rows of the one compiled scan)")
  flags.DEFINE_integer("stride", 2, "print every stride-th row (forward)")
  flags.DEFINE_string("save", "", "write the MJX outputs to this .npz")
  app.run(main)
