"""Saved policies: a BC cell trained through the sweep with --save_policy, reloaded by
`vipro_jax.deploy.Policy`, reproduces the protocol's actions and success; the control loop's
deadline accounting; ``experiments.run_policy`` end to end without importing a simulator.
"""

import json
import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments.configs import eval_bc
from tests.test_evaluation_rollout import PointEnv, towards_one
from vipro_jax import protocol
from vipro_jax.data import demos as demo_io
from vipro_jax.deploy import CPU_KERNELS, Policy, control_loop, loop, policy_file
from vipro_jax.evaluation import cells as cells_lib
from vipro_jax.evaluation import sweep
from vipro_jax.evaluation.rollout import rollout_seeds, run_episodes

SIZE = 32
CAMERA = "top_cap2"
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _demos(root, n=3, horizon=12):
  """PointEnv expert demos at SIZE px (the 'towards one' policy), in the on-disk format."""
  tdir = demo_io.task_dir(root, "metaworld", "drawer-open")
  man = demo_io.new_manifest("metaworld", "drawer-open", 0, n, [CAMERA], SIZE, True, horizon)
  for k in range(n):
    env = PointEnv(1, horizon, image_size=SIZE)
    o = env.reset([k])
    rec = {x: [] for x in (f"pixels_{CAMERA}", "proprio", "state", "actions", "rewards", "success")}
    for _ in range(horizon):
      a = np.asarray(towards_one(o, None, None)["action"], np.float32)
      rec[f"pixels_{CAMERA}"].append(o["pixels"][CAMERA][0])
      rec["proprio"].append(o["proprio"][0])
      rec["state"].append(o["state"][0])
      rec["actions"].append(a[0])
      o, r, _, info = env.step(a)
      rec["rewards"].append(r[0])
      rec["success"].append(info["success"][0])
    demo_io.write_episode(
      os.path.join(tdir, f"episode_{k}.npz"), {x: np.stack(v) for x, v in rec.items()}
    )
    man["episodes"].append({"file": f"episode_{k}.npz", "seed": k, "length": horizon})
  demo_io.write_manifest(os.path.join(tdir, demo_io.MANIFEST), man)
  return tdir


def _export_encoder(directory):
  """A ResNet-18 (width 8) export with random weights (`vipro:DIR`); shapes from eval_shape, so no
  initialisation is compiled."""
  from vipro_jax.models import get_model
  from vipro_jax.train.export import save_encoder

  model = get_model("resnet18", width=8)
  x = jnp.zeros((1, SIZE, SIZE, 3))
  shapes = jax.eval_shape(lambda: model.init(jax.random.key(0), x, train=False))
  rng = np.random.default_rng(0)

  def fill(path, s):
    name = jax.tree_util.keystr(path)
    if "var" in name or "scale" in name:
      return (1 + 0.2 * rng.random(s.shape)).astype(np.float32)
    if "kernel" in name:
      return (rng.standard_normal(s.shape) * np.sqrt(2 / np.prod(s.shape[:-1]))).astype(np.float32)
    return (0.1 * rng.standard_normal(s.shape)).astype(np.float32)

  variables = jax.tree_util.tree_map_with_path(fill, dict(shapes))
  pre = {"image_size": SIZE, "resize_size": round(SIZE * 256 / 224)}
  save_encoder(directory, "resnet18", {"width": 8}, variables, {"preprocess": pre})
  return f"vipro:{directory}"


def _make_env(suite, task, num_envs, **kw):
  return PointEnv(num_envs, camera=kw["cameras"][0], image_size=kw["image_size"])


