"""The learner's glibc malloc thresholds (rllib_ff.qmix.torch.allocator)."""

from __future__ import annotations

import ctypes.util
import platform
import subprocess
import sys

import pytest

import rllib_ff.qmix.torch.allocator as allocator

# Allocates, fills and frees a 64 MiB tensor six times and prints the minor page faults of each
# fill; with the thresholds raised first when argv[1] == "keep".
_REFILL = """
import resource, sys, torch
import rllib_ff.qmix.torch.allocator as a
if sys.argv[1] == "keep":
    assert a.keep_freed_memory() is True and a.keep_freed_memory() is True
for _ in range(6):
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    x = torch.ones(64 << 20, dtype=torch.uint8)
    print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
    del x
"""


def refill_faults(mode: str) -> list[int]:
    out = subprocess.run([sys.executable, "-c", _REFILL, mode], capture_output=True, text=True, check=True)
    return [int(n) for n in out.stdout.split()]


@pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="glibc only")
def test_freed_memory_is_reused_without_page_faults() -> None:
    """glibc takes both settings (once per process); then, once the heap has grown (the first
    round and one of the next two fault, as a small allocation lands between the blocks), every
    large freed block is reused by the next allocation without faulting its pages in again,
    which by default happens every round (64 MiB = 16,384 pages of 4 KiB)."""
    assert all(n > 10_000 for n in refill_faults("default"))
    assert all(n < 1_000 for n in refill_faults("keep")[3:])


def test_no_glibc_is_a_no_op(monkeypatch: pytest.MonkeyPatch) -> None:
    """Where no C library with mallopt is found, nothing is set and False is returned."""
    monkeypatch.setattr(allocator, "_done", None)
    monkeypatch.setattr(ctypes.util, "find_library", lambda name: None)
    assert allocator.keep_freed_memory() is False
    assert allocator.keep_freed_memory() is False  # decided once per process
