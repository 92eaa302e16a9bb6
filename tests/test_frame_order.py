"""Vi-PRoM's frame-order head h2: the set-aware default can learn the order of a shuffled clip, the
literal single-frame head of Eq. 3 cannot (chance, 1/N), on toy features and on the quick-start's
simulated egocentric corpus."""

import math
import os

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from vipro_jax import losses
from vipro_jax.models.heads import LinearHead, SetOrderHead

N = 3


def _toy_clips(rng, b, d=16):
  """Features of N frames moving along a per-clip direction from a random start: the position of
  a frame shows only relative to the other frames of its clip. Returns shuffled features and the
  original index of each."""
  base = 3.0 * rng.normal(size=(b, 1, d))
  step = rng.normal(size=(b, 1, d))
  step /= np.linalg.norm(step, axis=-1, keepdims=True)
  arrow = np.zeros((1, 1, d))
  arrow[..., 0] = 0.5  # a weak arrow of time (later frames drift along axis 0), as in real video
  f = base + np.arange(N)[None, :, None] * (step + arrow) + 0.05 * rng.normal(size=(b, N, d))
  order = np.stack([rng.permutation(N) for _ in range(b)])
  return np.take_along_axis(f, order[:, :, None], 1).astype(np.float32), order.astype(np.int32)


def _fit(head, per_frame: bool, steps=300, seed=0):
  rng = np.random.default_rng(seed)
  x0, _ = _toy_clips(rng, 4)
  params = head.init(jax.random.key(seed), x0.reshape(-1, 16) if per_frame else x0)
  tx = optax.adam(3e-3)
  opt = tx.init(params)

  def logits(p, x):
    if per_frame:
      return head.apply(p, x.reshape(-1, x.shape[-1])).reshape(x.shape[0], N, N)
    return head.apply(p, x)

  @jax.jit
  def step(p, o, x, y):
    loss, g = jax.value_and_grad(lambda p_: losses.frame_order_loss(logits(p_, x), y))(p)
    u, o = tx.update(g, o, p)
    return optax.apply_updates(p, u), o, loss

  for _ in range(steps):
    x, y = _toy_clips(rng, 64)
    params, opt, _ = step(params, opt, x, y)
  x, y = _toy_clips(np.random.default_rng(999), 2000)  # held-out clips
  return float(jnp.mean(jnp.argmax(logits(params, x), -1) == y))


def test_set_head_is_permutation_equivariant():
  head = SetOrderHead(N, 32)
  x = np.random.default_rng(0).normal(size=(5, N, 16)).astype(np.float32)
  params = head.init(jax.random.key(0), x)
  out = head.apply(params, x)
  assert out.shape == (5, N, N)
  perm = np.array([2, 0, 1])
  np.testing.assert_allclose(head.apply(params, x[:, perm]), out[:, perm], rtol=1e-5, atol=1e-6)
  with pytest.raises(ValueError, match=r"\[B, N=3, D\]"):
    head.apply(params, x[:, :2])


@pytest.mark.slow  # about 25 s of training on 2 cores
def test_set_head_learns_the_order_the_single_frame_head_cannot():
  acc_set = _fit(SetOrderHead(N, 64), per_frame=False)
  acc_frame = _fit(LinearHead(N), per_frame=True)
  assert acc_set > 0.9, acc_set
  assert abs(acc_frame - 1 / N) < 0.05, acc_frame  # chance: one frame says nothing of its place


# ------------------------------------------------------------------ the simulated egocentric corpus


def _held_out_order_accuracy(net, state, data_dir, out_size):
  """Order accuracy over every permutation of every held-out clip (no augmentation: the whole
  frame resized to out_size), so that no shuffle noise is left."""
  import itertools

  from vipro_jax import augment
  from vipro_jax.data import loaders as L

  host = dict(process_index=0, process_count=1)
  clips = []
  for b in L.clip_loader(data_dir, 1, 40, N, seed=0, crop="none", num_epochs=1, **host):
    hw = b["image_hw"][0]
    clips.append(b["frames"][0][np.argsort(b["order"][0]), : hw[0], : hw[1]])  # temporal order
  perms = np.array(list(itertools.permutations(range(N))), np.int32)

  @jax.jit
  def predict(frames):  # [P, N, h, w, 3] -> argmax [P, N]
    box = jnp.array([0.0, 0.0, frames.shape[2], frames.shape[3]], jnp.float32)
    prep = lambda im: augment.normalize(
      augment.crop_and_resize(augment.to_unit_float(im), box, out_size)
    )
    x = jax.vmap(jax.vmap(prep))(frames).reshape((-1, out_size, out_size, 3))
    variables = {"params": state.params, "batch_stats": state.batch_stats}
    _, order_logits = net.apply(variables, x, train=False)
    return jnp.argmax(order_logits.reshape(frames.shape[0], N, N), -1)

  hits = [np.asarray(predict(c[perms])) == perms for c in clips]
  return float(np.mean(hits)), len(clips)


