"""JAX kitchen core (vipro_jax.envs.kitchen.jax_core) against the numpy core
(vipro_jax.envs.kitchen.core), the reference, on states sampled along the scripted expert's native
episodes of all five tasks.

Native MjData goes to MJX with `mjx.put_data` (no mjx.step, so no slow physics compile); the other
states of an episode are written into that mjx.Data with `replace` (the physics fields the cores
read), so one jitted, vmapped call checks a whole episode. The episode's desk pose (model field
``body_pos``) goes into one `mjx.put_model` of the adapted model with `replace`.
"""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

import vipro_jax.envs as E
from vipro_jax.envs.jax_task import JaxTask, TaskState, make_jax_task
from vipro_jax.envs.kitchen import core as K
from vipro_jax.envs.kitchen import jax_core as KJ
from vipro_jax.envs.kitchen.expert import make_kitchen_expert

SEED = 3
# mjx.Data fields refreshed from each native state (everything the cores read, and more).
FIELDS = ("qpos", "qvel", "act", "ctrl", "mocap_pos", "mocap_quat", "site_xpos")


def _snap(d):
  return {f: np.array(getattr(d, f)) for f in FIELDS}


def _episode(task, seed):
  """Native expert episode on the JAX core's model: per step the state before the action, the
  action, the ctrl the numpy core wrote, random out-of-range actions and their ctrl, and the state
  after physics with the numpy core's proprio, state, reward and solved flag."""
  jt = KJ.KitchenJaxTask(task)
  core, m = jt.core, jt.mj_model()
  d = mujoco.MjData(m)
  core.reset(m, d, seed)
  expert = make_kitchen_expert(task)
  expert.reset(m, d, seed)
  rng = np.random.default_rng(seed)
  rec = {k: [] for k in ("pre", "action", "ctrl", "rand", "rand_ctrl", "post", "ref")}
  for _ in range(core.horizon):
    a = expert.act(m, d)
    rec["pre"].append(_snap(d))
    r = rng.uniform(-3.0, 3.0, core.action_dim)
    saved = d.ctrl.copy()
    core.set_action(m, d, r)
    rec["rand"].append(r)
    rec["rand_ctrl"].append(d.ctrl.copy())
    d.ctrl[:] = saved
    core.set_action(m, d, a)
    rec["action"].append(a)
    rec["ctrl"].append(d.ctrl.copy())
    mujoco.mj_step(m, d, nstep=core.frame_skip)
    rec["post"].append(_snap(d))
    p, s = core.observe(m, d)
    rec["ref"].append(dict(proprio=p, state=s, reward=core.reward(m, d), solved=core.solved(m, d)))
  stack = lambda xs: jax.tree.map(lambda *x: np.stack(x), *xs)  # noqa: E731
  rec = {k: stack(v) for k, v in rec.items()}
  template = mjx.put_data(m, d)  # the last state, transferred as a whole
  return jt, m, d, template, rec


@pytest.fixture(scope="module")
def mx():
  """The adapted kitchen model on the JAX device (the same for every task)."""
  return mjx.put_model(KJ.KitchenJaxTask("knob1_on").mj_model())


# Each task's core compiles its own functions (its constants are closed over), ~25 s per task on 2
# CPU cores: the default suite checks the grasp task and the knob task, `-m slow` all five.
DEFAULT_TASKS = ("sdoor_open", "light_on")
TASK_PARAMS = [
  t if t in DEFAULT_TASKS else pytest.param(t, marks=pytest.mark.slow) for t in K.TASKS
]


@pytest.fixture(scope="module", params=TASK_PARAMS)
def episode(request, mx):
  jt, m, d, template, rec = _episode(request.param, SEED)
  return jt, m, d, template, rec, mx.replace(body_pos=jnp.asarray(m.body_pos, mx.body_pos.dtype))


def _with(template, fields):
  return template.replace(
    **{f: jnp.asarray(v, getattr(template, f).dtype) for f, v in fields.items()}
  )


