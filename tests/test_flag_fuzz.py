"""Random numbers on every numeric flag of the long-running and data commands (``sim``, ``reconstruct``,
``to-bag``, ``robot``, ``demo``, ``assemble``): exit 0 with a result, or exit 2 with one line naming the flag,
within a time bound; never a traceback, a hang or a silent default."""

from __future__ import annotations

import math
import subprocess
import sys

import pytest
from hypothesis import HealthCheck, assume, example, given, settings
from hypothesis import strategies as st

from parkingtwin.cli import main

_NUMBERS = st.one_of(st.integers(-10**6, 10**6), st.floats(allow_nan=True, allow_infinity=True),
                     st.sampled_from([0, 1, 2, -1, 1e-300, 1e300, 0.5, 65536]))
_SETTINGS = settings(max_examples=12, deadline=None, suppress_health_check=list(HealthCheck))


def _text(value) -> str:
    return repr(value) if not isinstance(value, float) or math.isfinite(value) else str(value)


def _one_error_line(err: str) -> None:
    lines = [x for x in err.strip().splitlines() if x.strip() and not x.startswith("warning:") and "it/s" not in x
             and "frame/s" not in x and not x.startswith(("\r", "fuse", "bake", "export", "sim", "render"))]
    errors = [x for x in lines if "error" in x.lower()]
    assert "Traceback" not in err, err[-3000:]
    assert len(errors) == 1, err[-3000:]


def _code(args: list[str]) -> int:
    """``parkingtwin ARGS`` in this process: its exit code (argparse's 2 for a value of the wrong type included)."""
    try:
        return main(args)
    except SystemExit as exc:
        return exc.code


def _run(args: list[str], timeout_s: float) -> tuple[int | None, str]:
    """(exit code, stderr) of ``parkingtwin ARGS`` in its own process; None when still running at the bound."""
    proc = subprocess.Popen([sys.executable, "-m", "parkingtwin.cli", *args], stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)
    try:
        _, err = proc.communicate(timeout=timeout_s)
        return proc.returncode, err
    except subprocess.TimeoutExpired:
        proc.kill()
        return None, proc.communicate()[1]


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    from parkingtwin.sim import generate

    out = tmp_path_factory.mktemp("fuzz") / "ds"
    generate("tiny", out, seed=2, frames=8)
    return out


@_SETTINGS
@given(flag=st.sampled_from(["--frames", "--width", "--height", "--seed"]), value=_NUMBERS)
@example(flag="--seed", value=-1)  # found by this test: numpy's generator refused it with a traceback
def test_sim_flags(tmp_path_factory, capsys, flag, value):
    out = tmp_path_factory.mktemp("sim")
    fixed = {"--frames": "4", "--width": "64", "--height": "36"}
    fixed[flag] = _text(value)
    args = ["sim", "--preset", "tiny", "--out", str(out / "ds"), "--json"] + [x for kv in fixed.items() for x in kv]
    code = _code(args)
    assert code in (0, 2)
    if code == 2:
        _one_error_line(capsys.readouterr().err)


@_SETTINGS
@given(flag=st.sampled_from(["--camera-height", "--max-width", "--tile-size", "--voxel"]), value=_NUMBERS)
@example(flag="--max-width", value=1)  # found by this test: a frame binned to nothing (cv2.error in resize)
def test_reconstruct_flags(tiny, tmp_path_factory, capsys, flag, value):
    out = tmp_path_factory.mktemp("rec")
    code = _code(["reconstruct", str(tiny), "--store", str(out / "s.zarr"), f"{flag}={_text(value)}", "--json"])
    assert code in (0, 2)
    if code == 2:
        _one_error_line(capsys.readouterr().err)


