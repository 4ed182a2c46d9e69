"""Reused CPU buffers for a hot path's internal temporaries, so that they are not faulted in afresh on every call.

glibc's ``malloc`` gives the top of its heap back to the system once more than its trim threshold
(dynamic: twice the largest mapping freed so far, a few MB in a typical process) is free there. A
control update that allocates and frees a few MB of temporaries on every call then pays a page
fault per 4 kB page on every call, in the kernel: on the 2-core development machine the paper's
3-unicycle update (K = 512, 20 steps, float64) took 470–850 faults and 2.1–2.6 ms a call, and
1.3–1.4 ms with no fault once its closed-form integration's temporaries (and the uniforms of its
normals, drawn by the Box–Muller transform in that measurement) took their buffers from here. :func:`~torch_lsoc.keep_freed_memory` does the same for a whole process; this does it for the
library's own temporaries, without changing how anything else allocates.

The rule for a caller: a buffer is valid until the next request for the same ``site`` on the same
thread. So it holds temporaries only, is never returned or handed to user code (which could reach
the same site again), and is done with before the function that took it returns.
"""

from __future__ import annotations

import math
import threading

import torch
from torch import Tensor
from torch._C._functorch import maybe_current_level

# Buffers up to this many elements are kept (8 MB in float64); a larger temporary is an ordinary
# allocation, so that one large call does not leave its memory held by every thread that made it.
MAX_ELEMENTS = 1 << 20

_local = threading.local()


def scratch(site: str, shape: tuple[int, ...], dtype: torch.dtype, device: torch.device) -> Tensor:
    """An uninitialised ``shape`` tensor for ``site``'s temporaries: a view of this thread's kept
    buffer for ``site`` on CPU (grown when too small), a new tensor elsewhere, above
    :data:`MAX_ELEMENTS` or inside a ``torch.func`` transform.

    Keyed also by dtype and by inference mode: a buffer made under ``torch.inference_mode`` is an
    inference tensor, which may not be written outside it.
    """
    n = math.prod(shape)
    device = torch.device(device)
    # Inside a torch.func transform (grad, jvp, vmap) a kept buffer made outside it is a captured
    # tensor, which the transform refuses to see written in place.
    if device.type != "cpu" or n > MAX_ELEMENTS or maybe_current_level() is not None:
        return torch.empty(shape, dtype=dtype, device=device)
    buffers = getattr(_local, "buffers", None)
    if buffers is None:
        buffers = _local.buffers = {}
    key = (site, dtype, torch.is_inference_mode_enabled())
    kept = buffers.get(key)
    if kept is None or kept.numel() < n:
        kept = buffers[key] = torch.empty(n, dtype=dtype)
    return kept[:n].view(shape)