def test_put_data_state_matches_numpy_core(episode):
  """The last native state, moved to MJX by put_data as a whole: every readout equals the core's."""
  jt, m, d, template, rec, me = episode
  ts = jt.init_state(me, template, {})
  obs = jax.jit(jt.observe)(me, template, ts)
  p, s = jt.core.observe(m, d)
  np.testing.assert_array_equal(np.asarray(obs["proprio"]), p)
  np.testing.assert_allclose(np.asarray(obs["state"]), s, atol=1e-6)
  assert obs["state"].dtype == jnp.float32 and obs["state"].shape == (KJ.STATE_DIM,)
  r = jax.jit(jt.reward)(me, template, ts)
  assert r.dtype == jnp.float32
  np.testing.assert_allclose(float(r), jt.core.reward(m, d), atol=1e-5)
  assert bool(jax.jit(jt.solved)(me, template, ts)) == jt.core.solved(m, d)
  assert np.abs(np.asarray(obs["state"][-3:])).max() > 0.1  # the desk moved this episode


def test_readouts_match_numpy_core_along_expert_episode(episode):
  jt, _, _, template, rec, me = episode
  ts = jt.init_state(me, template, {})

  def readouts(m, fields):
    d = _with(template, fields)
    return jt.observe(m, d, ts), jt.reward(m, d, ts), jt.solved(m, d, ts)

  obs, reward, solved = jax.jit(jax.vmap(readouts, in_axes=(None, 0)))(me, rec["post"])
  ref = rec["ref"]
  np.testing.assert_array_equal(np.asarray(obs["proprio"]), ref["proprio"])
  np.testing.assert_allclose(np.asarray(obs["state"]), ref["state"], atol=1e-6)
  np.testing.assert_allclose(np.asarray(reward), ref["reward"], atol=1e-5)
  np.testing.assert_array_equal(np.asarray(solved), ref["solved"])
  # the expert solves every task from this seed: both flag values are exercised
  assert ref["solved"].any() and not ref["solved"].all()


def test_ctrl_map_matches_numpy_core(episode):
  jt, _, _, template, rec, me = episode
  ts = jt.init_state(me, template, {})

  def ctrl(fields, action):
    d, t = jt.apply_action(me, _with(template, fields), ts, action)
    return d.ctrl, t.last_action

  step = jax.jit(jax.vmap(ctrl))
  got, last = step(rec["pre"], rec["action"].astype(np.float32))
  np.testing.assert_allclose(np.asarray(got), rec["ctrl"], atol=1e-6)
  np.testing.assert_allclose(np.asarray(last), rec["action"], atol=1e-7)
  got, last = step(rec["pre"], rec["rand"].astype(np.float32))  # |a| up to 3: both clips act
  np.testing.assert_allclose(np.asarray(got), rec["rand_ctrl"], atol=1e-6)
  np.testing.assert_allclose(np.asarray(last), np.clip(rec["rand"], -1, 1), atol=1e-7)
  assert np.abs(rec["rand"]).max() > 1.0


def _count(jt, m, d, ts):
  """One env step's bookkeeping in the `jax_task` order: after_physics, then the solved count."""
  d, ts = jt.after_physics(m, d, ts)
  return ts.replace(solved_count=ts.solved_count + jt.solved(m, d, ts).astype(jnp.int32))


def test_counters_and_success_follow_the_episode(episode):
  """after_physics counts steps; success equals the numpy rule at every step of the episode."""
  jt, _, _, template, rec, me = episode

  def run(post):
    def body(ts, fields):
      ts = _count(jt, me, _with(template, fields), ts)
      return ts, (ts.t, ts.solved_count, jt.success(ts))

    return jax.lax.scan(body, jt.init_state(me, template, {}), post)[1]

  t, count, success = jax.jit(run)(rec["post"])
  solved = rec["ref"]["solved"]
  np.testing.assert_array_equal(np.asarray(t), np.arange(1, K.HORIZON + 1))
  np.testing.assert_array_equal(np.asarray(count), np.cumsum(solved))
  want = [K.episode_success_rule(solved[: i + 1]) for i in range(K.HORIZON)]
  np.testing.assert_array_equal(np.asarray(success), want)
  assert want[-1]  # the expert's episode succeeds


@pytest.fixture(scope="module")
def sdoor(mx):
  jt = KJ.KitchenJaxTask("sdoor_open")
  m = jt.mj_model()
  d = mujoco.MjData(m)
  jt.core.reset(m, d, 0)
  return jt, mx, mjx.put_data(m, d)


