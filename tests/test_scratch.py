"""Kept buffers for internal temporaries: reuse per site, dtype, inference mode and thread; never for large or non-CPU tensors."""

import subprocess
import sys
import threading

import pytest
import torch

from torch_lsoc._scratch import MAX_ELEMENTS, scratch

CPU = torch.device("cpu")


def test_a_site_gets_its_buffer_back_and_grows_it_when_too_small():
    a = scratch("test.a", (3, 4), torch.float64, CPU)
    b = scratch("test.a", (2, 5), torch.float64, CPU)
    assert b.shape == (2, 5) and b.data_ptr() == a.data_ptr()  # the same memory, another shape
    c = scratch("test.a", (100,), torch.float64, CPU)
    assert c.shape == (100,) and scratch("test.a", (12,), torch.float64, CPU).data_ptr() == c.data_ptr()


def test_sites_dtypes_and_inference_mode_get_buffers_of_their_own():
    ptrs = {scratch("test.b", (8,), torch.float64, CPU).data_ptr(), scratch("test.c", (8,), torch.float64, CPU).data_ptr(),
            scratch("test.b", (8,), torch.float32, CPU).data_ptr()}
    with torch.inference_mode():
        inference = scratch("test.b", (8,), torch.float64, CPU)
        ptrs.add(inference.data_ptr())
        assert inference.is_inference()
    assert len(ptrs) == 4
    scratch("test.b", (8,), torch.float64, CPU).fill_(1.0)  # an ordinary tensor again outside inference mode: writable


def test_each_thread_has_its_own_buffers():
    here = scratch("test.d", (8,), torch.float64, CPU).data_ptr()
    there = []
    thread = threading.Thread(target=lambda: there.append(scratch("test.d", (8,), torch.float64, CPU).data_ptr()))
    thread.start()
    thread.join()
    assert there[0] != here


def test_requests_inside_a_torch_func_transform_are_not_kept():
    # A kept buffer made outside the transform is a captured tensor there, which it may not write.
    kept = scratch("test.g", (8,), torch.float64, CPU)

    def uses_scratch(x):
        scratch("test.g", (8,), torch.float64, CPU).fill_(1.0)  # the captured buffer would raise here
        return x.sum()

    torch.func.grad(uses_scratch)(torch.ones(3))
    assert scratch("test.g", (8,), torch.float64, CPU).data_ptr() == kept.data_ptr()  # kept outside it still


def test_large_requests_are_not_kept():
    a = scratch("test.e", (MAX_ELEMENTS + 1,), torch.float64, CPU)
    b = scratch("test.e", (MAX_ELEMENTS + 1,), torch.float64, CPU)
    assert a.data_ptr() != b.data_ptr()


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_requests_are_not_kept():
    cuda = torch.device("cuda")
    a = scratch("test.f", (8,), torch.float64, cuda)
    b = scratch("test.f", (8,), torch.float64, cuda)
    assert a.device.type == "cuda" and a.data_ptr() != b.data_ptr()


# A child process, so that the allocator's state comes from this workload alone: the paper's
# 3-unicycle control update (K = 512, 20 steps), whose fresh temporaries made glibc give the top of
# its heap back and fault it in again on every call (470–850 faults a call measured before they
# were kept buffers).
CHILD = """
import resource, statistics, torch
from torch_lsoc.continuous import ControlNoise, DistanceFinalCost, PathIntegralEstimator, RecedingHorizonController, TeamDynamics
from torch_lsoc.models import Unicycle
f64 = torch.float64
team = TeamDynamics.replicate(Unicycle(), 3)
targets = torch.tensor([[[35.0, 20.0], [35.0, 20.0], [35.0, 20.0]]], dtype=f64)
estimator = PathIntegralEstimator(team, ControlNoise(torch.tensor([1.0, 0.5] * 3, dtype=f64), 5.0), DistanceFinalCost(targets, 10.0),
                                  horizon=20, dt=0.1, n_rollouts=512, generator=torch.Generator().manual_seed(0))
controller = RecedingHorizonController(estimator)
x = torch.tensor([10, 10, 0.3, 0, 10, 30, 0.3, 0, 10, 20, 0.3, 0], dtype=f64)
faults = []
for step in range(40):
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    controller.act(x, 0.0)
    faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
print(statistics.median(faults[10:]))
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's allocator")
def test_the_control_update_does_not_fault_its_temporaries_in_on_every_call():
    median = float(subprocess.run([sys.executable, "-c", CHILD], capture_output=True, text=True, check=True).stdout)
    assert median < 64  # 256 kB; its temporaries are about 5 MB (1 300 pages)