@_SETTINGS
@given(flag=st.sampled_from(["--frames", "--depth-skew-ms"]), value=_NUMBERS)
def test_to_bag_flags(tiny, tmp_path_factory, capsys, flag, value):
    out = tmp_path_factory.mktemp("bag")
    code = _code(["to-bag", str(tiny), "--out", str(out / "b"), f"{flag}={_text(value)}", "--json"])
    assert code in (0, 2)
    if code == 2:
        _one_error_line(capsys.readouterr().err)


@_SETTINGS
@given(flag=st.sampled_from(["--rate", "--loops", "--wait", "--frames", "--camera-height", "--pair-tolerance-ms"]),
       value=_NUMBERS)
def test_robot_flags(tiny, capsys, flag, value):
    """Without a worker a valid run ends with exit 2 "no worker subscribed" after --wait (0.5 s unless fuzzed)."""
    from parkingtwin.service.session import free_port

    assume(not (flag == "--wait" and 2 < value <= 86_400))  # a valid long wait waits as long as it was told to
    text = (
        _text(value)
        if flag != "--frames"
        else f"{_text(value)}:{_text(value + 3 if isinstance(value, int) else value)}"
    )
    args = ["robot", str(tiny), "--robot", "r1", "--connect", f"tcp/127.0.0.1:{free_port()}", f"{flag}={text}"]
    if flag != "--wait":
        args += ["--wait", "0.5"]
    code = _code(args)
    assert code == 2
    _one_error_line(capsys.readouterr().err)


@pytest.mark.slow
@pytest.mark.timeout(900)
@settings(max_examples=3, deadline=None, suppress_health_check=list(HealthCheck))
@given(flag=st.sampled_from(["--robots", "--rate", "--frames", "--width", "--height", "--port"]), value=_NUMBERS)
@example(flag="--port", value=0)  # found by this test: 4 frames have no held-out views; the demo then never exited
@example(flag="--width", value=3772)  # found by this test: 3772 x 36 rendered, then refused by the reader (exit 1)
def test_demo_flags(tmp_path_factory, flag, value):
    out = tmp_path_factory.mktemp("demo")
    fixed = {"--robots": "1", "--rate": "50", "--frames": "8", "--width": "64", "--height": "36", "--port": "0"}
    fixed[flag] = _text(value)
    code, err = _run(["demo", "--preset", "tiny", "--out", str(out), "--json"]
                     + [x for kv in fixed.items() for x in kv], 150)
    assert code in (0, 2), (code, err[-3000:])
    if code == 2:
        _one_error_line(err)


@settings(max_examples=4, deadline=None, suppress_health_check=list(HealthCheck))
@given(value=_NUMBERS)
def test_assemble_every(_tiny_built, tmp_path_factory, value):
    out = tmp_path_factory.mktemp("asm") / "floor.glb"
    proc = subprocess.Popen([sys.executable, "-m", "parkingtwin.cli", "assemble", str(_tiny_built), "--out", str(out),
                             f"--every={_text(value)}", "--json"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    first = proc.stdout.readline()  # a valid period: one round written, then it waits for the next
    code = proc.poll() if not first else None
    if code is None and not first:
        code = proc.wait(15)
    proc.kill()
    err = proc.communicate()[1]
    if first:
        assert out.stat().st_size > 1000 and "Traceback" not in err
        return
    assert code in (0, 2), err[-2000:]
    if code == 2:
        _one_error_line(err)


@pytest.fixture(scope="module")
def _tiny_built(tiny, tmp_path_factory):
    store = tmp_path_factory.mktemp("asm_store") / "s.zarr"
    assert main(["reconstruct", str(tiny), "--store", str(store), "--json"]) == 0
    return store


def test_every_option_of_every_command_says_what_it_is():
    """`--help` of each command has a text for every argument (ros-robot's --keys, --domain-id, --namespace,
    --idle-exit and a dozen others had none)."""
    import argparse

    from parkingtwin.cli import build_parser

    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    bare = [(name, a.option_strings or a.dest) for name, p in sub.choices.items() for a in p._actions
            if not isinstance(a, argparse._HelpAction) and not a.help]
    assert not bare, bare
