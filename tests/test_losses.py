"""Losses against hand-computed cases and PyTorch references; MoCo-v3 sharded == unsharded."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import torch
import torch.nn.functional as F
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from vipro_jax import losses


def _torch_ctr(q, k, t):
  """MoCo-v3's reference `contrastive_loss`, in PyTorch, on one device."""
  q = F.normalize(torch.tensor(np.asarray(q), dtype=torch.float64), dim=1)
  k = F.normalize(torch.tensor(np.asarray(k), dtype=torch.float64), dim=1)
  logits = q @ k.T / t
  return float(F.cross_entropy(logits, torch.arange(q.shape[0])) * 2 * t)


def test_info_nce_hand_computed():
  # Orthonormal pairs: q_i . k_j = delta_ij -> loss = -log(e^{1/T} / (e^{1/T} + (B-1))).
  q = jnp.eye(3, 4)
  t = 0.5
  want = -math.log(math.exp(2.0) / (math.exp(2.0) + 2.0))
  np.testing.assert_allclose(losses.info_nce(q, q, t), want, rtol=1e-6)
  # Unnormalised inputs: normalisation makes the scale irrelevant.
  np.testing.assert_allclose(losses.info_nce(3.0 * q, 0.2 * q, t), want, rtol=1e-6)
  # Explicit labels pick a different positive.
  lab = jnp.array([1, 0, 2])
  want_rows = [-math.log(1 / (math.exp(2) + 2)), -math.log(1 / (math.exp(2) + 2)), want]
  np.testing.assert_allclose(losses.info_nce(q, q, t, labels=lab), np.mean(want_rows), rtol=1e-6)


def test_info_nce_keys_are_constants():
  q = jax.random.normal(jax.random.key(0), (4, 8))
  k = jax.random.normal(jax.random.key(1), (4, 8))
  gk = jax.grad(lambda k_: losses.info_nce(q, k_))(k)
  assert float(jnp.abs(gk).max()) == 0.0
  gk2 = jax.grad(lambda k_: losses.info_nce(q, k_, stop_gradient_keys=False))(k)
  assert float(jnp.abs(gk2).max()) > 0.0


def test_moco_v3_loss_matches_pytorch_reference():
  ks = jax.random.split(jax.random.key(2), 4)
  q1, q2, k1, k2 = (jax.random.normal(kk, (16, 32)) for kk in ks)
  for t in (1.0, 0.2):
    want = _torch_ctr(q1, k2, t) + _torch_ctr(q2, k1, t)
    np.testing.assert_allclose(losses.moco_v3_loss(q1, q2, k1, k2, t), want, rtol=1e-5)


def test_moco_v3_loss_8_devices_equals_1_device():
  assert jax.device_count() >= 8, "conftest must force 8 CPU devices"
  b, d = 32, 16
  ks = jax.random.split(jax.random.key(3), 4)
  arrs = [np.asarray(jax.random.normal(kk, (b, d))) for kk in ks]
  single = float(losses.moco_v3_loss(*[jax.device_put(a, jax.devices()[0]) for a in arrs]))
  mesh = Mesh(np.array(jax.devices()[:8]), ("data",))
  sh = NamedSharding(mesh, P("data"))
  sharded = [jax.device_put(a, sh) for a in arrs]
  assert len(sharded[0].addressable_shards) == 8
  fn = jax.jit(lambda q1, q2, k1, k2: losses.moco_v3_loss(q1, q2, k1, k2, 1.0))
  multi = float(fn(*sharded))
  np.testing.assert_allclose(multi, single, rtol=1e-6)
  # The keys span the global batch: the loss differs from the mean of per-shard local losses.
  local = np.mean(
    [float(losses.moco_v3_loss(*[a[i * 4 : (i + 1) * 4] for a in arrs])) for i in range(8)]
  )
  assert abs(local - multi) > 1e-3
  # And gradients agree too.
  g1 = jax.grad(lambda q: losses.moco_v3_loss(q, arrs[1], arrs[2], arrs[3]))(arrs[0])
  g8 = jax.jit(jax.grad(lambda q, a, b_, c: losses.moco_v3_loss(q, a, b_, c)))(*sharded)
  np.testing.assert_allclose(np.asarray(g8), np.asarray(g1), atol=1e-6)