def _config(demo_dir):
  c = eval_bc.get_config("tiny")
  c.suites = eval_bc._suites(["drawer-open"], [CAMERA], [], [])
  c.seeds = (100, 125)
  c.demos = (3,)
  c.demo_dir = demo_dir
  c.image_size = SIZE
  c.embed_batch_size = 4  # = the env batch: demo features and rollouts share one compile
  c.bc.update(hidden=[16, 16], num_steps=200, eval_every=100)
  c.eval.update(num_episodes=4, num_envs=4, max_steps=0, pipeline=False)
  c.env_factory_override = _make_env
  return c


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
  tmp = tmp_path_factory.mktemp("deploy")
  tdir = _demos(str(tmp / "demos"))
  c = _config(str(tmp / "demos"))
  work = str(tmp / "eval")
  spec = _export_encoder(str(tmp / "encoder"))
  counts = sweep.run_sweep(c, [("tiny", spec)], work, progress=False, save_policy=True)
  assert counts["ran"] == 2
  results = sorted(protocol.load_results(work), key=lambda r: r["cell"]["seed"])
  path = policy_file.policy_path(protocol.result_path(work, protocol.Cell(**results[0]["cell"])))
  return {
    "config": c,
    "results": results,
    "work": work,
    "policy": path,
    "task_dir": tdir,
    "spec": spec,
  }


@pytest.fixture(scope="module")
def policy(trained):
  return Policy.load(trained["policy"])


def test_saved_policy_reproduces_protocol_actions_and_success(trained, policy):
  c, r = trained["config"], trained["results"][0]
  assert r["policy_file"] == os.path.basename(trained["policy"])
  meta, head, enc = policy_file.read_policy(trained["policy"])
  assert meta["cell_id"] == r["cell_id"] and meta["best_step"] == r["best_step"]
  assert meta["best_success"] == r["best_success"]
  assert meta["cameras"] == [CAMERA] and meta["proprio_dim"] == 1 and meta["action_dim"] == 1
  assert meta["action_low"] == [-1.0] and meta["action_high"] == [1.0]
  # The protocol's path: the sweep's encoder bundle + its jitted (vmapped) BC actor.
  bundle = cells_lib.load_encoder_bundle(trained["spec"], "tiny", image_size=SIZE)
  assert bundle.fingerprint == meta["encoder"]["fingerprint"]
  jax.tree.map(np.testing.assert_array_equal, enc, jax.device_get(bundle.variables))
  hyper = cells_lib.bc_lib.BCHyper.from_config(c.bc)
  actor = cells_lib._bc_policy_actions(1, hyper)
  stack = lambda t: jax.tree.map(lambda v: jnp.asarray(v)[None], t)
  with np.load(os.path.join(trained["task_dir"], "episode_1.npz")) as z:
    frames, proprio = z[f"pixels_{CAMERA}"], z["proprio"]

  def protocol_actions(f, p):
    a = actor(
      stack(head["params"]),
      stack(head["batch_stats"]),
      bundle.embed_fn(f),
      jnp.asarray(p),
      jnp.zeros(len(f), jnp.int32),
    )
    return np.clip(np.asarray(a), -1, 1)

  # Same batch as the protocol's env batch (4): act_batch; one observation at a time: act.
  want4 = np.concatenate(
    [protocol_actions(frames[i : i + 4], proprio[i : i + 4]) for i in (0, 4, 8)]
  )
  assert np.abs(want4).max() > 0  # a trained head, not zeros
  want1 = np.concatenate(
    [protocol_actions(frames[i : i + 1], proprio[i : i + 1]) for i in range(12)]
  )
  # The protocol encodes through the deployed forward (folded, Winograd, XLA's own kernels): as
  # loaded the actions agree to 1e-6; with the model's own forward (unfolded, jaxlib's default
  # kernels) to float rounding of the reordered sums.
  assert bundle.forward == "folded+winograd/xla"
  unfolded = Policy.load(trained["policy"], fold_batchnorm=False, cpu_kernels="default")
  for p, tol in ((policy, dict(rtol=0, atol=1e-6)), (unfolded, dict(rtol=2e-5, atol=1e-6))):
    got4 = np.concatenate(
      [p.act_batch({CAMERA: frames[i : i + 4]}, proprio[i : i + 4]) for i in (0, 4, 8)]
    )
    np.testing.assert_allclose(got4, want4, **tol)
    got1 = np.stack([p.act({CAMERA: f}, q) for f, q in zip(frames, proprio)])
    np.testing.assert_allclose(got1, want1, **tol)
    # Across batch sizes XLA's convolutions round differently (the protocol's own actions too).
    np.testing.assert_allclose(got1, want4, rtol=1e-5, atol=1e-6)
  # The deployed policy replays the protocol's evaluation at its best point: same success.
  e = r["best_step"] // c.bc.eval_every - 1
  seeds = rollout_seeds(r["cell"]["seed"], e, c.eval.num_episodes)
  out = run_episodes(
    [PointEnv(4, image_size=SIZE)],
    lambda obs, slot, key: {"action": policy.act_batch(obs["pixels"], obs["proprio"])},
    seeds,
  )
  assert float(out.success.mean()) == r["best_success"]


