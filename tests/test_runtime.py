"""scflow/runtime.py: one spelling of device, precision and threads for every command."""

from __future__ import annotations

import pytest
import torch

from scflow.errors import InputError
from scflow.runtime import auto_threads, check_precision, resolve_device, set_threads


def test_device_and_precision_spellings():
    cpu = torch.device("cpu")
    assert resolve_device("cpu") == cpu
    assert resolve_device("auto").type == ("cuda" if torch.cuda.is_available() else "cpu")
    for bad in ("tpu", "gpu0"):
        with pytest.raises(InputError, match="device"):
            resolve_device(bad)
    assert check_precision("auto", cpu, allow_auto=True) == "fp32"
    assert check_precision("bf16", cpu) == "bf16"
    with pytest.raises(InputError, match="precision.*auto, fp32"):
        check_precision("fp8", cpu, allow_auto=True)
    with pytest.raises(InputError, match="precision"):
        check_precision("auto", cpu)  # refine has no auto
    with pytest.raises(InputError, match="fp16 needs a CUDA device"):
        check_precision("fp16", cpu)


@pytest.mark.parametrize(
    "cores, load, want",
    [(2, 0.0, 2), (2, 0.4, 2), (2, 0.6, 1), (2, 1.0, 1), (2, 5.0, 1), (16, 3.2, 13), (16, 0.0, 16), (1, 0.0, 1)],
)
def test_auto_threads_leaves_the_busy_cores_alone(cores, load, want):
    assert auto_threads(cores, load) == want


def test_set_threads(monkeypatch):
    before = torch.get_num_threads()
    try:
        assert set_threads(1) == (1, "given") and torch.get_num_threads() == 1
        assert set_threads("2")[0] == 2
        monkeypatch.setenv("OMP_NUM_THREADS", "1")
        torch.set_num_threads(1)
        assert set_threads("auto") == (1, "OMP_NUM_THREADS")  # the user's setting wins over auto
        for bad in ("0", "-3", "many"):
            with pytest.raises(InputError, match="threads"):
                set_threads(bad)
    finally:
        torch.set_num_threads(before)


def test_cli_threads_bad_value_is_one_line(tmp_path, capsys):
    from scflow.cli import main

    assert main(["refine", str(tmp_path), "--init", "x.csv", "--out", str(tmp_path / "o.csv"), "--threads", "0"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "threads: must be auto or a number >= 1" in err[0]


def test_an_interrupt_that_c_code_turned_into_system_error_is_still_the_interrupt(capsys, monkeypatch):
    import scflow.commands.models as models_cmd
    from scflow.cli import main
    from scflow.runtime import Terminated, as_interrupt

    term = Terminated()
    wrapped = SystemError("<built-in function str> returned a result with an exception set")
    wrapped.__cause__ = term
    twice = SystemError("outer")
    twice.__cause__ = wrapped
    assert as_interrupt(wrapped) is term and as_interrupt(twice) is term and as_interrupt(term) is term
    assert as_interrupt(SystemError("a real bug")) is None and as_interrupt(ValueError()) is None

    def run(args):
        raise wrapped

    monkeypatch.setattr(models_cmd, "run", run)
    assert main(["models"]) == 143
    assert capsys.readouterr().err.strip() == "scflow models: terminated"

    def bug(args):
        raise SystemError("a real bug")

    monkeypatch.setattr(models_cmd, "run", bug)
    with pytest.raises(SystemError, match="a real bug"):
        main(["models"])
