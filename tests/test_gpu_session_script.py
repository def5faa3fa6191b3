"""benchmarks/gpu_session: the prepared GPU run must at least parse, and every scflow flag it passes must
exist (a typo would waste the session's only device call). The full SMOKE=1 run is in its README."""

import re
import shlex
import subprocess
from pathlib import Path

import pytest

HERE = Path(__file__).resolve().parents[1] / "benchmarks" / "gpu_session"


@pytest.mark.parametrize("name", ["run.sh", "prepare.sh"])
def test_scripts_parse(name):
    r = subprocess.run(["bash", "-n", str(HERE / name)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr


def test_every_flag_exists_in_the_command_it_is_given_to():
    from scflow.cli import build_parser

    text = (HERE / "run.sh").read_text().replace("\\\n", " ")
    parser = build_parser()
    subs = next(a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction").choices
    used = {}
    for cmd in ("synth", "train"):
        flags = set()
        for line in re.findall(rf"\$SC {cmd}([^\n]*)", text):
            flags |= {t for t in shlex.split(line.replace("$", "")) if t.startswith("--")}
        if cmd == "train":
            m = re.search(r'TRAIN_ARGS="([^"]*)"', text)
            flags |= {t for t in m.group(1).split() if t.startswith("--")}
        used[cmd] = flags
    for cmd, flags in used.items():
        known = {o for a in subs[cmd]._actions for o in a.option_strings}
        assert flags and flags <= known, (cmd, sorted(flags - known))
