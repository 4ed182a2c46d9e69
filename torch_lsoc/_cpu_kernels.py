"""In-place ``exp`` and ``log`` of CPU tensors through numpy's SIMD kernels.

The discrete solver's sweeps make an ``exp`` and a ``log`` pass over the whole iterate. On the
2-core development machine (AMD EPYC, AVX-512), float64, idle, numpy's kernels ran 2.3–3.5×
faster than torch's on one thread (31 250 elements: ``exp`` 33 against 89 µs, ``log`` 33 against
115 µs; 23 M elements: 38 against 87 ms and 35 against 112 ms) and faster than torch's on two
threads as well (23 M: 26 against 44 ms and 21 against 57 ms), with the same results to within
one rounding (``tests/test_cpu_kernels.py``). numpy's ufuncs run on the calling thread, so they add no
thread pool beside torch's. On CPU these go through numpy on views of the tensors' own memory;
elsewhere (CUDA, tensors that autograd tracks) they are torch's.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor
from torch.autograd.graph import increment_version

_NUMPY_DTYPES = (torch.float32, torch.float64)


def _numpy_view(t: Tensor) -> np.ndarray | None:
    """A numpy array sharing ``t``'s memory, or ``None`` where numpy cannot take it (or torch would
    refuse the write: an inference tensor outside inference mode)."""
    if t.device.type != "cpu" or t.dtype not in _NUMPY_DTYPES or t.requires_grad or t.is_conj() or t.is_neg():
        return None
    if t.is_inference() and not torch.is_inference_mode_enabled():
        return None
    if not t.is_contiguous() and any(stride == 0 and size > 1 for stride, size in zip(t.stride(), t.shape, strict=True)):
        return None  # an expanded tensor: torch refuses to write it in place, and says so
    return t.numpy()


def _in_place(t: Tensor, ufunc, fallback) -> Tensor:
    a = _numpy_view(t)
    if a is None:
        return fallback(t)
    with np.errstate(all="ignore"):  # 0, inf and NaN are results here, as in torch, not warnings
        ufunc(a, out=a)
    # A write torch did not see: bump the version as its in-place op would, so that autograd
    # refuses a tensor it saved and was changed since, instead of using the new values.
    increment_version(t)
    return t


def _into(t: Tensor, out: Tensor, ufunc, fallback) -> Tensor:
    a, b = _numpy_view(t), _numpy_view(out)
    if a is None or b is None or t.dtype != out.dtype or t.shape != out.shape:
        return fallback(t, out=out)
    with np.errstate(all="ignore"):
        ufunc(a, out=b)
    increment_version(out)
    return out


def exp_(t: Tensor) -> Tensor:
    """``t.exp_()``: ``0`` where it underflows, ``inf`` where it overflows, as torch's."""
    return _in_place(t, np.exp, Tensor.exp_)


def log_(t: Tensor) -> Tensor:
    """``t.log_()``: ``-inf`` at 0, NaN below it, as torch's."""
    return _in_place(t, np.log, Tensor.log_)


def log_into(t: Tensor, out: Tensor) -> Tensor:
    """``torch.log(t, out=out)`` for an ``out`` of ``t``'s shape and dtype, ``t`` unchanged."""
    return _into(t, out, np.log, torch.log)
