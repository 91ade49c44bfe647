"""Failures on the single-run path end in one line and a clean exit: a Ctrl-C, a run too large for the
memory, a seed or a gain out of range, a step as long as the run."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from typer.testing import CliRunner

import sosmc
from sosmc.cli import app
from sosmc.errors import ConfigError

runner = CliRunner()
SRC = str(Path(sosmc.__file__).resolve().parents[1])


def invoke(*args):
    return runner.invoke(app, [str(a) for a in args])


def assert_clean_error(result, *needles):
    assert result.exit_code == 2, result.output
    text = result.output.strip()
    assert "Traceback" not in text
    lines = [ln for ln in text.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), text
    for n in needles:
        assert n in text, text


def _threads(pid: int) -> int:
    try:
        with open(f"/proc/{pid}/status") as fh:
            return int(next(ln for ln in fh if ln.startswith("Threads:")).split()[1])
    except (OSError, StopIteration):
        return 0


@pytest.mark.slow
@pytest.mark.skipif(not Path("/proc/self/status").exists(), reason="reads the thread count from /proc")
def test_ctrl_c_while_computing_ends_in_one_line_and_status_2(tmp_path):
    """A real SIGINT after XLA has started (its thread pool exists): compiling or running the loop.

    Before the fix a signal late in the compile ended by SIGSEGV (rc -11) after printing the line (3 of 3
    tries at 12 s from the start on the 2-core dev box; 2 of 9 tries over 1..10 s after XLA started): the
    interpreter's exit tore JAX down under XLA's still-running compile threads.
    """
    env = dict(os.environ, PYTHONPATH=SRC + os.pathsep + os.environ.get("PYTHONPATH", ""))
    out = tmp_path / "X.nc"
    interrupted = 0
    for delay in (1.0, 4.0, 7.0, 10.0):  # after XLA starts: compiling, then running (about 5 to 20 s here)
        p = subprocess.Popen([sys.executable, "-c", "from sosmc.cli import main; main()", "run", "depth",
                              "--out", str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env,
                             cwd=tmp_path)
        start = time.monotonic()
        while p.poll() is None and _threads(p.pid) <= 4 and time.monotonic() - start < 120:
            time.sleep(0.02)  # until JAX has started XLA's CPU client (its worker threads)
        time.sleep(delay)
        if p.poll() is not None:  # finished before the signal: this try cannot tell
            p.communicate()
            out.unlink(missing_ok=True)
            continue
        p.send_signal(signal.SIGINT)
        stdout, stderr = p.communicate(timeout=120)
        if p.returncode == 0 and b"wrote" in stdout:  # the signal came as it ended
            out.unlink(missing_ok=True)
            continue
        interrupted += 1
        err = stderr.decode()
        assert p.returncode == 2, (delay, p.returncode, err)
        assert "Traceback" not in err and "Fatal Python error" not in err, err
        lines = [ln for ln in err.splitlines() if ln.strip()]
        assert lines == ["error: interrupted; outputs already written are complete, nothing was left "
                         "half-written"], err
        assert sorted(q.name for q in tmp_path.iterdir()) == [], "no output and no temporary file"
    assert interrupted >= 2, "the runs ended before the signal; nothing was tested"


GC_INTERRUPT = """
import gc, sys, time
from sosmc.cli.app import user_errors

state = {"armed": True}

def callback(phase, info):  # like JAX's gc callback: Python ignores what it raises
    if state["armed"] and phase == "start":
        state["armed"] = False
        raise KeyboardInterrupt

@user_errors
def command():
    gc.callbacks.append(callback)
    gc.collect()
    t = time.monotonic()
    while time.monotonic() - t < 20:  # a long computation that should have been interrupted
        sum(range(1000))
    print("finished")

command()
"""


def test_ctrl_c_inside_an_ignored_callback_still_interrupts(tmp_path):
    """A SIGINT that lands in JAX's gc callback was printed as "Exception ignored in ..." with a traceback
    and lost: the run went on to the end and wrote its output."""
    env = dict(os.environ, PYTHONPATH=SRC + os.pathsep + os.environ.get("PYTHONPATH", ""))
    p = subprocess.run([sys.executable, "-c", GC_INTERRUPT], capture_output=True, text=True, env=env, timeout=120)
    assert p.returncode == 2, (p.returncode, p.stdout, p.stderr)
    assert "finished" not in p.stdout
    assert p.stderr.strip().splitlines() == ["error: interrupted; outputs already written are complete, nothing was "
                                             "left half-written"], p.stderr
