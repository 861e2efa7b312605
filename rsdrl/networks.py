"""Residual sensor-fusion encoder and the actor / critic heads (paper Sec. "Sensor Data Fusion").

The image branch is a stack of residual blocks, each computing Eq. (fusion)

    features = F_W(image) + W_s image

with F_W a few convolutions and W_s a strided 1x1 convolution (the projection shortcut, used
whenever the block changes the spatial size or the channel count), followed by a Dense layer to
``image_features`` (100). The sensor branch is one Dense layer to ``sensor_features`` (16). The
two are concatenated (116 features); a Q-network appends the 2 actions (118 inputs) and maps
them through an MLP to a scalar; the actor maps the features through an MLP to the parameters
of its action distribution. With ``obs="image"`` / ``"sensor"`` only that branch exists; the
rest of each network is unchanged.

Per the paper's design each of Q1, Q2 and the actor has its own encoder. With
``shared_encoder`` the critics share one and the actor reads its features through
``stop_gradient`` (the SAC-AE / DrQ arrangement).

Speed options (``rsdrl.agent_lib.LearnerOptions``), none of which changes the function computed:

* ``compute_dtype="bfloat16"``: convs and dense layers compute in bf16 with float32 params;
  LayerNorm, the output layer of each head and everything after it stay float32 (a bf16 Q of
  magnitude 100 would be off by up to 0.5).
* ``fused_critics``: the critics are one ensemble, ``jax.vmap`` over stacked params (leading
  axis ``num_critics``): one batched conv stack instead of ``num_critics`` of them. Its params
  are ``{"params": {"encoder": ..., "heads": ...}}``; ``stack_critic_params`` maps the per-critic
  layout onto it, and the two give the same Q.
* ``conv_impl="patches"``: each conv is ``conv_patches`` (strided slices of the padded input
  and one ``dot_general`` with the kernel) instead of ``lax.conv_general_dilated``; the same
  ``nn.Conv`` module and params. Under ``jax.vmap`` over seeds (or the fused critics) the
  kernel's batch axis is a dot batch dimension, a batched GEMM, where a vmapped conv is a
  grouped convolution (``feature_group_count`` = the vmapped size).
* ``conv_impl="rows"``: ``conv_rows``, patches whose slices run along the width only (a third
  of the copies of a 3x3 conv's input) for the convs of row stride 1, ``conv_patches`` for the
  others; batched over seeds as ``patches`` is.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
from brax.training import distribution

from rsdrl.conv import conv_module

ModuleDef = Any


def scale_image(image: jax.Array, dtype=jnp.float32) -> jax.Array:
  """uint8 (..., H, W, C) in [0, 255] -> ``dtype`` in [0, 1] (integers to 255 are exact in bf16;
  XLA fuses the cast into the first conv's input)."""
  return image.astype(dtype) / jnp.asarray(255.0, dtype)


class ResidualBlock(nn.Module):
  """``F_W(x) + W_s x`` (Eq. fusion). ``W_s`` is a 1x1 conv with the block's stride when the
  shape changes, else the identity. No activation after the sum, so the block is exactly Eq.
  (fusion); nonlinearity lives inside ``F_W``."""

  features: int
  conv: ModuleDef
  act: Callable
  norm: ModuleDef | None = None
  strides: int = 1
  num_convs: int = 2

  @nn.compact
  def __call__(self, x):
    norm = self.norm or (lambda name: lambda y: y)
    y = x
    for i in range(self.num_convs):
      y = self.conv(
        self.features, (3, 3), strides=(self.strides,) * 2 if i == 0 else (1, 1), name=f"conv_{i}"
      )(y)
      y = norm(name=f"norm_{i}")(y)
      if i < self.num_convs - 1:
        y = self.act(y)
    if x.shape[-1] != self.features or self.strides != 1:
      shortcut = self.conv(self.features, (1, 1), strides=(self.strides,) * 2, name="shortcut")(x)
    else:
      shortcut = x
    return y + shortcut


class ImageEncoder(nn.Module):
  """Residual blocks -> flatten -> Dense(features) -> LayerNorm -> tanh."""

  block_channels: Sequence[int] = (32, 64)
  block_strides: Sequence[int] = (2, 2)
  convs_per_block: int = 2
  features: int = 100
  act: Callable = nn.relu
  block: ModuleDef = ResidualBlock
  dtype: Any = jnp.float32  # compute dtype of the convs and the dense layer
  conv_impl: str = "lax"  # ``conv_module``'s choice

  @nn.compact
  def __call__(self, image):
    x = scale_image(image, self.dtype)
    conv = functools.partial(
      conv_module(self.conv_impl), padding="SAME", dtype=self.dtype, param_dtype=jnp.float32
    )
    for i, (channels, stride) in enumerate(zip(self.block_channels, self.block_strides)):
      x = self.block(
        channels,
        conv=conv,
        act=self.act,
        strides=stride,
        num_convs=self.convs_per_block,
        name=f"block_{i}",
      )(x)
    x = self.act(x)
    x = x.reshape(x.shape[:-3] + (-1,))
    x = nn.Dense(self.features, dtype=self.dtype, name="dense")(x)
    # LayerNorm + tanh bounds the image features as in SAC-AE/DrQ, so they cannot swamp the
    # 16 sensor features in the concatenation. Float32 whatever the compute dtype.
    return jnp.tanh(nn.LayerNorm(name="norm")(x.astype(jnp.float32)))


class FusionEncoder(nn.Module):
  """Two-branch encoder; ``obs_mode`` picks which branches exist."""

  obs_mode: str = "fusion"
  image_features: int = 100
  sensor_features: int = 16
  block_channels: Sequence[int] = (32, 64)
  block_strides: Sequence[int] = (2, 2)
  convs_per_block: int = 2
  act: Callable = nn.relu
  dtype: Any = jnp.float32
  conv_impl: str = "lax"

  @nn.compact
  def __call__(self, obs):
    if self.obs_mode == "fusion":
      image, sensor = obs["image"], obs["sensor"]
    elif self.obs_mode == "image":
      image, sensor = obs, None
    elif self.obs_mode == "sensor":
      image, sensor = None, obs
    else:
      raise ValueError(f"unknown obs mode {self.obs_mode!r}")
    parts = []
    if image is not None:
      parts.append(
        ImageEncoder(
          self.block_channels,
          self.block_strides,
          self.convs_per_block,
          self.image_features,
          self.act,
          dtype=self.dtype,
          conv_impl=self.conv_impl,
          name="image",
        )(image)
      )
    if sensor is not None:
      dense = nn.Dense(self.sensor_features, dtype=self.dtype, name="sensor")
      parts.append(nn.elu(dense(sensor.astype(jnp.float32))).astype(jnp.float32))
    return jnp.concatenate(parts, axis=-1)


class MLP(nn.Module):
  """Hidden layers in ``dtype``; the output layer always in float32."""

  hidden_sizes: Sequence[int]
  out_size: int
  act: Callable = nn.relu
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, x):
    for i, h in enumerate(self.hidden_sizes):
      x = self.act(nn.Dense(h, dtype=self.dtype, name=f"hidden_{i}")(x))
    return nn.Dense(self.out_size, dtype=jnp.float32, name="out")(x.astype(jnp.float32))