@pytest.mark.parametrize(
  "history",
  [
    [1, 1, 1, 1, 1],  # five solved steps: not more than 5
    [1, 0, 1, 0, 1, 0, 1, 1, 0, 1],  # six, not contiguous
    [0] * 44 + [1] * 6,  # six at the end of a full episode
    [0] * 50,
    [1] * 50,
  ],
)
def test_success_rule_on_hand_made_histories(sdoor, history):
  jt, mx, d0 = sdoor
  q_solved = np.asarray(d0.qpos).copy()
  q_solved[jt.task_qpos_adr] = K.TASK_SPECS["sdoor_open"].goal
  qs = np.where(np.asarray(history, bool)[:, None], q_solved[None], np.asarray(d0.qpos)[None])

  def run(qs):
    def body(ts, q):
      ts = _count(jt, mx, d0.replace(qpos=q), ts)
      return ts, jt.success(ts)

    return jax.lax.scan(body, jt.init_state(mx, d0, {}), qs)

  ts, success = jax.jit(run)(jnp.asarray(qs, d0.qpos.dtype))
  want = [K.episode_success_rule(history[: i + 1]) for i in range(len(history))]
  np.testing.assert_array_equal(np.asarray(success), want)
  assert int(ts.solved_count) == sum(history) and int(ts.t) == len(history)


@pytest.mark.parametrize("task", ["sdoor_open", "micro_open"])  # the two arm start poses
def test_start_bank_equals_native_resets(task, mx):
  seeds = [0, 7, 12345]
  jt = KJ.KitchenJaxTask(task)
  m = jt.mj_model()
  body_pos0 = m.body_pos.copy()
  bank = jt.start_bank(seeds)
  assert set(bank) == set(KJ.START_FIELDS) | {"body_pos", "seed"} and jt.model_fields == (
    "body_pos",
  )
  np.testing.assert_array_equal(m.body_pos, body_pos0)  # the host model keeps the XML's desk pose
  m_ref = K.KitchenTask(task).build_spec().compile()
  d = mujoco.MjData(m_ref)
  for i, s in enumerate(seeds):
    K.KitchenTask(task).reset(m_ref, d, s)
    for f in KJ.START_FIELDS:
      np.testing.assert_array_equal(bank[f][i], getattr(d, f), err_msg=f"{task} seed {s} {f}")
    np.testing.assert_array_equal(bank["body_pos"][i], m_ref.body_pos)
  assert not np.allclose(bank["qpos"][0], bank["qpos"][1])  # seeds give different starts
  assert not np.allclose(bank["body_pos"][0], bank["body_pos"][1])  # and different desk poses
  env = E.make("kitchen", task, num_envs=len(seeds), render=False)
  obs = env.reset(seeds)
  env.close()
  d0 = mjx.put_data(m, mujoco.MjData(m))

  def first_obs(start):
    me = mx.replace(body_pos=start["body_pos"])
    d = _with(d0, {f: start[f] for f in KJ.START_FIELDS})
    return jt.observe(me, d, jt.init_state(me, d, start))

  fields = KJ.START_FIELDS + jt.model_fields
  got = jax.jit(jax.vmap(first_obs))({f: jnp.asarray(bank[f], mx.body_pos.dtype) for f in fields})
  np.testing.assert_array_equal(np.asarray(got["proprio"]), obs["proprio"])
  np.testing.assert_allclose(np.asarray(got["state"]), obs["state"], atol=1e-6)


def test_init_state(sdoor):
  jt, mx, d0 = sdoor
  ts = jt.init_state(mx, d0, {})
  assert isinstance(ts, TaskState) and isinstance(jt, JaxTask)
  assert type(make_jax_task("kitchen", "light_on")) is KJ.KitchenJaxTask
  _, ts1 = jt.after_physics(mx, d0, ts)
  assert int(ts1.t) == 1 and int(ts1.solved_count) == 0  # the caller counts solved steps
  assert int(ts.t) == 0 and int(ts.solved_count) == 0 and ts.t.dtype == jnp.int32
  assert ts.last_action.shape == (9,) and ts.last_action.dtype == jnp.float32
  np.testing.assert_allclose(np.asarray(ts.goal), jt.core.goal, atol=1e-7)
  assert float(ts.goal[jt.tracked_index]) == pytest.approx(0.44)
  assert (jt.horizon, jt.action_dim, jt.proprio_dim, jt.state_dim, jt.frame_skip) == (
    50,
    9,
    9,
    62,
    40,
  )
  assert jt.model_fields == ("body_pos",) and jt.suite == "kitchen"
  assert not bool(jt.solved(mx, d0, ts))  # the start is not solved


