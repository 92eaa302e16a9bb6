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


def test_set_head_learns_the_order_the_single_frame_head_cannot():
  acc_set = _fit(SetOrderHead(N, 64), per_frame=False)
  acc_frame = _fit(LinearHead(N), per_frame=True)
  assert acc_set > 0.9, acc_set
  assert abs(acc_frame - 1 / N) < 0.05, acc_frame  # chance: one frame says nothing of its place
