"""Residual fusion encoder: feature sizes per obs mode, Eq. (fusion) shortcut, shared encoder, augmentation."""

import functools
import re
import types

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rsdrl import agent_lib, augment, conv, networks
from rsdrl.config import Config
from rsdrl.cpu import jit_once

B, H, W, S = 3, 8, 8, 16


def make_obs(mode, key=jax.random.PRNGKey(0)):
  k1, k2 = jax.random.split(key)
  image = jax.random.randint(k1, (B, H, W, 4), 0, 256).astype(jnp.uint8)
  sensor = jax.random.normal(k2, (B, S))
  return {"fusion": {"image": image, "sensor": sensor}, "image": image, "sensor": sensor}[mode]


CONFIG = Config(block_channels=(4, 8), block_strides=(2, 2), hidden_sizes=(32, 32))


@pytest.mark.parametrize("mode,size", [("fusion", 116), ("image", 100), ("sensor", 16)])
def test_encoder_feature_sizes(mode, size):
  obs = make_obs(mode)
  enc = networks.FusionEncoder(obs_mode=mode, block_channels=(4, 8), block_strides=(2, 2))
  params = jit_once(enc.init)(jax.random.PRNGKey(1), obs)
  feats = jax.jit(enc.apply)(params, obs)
  assert feats.shape == (B, size)
  assert np.all(np.isfinite(feats))
  branches = set(params["params"])
  assert branches == {"fusion": {"image", "sensor"}, "image": {"image"}, "sensor": {"sensor"}}[mode]


@pytest.mark.parametrize("mode,size", [("fusion", 116), ("image", 100), ("sensor", 16)])
def test_q_and_actor_input_sizes(mode, size):
  nets = networks.make_networks(mode, 2, CONFIG, actor_out_size=4, num_critics=2)
  obs = make_obs(mode)
  cparams = jax.eval_shape(nets.critic_init, jax.random.PRNGKey(0), obs)  # shapes only
  aparams = jax.eval_shape(nets.actor_init, jax.random.PRNGKey(1), obs)
  assert nets.feature_size == size
  for i in range(2):
    # Q-network input: features + 2 actions (118 in fusion mode).
    assert cparams["params"][f"heads_{i}"]["hidden_0"]["kernel"].shape == (size + 2, 32)
  actor_mlp = [v for k, v in aparams["params"].items() if k.startswith("MLP")][0]
  assert actor_mlp["hidden_0"]["kernel"].shape == (size, 32)
  q = jax.eval_shape(nets.critic_apply, cparams, obs, jnp.zeros((B, 2)))
  assert q.shape == (B, 2)
  assert jax.eval_shape(nets.actor_apply, aparams, cparams, obs).shape == (B, 4)
  # Paper design: Q1, Q2 and the actor each have their own encoder.
  assert {"encoders_0", "encoders_1"} <= set(cparams["params"])
  assert any(k.startswith("FusionEncoder") for k in aparams["params"])


def _zero_residual(params, num_convs):
  params = jax.tree.map(lambda x: x, params)
  for i in range(num_convs):
    for leaf in ("kernel", "bias"):
      params["params"][f"conv_{i}"][leaf] = jnp.zeros_like(params["params"][f"conv_{i}"][leaf])
  return params


@pytest.mark.parametrize("num_convs", [2, 3])
def test_residual_block_zeroed_is_projection_shortcut(num_convs):
  x = jax.random.normal(jax.random.PRNGKey(0), (B, 8, 8, 4))
  conv = functools.partial(nn.Conv, padding="SAME")
  block = networks.ResidualBlock(features=6, conv=conv, act=nn.relu, strides=2, num_convs=num_convs)
  init = jit_once(block.init)(jax.random.PRNGKey(1), x)
  params = _zero_residual(init, num_convs)
  out = jax.jit(block.apply)(params, x)
  shortcut = nn.Conv(6, (1, 1), strides=(2, 2), padding="SAME").apply(
    {"params": params["params"]["shortcut"]}, x
  )
  assert out.shape == (B, 4, 4, 6)
  np.testing.assert_array_equal(out, shortcut)
  # And the residual path is not trivially zero at init.
  assert not np.allclose(jax.jit(block.apply)(init, x), shortcut)


def test_residual_block_identity_shortcut_when_shapes_match():
  x = jax.random.normal(jax.random.PRNGKey(0), (B, 8, 8, 6))
  conv = functools.partial(nn.Conv, padding="SAME")
  block = networks.ResidualBlock(features=6, conv=conv, act=nn.relu, strides=1)
  params = jit_once(block.init)(jax.random.PRNGKey(1), x)
  assert "shortcut" not in params["params"]
  np.testing.assert_array_equal(jax.jit(block.apply)(_zero_residual(params, 2), x), x)


