"""Convolutions for the image encoder: ``conv_patches``, a conv as strided slices of the padded
input and one ``dot_general`` with the kernel (under ``jax.vmap`` over seeds a batched GEMM,
where a vmapped ``lax.conv_general_dilated`` is a grouped convolution), and ``conv_module``,
``nn.Conv`` with either arithmetic."""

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
  nd = lhs.ndim - 2
  dn = jax.lax.conv_dimension_numbers(lhs.shape, rhs.shape, dimension_numbers)
  if dn != _channels_last(lhs.ndim):
    raise ValueError(f"conv_patches needs NHWC / HWIO dimension numbers, got {dn}")
  if feature_group_count != 1 or batch_group_count != 1:
    raise ValueError("conv_patches supports feature_group_count = batch_group_count = 1 only")
  if any(d != 1 for d in lhs_dilation or ()):
    raise ValueError(f"conv_patches does not support lhs_dilation, got {lhs_dilation}")
  window = rhs.shape[:nd]
  dilation = tuple(rhs_dilation or (1,) * nd)
  strides = tuple(window_strides)
  span = tuple((k - 1) * d + 1 for k, d in zip(window, dilation))
  if isinstance(padding, str):
    padding = jax.lax.padtype_to_pads(lhs.shape[1:-1], span, strides, padding)
  x = jax.lax.pad(
    lhs, jnp.zeros((), lhs.dtype), [(0, 0, 0)] + [(lo, hi, 0) for lo, hi in padding] + [(0, 0, 0)]
  )
  out = tuple((n - s) // st + 1 for n, s, st in zip(x.shape[1:-1], span, strides))
  slices = []
  for offset in itertools.product(*(range(k) for k in window)):
    start = tuple(i * d for i, d in zip(offset, dilation))
    limit = tuple(b + (o - 1) * st + 1 for b, o, st in zip(start, out, strides))
    slices.append(
      jax.lax.slice(
        x, (0,) + start + (0,), x.shape[:1] + limit + x.shape[-1:], (1,) + strides + (1,)
      )
    )
  patches = slices[0] if len(slices) == 1 else jnp.concatenate(slices, axis=-1)
  kernel = rhs.reshape((-1, rhs.shape[-1]))  # (window..., in) row-major: the patches' order
  return jax.lax.dot_general(
    patches,
    kernel,
    (((nd + 1,), (0,)), ((), ())),
    precision=precision,
    preferred_element_type=preferred_element_type,
  )


def conv_module(conv_impl: str = "lax") -> ModuleDef:
  """``nn.Conv`` whose arithmetic is ``lax.conv_general_dilated`` ("lax") or ``conv_patches``
  ("patches"); the same module class, param names, shapes and initialisers either way."""
  if conv_impl not in CONV_IMPLS:
    raise ValueError(f"unknown conv_impl {conv_impl!r}; valid choices: {', '.join(CONV_IMPLS)}")
  if conv_impl == "lax":
    return nn.Conv
  return functools.partial(nn.Conv, conv_general_dilated=conv_patches)


__all__ = ["conv_module", "conv_patches"]
