"""scflow.hardware: /proc/cpuinfo parsing (model name, bf16 flags) on fabricated files, and describe()'s keys."""

from __future__ import annotations

import json
import os

import pytest

from scflow import hardware

CPUINFO = """processor\t: 0
vendor_id\t: GenuineIntel
model name\t: Example CPU @ 3.00GHz
flags\t\t: fpu sse2 avx512f avx512bw{extra}

processor\t: 1
model name\t: Example CPU @ 3.00GHz
flags\t\t: fpu sse2 avx512f avx512bw{extra}
"""


@pytest.fixture()
def fake_cpuinfo(tmp_path, monkeypatch):
    def make(extra: str = "", text: str | None = None):
        p = tmp_path / "cpuinfo"
        p.write_text(CPUINFO.format(extra=extra) if text is None else text)
        monkeypatch.setattr(hardware, "CPUINFO", p)
        return p

    return make


def test_cpu_model_is_the_first_model_name(fake_cpuinfo):
    fake_cpuinfo()
    assert hardware.cpu_model() == "Example CPU @ 3.00GHz"


@pytest.mark.parametrize(
    "extra, want",
    [("", False), (" avx512_bf16", True), (" amx_bf16 amx_tile", True), (" avx512_bf16x", False), (" amx_tile", False)],
)
def test_bf16_needs_the_exact_flag(fake_cpuinfo, extra, want):
    fake_cpuinfo(extra)
    assert hardware.cpu_has_bf16() is want


def test_flag_names_elsewhere_do_not_count(fake_cpuinfo):
    # a flag name in another field (here the model name) is not a CPU feature
    fake_cpuinfo(text="model name\t: amx_bf16 lookalike\nflags\t\t: fpu sse2\n")
    assert hardware.cpu_model() == "amx_bf16 lookalike" and hardware.cpu_has_bf16() is False
    assert hardware.cpu_flags() == {"fpu", "sse2"}


def test_no_cpuinfo_falls_back(tmp_path, monkeypatch):
    monkeypatch.setattr(hardware, "CPUINFO", tmp_path / "missing")
    monkeypatch.setattr(hardware.platform, "processor", lambda: "")
    assert hardware.cpu_model() == "unknown" and hardware.cpu_has_bf16() is False
    monkeypatch.setattr(hardware.platform, "processor", lambda: "x86_64")
    assert hardware.cpu_model() == "x86_64"


def test_describe_keys_and_values(fake_cpuinfo):
    import numpy as np
    import torch

    fake_cpuinfo()
    d = hardware.describe("cpu")
    assert set(d) == {
        "cpu",
        "cpu_count",
        "torch_threads",
        "torch",
        "cuda",
        "gpu",
        "python",
        "platform",
        "numpy",
        "opencv",
        "load_average",
    }
    assert d["cpu"] == "Example CPU @ 3.00GHz" and d["cpu_count"] == os.cpu_count()
    assert d["torch_threads"] == torch.get_num_threads() and d["torch"] == torch.__version__
    assert d["numpy"] == np.__version__ and d["gpu"] is None  # a CPU device has no GPU name
    assert len(d["load_average"]) == 3 and all(x >= 0 for x in d["load_average"])
    assert json.loads(json.dumps(d)) == d  # JSON-ready as it is