def test_run_once_compile_gives_the_params_of_jit():
  """``jit_once`` (the CPU compiles run-once programs without LLVM's optimisations) computes
  what ``jax.jit`` computes up to float rounding (about 2% of the params differ, by up to 4 ulp:
  the truncated normal's arithmetic is contracted differently; the bound leaves room for other
  CPUs): the trainer's init uses it."""
  nets = networks.make_networks("sensor", 2, CONFIG, actor_out_size=4, num_critics=2)
  obs, key = make_obs("sensor"), jax.random.PRNGKey(3)
  once = jit_once(nets.critic_init)
  fast, plain = once(key, obs), jax.jit(nets.critic_init)(key, obs)
  jax.tree.map(lambda a, b: np.testing.assert_array_max_ulp(a, b, maxulp=8), fast, plain)
  assert once(jax.random.PRNGKey(4), obs) is not None  # the same signature: compiled once
  assert len(once._compiled) == (jax.default_backend() == "cpu")  # elsewhere: plain jax.jit
  # A committed argument goes to jax.jit (which reshards it) and compiles nothing here.
  once(jax.device_put(key, jax.devices()[0]), obs)
  assert len(once._compiled) == (jax.default_backend() == "cpu")
  with pytest.raises(ValueError, match="no static arguments"):
    jit_once(nets.critic_init, static_argnums=1)


def test_images_scaled_inside_network():
  img = jnp.full((1, 4, 4, 4), 255, jnp.uint8)
  np.testing.assert_allclose(networks.scale_image(img), 1.0)
  assert networks.scale_image(img).dtype == jnp.float32


def test_shared_encoder_actor_reads_stop_gradient_features():
  config = CONFIG.replace(shared_encoder=True)
  nets = networks.make_networks("fusion", 2, config, actor_out_size=4, num_critics=2)
  obs = make_obs("fusion")
  cparams = jit_once(nets.critic_init)(jax.random.PRNGKey(0), obs)
  aparams = jit_once(nets.actor_init)(jax.random.PRNGKey(1), obs)
  assert "encoders_0" in cparams["params"] and "encoders_1" not in cparams["params"]
  assert not any(k.startswith("FusionEncoder") for k in aparams["params"])
  grads = jax.jit(jax.grad(lambda c: nets.actor_apply(aparams, c, obs).sum()))(cparams)
  assert all(np.all(g == 0) for g in jax.tree.leaves(grads))
  # But the actor output does depend on the critic encoder's parameters.
  bumped = jax.tree.map(lambda x: x + 0.1, cparams)
  actor = jax.jit(nets.actor_apply)
  assert not np.allclose(actor(aparams, cparams, obs), actor(aparams, bumped, obs))


def test_random_shift_is_a_crop_of_the_padded_image():
  images = jax.random.randint(jax.random.PRNGKey(0), (8, 6, 6, 4), 0, 256).astype(jnp.uint8)
  out = augment.random_shift(jax.random.PRNGKey(1), images, pad=2)
  assert out.shape == images.shape and out.dtype == jnp.uint8
  padded = np.pad(np.asarray(images), ((0, 0), (2, 2), (2, 2), (0, 0)), mode="edge")
  shifted = 0
  for b in range(8):
    crops = [
      (i, j)
      for i in range(5)
      for j in range(5)
      if np.array_equal(padded[b, i : i + 6, j : j + 6], out[b])
    ]
    assert crops, f"image {b} is not a crop"
    shifted += (2, 2) not in crops
  assert shifted > 0
  sensor = jnp.ones((8, 16))
  aug = augment.augment_obs(jax.random.PRNGKey(2), {"image": images, "sensor": sensor}, "fusion")
  np.testing.assert_array_equal(aug["sensor"], sensor)