def test_act_rejects_bad_inputs(policy):
  f = np.zeros((SIZE, SIZE, 3), np.uint8)
  p = np.zeros(1, np.float32)
  with pytest.raises(ValueError, match=r"missing \['top_cap2'\]"):
    policy.act({"left_cap2": f}, p)
  with pytest.raises(ValueError, match="unexpected"):
    policy.act({CAMERA: f, "wrist": f}, p)
  with pytest.raises(ValueError, match=r"shape \(32, 32\).*uint8\[H, W, 3\]"):
    policy.act({CAMERA: f[..., 0]}, p)
  with pytest.raises(ValueError, match="float32, expected"):
    policy.act({CAMERA: f.astype(np.float32)}, p)
  with pytest.raises(ValueError, match=r"proprio has shape \(3,\).*proprio size 1"):
    policy.act({CAMERA: f}, np.zeros(3))
  with pytest.raises(ValueError, match="proprio has shape"):
    policy.act_batch({CAMERA: f[None].repeat(2, 0)}, np.zeros((3, 1)))
  # Another frame size goes through the protocol's resize (and compiles once).
  a = policy.act({CAMERA: np.full((48, 64, 3), 60, np.uint8)}, p)
  assert a.shape == (1,) and np.all(np.abs(a) <= 1)


def test_policy_file_errors(tmp_path, trained):
  bad = tmp_path / "x.policy.msgpack"
  bad.write_bytes(b"not msgpack")
  with pytest.raises(ValueError, match="not a policy file"):
    policy_file.read_policy(str(bad))
  meta, head, enc = policy_file.read_policy(trained["policy"])
  enc = jax.tree.map(lambda v: v + 1, enc)
  policy_file.write_policy(str(bad), meta, head, enc)
  with pytest.raises(ValueError, match="sha256"):
    Policy.load(str(bad), warmup=False)
  with pytest.raises(ValueError, match="not a vipro_jax.models class"):
    policy_file.build_model({"class": "os:system", "fields": {}})


class FakeClock:
  def __init__(self):
    self.t = 0.0
    self.sleeps = []

  def __call__(self):
    return self.t

  def sleep(self, s):
    assert s > 0
    self.sleeps.append(s)
    self.t += s