def test_moco_v3_loss_bad_shapes():
  a = jnp.ones((4, 8))
  with pytest.raises(ValueError, match="k2"):
    losses.moco_v3_loss(a, a, a, jnp.ones((4, 7)))
  with pytest.raises(ValueError, match=r"\[B, D\]"):
    losses.info_nce(jnp.ones((4,)), a)


def test_mae_loss_hand_computed():
  pred = jnp.zeros((1, 3, 4))
  target = jnp.array([[[1.0, 2.0, 3.0, 4.0], [0.0, 0.0, 0.0, 0.0], [2.0, 2.0, 2.0, 2.0]]])
  mask = jnp.array([[1, 0, 1]])
  # Raw target: masked patches 0 and 2 -> mean((1+4+9+16)/4, 16/4) = (7.5 + 4) / 2.
  np.testing.assert_allclose(losses.mae_loss(pred, target, mask, norm_pix=False), 5.75, rtol=1e-6)
  # norm_pix: patch 0 normalised with unbiased var 5/3; patch 2 has var 0 -> zeros.
  t0 = (np.array([1.0, 2.0, 3.0, 4.0]) - 2.5) / np.sqrt(5 / 3 + 1e-6)
  want = (np.mean(t0**2) + 0.0) / 2
  np.testing.assert_allclose(losses.mae_loss(pred, target, mask), want, rtol=1e-5)
  # Changing a visible patch's prediction changes nothing.
  pred2 = pred.at[0, 1].set(100.0)
  np.testing.assert_allclose(losses.mae_loss(pred2, target, mask), want, rtol=1e-5)
  with pytest.raises(ValueError, match="mask"):
    losses.mae_loss(pred, target, jnp.ones((1, 2)))


def test_mae_normalize_matches_torch_var():
  t = np.random.default_rng(0).normal(size=(2, 5, 12)).astype(np.float32)
  tt = torch.tensor(t)
  ref = (tt - tt.mean(-1, keepdim=True)) / (tt.var(-1, keepdim=True) + 1e-6) ** 0.5
  np.testing.assert_allclose(losses.normalize_patches(t), ref.numpy(), rtol=1e-5, atol=1e-6)


def test_pseudo_label_loss_hard_soft_and_broadcast():
  logits = jnp.log(jnp.array([[0.5, 0.25, 0.25], [0.1, 0.1, 0.8]]))
  np.testing.assert_allclose(
    losses.pseudo_label_loss(logits, jnp.array([0, 2])),
    -(math.log(0.5) + math.log(0.8)) / 2,
    rtol=1e-6,
  )
  probs = jnp.array([[0.5, 0.5, 0.0], [0.0, 0.0, 1.0]])
  want = (-(0.5 * math.log(0.5) + 0.5 * math.log(0.25)) - math.log(0.8)) / 2
  np.testing.assert_allclose(losses.pseudo_label_loss(logits, probs), want, rtol=1e-6)
  # Per-clip labels broadcast over N=2 frames of [B, N, K] logits.
  frame_logits = jnp.stack([logits, logits[::-1]], axis=1)  # [2, 2, 3]
  lab = jnp.array([0, 2])
  want_b = np.mean([-math.log(0.5), -math.log(0.1), -math.log(0.8), -math.log(0.25)])
  np.testing.assert_allclose(losses.pseudo_label_loss(frame_logits, lab), want_b, rtol=1e-6)
  # Agrees with torch's soft-target cross entropy.
  ref = F.cross_entropy(torch.tensor(np.asarray(logits)), torch.tensor(np.asarray(probs)))
  np.testing.assert_allclose(losses.pseudo_label_loss(logits, probs), float(ref), rtol=1e-6)
  with pytest.raises(ValueError, match="K classes"):
    losses.pseudo_label_loss(logits, jnp.ones((2, 4)) / 4)