@pytest.mark.parametrize("shared", [False, True])
def test_fused_critic_ensemble_matches_per_critic_networks(shared):
  """The vmapped ensemble over stacked params gives each critic's Q of the per-critic layout."""
  config = CONFIG.replace(shared_encoder=shared)
  obs, action = make_obs("fusion"), jax.random.uniform(jax.random.PRNGKey(5), (B, 2))
  plain = networks.make_networks("fusion", 2, config, 4, 2, fused_critics=False)
  fused = networks.make_networks("fusion", 2, config, 4, 2, fused_critics=True)
  params = jit_once(plain.critic_init)(jax.random.PRNGKey(0), obs)
  stacked = networks.stack_critic_params(params, 2, shared)
  # The fused init has the same layout as the stacked per-critic params.
  init = jax.eval_shape(fused.critic_init, jax.random.PRNGKey(0), obs)
  assert jax.tree.structure(init) == jax.tree.structure(stacked)
  assert jax.tree.map(lambda x: x.shape, init) == jax.tree.map(lambda x: x.shape, stacked)

  @jax.jit
  def both(params, stacked):
    q_fused = fused.critic_apply(stacked, obs, action)
    q_split = fused.critic_heads(stacked, fused.critic_features(stacked, obs), action)
    q_plain_split = plain.critic_heads(params, plain.critic_features(params, obs), action)
    return (
      plain.critic_apply(params, obs, action),
      q_fused,
      q_split,
      q_plain_split,
      (
        plain.encode(params, obs),
        fused.encode(stacked, obs),
      ),
    )

  q_plain, q_fused, q_split, q_plain_split, (e_plain, e_fused) = both(params, stacked)
  assert q_fused.shape == (B, 2)
  np.testing.assert_allclose(q_fused, q_plain, rtol=1e-5, atol=1e-6)
  np.testing.assert_allclose(q_split, q_plain, rtol=1e-5, atol=1e-6)
  np.testing.assert_allclose(q_plain_split, q_plain, rtol=1e-6, atol=1e-7)
  np.testing.assert_allclose(e_fused, e_plain, rtol=1e-5, atol=1e-6)
  assert not np.allclose(q_plain[:, 0], q_plain[:, 1])  # two distinct critics


def test_bf16_compute_keeps_float32_params_and_is_close_to_float32():
  obs, action = make_obs("fusion"), jax.random.uniform(jax.random.PRNGKey(5), (B, 2))
  f32 = networks.make_networks("fusion", 2, CONFIG, 4, 2, dtype="float32", fused_critics=True)
  bf16 = networks.make_networks("fusion", 2, CONFIG, 4, 2, dtype="bfloat16", fused_critics=True)
  cparams = jit_once(f32.critic_init)(jax.random.PRNGKey(0), obs)
  aparams = jit_once(f32.actor_init)(jax.random.PRNGKey(1), obs)
  # Same params (bf16 init gives the same float32 tree); only the arithmetic differs.
  assert jax.tree.map(lambda x: (x.shape, x.dtype), cparams) == jax.tree.map(
    lambda x: (x.shape, x.dtype), jax.eval_shape(bf16.critic_init, jax.random.PRNGKey(0), obs)
  )
  assert all(x.dtype == jnp.float32 for x in jax.tree.leaves(cparams))

  @jax.jit
  def outputs(cparams, aparams):
    return [
      (n.critic_apply(cparams, obs, action), n.actor_apply(aparams, cparams, obs))
      for n in (f32, bf16)
    ]

  (q32, a32), (q16, a16) = outputs(cparams, aparams)
  assert q16.dtype == jnp.float32 and a16.dtype == jnp.float32  # output layers stay float32
  for lo, hi in ((q16, q32), (a16, a32)):
    rel = np.linalg.norm(np.asarray(lo) - np.asarray(hi)) / np.linalg.norm(np.asarray(hi))
    assert 0 < rel < 3e-2, rel


def _conv_pair(features, kernel, strides, dtype, impl="patches", **kw):
  """The flax conv and its ``conv_impl=impl`` twin, same settings."""
  kw = dict(padding="SAME", dtype=dtype, param_dtype=jnp.float32) | kw
  return (
    nn.Conv(features, kernel, strides=strides, **kw),
    conv.conv_module(impl)(features, kernel, strides=strides, **kw),
  )


def _assert_same_tree(a, b):
  assert jax.tree.structure(a) == jax.tree.structure(b)
  for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
    assert x.shape == y.shape and x.dtype == y.dtype
    np.testing.assert_array_equal(x, y)


def _assert_close(a, b, dtype):
  """Leaf by leaf; bf16 outputs are rounded to 8 bits, so they may differ by an ulp or two."""
  tol = dict(rtol=2e-2, atol=2e-2) if dtype == jnp.bfloat16 else dict(rtol=1e-5, atol=1e-5)
  assert jax.tree.structure(a) == jax.tree.structure(b)
  for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
    assert x.shape == y.shape and x.dtype == y.dtype
    np.testing.assert_allclose(np.asarray(x, np.float32), np.asarray(y, np.float32), **tol)