def test_bad_input(sdoor):
  jt, mx, d0 = sdoor
  with pytest.raises(ValueError, match="valid tasks"):
    KJ.KitchenJaxTask("kettle_move")
  ts = jt.init_state(mx, d0, {})
  for shape in [(8,), (2, 9), ()]:
    with pytest.raises(ValueError, match=r"shape \(9,\)"):
      jt.apply_action(mx, d0, ts, jnp.zeros(shape))
  with pytest.raises(ValueError, match="seeds"):
    jt.start_bank(None)
  with pytest.raises(ValueError, match="at least one seed"):
    jt.start_bank([])


def test_mjx_leaves_children_of_mocap_bodies_behind():
  """Why the desk is placed through model.body_pos and not as a mocap body: MJX 3.11 moves a mocap
  body but not its children (native MuJoCo moves both). Fails once MJX carries them along."""
  from experiments.investigations import mjx_mocap_children as repro

  names, native, mjx_xpos = repro.child_positions(shift=(0.3, -0.1, 0.0))
  i = names.index("base")
  np.testing.assert_allclose(mjx_xpos[i], native[i], atol=1e-6)  # the mocap body itself moves
  for child in ("child", "slider"):
    j = names.index(child)
    np.testing.assert_allclose(native[j][:2] - mjx_xpos[j][:2], [0.3, -0.1], atol=1e-6)


@pytest.mark.slow
def test_jax_core_env_steps_in_mjx_match_native():
  """Two expert env steps with the JAX core around jit(frame_skip x mjx.step) vs the numpy core
  around mj_step, from the same bank start (slow: the kitchen's mjx.step compiles for minutes on
  a CPU). Run: ``pytest tests/test_envs_kitchen_jax.py -m slow -q``."""
  jt = KJ.KitchenJaxTask("sdoor_open")
  m = jt.mj_model()
  bank = jt.start_bank([0])
  d = mujoco.MjData(m)
  jt.core.reset(m, d, 0)
  expert = make_kitchen_expert("sdoor_open")
  expert.reset(m, d, 0)
  mx = mjx.put_model(m)
  mx = mx.replace(body_pos=jnp.asarray(bank["body_pos"][0], mx.body_pos.dtype))
  dx = mjx.put_data(m, mujoco.MjData(m))
  dx = _with(dx, {f: bank[f][0] for f in KJ.START_FIELDS})
  ts = jt.init_state(mx, dx, {f: bank[f][0] for f in KJ.START_FIELDS})

  @jax.jit
  def env_step(dx, ts, action):
    dx, ts = jt.apply_action(mx, dx, ts, action)
    dx = jax.lax.fori_loop(
      0,
      jt.frame_skip,
      lambda _, y: jax.tree.map(lambda n, o: n.astype(o.dtype), mjx.step(mx, y), y),
      dx,
    )
    dx, ts = jt.after_physics(mx, dx, ts)
    flag = jt.solved(mx, dx, ts)
    ts = ts.replace(solved_count=ts.solved_count + flag.astype(jnp.int32))
    return dx, ts, jt.observe(mx, dx, ts), jt.reward(mx, dx, ts), flag

  for _ in range(2):
    a = expert.act(m, d)
    jt.core.set_action(m, d, a)
    mujoco.mj_step(m, d, nstep=jt.frame_skip)
    dx, ts, obs, r, flag = env_step(dx, ts, jnp.asarray(a))
    p, s = jt.core.observe(m, d)
    np.testing.assert_allclose(np.asarray(obs["state"]), s, atol=1e-3)
    np.testing.assert_allclose(np.asarray(obs["proprio"]), p, atol=1e-3)
    np.testing.assert_allclose(float(r), jt.core.reward(m, d), atol=1e-3)
    assert bool(flag) == jt.core.solved(m, d)
  assert int(ts.t) == 2