def test_frame_order_and_vipro_loss():
  # Perfectly confident right answers -> ~0; uniform -> log N.
  n = 3
  order = jnp.array([[2, 0, 1]])
  good = 50.0 * jax.nn.one_hot(order, n)
  assert float(losses.frame_order_loss(good, order)) < 1e-6
  np.testing.assert_allclose(
    losses.frame_order_loss(jnp.zeros((1, n, n)), order), math.log(n), rtol=1e-6
  )
  with pytest.raises(ValueError, match=r"\[B, N, N\]"):
    losses.frame_order_loss(jnp.zeros((1, 3, 4)), order)
  vs = jnp.zeros((1, n, 5))
  lab = jnp.array([1])
  total, aux = losses.vipro_loss(vs, lab, jnp.zeros((1, n, n)), order)
  np.testing.assert_allclose(total, math.log(5) + 0.33 * math.log(3), rtol=1e-6)
  np.testing.assert_allclose(aux["loss_vs"], math.log(5), rtol=1e-6)
  total_vs, _ = losses.vipro_loss(vs, lab, None, None, use_td=False)
  np.testing.assert_allclose(total_vs, math.log(5), rtol=1e-6)
  total_td, _ = losses.vipro_loss(None, None, jnp.zeros((1, n, n)), order, use_vs=False)
  np.testing.assert_allclose(total_td, 0.33 * math.log(3), rtol=1e-6)
  with pytest.raises(ValueError, match="at least one"):
    losses.vipro_loss(None, None, None, None, use_vs=False, use_td=False)


def test_r3m_time_contrastive_hand_computed():
  # B = 2, D = 1. Clip 0: s0=0, s1=1, s2=3; clip 1: s0=10, s1=11, s2=12.
  e0 = jnp.array([[0.0], [10.0]])
  e1 = jnp.array([[1.0], [11.0]])
  e2 = jnp.array([[3.0], [12.0]])

  def row(pos, neg, cross):
    return -math.log(math.exp(pos) / (math.exp(pos) + math.exp(neg) + math.exp(cross)))

  l_clip0 = (row(-2, -3, -9) + row(-1, -3, -10)) / 2
  l_clip1 = (row(-1, -2, -9) + row(-1, -2, -10)) / 2
  loss, acc = losses.time_contrastive_loss(e0, e1, e2)
  np.testing.assert_allclose(loss, (l_clip0 + l_clip1) / 2, rtol=1e-5)
  np.testing.assert_allclose(acc, 1.0)
  np.testing.assert_allclose(
    losses.neg_l2_similarity(jnp.array([0.0, 0.0]), jnp.array([3.0, 4.0])), -5.0, rtol=1e-6
  )


def test_r3m_language_and_penalties():
  pos = jnp.array([1.0, 0.0])
  negs = jnp.array([[0.0, 0.0], [1.0, -1.0]])
  want = np.mean([-math.log(math.e / (math.e + 2)), -math.log(1 / (1 + math.e + math.exp(-1)))])
  np.testing.assert_allclose(losses.language_alignment_loss(pos, negs), want, rtol=1e-6)
  l1, l2 = losses.embedding_penalties(jnp.array([[3.0, -4.0], [0.0, 0.0]]))
  np.testing.assert_allclose(l1, 3.5, rtol=1e-6)
  np.testing.assert_allclose(l2, 2.5, rtol=1e-5)


# ------------------------------------------------------------- R3M's trainer, transcribed in torch