class Critic(nn.Module):
  """``num_critics`` Q-networks ``Q_i(s, a)`` -> (..., num_critics)."""

  encoder: Callable[[], nn.Module]
  hidden_sizes: Sequence[int]
  num_critics: int = 2
  shared_encoder: bool = False
  dtype: Any = jnp.float32

  def setup(self):
    n_enc = 1 if self.shared_encoder else self.num_critics
    self.encoders = [self.encoder() for _ in range(n_enc)]
    self.heads = [MLP(self.hidden_sizes, 1, dtype=self.dtype) for _ in range(self.num_critics)]

  def encode(self, obs):
    """Features of the (first) critic encoder; what a shared-encoder actor reads."""
    return self.encoders[0](obs)

  def features(self, obs):
    """(n_encoders, B, F): each encoder's features of ``obs``."""
    return jnp.stack([enc(obs) for enc in self.encoders])

  def heads_q(self, feats, action):
    """(B, num_critics) from ``features``' output."""
    qs = [
      head(jnp.concatenate([feats[0 if self.shared_encoder else i], action], axis=-1))[..., 0]
      for i, head in enumerate(self.heads)
    ]
    return jnp.stack(qs, axis=-1)

  def __call__(self, obs, action):
    return self.heads_q(self.features(obs), action)