def test_control_loop_deadlines_on_a_fake_slow_policy():
  clock = FakeClock()
  durations = [0.05, 0.15, 0.05, 0.25, 0.05, 0.099]
  sent = []

  def act(obs):
    clock.t += durations[obs]
    return np.array([obs], np.float32)

  rep = control_loop(
    act,
    range(len(durations)),
    10.0,
    command=lambda a, o: sent.append((float(a[0]), clock.t)),
    clock=clock,
    sleep=clock.sleep,
  )
  # 10 Hz ticks at 0, .1, .2, ...: step 1 (0.1 -> 0.25) and step 3 (0.4 -> 0.65) overrun;
  # the loop resumes at 0.3 (tick 0.2 skipped) and at 0.7 (0.5, 0.6 skipped); step 5 (0.8 ->
  # 0.899) meets its deadline 0.9 and the loop sleeps to 0.9 before finding no observation.
  np.testing.assert_allclose(rep.latency_s, durations, atol=1e-9)
  assert rep.missed.tolist() == [False, True, False, True, False, False]
  assert rep.num_missed == 2 and rep.skipped_ticks == 3
  np.testing.assert_allclose([t for _, t in sent], [0.05, 0.25, 0.35, 0.65, 0.75, 0.899], atol=1e-9)
  np.testing.assert_allclose(rep.wall_s, 0.9, atol=1e-9)
  assert rep.actions[:, 0].tolist() == [0, 1, 2, 3, 4, 5]
  pc = rep.percentiles_ms()
  np.testing.assert_allclose(pc["p50"], np.percentile(durations, 50) * 1e3)
  np.testing.assert_allclose(pc["p99"], np.percentile(durations, 99) * 1e3)
  assert rep.summary()["missed_deadlines"] == 2
  short = control_loop(act, range(6), 10.0, clock=clock, sleep=clock.sleep, max_steps=2)
  assert short.num_steps == 2
  with pytest.raises(ValueError, match="hz"):
    control_loop(act, [], 0.0)


def test_run_policy_end_to_end_without_simulators(tmp_path, trained, policy):
  out = tmp_path / "actions.npz"
  script = textwrap.dedent(f"""
    import json, sys
    from absl import flags
    from experiments import run_policy
    flags.FLAGS(["run_policy", "--policy={trained["policy"]}",
                 "--source=demos:{trained["task_dir"]}", "--hz=200", "--output={out}"])
    run_policy.main([])  # imports vipro_jax.deploy, loads the policy, acts on every step
    sims = ("mujoco", "metaworld", "gymnasium", "gymnasium_robotics", "brax")
    print("SIMS", json.dumps(sorted(m for m in sys.modules if m.split(".")[0] in sims)))
  """)
  env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=ROOT)
  r = subprocess.run(
    [sys.executable, "-c", script], cwd=ROOT, env=env, capture_output=True, text=True
  )
  assert r.returncode == 0, r.stderr[-3000:]
  line = next(x for x in r.stdout.splitlines() if x.startswith("SIMS"))
  assert json.loads(line[5:]) == []
  summary = json.loads(r.stdout[r.stdout.index("{") : r.stdout.index("SIMS")])
  assert summary["steps"] == 36 and summary["episodes"] == 3 and summary["hz"] == 200
  assert summary["latency_p50_ms"] > 0 and "mse_vs_recorded" in summary
  with np.load(out) as z:
    assert z["actions"].shape == (36, 1) and z["step"].tolist() == list(range(12)) * 3
    assert z["episode"].tolist() == sorted([0, 1, 2] * 12)
    assert json.loads(str(z["summary_json"]))["steps"] == 36
    # The same actions as the policy gives in-process on episode 1's recorded frames.
    with np.load(os.path.join(trained["task_dir"], "episode_1.npz")) as ep:
      want = [policy.act({CAMERA: f}, p) for f, p in zip(ep[f"pixels_{CAMERA}"], ep["proprio"])]
    np.testing.assert_allclose(z["actions"][12:24], np.stack(want), rtol=0, atol=1e-6)