def _r3m_trainer_reference(alle, lang, pred, perms, lang_mask, w):
  """R3M `Trainer.update`'s loss (r3m/trainer.py), transcribed: alle [B, 5, D] in R3M's order
  (e0, eg, es0, es1, es2); `pred` = its LanguageReward MLP; `perms` replaces its randperm calls
  in the order R3M makes them."""
  eps = 1e-8
  e0, eg, es0, es1, es2 = (alle[:, i] for i in range(5))
  flat = alle.reshape(-1, alle.shape[-1])
  full = w["l2"] * torch.linalg.norm(flat, ord=2, dim=-1).mean()
  full = full + w["l1"] * torch.linalg.norm(flat, ord=1, dim=-1).mean()

  def reward(a, b):
    return pred(torch.cat([a, b, lang], -1)).squeeze(-1)

  def sim(a, b):
    return -torch.linalg.norm(a - b, dim=-1)

  it = iter(perms)
  p1, p2, p3 = reward(e0, eg), reward(e0, es1), reward(e0, es2)
  n1, n2, n3 = [reward(e0, e0)], [reward(e0, es0)], [reward(e0, es1)]
  for _ in range(w["num_neg"]):
    i = next(it)
    n1.append(reward(e0[i], eg[i]))
    i = next(it)
    n2.append(reward(e0[i], es1[i]))
    i = next(it)
    n3.append(reward(e0[i], es2[i]))
  n1, n2, n3 = (torch.stack(n, -1) for n in (n1, n2, n3))

  def nce(p, n):
    return -torch.log(eps + torch.exp(p) / (eps + torch.exp(p) + torch.exp(n).sum(-1)))

  rew = ((nce(p1, n1) + nce(p2, n2) + nce(p3, n3)) / 3 * lang_mask).mean()
  s02, s12, s01 = sim(es2, es0), sim(es2, es1), sim(es1, es0)
  neg0, neg2 = [], []
  for _ in range(w["num_neg"]):
    neg0.append(sim(es0, es0[next(it)]))
    neg2.append(sim(es2, es2[next(it)]))
  neg0, neg2 = torch.stack(neg0, -1), torch.stack(neg2, -1)
  sm1 = -torch.log(
    eps + torch.exp(s12) / (eps + torch.exp(s02) + torch.exp(s12) + torch.exp(neg2).sum(-1))
  )
  sm2 = -torch.log(
    eps + torch.exp(s01) / (eps + torch.exp(s01) + torch.exp(s02) + torch.exp(neg0).sum(-1))
  )
  tcn = ((sm1 + sm2) / 2.0).mean()
  return float(full + w["lang"] * rew + w["tcn"] * tcn), float(rew), float(tcn)


def test_r3m_objective_matches_r3m_trainer_transcription():
  import ml_collections

  from vipro_jax.methods import r3m as r3m_method
  from vipro_jax.models.heads import ScoreMLP

  b, d, l_dim, hidden, m = 6, 8, 4, 16, 3
  rng = np.random.default_rng(0)
  # ours: (e0, es0, es1, es2, eg); R3M's batch: (e0, eg, es0, es1, es2)
  ours = rng.normal(size=(b, 5, d)).astype(np.float32)
  lang = rng.normal(size=(b, l_dim)).astype(np.float32)
  mask = np.array([1, 1, 0, 1, 1, 1], np.float32)
  head = ScoreMLP((hidden,) * 4)
  params = head.init(jax.random.key(0), ours[:, 0], ours[:, 1], lang)["params"]
  perms = [rng.permutation(b) for _ in range(5 * m)]  # R3M's call order: lang x3 per k, then tcn
  lang_perms = [perms[3 * k : 3 * k + 3] for k in range(m)]
  tcn_perms = [perms[3 * m + 2 * k : 3 * m + 2 * k + 2] for k in range(m)]
  neg_rows = np.stack(
    [
      np.stack([t[0] for t in tcn_perms]),  # TCN s0
      np.stack([t[1] for t in tcn_perms]),  # TCN s2
      np.stack([lp[0] for lp in lang_perms]),  # pair (g vs 0)
      np.stack([lp[1] for lp in lang_perms]),  # pair (s1 vs s0)
      np.stack([lp[2] for lp in lang_perms]),  # pair (s2 vs s1)
    ]
  )
  w = dict(tcn=1.0, lang=1.0, l1=1e-5, l2=1e-5, num_neg=m)
  config = ml_collections.ConfigDict(
    {"r3m": dict(tcn_weight=1.0, lang_weight=1.0, l1_weight=1e-5, l2_weight=1e-5)}
  )
  score = lambda a, c, lg: head.apply({"params": params}, a, c, lg)
  total, metrics = r3m_method.r3m_losses(
    jnp.asarray(ours),
    score,
    jnp.asarray(lang),
    jnp.asarray(neg_rows),
    config.r3m,
    jnp.asarray(mask),
  )
  # torch LanguageReward with the same weights (Linear weight = kernel.T)
  layers = []
  for i in range(5):
    name = f"fc{i}" if i < 4 else "out"
    lin = torch.nn.Linear(*np.asarray(params[name]["kernel"]).shape)
    lin.weight.data = torch.tensor(np.asarray(params[name]["kernel"]).T.copy())
    lin.bias.data = torch.tensor(np.asarray(params[name]["bias"]).copy())
    layers += [lin, torch.nn.ReLU()] if i < 4 else [lin]
  pred = torch.nn.Sequential(*layers).double()
  alle = torch.tensor(ours[:, [0, 4, 1, 2, 3]], dtype=torch.float64)
  seq = [p for lp in lang_perms for p in lp] + [p for tp in tcn_perms for p in tp]
  with torch.no_grad():
    want, want_rew, want_tcn = _r3m_trainer_reference(
      alle,
      torch.tensor(lang, dtype=torch.float64),
      pred,
      [torch.tensor(p) for p in seq],
      torch.tensor(mask, dtype=torch.float64),
      w,
    )
  np.testing.assert_allclose(float(metrics["loss_lang"]), want_rew, rtol=1e-5)
  np.testing.assert_allclose(float(metrics["loss_tcn"]), want_tcn, rtol=1e-5)
  np.testing.assert_allclose(float(total), want, rtol=1e-5)
  # Its score MLP has R3M's depth: four hidden Linear + ReLU, then one output.
  assert sorted(params) == ["fc0", "fc1", "fc2", "fc3", "out"]


