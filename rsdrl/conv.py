"""Convolutions for the image encoder: ``conv_patches``, a conv as strided slices of the padded
input and one ``dot_general`` with the kernel (under ``jax.vmap`` over seeds a batched GEMM,
where a vmapped ``lax.conv_general_dilated`` is a grouped convolution); ``conv_rows``, the same
with slices along the width only for convs of row stride 1 that do not widen; and
``conv_module``, ``nn.Conv`` with any of them."""

from __future__ import annotations

import functools
import itertools
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from rsdrl.config import CONV_IMPLS

ModuleDef = Any


def _channels_last(ndim: int) -> jax.lax.ConvDimensionNumbers:
  """Dimension numbers of ``nn.Conv``: NHWC input and output, HWIO kernel (any spatial rank)."""
  spatial = tuple(range(1, ndim - 1))
  return jax.lax.ConvDimensionNumbers(
    (0, ndim - 1) + spatial, (ndim - 1, ndim - 2) + tuple(range(ndim - 2)), (0, ndim - 1) + spatial
  )


def _padded(lhs, rhs, strides, padding, lhs_dilation, rhs_dilation, dn, groups, batch_groups):
  """The checks both convs share, then (window, kernel dilation, strides, the padded input,
  the output's spatial shape)."""
  nd = lhs.ndim - 2
  dn = jax.lax.conv_dimension_numbers(lhs.shape, rhs.shape, dn)
  if dn != _channels_last(lhs.ndim):
    raise ValueError(f"conv_patches / conv_rows need NHWC / HWIO dimension numbers, got {dn}")
  if groups != 1 or batch_groups != 1:
    raise ValueError(
      "conv_patches / conv_rows support feature_group_count = batch_group_count = 1 only"
    )
  if any(d != 1 for d in lhs_dilation or ()):
    raise ValueError(f"conv_patches / conv_rows do not support lhs_dilation, got {lhs_dilation}")
  window = rhs.shape[:nd]
  dilation = tuple(rhs_dilation or (1,) * nd)
  strides = tuple(strides)
  span = tuple((k - 1) * d + 1 for k, d in zip(window, dilation))
  if isinstance(padding, str):
    padding = jax.lax.padtype_to_pads(lhs.shape[1:-1], span, strides, padding)
  x = jax.lax.pad(
    lhs, jnp.zeros((), lhs.dtype), [(0, 0, 0)] + [(lo, hi, 0) for lo, hi in padding] + [(0, 0, 0)]
  )
  out = tuple((n - s) // st + 1 for n, s, st in zip(x.shape[1:-1], span, strides))
  return window, dilation, strides, x, out


def _window_slices(x, window, dilation, strides, out, axes):
  """The strided slices of the padded ``x`` for every kernel offset along ``axes`` (its spatial
  axes; the others whole), concatenated on the channel axis in the kernel's row-major order."""
  nd = x.ndim - 2
  slices = []
  for offset in itertools.product(*(range(window[a]) for a in axes)):
    start, limit, step = [0] * nd, list(x.shape[1:-1]), [1] * nd
    for a, i in zip(axes, offset):
      start[a] = i * dilation[a]
      limit[a] = start[a] + (out[a] - 1) * strides[a] + 1
      step[a] = strides[a]
    slices.append(
      jax.lax.slice(x, (0, *start, 0), (x.shape[0], *limit, x.shape[-1]), (1, *step, 1))
    )
  return slices[0] if len(slices) == 1 else jnp.concatenate(slices, axis=-1)


def conv_patches(
  lhs,
  rhs,
  window_strides,
  padding,
  lhs_dilation=None,
  rhs_dilation=None,
  dimension_numbers=None,
  feature_group_count=1,
  batch_group_count=1,
  precision=None,
  preferred_element_type=None,
):
  """``lax.conv_general_dilated`` for channels-last operands as im2col: the padded input's
  strided window slices, concatenated on the channel axis, times the kernel reshaped to
  (window * in, out) in one ``dot_general``. No convolution op, forward or backward, so under
  ``vmap`` over the kernel the batch axis is a dot batch dimension. (Not
  ``lax.conv_general_dilated_patches``: that is itself a conv with ``feature_group_count`` =
  input channels.) Takes ``lax.conv_general_dilated``'s arguments (``nn.Conv``'s
  ``conv_general_dilated``); input dilation and feature / batch groups are not supported."""
  window, dilation, strides, x, out = _padded(
    lhs,
    rhs,
    window_strides,
    padding,
    lhs_dilation,
    rhs_dilation,
    dimension_numbers,
    feature_group_count,
    batch_group_count,
  )
  nd = len(window)
  patches = _window_slices(x, window, dilation, strides, out, tuple(range(nd)))
  kernel = rhs.reshape((-1, rhs.shape[-1]))  # (window..., in) row-major: the patches' order
  return jax.lax.dot_general(
    patches,
    kernel,
    (((nd + 1,), (0,)), ((), ())),
    precision=precision,
    preferred_element_type=preferred_element_type,
  )


def conv_rows(
  lhs,
  rhs,
  window_strides,
  padding,
  lhs_dilation=None,
  rhs_dilation=None,
  dimension_numbers=None,
  feature_group_count=1,
  batch_group_count=1,
  precision=None,
  preferred_element_type=None,
):
  """``conv_patches`` with a third of its copies for 2-D convs of row stride 1 that do not widen
  (out channels <= in): the window slices along the width only (``kw`` copies of the input, not
  ``kh * kw``), one ``dot_general`` with the kernel's rows side by side ((kw * in, kh * out))
  over every padded row, then the sum of each kernel row's output shifted by its row offset.
  It computes ``(kh - 1) * dilation`` padded rows more than the output has, and writes ``kh``
  outputs per pixel, which for a widening conv cost more than the slices save. Other convs go
  to ``conv_patches``; the same arguments and limits."""
  args = (lhs_dilation, rhs_dilation, dimension_numbers, feature_group_count, batch_group_count)
  widens = rhs.shape[-1] > rhs.shape[-2]  # HWIO
  if lhs.ndim != 4 or tuple(window_strides)[0] != 1 or rhs.shape[0] == 1 or widens:
    return conv_patches(lhs, rhs, window_strides, padding, *args, precision, preferred_element_type)
  window, dilation, strides, x, out = _padded(lhs, rhs, window_strides, padding, *args)
  (kh, kw), cin, cout = window, rhs.shape[2], rhs.shape[3]
  patches = _window_slices(x, window, dilation, strides, out, (1,))  # (N, Hp, Wo, kw * in)
  kernel = jnp.transpose(rhs, (1, 2, 0, 3)).reshape(kw * cin, kh * cout)
  rows = jax.lax.dot_general(
    patches,
    kernel,
    (((3,), (0,)), ((), ())),
    precision=precision,
    preferred_element_type=preferred_element_type,
  ).reshape(patches.shape[:3] + (kh, cout))
  shifted = [rows[:, i * dilation[0] : i * dilation[0] + out[0], :, i] for i in range(kh)]
  return functools.reduce(jnp.add, shifted)


def conv_module(conv_impl: str = "lax") -> ModuleDef:
  """``nn.Conv`` whose arithmetic is ``lax.conv_general_dilated`` ("lax"), ``conv_patches``
  ("patches") or ``conv_rows`` ("rows"); the same module class, param names, shapes and
  initialisers whichever."""
  if conv_impl not in CONV_IMPLS:
    raise ValueError(f"unknown conv_impl {conv_impl!r}; valid choices: {', '.join(CONV_IMPLS)}")
  if conv_impl == "lax":
    return nn.Conv
  arithmetic = conv_rows if conv_impl == "rows" else conv_patches
  return functools.partial(nn.Conv, conv_general_dilated=arithmetic)


__all__ = ["conv_module", "conv_patches", "conv_rows"]