def test_sources_and_output_forms(tmp_path, trained):
  with pytest.raises(ValueError, match="demos:DIR or rlds:DIR"):
    loop.parse_source("tfds:/x")
  assert loop.parse_source("rlds:/a:b") == ("rlds", "/a:b")
  eps = list(loop.demo_episodes(os.path.dirname(os.path.dirname(trained["task_dir"]))))
  assert len(eps) == 3 and eps[0]["images"][CAMERA].shape == (12, SIZE, SIZE, 3)
  with pytest.raises(ValueError, match=r"camera\(s\) \['wrist'\].*\['top_cap2'\]"):
    next(loop.steps_of(eps, ["wrist"]))
  steps = list(loop.steps_of(eps[:1], ["wrist"], {"wrist": CAMERA}))
  assert len(steps) == 12 and steps[3]["images"]["wrist"].shape == (SIZE, SIZE, 3)
  with pytest.raises(ValueError, match="no demos under"):
    list(loop.demo_episodes(str(tmp_path)))
  # rlds: the reader (vipro_jax.data.rlds.iter_episodes) gets the mapped image keys.
  calls = []

  def fake_reader(path, **kw):
    calls.append((path, kw))
    ep = eps[0]
    return iter([{"images": {"wrist_rgb": ep["images"][CAMERA]}, "proprio": ep["proprio"]}])

  got = loop.source_episodes(
    "rlds:/data/ds/1.0.0", [CAMERA], {CAMERA: "wrist_rgb"}, rlds_iter_episodes=fake_reader
  )
  steps = list(loop.steps_of(got, [CAMERA], {CAMERA: "wrist_rgb"}))
  assert len(steps) == 12 and steps[0]["recorded_action"] is None
  assert calls == [
    (
      "/data/ds/1.0.0",
      {"split": "train", "image_keys": ["wrist_rgb"], "proprio_key": None, "action_key": None},
    )
  ]
  assert loop.parse_camera_map("a=b, c=d") == {"a": "b", "c": "d"}
  with pytest.raises(ValueError, match="POLICY_CAMERA=SOURCE_KEY"):
    loop.parse_camera_map("wrist")
  with pytest.raises(ValueError, match="no RLDS reader"):
    loop.source_episodes("rlds:/x", [CAMERA])


def _compiled_text(p, frame, proprio):
  return p._forward.lower(p._enc, p._head, (frame[None],), proprio[None]).compile().as_text()


def test_cpu_kernel_choices_act_alike(trained, policy):
  # As loaded on a CPU: BatchNorm folded, Winograd 3x3s, XLA's own kernels (no YNNPACK fusion in
  # the compiled forward); folding off, direct 3x3s, YNNPACK kernels and jaxlib's defaults give the
  # same actions up to float rounding.
  assert policy.folded and policy.winograd and policy.compiler_options == CPU_KERNELS["xla"]
  with np.load(os.path.join(trained["task_dir"], "episode_1.npz")) as z:
    frames, proprio = z[f"pixels_{CAMERA}"][:6], z["proprio"][:6]
  assert "__ynn_fusion" not in _compiled_text(policy, frames[0], proprio[0])
  got = np.stack([policy.act({CAMERA: f}, p) for f, p in zip(frames, proprio)])
  assert np.abs(got).max() > 0
  for kw in (
    dict(fold_batchnorm=False),
    dict(winograd=False),
    dict(cpu_kernels="ynnpack"),
    dict(cpu_kernels="default"),
  ):
    other = Policy.load(trained["policy"], **kw)
    assert other.folded == kw.get("fold_batchnorm", True)
    assert not other.winograd
    if kw.get("cpu_kernels") == "ynnpack":
      assert "__ynn_fusion" in _compiled_text(other, frames[0], proprio[0])
    want = np.stack([other.act({CAMERA: f}, p) for f, p in zip(frames, proprio)])
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6, err_msg=str(kw))
  with pytest.raises(ValueError, match=r"cpu_kernels='mkl', expected one of \['xla'"):
    Policy.load(trained["policy"], warmup=False, cpu_kernels="mkl")
  with pytest.raises(ValueError, match="winograd=True needs the folded"):
    Policy.load(trained["policy"], warmup=False, fold_batchnorm=False, winograd=True)


