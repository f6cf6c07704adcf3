"""glibc's allocator kept from handing freed tensors back to the kernel (omnidrl.memory).

Checked against the kernel's own count of minor page faults: a tensor allocated where a
freed one was reuses its pages, so touching it costs no faults; one the kernel maps
afresh faults once per page.
"""

from __future__ import annotations

import os
import platform
import subprocess
import sys

import pytest

from omnidrl import memory

GLIBC = platform.system() == "Linux" and platform.libc_ver()[0] == "glibc"
MB = 40  # above glibc's adaptive mmap threshold's ceiling (32 MiB): as it comes, every such block is mapped afresh
ROUNDS = 20
PROBE = f"""
import resource, sys, torch
from omnidrl.memory import reuse_freed_memory
applied = reuse_freed_memory()
for counted in (False, True):  # the heap settles in the first rounds, then every round is counted
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range({ROUNDS}):
        x = torch.ones({MB} << 18)  # float32: {MB} MiB, every page written
        del x
print(int(applied), resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""


def probe(**env) -> tuple[bool, int]:
    """(whether the setting applied, minor faults of ROUNDS allocations of MB MiB after ROUNDS more) in a fresh interpreter."""
    clean = {k: v for k, v in os.environ.items() if k != "OMNIDRL_MALLOC" and not k.startswith("MALLOC_")}
    out = subprocess.run([sys.executable, "-c", PROBE], env={**clean, **env}, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    applied, faults = out.stdout.split()
    return bool(int(applied)), int(faults)


@pytest.mark.skipif(not GLIBC, reason="the setting is glibc's")
def test_freed_tensors_reuse_their_pages():
    pages = (MB << 20) // os.sysconf("SC_PAGE_SIZE")
    applied, faults = probe()
    assert applied
    assert faults < pages, (faults, pages)  # reused: no round faults on all its pages
    applied, faults = probe(OMNIDRL_MALLOC="default")
    assert not applied
    assert faults > (ROUNDS - 2) * pages, (faults, pages)  # as it comes: every allocation faults on every page
    applied, faults = probe(MALLOC_MMAP_THRESHOLD_=str(1 << 20))  # the user's own glibc setting stands
    assert not applied and faults > (ROUNDS - 2) * pages


@pytest.fixture
def fresh(monkeypatch):
    """reuse_freed_memory as if not yet called in this process, with no setting in the environment."""
    monkeypatch.setattr(memory, "_applied", None)
    for name in [k for k in os.environ if k == "OMNIDRL_MALLOC" or k.startswith("MALLOC_")]:
        monkeypatch.delenv(name)
    return monkeypatch


def test_the_environment_decides(fresh):
    fresh.setenv("OMNIDRL_MALLOC", "default")
    assert memory.reuse_freed_memory() is False
    fresh.setattr(memory, "_applied", None)
    fresh.delenv("OMNIDRL_MALLOC")
    fresh.setenv("MALLOC_TRIM_THRESHOLD_", "0")
    assert memory.reuse_freed_memory() is False
    fresh.setattr(memory, "_applied", None)
    fresh.delenv("MALLOC_TRIM_THRESHOLD_")
    assert memory.reuse_freed_memory() is GLIBC
    fresh.setenv("OMNIDRL_MALLOC", "default")  # decided once a process: a later call does not change it
    assert memory.reuse_freed_memory() is GLIBC


def test_an_unknown_setting_is_refused(fresh):
    fresh.setenv("OMNIDRL_MALLOC", "tcmalloc")
    with pytest.raises(ValueError, match="OMNIDRL_MALLOC must be 'reuse' or 'default', got 'tcmalloc'"):
        memory.reuse_freed_memory()