def test_r3m_nce_is_stable_and_equals_the_plain_formula():
  pos = jnp.array([0.5, 200.0])
  negs = jnp.array([[0.0, -1.0], [199.0, 150.0]])
  got = np.asarray(losses.r3m_nce(pos, negs))
  assert np.all(np.isfinite(got))
  p, n = 0.5, np.array([0.0, -1.0])
  np.testing.assert_allclose(
    got[0], -np.log(1e-8 + np.exp(p) / (1e-8 + np.exp(p) + np.exp(n).sum())), rtol=1e-6
  )
  np.testing.assert_allclose(got[1], np.log1p(np.exp(-1.0) + np.exp(-50.0)), rtol=1e-5)


def test_pseudo_label_loss_masks_unlabelled_frames():
  rng = np.random.default_rng(1)
  logits = jnp.asarray(rng.normal(size=(2, 3, 5)).astype(np.float32))
  labels = jnp.array([[1, 4, 2], [0, 3, 3]])
  mask = jnp.array([[True, False, True], [True, True, False]])
  logp = np.asarray(jax.nn.log_softmax(logits, -1))
  want = -np.mean([logp[0, 0, 1], logp[0, 2, 2], logp[1, 0, 0], logp[1, 1, 3]])
  np.testing.assert_allclose(losses.pseudo_label_loss(logits, labels, mask), want, rtol=1e-6)
  # What sits in a masked slot (0 from the loader, or anything else) changes nothing.
  other = labels.at[0, 1].set(0).at[1, 2].set(4)
  np.testing.assert_allclose(losses.pseudo_label_loss(logits, other, mask), want, rtol=1e-6)
  # Per-clip labels and mask broadcast over the frames; a clip without label drops out.
  clip = losses.pseudo_label_loss(logits, jnp.array([2, 0]), jnp.array([False, True]))
  np.testing.assert_allclose(clip, -np.mean(logp[1, :, 0]), rtol=1e-6)
  # Soft targets with a mask; nothing labelled -> 0, not NaN.
  probs = jax.nn.one_hot(labels, 5)
  np.testing.assert_allclose(losses.pseudo_label_loss(logits, probs, mask), want, rtol=1e-6)
  assert float(losses.pseudo_label_loss(logits, labels, jnp.zeros((2, 3), bool))) == 0.0
  total, aux = losses.vipro_loss(
    logits, labels, jnp.zeros((2, 3, 3)), jnp.array([[0, 1, 2]] * 2), vs_mask=mask
  )
  np.testing.assert_allclose(total, want + 0.33 * math.log(3), rtol=1e-6)