@pytest.mark.slow
def test_vipro_order_heads_on_the_sim_corpus(tmp_path):
  """Vi-PRoM stage 2 (frame order only, ResNet-18 width 8 from scratch, 32 px) on the quick-start's
  kind of corpus (MetaWorld experts filmed by a moving head camera), one video held out: the
  set-aware head learns the order of the training clips (its loss well below chance, ln 3), the
  literal single-frame head stays near chance. Held-out accuracy is printed, not asserted: in 300
  steps neither head generalised to the held-out video (0.385 each on 13 clips, 2026-12-16)."""
  import json

  from jax.sharding import Mesh

  from data_prep import build_egonet, egonet_lib, make_sim_videos
  from experiments.configs import vipro as vipro_cfg
  from vipro_jax.methods import vipro
  from vipro_jax.train import loop
  from vipro_jax.train.checkpoint import Checkpointer
  from vipro_jax.train.metrics import read_metrics

  sim = str(tmp_path / "sim")
  make_sim_videos.make_corpus(
    sim, 5, seconds=8.0, size=64, workers=1, progress=False, log=lambda *_: None
  )
  with open(os.path.join(sim, "v1", "annotations", "narration.json")) as f:
    nar = json.load(f)
  uids = sorted(nar)
  dirs = {}
  for name, keep in (("train", uids[:-1]), ("held", uids[-1:])):
    path = str(tmp_path / f"narration_{name}.json")
    with open(path, "w") as f:
      json.dump({u: nar[u] for u in keep}, f)
    dirs[name] = str(tmp_path / f"egonet_{name}")
    cfg = egonet_lib.BuildConfig(short_side=40, shard_size=64)
    build_egonet.build(
      sim, dirs[name], cfg, narration_file=path, workers=1, progress=False, log=lambda *_: None
    )
  mesh = Mesh(np.array(jax.devices()[:1]), ("data",))
  result = {}
  for head in ("set", "frame"):
    c = vipro_cfg.get_config("quickstart")
    c.num_steps, c.log_every, c.checkpoint_every, c.batch_size = 300, 10, 300, 16
    c.model.width, c.aug.out_size = 8, 32
    c.data.update(data_dir=dirs["train"], image_size=40, frame_shape=(40, 40), pseudo_labels="")
    c.vipro.update(use_vs=False, order_head=head, init_from="", per_frame_labels=False)
    wd = str(tmp_path / f"run_{head}")
    loop.train(vipro, c, wd, mesh=mesh, progress=False)
    rows = read_metrics(wd)
    state = vipro.init(jax.random.PRNGKey(0), c, next(vipro.make_data(c)))
    ckpt = Checkpointer(os.path.join(wd, "checkpoints"), keep=2)
    state = ckpt.restore(ckpt.latest_step(), like=state)
    acc, n_clips = _held_out_order_accuracy(vipro.make_model(c)["net"], state, dirs["held"], 32)
    result[head] = dict(
      held_out_acc=acc,
      held_out_clips=n_clips,
      train_loss_td=float(np.mean([r["loss_td"] for r in rows[-5:]])),
      train_order_acc=float(np.mean([r["order_acc"] for r in rows[-5:]])),
    )
  print("order heads on the sim corpus:", json.dumps(result))
  assert result["set"]["held_out_clips"] >= 12
  assert result["set"]["train_loss_td"] < 0.9 * math.log(N), result
  assert result["frame"]["train_loss_td"] > 0.9 * math.log(N), result
  assert result["frame"]["train_loss_td"] - result["set"]["train_loss_td"] > 0.1, result
