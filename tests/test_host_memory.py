"""Retaining freed host memory: XLA:CPU's per-call buffers stop page-faulting, and the switch can be refused."""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
import textwrap

import pytest

from mdiff_jax import host_memory

# What XLA:CPU does on every call of a compiled function, reduced to malloc: take a 32 MB buffer (far above glibc's
# mmap threshold; the train step's is 439 MB for tiny and ~4 GB for the paper-size model), write it, free it.
_PROGRAM = textwrap.dedent(
    """
    import ctypes, json, resource, sys
    from mdiff_jax.host_memory import retain_freed_memory
    retained = retain_freed_memory() if sys.argv[1] == "retain" else False
    libc = ctypes.CDLL("libc.so.6")
    libc.malloc.restype = ctypes.c_void_p
    libc.malloc.argtypes = (ctypes.c_size_t,)
    libc.free.argtypes = (ctypes.c_void_p,)
    size = 32 * 1024 * 1024
    faults = []
    for _ in range(6):
        before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
        buffer = libc.malloc(size)
        ctypes.memset(buffer, 1, size)
        libc.free(buffer)
        faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
    print(json.dumps({"retained": retained, "faults_per_call": sum(faults[1:]) / 5, "faults": faults}))
    """
)
_PAGES_PER_BUFFER = 32 * 1024 * 1024 // 4096


def _faults_per_call(mode: str, env: dict) -> dict:
    out = subprocess.run([sys.executable, "-c", _PROGRAM, mode], env=env, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.skipif(platform.system() != "Linux" or platform.libc_ver()[0] != "glibc", reason="needs glibc's mallopt")
def test_retained_memory_stops_the_per_call_page_faults():
    env = {k: v for k, v in os.environ.items() if k != host_memory.OPT_OUT_ENV}
    default = _faults_per_call("default", env)
    if default["faults_per_call"] < _PAGES_PER_BUFFER / 2:
        pytest.skip(f"this malloc already reuses the buffers ({default['faults_per_call']:.0f} faults per call)")
    retained = _faults_per_call("retain", env)
    assert retained["retained"] is True
    # Without the options every call faults its fresh buffer back in (8,192 pages); with them, none after the first.
    assert retained["faults_per_call"] < default["faults_per_call"] / 10, (default, retained)


def test_the_environment_can_opt_out(monkeypatch):
    monkeypatch.setattr(host_memory, "_applied", None)
    monkeypatch.setenv(host_memory.OPT_OUT_ENV, "0")
    assert host_memory.retain_freed_memory() is False
    monkeypatch.setenv(host_memory.OPT_OUT_ENV, "1")
    assert host_memory.retain_freed_memory() is False  # the first answer stands for the process


def test_another_c_library_leaves_malloc_alone(monkeypatch, caplog):
    monkeypatch.setattr(host_memory, "_applied", None)
    monkeypatch.delenv(host_memory.OPT_OUT_ENV, raising=False)
    monkeypatch.setattr(platform, "libc_ver", lambda: ("musl", "1.2"))
    with caplog.at_level("INFO"):
        assert host_memory.retain_freed_memory() is False
    assert "'musl', not glibc" in caplog.text


def test_asking_whether_it_is_retained_applies_nothing(monkeypatch):
    monkeypatch.setattr(host_memory, "_applied", None)
    assert host_memory.retained() is False
    assert host_memory._applied is None  # a report (the train benchmark's) must not set malloc options itself
    monkeypatch.setattr(host_memory, "_applied", True)
    assert host_memory.retained() is True


def test_an_accelerator_backend_leaves_malloc_alone(monkeypatch, caplog):
    monkeypatch.setattr(host_memory, "_applied", None)
    monkeypatch.delenv(host_memory.OPT_OUT_ENV, raising=False)
    monkeypatch.setattr(platform, "libc_ver", lambda: ("glibc", "2.36"))
    monkeypatch.setattr(host_memory, "_configured_platforms", lambda: "cuda,cpu")
    with caplog.at_level("INFO"):
        assert host_memory.retain_freed_memory() is False
    assert "accelerator" in caplog.text


def test_the_backend_is_read_from_jax_platforms_without_starting_one(monkeypatch):
    def no_backend():
        raise AssertionError("jax.default_backend() started a backend")

    monkeypatch.setattr(host_memory.jax, "default_backend", no_backend)
    monkeypatch.setattr(host_memory, "_configured_platforms", lambda: "cpu")
    assert host_memory._default_backend_is_cpu()
    monkeypatch.setattr(host_memory, "_configured_platforms", lambda: "tpu")
    assert not host_memory._default_backend_is_cpu()
    monkeypatch.setattr(host_memory, "_configured_platforms", lambda: "")
    monkeypatch.setattr(host_memory, "_accelerator_plugins", lambda: [])
    assert host_memory._default_backend_is_cpu()  # no plugin: JAX can only run on the CPU
