"""DrQ's image augmentation (Kostrikov et al., 2020): a random shift of each image in a batch."""

from __future__ import annotations

import jax
import jax.numpy as jnp


def random_shift(key: jax.Array, images: jax.Array, pad: int = 4) -> jax.Array:
  """DrQ augmentation: replicate-pad by ``pad`` and crop back at a random offset per image.

  images: (B, H, W, C), any dtype (applied to the uint8 batch before scaling)."""
  b, h, w, _ = images.shape
  padded = jnp.pad(images, ((0, 0), (pad, pad), (pad, pad), (0, 0)), mode="edge")
  offsets = jax.random.randint(key, (b, 2), 0, 2 * pad + 1)

  def crop(img, off):
    return jax.lax.dynamic_slice(img, (off[0], off[1], 0), (h, w, img.shape[-1]))

  return jax.vmap(crop)(padded, offsets)


def augment_obs(key: jax.Array, obs, obs_mode: str):
  """Applies ``random_shift`` to the image part of a batch of observations."""
  if obs_mode == "fusion":
    return {**obs, "image": random_shift(key, obs["image"])}
  if obs_mode == "image":
    return random_shift(key, obs)
  return obs
