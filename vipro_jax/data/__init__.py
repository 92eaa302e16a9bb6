"""Data: record schema + shard I/O (records), grain loaders (loaders), narration embeddings (text),
synthetic Ego4D for tests (fake_ego4d). Builders live in data_prep/.

    from vipro_jax.data import frame_loader, clip_loader, r3m_loader
"""

from vipro_jax.data.loaders import clip_loader, frame_loader, load_pseudo_labels, r3m_loader

__all__ = ["clip_loader", "frame_loader", "load_pseudo_labels", "r3m_loader"]