def _outputs_and_grads(mods, params, x, cot):
  """Each module's output and the grads of ``sum(output * cot)`` w.r.t. params and input."""

  def run(mod, params, x):
    out, vjp = jax.vjp(mod.apply, params, x)
    return out, vjp(cot.astype(out.dtype))

  return jax.jit(lambda p, x: [run(m, p, x) for m in mods])(params, x)


@pytest.mark.parametrize("impl", ["patches", "rows"])
@pytest.mark.parametrize("dtype", [jnp.float32, jnp.bfloat16])
@pytest.mark.parametrize("size", [7, 8])
@pytest.mark.parametrize("kernel,strides", [((3, 3), 1), ((3, 3), 2), ((1, 1), 2)])
def test_conv_patches_matches_flax_conv_forward_and_backward(kernel, strides, size, dtype, impl):
  mods = _conv_pair(5, kernel, strides, dtype, impl)
  x = jax.random.normal(jax.random.PRNGKey(0), (2, size, size, 6))  # 6 -> 5: the rows path
  params = mods[0].init(jax.random.PRNGKey(1), x)
  # A drop-in: the same param names, shapes and initial values for the same key.
  _assert_same_tree(mods[1].init(jax.random.PRNGKey(1), x), params)
  cot = jax.random.normal(jax.random.PRNGKey(2), jax.eval_shape(mods[0].apply, params, x).shape)
  (out_lax, grads_lax), (out_patches, grads_patches) = _outputs_and_grads(mods, params, x, cot)
  _assert_close(out_patches, out_lax, dtype)
  _assert_close(grads_patches, grads_lax, dtype)  # kernel, bias and input


@pytest.mark.parametrize("impl,strides", [("patches", (2, 1)), ("rows", (1, 2))])
@pytest.mark.parametrize("padding,dilation", [("VALID", 1), ("SAME", 2), (((2, 0), (1, 3)), 1)])
def test_conv_patches_matches_flax_conv_other_paddings(padding, dilation, impl, strides):
  mods = _conv_pair(
    4, (3, 2), strides, jnp.float32, impl, padding=padding, kernel_dilation=dilation
  )
  x = jax.random.normal(jax.random.PRNGKey(0), (2, 9, 6, 5))
  params = mods[0].init(jax.random.PRNGKey(1), x)
  out_lax, out_patches = jax.jit(lambda p: [m.apply(p, x) for m in mods])(params)
  _assert_close(out_patches, out_lax, jnp.float32)


def test_rows_conv_slices_along_the_width_only():
  """A 3x3 conv of row stride 1 that does not widen: three slices concatenated (patches: nine);
  one that widens, or of row stride 2, is the patches conv."""

  def concatenated(fn, x, k):
    text = jax.jit(fn).lower(x, k).as_text()
    return [op.count("%") for op in re.findall(r"stablehlo\.concatenate.*", text)]

  def rows(stride):
    return lambda x, k: conv.conv_rows(x, k, stride, "SAME", dimension_numbers=NHWC)

  def patches(x, k):
    return conv.conv_patches(x, k, (1, 1), "SAME", dimension_numbers=NHWC)

  x, k = jnp.zeros((2, 8, 8, 4)), jnp.zeros((3, 3, 4, 4))
  assert concatenated(rows((1, 1)), x, k) == [3] and concatenated(patches, x, k) == [9]
  assert concatenated(rows((2, 2)), x, k) == [9]
  assert concatenated(rows((1, 1)), x, jnp.zeros((3, 3, 4, 5))) == [9]


def test_conv_patches_rejects_what_it_does_not_compute():
  x, k = jnp.zeros((1, 4, 4, 2)), jnp.zeros((3, 3, 2, 2))
  with pytest.raises(ValueError, match="feature_group_count"):
    conv.conv_patches(x, k[:, :, :1], (1, 1), "SAME", None, None, ("NHWC", "HWIO", "NHWC"), 2)
  with pytest.raises(ValueError, match="NHWC"):
    conv.conv_patches(x, k, (1, 1), "SAME", dimension_numbers=("NCHW", "OIHW", "NCHW"))
  with pytest.raises(ValueError, match="valid choices: lax, patches"):
    conv.conv_module("cudnn")


NHWC = ("NHWC", "HWIO", "NHWC")


def _stablehlo_convs(fn, *args):
  """Each convolution of ``fn``'s lowered StableHLO as (feature_group_count, batch_group_count)."""
  text = jax.jit(fn).lower(*args).as_text()
  ops = re.findall(r"stablehlo\.convolution.*", text)
  groups = [
    tuple(
      int(re.search(f"{g} = (\\d+)", op).group(1))
      for g in ("feature_group_count", "batch_group_count")
    )
    for op in ops
  ]
  return groups, text


