"""keep_freed_memory: large temporaries stop costing page faults on every pass (glibc)."""

import subprocess
import sys

import pytest

# A child process, so that the allocator of the test session stays as it was. Each pass allocates
# and frees a 64 MB tensor: above glibc's largest dynamic mmap threshold (32 MB), so by default it
# is mapped afresh (16 384 pages faulted in) every pass.
CHILD = """
import resource, statistics, torch
from torch_lsoc import keep_freed_memory
def faults_per_pass():
    a = torch.ones(16 * 1024 * 1024)
    b = a * 2  # the first pass maps what later passes may reuse
    del b
    faults = []
    for _ in range(20):
        before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
        b = a * 2
        del b
        faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
    # The median pass: with freed memory kept, a pass now and then still faults its 64 MB in afresh
    # (0 to 3 passes of 10 in eight runs of this child), so a mean over passes would be flaky.
    return statistics.median(faults)
default = faults_per_pass()
applied = keep_freed_memory() and keep_freed_memory()  # twice: the same thresholds again
print(default, faults_per_pass(), applied)
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's allocator")
def test_freed_memory_is_reused_instead_of_faulted_in_again():
    out = subprocess.run([sys.executable, "-c", CHILD], capture_output=True, text=True, check=True).stdout.split()
    default, kept, applied = float(out[0]), float(out[1]), out[2] == "True"
    if not applied:
        pytest.skip("not glibc: keep_freed_memory changes nothing")
    assert default > 8000  # about one fault per 4 kB page of the 64 MB: the test can tell
    assert kept < 0.05 * default