class Actor(nn.Module):
  """Encoder (own, or the critic's features passed in) -> MLP -> ``out_size`` parameters."""

  encoder: Callable[[], nn.Module]
  hidden_sizes: Sequence[int]
  out_size: int
  own_encoder: bool = True
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, obs_or_features):
    x = self.encoder()(obs_or_features) if self.own_encoder else obs_or_features
    return MLP(self.hidden_sizes, self.out_size, dtype=self.dtype)(x)


class Networks(NamedTuple):
  """Pure functions over parameters. ``actor_apply(actor_params, critic_params, obs)`` ignores
  ``critic_params`` unless the encoder is shared (then it reads the critic encoder's features
  through ``stop_gradient``). ``critic_features`` and ``critic_heads`` split ``critic_apply`` in
  two: ``critic_heads(p, critic_features(p, obs), a) == critic_apply(p, obs, a)``, so features
  computed once can serve several actions."""

  actor_init: Callable
  actor_apply: Callable
  critic_init: Callable
  critic_apply: Callable  # (critic_params, obs, action) -> (B, num_critics)
  encode: Callable  # (critic_params, obs) -> features of the critic encoder
  feature_size: int
  critic_features: Callable = None  # (critic_params, obs) -> (n_encoders, B, F)
  critic_heads: Callable = None  # (critic_params, features, action) -> (B, num_critics)
  num_critics: int = 2
  fused_critics: bool = False


def stack_critic_params(params, num_critics: int, shared_encoder: bool = False):
  """Per-critic layout (``encoders_i``, ``heads_i`` of ``Critic``) -> the fused ensemble's
  ``{"encoder": stacked, "heads": stacked}`` (leading axis ``num_critics``)."""
  p = params["params"]
  stack = lambda trees: jax.tree.map(lambda *xs: jnp.stack(xs), *trees)
  n_enc = 1 if shared_encoder else num_critics
  encoder = stack([p[f"encoders_{i}"] for i in range(n_enc)])
  if shared_encoder:
    encoder = jax.tree.map(lambda x: x[0], encoder)
  return {
    "params": {"encoder": encoder, "heads": stack([p[f"heads_{i}"] for i in range(num_critics)])}
  }


def _fused_critic_fns(encoder, hidden, dtype, shared, num_critics, feature_size, action_size):
  """(init, apply, features, heads, encode) of the critics as one ensemble over stacked params."""
  enc_mod, head_mod = encoder(), MLP(hidden, 1, dtype=dtype)
  n_enc = 1 if shared else num_critics

  def critic_init(key, obs):
    k_enc, k_head = jax.random.split(key)
    if shared:
      enc_p = enc_mod.init(k_enc, obs)["params"]
    else:
      enc_p = jax.vmap(enc_mod.init, in_axes=(0, None))(jax.random.split(k_enc, n_enc), obs)
      enc_p = enc_p["params"]
    x = jnp.zeros(jax.tree.leaves(obs)[0].shape[:1] + (feature_size + action_size,))
    head_p = jax.vmap(head_mod.init, in_axes=(0, None))(jax.random.split(k_head, num_critics), x)
    return {"params": {"encoder": enc_p, "heads": head_p["params"]}}

  def critic_features(params, obs):
    enc_p = params["params"]["encoder"]
    if shared:
      return enc_mod.apply({"params": enc_p}, obs)[None]
    return jax.vmap(lambda p: enc_mod.apply({"params": p}, obs))(enc_p)

  def critic_heads(params, feats, action):
    feats = jnp.broadcast_to(feats, (num_critics,) + feats.shape[1:])
    action = jnp.broadcast_to(action, (num_critics,) + action.shape)
    x = jnp.concatenate([feats, action.astype(feats.dtype)], axis=-1)
    q = jax.vmap(lambda p, x: head_mod.apply({"params": p}, x))(params["params"]["heads"], x)
    return jnp.moveaxis(q[..., 0], 0, -1)

  def critic_apply(params, obs, action):
    return critic_heads(params, critic_features(params, obs), action)

  def encode(critic_params, obs):
    return critic_features(critic_params, obs)[0]

  return critic_init, critic_apply, critic_features, critic_heads, encode