def test_winograd_conv3x3_matches_direct_convolution():
  from vipro_jax.deploy.winograd import AT, BT, G, winograd_conv3x3, winograd_kernel

  # The 1-D identity by hand: two outputs of a 3-tap correlation of 4 samples.
  d, g = np.array([1.0, -2.0, 3.0, 5.0]), np.array([0.5, 2.0, -1.0])
  np.testing.assert_allclose(AT @ ((G @ g) * (BT @ d)), [d[0:3] @ g, d[1:4] @ g], atol=1e-12)
  rng = np.random.default_rng(0)
  conv = jax.jit(
    lambda x, w: jax.lax.conv_general_dilated(
      x,
      w,
      (1, 1),
      ((1, 1), (1, 1)),
      dimension_numbers=("NHWC", "HWIO", "NHWC"),
      precision="highest",
    )
  )
  # Even and odd sides (odd ones pad the last tile), a 1x1 image, batch 2, C != K.
  for shape, k in (((2, 6, 8, 3), 5), ((1, 7, 5, 4), 2), ((1, 1, 1, 2), 3)):
    x = rng.standard_normal(shape).astype(np.float32)
    w = rng.standard_normal((3, 3, shape[-1], k)).astype(np.float32)
    got = np.asarray(jax.jit(winograd_conv3x3)(x, winograd_kernel(w)))
    np.testing.assert_allclose(
      got, np.asarray(conv(x, w)), rtol=1e-5, atol=1e-5, err_msg=str(shape)
    )
  with pytest.raises(ValueError, match=r"needs a \[3, 3, C, K\] kernel, got shape \(1, 1, 2, 2\)"):
    winograd_kernel(np.zeros((1, 1, 2, 2)))
  with pytest.raises(ValueError, match="does not fit input channels 3"):
    winograd_conv3x3(np.zeros((1, 4, 4, 3), np.float32), np.zeros((4, 4, 2, 2), np.float32))


@pytest.mark.slow
def test_folded_resnet_matches_the_flax_forward():
  from vipro_jax.deploy.fold import fold_resnet
  from vipro_jax.models import get_model

  for depth in (18, 50):
    model = get_model(f"resnet{depth}", width=4)
    x = jax.random.normal(jax.random.key(1), (2, 32, 32, 3))
    v = model.init(jax.random.key(0), x, train=False)
    rng = np.random.default_rng(depth)
    v = jax.tree_util.tree_map_with_path(
      lambda p, a, rng=rng: (
        a + 0.2 * rng.random(a.shape).astype(np.float32)
        if "batch_stats" in jax.tree_util.keystr(p) or "scale" in jax.tree_util.keystr(p)
        else a
      ),
      jax.device_get(v),
    )
    want = np.asarray(model.apply(v, x, train=False))
    for winograd in (False, True):
      forward, folded = fold_resnet(model, v, winograd=winograd)
      got = np.asarray(jax.jit(forward)(folded, x))
      # Features reach ~140 here; Winograd's rounding gets a few float32 ulps at that scale.
      atol = 1e-6 * np.abs(want).max() if winograd else 1e-5
      np.testing.assert_allclose(got, want, rtol=1e-4, atol=atol, err_msg=f"winograd={winograd}")


def test_rlds_source_replays_like_the_demos(tmp_path, trained, policy):
  pytest.importorskip("tensorflow_datasets")
  from data_prep import export_rlds
  from vipro_jax.data import rlds

  out = str(tmp_path / "rlds")
  export_rlds.export(os.path.dirname(os.path.dirname(trained["task_dir"])), out, progress=False)
  eps = loop.source_episodes(f"rlds:{out}", policy.cameras, rlds_iter_episodes=rlds.iter_episodes)
  clock = FakeClock()
  rep_r, sum_r = loop.replay(policy, eps, 10.0, clock=clock, sleep=clock.sleep)
  rep_d, sum_d = loop.replay(
    policy, loop.demo_episodes(trained["task_dir"]), 10.0, clock=clock, sleep=clock.sleep
  )
  assert rep_r.num_steps == rep_d.num_steps == 36 and sum_r["episodes"] == 3
  np.testing.assert_array_equal(rep_r.actions, rep_d.actions)
  assert sum_r["mse_vs_recorded"] == sum_d["mse_vs_recorded"]