@pytest.mark.parametrize("impl,strides", [("patches", 2), ("rows", 1)])
@pytest.mark.parametrize("dtype", [jnp.float32, jnp.bfloat16])
def test_vmapped_patches_conv_over_seeds_is_a_batched_matmul(dtype, impl, strides):
  """Over 3 seeds' params (jax.vmap, as the trainer runs seeds): the vmapped flax conv's values
  and grads, with no grouped convolution in the lowered program, forward or backward."""
  seeds = 3
  mods = _conv_pair(6, (3, 3), strides, dtype, impl)
  x = jax.random.normal(jax.random.PRNGKey(0), (seeds, 2, 7, 7, 6))
  params = jax.vmap(mods[0].init)(jax.random.split(jax.random.PRNGKey(1), seeds), x)
  out_shape = jax.eval_shape(jax.vmap(mods[0].apply), params, x).shape
  cot = jax.random.normal(jax.random.PRNGKey(2), out_shape)

  def vmapped(mod):
    def run(params, x, cot):
      out, vjp = jax.vjp(mod.apply, params, x)
      return out, vjp(cot.astype(out.dtype))

    return jax.vmap(run)

  (out_lax, grads_lax), (out_patches, grads_patches) = jax.jit(
    lambda p, x, c: [vmapped(m)(p, x, c) for m in mods]
  )(params, x, cot)
  _assert_close(out_patches, out_lax, dtype)
  _assert_close(grads_patches, grads_lax, dtype)
  lax_groups, _ = _stablehlo_convs(vmapped(mods[0]), params, x, cot)
  assert lax_groups and all(g == (seeds, 1) for g in lax_groups)  # what the check detects
  groups, text = _stablehlo_convs(vmapped(mods[1]), params, x, cot)
  assert not any(f > 1 or b > 1 for f, b in groups)
  assert not groups  # no convolution at all: slices, pads and dot_generals
  dots = re.findall(r"stablehlo\.dot_general.*", text)
  assert dots and all("batching_dims = [0] x [0]" in d for d in dots)


@pytest.mark.parametrize("dtype", ["float32", "bfloat16"])
@pytest.mark.parametrize("mode", ["fusion", "image"])
def test_encoder_conv_impl_patches_gives_the_flax_conv_features(mode, dtype):
  obs = make_obs(mode)
  encoders = [
    networks.FusionEncoder(
      obs_mode=mode, block_channels=(4, 8), block_strides=(2, 2), dtype=dtype, conv_impl=impl
    )
    for impl in ("lax", "patches", "rows")
  ]
  params = jit_once(encoders[0].init)(jax.random.PRNGKey(1), obs)
  _assert_same_tree(jit_once(encoders[1].init)(jax.random.PRNGKey(1), obs), params)
  _assert_same_tree(jit_once(encoders[2].init)(jax.random.PRNGKey(1), obs), params)
  f_lax, f_patches, f_rows = jax.jit(lambda p: [e.apply(p, obs) for e in encoders])(params)
  _assert_close(f_patches, f_lax, jnp.dtype(dtype))
  _assert_close(f_rows, f_lax, jnp.dtype(dtype))


def test_conv_impl_is_a_checked_config_key():
  config = CONFIG.replace(conv_impl="patches")
  obs, action = make_obs("fusion"), jax.random.uniform(jax.random.PRNGKey(5), (B, 2))
  nets = [networks.make_networks("fusion", 2, c, 4, 2) for c in (CONFIG, config)]
  params = jit_once(nets[0].critic_init)(jax.random.PRNGKey(0), obs)
  q_lax, q_patches = jax.jit(lambda p: [n.critic_apply(p, obs, action) for n in nets])(params)
  np.testing.assert_allclose(q_patches, q_lax, rtol=1e-5, atol=1e-5)
  with pytest.raises(ValueError, match="valid choices: lax, patches"):
    CONFIG.replace(conv_impl="cudnn")
  with pytest.raises(ValueError, match="valid choices: lax, patches"):
    networks.make_networks("fusion", 2, CONFIG, 4, 2, conv_impl="cudnn")
  with pytest.raises(ValueError, match="'conv_impl' must be one of lax, patches"):
    agent_lib.learner_options(types.SimpleNamespace(conv_impl="cudnn"))
  assert agent_lib.learner_options(config).conv_impl == "patches"