def _separate_critic_fns(encoder, hidden, dtype, shared, num_critics, action_size):
  """(init, apply, features, heads, encode) of ``num_critics`` flax critics (``Critic``)."""
  critic = Critic(encoder, hidden, num_critics, shared, dtype=dtype)

  def critic_init(key, obs):
    action = jnp.zeros(jax.tree.leaves(obs)[0].shape[:1] + (action_size,), jnp.float32)
    return critic.init(key, obs, action)

  def critic_apply(params, obs, action):
    return critic.apply(params, obs, action)

  def critic_features(params, obs):
    return critic.apply(params, obs, method=Critic.features)

  def critic_heads(params, feats, action):
    return critic.apply(params, feats, action, method=Critic.heads_q)

  def encode(critic_params, obs):
    return critic.apply(critic_params, obs, method=Critic.encode)

  return critic_init, critic_apply, critic_features, critic_heads, encode


def make_networks(
  obs_mode: str,
  action_size: int,
  config,
  actor_out_size: int,
  num_critics: int,
  dtype: Any = None,
  fused_critics: bool | None = None,
  conv_impl: str | None = None,
) -> Networks:
  """Builds the encoder, critic and actor from ``config`` (a ``rsdrl.config.Config``).
  ``dtype`` / ``fused_critics`` / ``conv_impl`` default to the config's ``compute_dtype`` /
  ``fused_critics`` / ``conv_impl``."""
  if dtype is None:
    dtype = getattr(config, "compute_dtype", "float32")
  dtype = jnp.dtype(dtype)
  if fused_critics is None:
    fused_critics = bool(getattr(config, "fused_critics", False))
  if conv_impl is None:
    conv_impl = getattr(config, "conv_impl", "lax")
  conv_module(conv_impl)  # checks the name before anything is traced
  encoder = functools.partial(
    FusionEncoder,
    obs_mode=obs_mode,
    image_features=config.image_features,
    sensor_features=config.sensor_features,
    block_channels=tuple(config.block_channels),
    block_strides=tuple(config.block_strides),
    convs_per_block=config.convs_per_block,
    dtype=dtype,
    conv_impl=conv_impl,
  )
  hidden = tuple(config.hidden_sizes)
  shared = config.shared_encoder
  actor = Actor(encoder, hidden, actor_out_size, own_encoder=not shared, dtype=dtype)
  feature_size = {
    "fusion": config.image_features + config.sensor_features,
    "image": config.image_features,
    "sensor": config.sensor_features,
  }[obs_mode]

  if fused_critics:
    fns = _fused_critic_fns(encoder, hidden, dtype, shared, num_critics, feature_size, action_size)
  else:
    fns = _separate_critic_fns(encoder, hidden, dtype, shared, num_critics, action_size)
  critic_init, critic_apply, critic_features, critic_heads, encode = fns

  def actor_init(key, obs):
    x = obs if not shared else jnp.zeros(jax.tree.leaves(obs)[0].shape[:1] + (feature_size,))
    return actor.init(key, x)

  def actor_apply(actor_params, critic_params, obs):
    if shared:
      return actor.apply(actor_params, jax.lax.stop_gradient(encode(critic_params, obs)))
    return actor.apply(actor_params, obs)

  return Networks(
    actor_init,
    actor_apply,
    critic_init,
    critic_apply,
    encode,
    feature_size,
    critic_features,
    critic_heads,
    num_critics,
    fused_critics,
  )


def tanh_gaussian(action_size: int) -> distribution.NormalTanhDistribution:
  """brax's tanh-squashed Gaussian; its parameters are (loc, pre-softplus scale)."""
  return distribution.NormalTanhDistribution(event_size=action_size)
