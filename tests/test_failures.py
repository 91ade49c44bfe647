"""Failures on the single-run path end in one line and a clean exit: a Ctrl-C, a run too large for the
memory, a seed or a gain out of range, a step as long as the run."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import xarray as xr

import sosmc
from sosmc.errors import ConfigError, SosmcError

from clihelp import assert_clean_error, invoke

SRC = str(Path(sosmc.__file__).resolve().parents[1])


def _default_sigint() -> None:
    """In the child: SIGINT back to its default, so that Python installs its KeyboardInterrupt handler.

    A shell without job control starts background jobs with SIGINT ignored, and a Python started with
    SIGINT ignored keeps ignoring it (``_thread.interrupt_main`` then does nothing): without this, the
    tests would pass or fail with how the test runner itself was started.
    """
    signal.signal(signal.SIGINT, signal.SIG_DFL)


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
    for delay in (0.5, 1.0, 2.0, 4.0, 7.0, 10.0):  # after XLA starts: compiling, then running (3 to 20 s)
        p = subprocess.Popen([sys.executable, "-c", "from sosmc.cli import main; main()", "run", "depth",
                              "--out", str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env,
                             cwd=tmp_path, preexec_fn=_default_sigint)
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
        # the signal may land after the output was renamed into place and before "wrote" was printed: then
        # the file is the whole run; otherwise there is none, and never a temporary file
        left = sorted(q.name for q in tmp_path.iterdir())
        assert left in ([], ["X.nc"]), left
        if left:
            with xr.open_dataset(out) as ds:
                complete = ds.sizes["time"] == 30001 and "metric_effort" in ds.attrs  # 300 s at 0.01 s
            assert complete, "an output that is there is the whole run"
            out.unlink()
    assert interrupted >= 2, "the runs ended before the signal; nothing was tested"


@pytest.mark.slow
@pytest.mark.skipif(not Path("/proc/self/status").exists(), reason="reads the thread count from /proc")
def test_ctrl_c_while_reproduce_compiles_stops_at_once(tmp_path):
    """``reproduce`` compiles its configurations on several threads; a Ctrl-C then waited for the compiles
    under way (26 s and 34 s to stop, from signals 10 and 12 s after the start): it stops at once."""
    env = dict(os.environ, PYTHONPATH=SRC + os.pathsep + os.environ.get("PYTHONPATH", ""), SOSMC_JAX_CACHE="0")
    p = subprocess.Popen([sys.executable, "-c", "from sosmc.cli import main; main()", "reproduce", "--out",
                          str(tmp_path / "r")], stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env,
                         cwd=tmp_path, preexec_fn=_default_sigint)
    start = time.monotonic()
    while p.poll() is None and _threads(p.pid) <= 4 and time.monotonic() - start < 120:
        time.sleep(0.02)  # until JAX has started XLA's CPU client
    time.sleep(3.0)  # compiling (uncached, the whole set takes about 20 s here)
    assert p.poll() is None, "reproduce ended before the signal"
    p.send_signal(signal.SIGINT)
    sent = time.monotonic()
    _, stderr = p.communicate(timeout=120)
    assert p.returncode == 2 and stderr.decode().splitlines()[-1].startswith("error: interrupted"), stderr
    assert time.monotonic() - sent < 10.0, "the interrupt waited for the compiles under way"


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
    p = subprocess.run([sys.executable, "-c", GC_INTERRUPT], capture_output=True, text=True, env=env, timeout=120,
                       preexec_fn=_default_sigint)
    assert p.returncode == 2, (p.returncode, p.stdout, p.stderr)
    assert "finished" not in p.stdout
    assert p.stderr.strip().splitlines() == ["error: interrupted; outputs already written are complete, nothing was "
                                             "left half-written"], p.stderr


CONSOLE_SCRIPT = Path(sys.executable).with_name("sosmc")


@pytest.mark.skipif(not CONSOLE_SCRIPT.exists(), reason="the sosmc console script is not installed next to Python")
def test_ctrl_c_while_the_console_script_starts_ends_in_one_line(tmp_path):
    """A SIGINT in the console script's first second (while the package imports) ended in a traceback, an
    ImportError from the extension it interrupted, or, landing in JAX's gc callback, nowhere: the run went on,
    wrote its output and exited 0. It is held until the command line runs, which ends at once in the one
    line, status 2, with nothing written (a signal landing later, in the command, ends the same way)."""
    out = tmp_path / "r.nc"
    tested = 0
    for delay in (0.1, 0.3, 0.6, 0.9):
        p = subprocess.Popen([sys.executable, str(CONSOLE_SCRIPT), "run", "depth", "--t-final", "2", "--out",
                              str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tmp_path,
                             preexec_fn=_default_sigint)
        time.sleep(delay)
        p.send_signal(signal.SIGINT)
        _, stderr = p.communicate(timeout=120)
        if p.returncode == -signal.SIGINT and stderr == "" and not list(tmp_path.iterdir()):
            continue  # on a loaded machine the signal came before Python had its own handler: nothing to test
        tested += 1
        assert p.returncode == 2, (delay, p.returncode, stderr)
        assert stderr.strip().splitlines() == ["error: interrupted; outputs already written are complete, nothing "
                                               "was left half-written"], (delay, stderr)
        assert not out.exists() and not list(tmp_path.iterdir()), delay
    assert tested >= 2, "every signal came before the interpreter's start; nothing was tested"


LATE_INTERRUPT = """
import os, signal, time
from sosmc.cli import main

class Late:  # destroyed in the interpreter's exit, after Python has handed SIGINT back to its default
    def __del__(self):
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(0.2)

late = Late()
main()
"""


def test_a_ctrl_c_in_the_exit_of_a_finished_command_is_ignored():
    """A Ctrl-C that lands as a finished command's process exits killed it by the signal (status -2, no line),
    after its outputs were written: it must end with the command's own status."""
    env = dict(os.environ, PYTHONPATH=SRC + os.pathsep + os.environ.get("PYTHONPATH", ""))
    p = subprocess.run([sys.executable, "-c", LATE_INTERRUPT, "scenarios"], capture_output=True, text=True,
                       env=env, timeout=120, preexec_fn=_default_sigint)
    assert p.returncode == 0, (p.returncode, p.stderr)
    assert "lawnmower_25x15" in p.stdout and p.stderr == "", p.stderr


USAGE_ERRORS = """
import contextlib, io, json, sys
from sosmc.cli import main
for argv in json.loads(sys.argv[1]):
    sys.argv, err, code = ["sosmc", *argv], io.StringIO(), None
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        try:
            main()
        except SystemExit as exc:
            code = exc.code
    print(json.dumps([code, err.getvalue()]))
"""


def test_usage_errors_of_the_command_are_one_line_naming_the_help():
    """Click's usage errors (a bad value, an unknown option or command, a missing argument) were three lines
    (usage, 'Try ... --help', the error) from the ``sosmc`` command; they are one line and status 2."""
    import json

    cases = [(["run", "depth", "--record-every", "0"], "'--record-every'", "sosmc run --help"),
             (["montecarlo", "heading", "--runs", "abc"], "'--runs'", "sosmc montecarlo --help"),
             (["frontier"], "Missing argument", "sosmc frontier --help"),
             (["energy", "heading", "--numerics", "authors"], "No such option: --numerics", "sosmc energy --help"),
             (["foo"], "No such command 'foo'", "sosmc --help"),
             (["run", "depth", "--dt"], "'--dt' requires an argument", "sosmc run --help")]
    env = dict(os.environ, PYTHONPATH=SRC + os.pathsep + os.environ.get("PYTHONPATH", ""))
    p = subprocess.run([sys.executable, "-c", USAGE_ERRORS, json.dumps([c[0] for c in cases])], capture_output=True,
                       text=True, env=env, timeout=120)
    assert p.returncode == 0, p.stderr
    for (argv, needle, hint), line in zip(cases, p.stdout.splitlines(), strict=True):
        code, err = json.loads(line)
        assert code == 2, (argv, code, err)
        assert err.count("\n") == 1 and err.startswith("error: ") and needle in err and hint in err, (argv, err)


def test_an_empty_out_is_refused_not_read_as_the_current_folder(tmp_path):
    """`sosmc reproduce --out ""` (an unset shell variable) wrote results and figures where it ran."""
    import json

    commands = [["reproduce"], ["run", "depth"], ["montecarlo", "depth", "--runs", "2"],
                ["energy", "depth", "--conditions", "ideal"], ["frontier", "depth"], ["optimal", "depth"],
                ["tune", "depth"]]
    cases = [[*c, "--out", empty] for c in commands for empty in ("", " ")]
    env = dict(os.environ, PYTHONPATH=SRC + os.pathsep + os.environ.get("PYTHONPATH", ""))
    p = subprocess.run([sys.executable, "-c", USAGE_ERRORS, json.dumps(cases)], capture_output=True, text=True,
                       env=env, timeout=120, cwd=tmp_path)
    assert p.returncode == 0, p.stderr
    for argv, line in zip(cases, p.stdout.splitlines(), strict=True):
        code, err = json.loads(line)
        assert (code, err) == (2, "error: Invalid value for '--out' / '-o': is empty; give a path ('.' for the "
                                  f"current folder) (see 'sosmc {argv[0]} --help')\n"), argv
    assert list(tmp_path.iterdir()) == []


def builtin_text(name):
    import importlib.resources as res

    return (res.files("sosmc") / "scenarios" / f"{name}.toml").read_text()


@pytest.mark.parametrize("args,needle", [
    (["run", "heading", "--uncertainty", "random", "--seed", str(2**63)], "0 <= seed < 2**63"),
    (["run", "heading", "--uncertainty", "random", "--seed", str(2**64 + 5)], "0 <= seed < 2**63"),
    (["run", "depth", "--dt", "75", "--t-final", "75"], "'--dt' = 75 s leaves 1 step in '--t-final' = 75 s; a run "
                                                         "needs at least 2 steps"),
    (["run", "depth", "--t-final", "1e300"], "'--t-final' = 1e+300 is 1e+302 steps of dt = 0.01"),  # was 't_final'
    (["run", "heading", "--out", "/proc/x.nc"], "cannot write in the folder '/proc'"),
    (["reproduce", "--out", "/proc/results"], "cannot write in '/proc'"),
    (["optimal", "heading", "--out", "/proc/o.nc"], "cannot write in the folder '/proc'"),
    (["tune", "heading", "--path-error-mm", "5", "--out", "/proc/t.toml"], "cannot write in the folder '/proc'"),
    (["run", "heading", "--record-every", "3"], "--record-every applies to a recorded run"),
    (["run", "heading", "--t-final", "2", "--record-every", "3", "--out", "/tmp/never.nc"], "must divide the 200 steps"),
])
def test_bad_run_values_end_in_one_line(args, needle):
    assert_clean_error(invoke(*args), needle)


def test_the_python_api_names_its_own_arguments():
    """The command line's option names are the command line's: simulate() names its keyword arguments."""
    with pytest.raises(ConfigError, match=r"^'t_final' = 1e\+300 is 1e\+302 steps of dt = 0.01"):
        sosmc.simulate("depth", "smc", t_final=1e300)


@pytest.mark.parametrize("edit,needle", [
    (lambda s: s.replace("delta = [0.2, 0.3, 0.27, 0.0, 0.1, 0.1]", "delta = [5.0, 0.3, 0.27, 0.0, 0.1, 0.1]"),
     "'controller.delta' = [5.0"),
    (lambda s: s.replace("delta = [0.2, 0.3, 0.27, 0.0, 0.1, 0.1]", "delta = [1.0, 0.3, 0.27, 0.0, 0.1, 0.1]"),
     "must be in [0, 1)"),
    (lambda s: s.replace("U = 1.0 ", "U = 4.0 "), "I - diag(delta) U has an eigenvalue"),
    (lambda s: s.replace("U = 1.0 ", "U = 0.0 "), "'controller.U' must be symmetric positive definite"),
    (lambda s: s.replace("U = 1.0 ", "U = [1.0, -1.0, 1.0, 1.0, 1.0] "), "'controller.U' must be symmetric positive"),
    (lambda s: s.replace("Q = 2.0 ", "Q = -2.0 "), "'controller.Q' must be symmetric positive semi-definite"),
    (lambda s: s.replace("lambda = [1.0, 1.0, 8.0, 1.0, 3.0, 1.0]", "lambda = [1.0, 1.0, 0.0, 1.0, 3.0, 1.0]"),
     "'controller.lambda'"),
    (lambda s: s.replace("gamma = 1.5 ", "gamma = 0.0 "), "'controller.gamma' must be > 0"),
    # these two ended in 'simulation diverged' (1e300 N of switching force, a cost overflowing)
    (lambda s: s.replace("lambda = [1.0, 1.0, 8.0, 1.0, 3.0, 1.0]", "lambda = [1e300, 1.0, 8.0, 1.0, 3.0, 1.0]"),
     "'controller.lambda' = [1e+300, 1.0, 8.0, 1.0, 3.0, 1.0] must be at most 1e+15 in size per entry"),
    (lambda s: s.replace("Q = 2.0 ", "Q = 1e300 "), "'controller.Q' must be at most 1e+15 in size per entry"),
    (lambda s: s.replace("S1 = 1.0 ", "S1 = [1.0, 1.0, 0.0, 1.0, 1.0, 1.0] "), "'controller.S1' is singular"),
    (lambda s: s.replace("S2 = 1.0", "S2 = -1.0"), "S1^-1 S2 has an eigenvalue"),
    (lambda s: s.replace("window = 1.0 ", "window = 0.0 "), "'controller.window' must be > 0"),
    (lambda s: s.replace("prediction_dt = 0.1 ", "prediction_dt = 3.0 "), "'controller.prediction_dt' = 3 s must be <="),
    (lambda s: s.replace("prediction_dt = 0.1 ", "prediction_dt = 0.3 "), "whole multiple of controller.prediction_dt"),
    (lambda s: s.replace('surface = "ned"', 'surface = "wing"'), "'controller.surface' = 'wing' is unknown"),
    (lambda s: s.replace("t_final = 30.0", "t_final = 30.0\ndt = 30.0").replace("dt = 0.01\n", ""),
     "a run needs at least 2 steps"),
    (lambda s: s.replace('kind = "reference"', 'kind = "random"\nseed = 9223372036854775808'),
     "'uncertainty.seed' = 9223372036854775808 is out of range"),
    (lambda s: s.replace('kind = "reference"', 'kind = "random"\nseed = 1.5'), "'uncertainty.seed' must be a whole"),
    (lambda s: s.replace("attitude_deg = [0.0, 0.0, 0.0]", "attitude_deg = [0.0, 90.0, 0.0]"), "pitch = 90 deg"),
    (lambda s: s.replace("x_speed = 0.25 ", "x_speed = 1e300 "),
     "'reference.x_speed' and 'reference.y_speed' make the path's speed reach 1e+300 m/s, more than the 100 m/s"),
    (lambda s: s.replace("attitude_deg = [0.0, 0.0, 0.0]", "attitude_deg = [0.0, 0.0, 720.0]"),
     "'initial.attitude_deg' = [0, 0, 720]: roll and yaw must be within +-180 deg"),
    # these three ended in 'simulation diverged' with advice on dt and gains
    (lambda s: s.replace("nu = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]", "nu = [1e300, 0.0, 0.0, 0.0, 0.0, 0.0]"),
     "'initial.nu' starts at 1e+300 m/s, more than the 100 m/s"),
    (lambda s: s.replace("nu = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]", "nu = [0.0, 0.0, 0.0, 0.0, 0.0, 30.0]"),
     "'initial.nu' starts turning at 30 rad/s, more than a turn a second"),
    (lambda s: s.replace("position = [0.0, 0.0, 0.0]", "position = [0.0, 2e6, 0.0]"),
     "'initial.position' is 2e+06 m from the origin, more than 1000 km"),
])
def test_gains_out_of_what_the_equations_allow_are_named(tmp_path, edit, needle):
    text = builtin_text("heading")
    bad = edit(text)
    assert bad != text, "the edit did not apply"
    path = tmp_path / "bad.toml"
    path.write_text(bad)
    assert_clean_error(invoke("run", path), needle)


def test_a_lawnmower_path_too_fast_for_any_vehicle_is_named(tmp_path):
    """width = 1e300 m (a path at 2.5e298 m/s) ended in 'simulation diverged' with advice on dt and gains; the
    paper's widest survey (30 x 20 m) stays far below the bound."""
    from sosmc.io.scenarios import load_scenario

    text = builtin_text("lawnmower_25x15")
    for width, needle in ((1e300, "make the path's speed reach 2.5e+298 m/s"), (5000.0, "reach 125 m/s")):
        path = tmp_path / "wide.toml"
        path.write_text(text.replace("width = 25.0 ", f"width = {width!r} "))
        assert_clean_error(invoke("run", path), "'reference.width' and 'reference.spacing'", needle)
    path.write_text(text.replace("width = 25.0 ", "width = 30.0 ").replace("spacing = 15.0 ", "spacing = 20.0 "))
    assert load_scenario(str(path)).reference.kind == "lawnmower"


def test_a_table2_amplitude_that_leaves_no_body_is_named(tmp_path):
    """Table 2 moves the centre of gravity by 0.08 m times e(t): at e = 100 the AUV-150's mass matrix is no longer
    positive definite (m x_G^2 outgrows I_y) and the run diverged with advice on dt and gains. The bound named is
    where the smallest eigenvalue of the plant's M(e) crosses zero (to the 3 digits shown)."""
    import numpy as np

    from sosmc.io.scenarios import load_scenario
    from sosmc.io.uncertainty import named_uncertainty
    from sosmc.model.plant import plant_mass

    text = builtin_text("heading").replace('kind = "reference"', 'kind = "table2"\namplitude = 100.0')
    path = tmp_path / "big.toml"
    path.write_text(text)
    r = invoke("run", path)
    assert_clean_error(r, "'uncertainty.amplitude' = 100: at the excitation e = ", "use an amplitude below ")
    bound = float(r.output.rsplit("below ", 1)[1])
    veh, unc = sosmc.load_vehicle("auv150"), named_uncertainty("table2")
    lowest = [np.linalg.eigvalsh(veh.reduce_matrix(np.asarray(plant_mass(veh, unc, e))))[0]
              for e in (0.0, 1.0, 0.99 * bound, 1.01 * bound)]
    assert lowest[0] > 0 and lowest[1] > 0 and lowest[2] > 0 > lowest[3]
    path.write_text(text.replace("amplitude = 100.0", "amplitude = 1e300"))
    assert_clean_error(invoke("run", path), f"'uncertainty.amplitude' = 1e+300: at the excitation e = {bound:.3g} ")
    path.write_text(text.replace("amplitude = 100.0", f"amplitude = {0.99 * bound!r}"))
    assert load_scenario(str(path)).amplitude == 0.99 * bound  # just below: a body, loaded


def test_an_integer_too_large_for_a_float_is_named_not_a_traceback(tmp_path):
    """TOML's parser reads an integer of any length; float() of one beyond 1.8e308 raised OverflowError, a
    traceback, in the scenario, the vehicle and the Python API."""
    import sosmc.io.vehicles as vehicles
    from sosmc.errors import ConfigError

    huge = "9" * 400
    path = tmp_path / "long.toml"
    path.write_text(builtin_text("heading").replace("t_final = 30.0", f"t_final = {huge}"))
    assert_clean_error(invoke("run", path), f"scenario file '{path}': 't_final' = 999999... (400 digits) is too "
                                            "large to compute with")
    text = (Path(vehicles.__file__).parent.parent / "presets" / "auv150.toml").read_text()
    (tmp_path / "heavy.toml").write_text(text.replace("mass = 490.0", f"mass = -{huge}"))
    (tmp_path / "uses_heavy.toml").write_text(builtin_text("heading").replace('vehicle = "auv150"',
                                                                             'vehicle = "heavy.toml"'))
    assert_clean_error(invoke("run", tmp_path / "uses_heavy.toml"),
                       "vehicle file", "'rigid_body.mass' = -999999... (400 digits) is too large")
    with pytest.raises(ConfigError, match=r"^t_final = 100000\.\.\. \(401 digits\) is too large"):
        sosmc.simulate("heading", "smc", t_final=10**400, record=False)
    with pytest.raises(ConfigError, match=r"'rigid_body.mass' = 100000\.\.\. \(401 digits\) is out of range"):
        vehicles.vehicle_from_dict({"rigid_body": {"mass": 10**400, "r_G": [0, 0, 0], "inertia": [1, 1, 1]}})


def test_the_largest_seed_runs_and_a_whole_float_seed_is_accepted():
    from sosmc.io.scenarios import check_seed

    assert check_seed(2**63 - 1) == 2**63 - 1 and check_seed(3.0) == 3
    r = invoke("run", "heading", "--uncertainty", "random", "--seed", str(2**63 - 1), "--t-final", "0.5")
    assert r.exit_code == 0, r.output


def test_a_one_step_divergence_names_the_step_not_a_contradictory_cause():
    """dt = t_final / 2 on depth diverges in its first step; the message used to say |theta| reached 89 deg
    next to the (valid, all-zero) initial state."""
    r = invoke("run", "depth", "--dt", "37.5", "--t-final", "75")
    assert_clean_error(r, "in the step from t = 0 s to t = 37.5 s", "the initial state (t = 0 s)")
    assert "|theta| reached 89 deg, where" not in r.output


def test_a_run_too_large_for_the_memory_is_refused_before_compiling(tmp_path):
    out = tmp_path / "x.nc"
    r = invoke("run", "heading", "--t-final", "1e6", "--out", out)
    assert_clean_error(r, "of memory", "is available", "--t-final", "--dt")
    assert not out.exists() and list(tmp_path.iterdir()) == []


def test_a_receding_horizon_far_past_the_run_counts_in_the_memory_check(tmp_path):
    """The receding costate reads the reference a horizon past each step: 1e6 s at a prediction_dt of 100 s is 1e8
    rows of table past a 30 s run. The estimates left them out, and the run was killed by the system instead."""
    from sosmc.io.scenarios import builtin_path
    from sosmc.studies.montecarlo import make_spec
    from sosmc.studies.montecarlo.study import check_memory as study_memory
    from sosmc.studies.run import check_memory, memory_estimate, plan

    text = builtin_path("heading").read_text()
    for key, value in (("horizon", "1000000.0"), ("prediction_dt", "100.0"), ("costate", '"receding"')):
        text = "\n".join(f"{key} = {value}" if line.startswith(f"{key} = ") else line for line in text.splitlines())
    path = tmp_path / "far.toml"
    path.write_text(text)
    p = plan(str(path), "sosmc", record=False)
    est = memory_estimate(p)
    assert est["look_rows"] == 10**8 and est["table"] > 10**8 * 4 * 5 * 8
    with pytest.raises(SosmcError, match=r"use a shorter controller horizon \(now 1e\+06 s, tabulated 100000000 "
                                         r"steps past the end\)"):
        check_memory(p, available=16e9)
    with pytest.raises(ConfigError, match="use a shorter controller.horizon in the scenario"):
        study_memory(make_spec(str(path), 2, costate="receding"), 1, available=16e9)


def test_the_memory_estimate_bounds_what_xla_allocates():
    """The estimate covers XLA's own account of the compiled run (temporaries + outputs), within a factor 2."""
    from sosmc.studies.run import memory_estimate, plan

    for record in (False, True):
        p = plan("heading", "sosmc", t_final=200.0, record=record)
        stats = p.compile().memory_analysis()
        xla = stats.temp_size_in_bytes + stats.output_size_in_bytes
        est = memory_estimate(p)["total"]
        assert xla <= est <= 2.5 * xla, (record, xla, est)


def test_refusal_suggests_a_record_every_that_fits():
    from sosmc.studies.run import check_memory, memory_estimate, plan

    p = plan("heading", "sosmc", t_final=1000.0, record=True)
    est = memory_estimate(p)
    with pytest.raises(sosmc.SosmcError, match="--record-every N") as exc:
        check_memory(p, available=est["table"] + 0.3 * est["records"])
    n = int(str(exc.value).split("N >= ")[1].split(",")[0])
    fits = plan("heading", "sosmc", t_final=1000.0, record=True, record_every=[k for k in (4, 5, 8, 10) if k >= n][0])
    check_memory(fits, available=est["table"] + 0.3 * est["records"])


def test_tune_searches_delta_below_one_only():
    from sosmc.io.scenarios import load_scenario
    from sosmc.studies.tune import tune

    with pytest.raises(ConfigError, match=r"delta_max must be in \(0, 1\)"):
        tune(load_scenario("heading"), path_error_mm=5.0, delta_max=1.0)


def test_ctrl_c_during_an_atomic_write_waits_for_the_writer_then_leaves_nothing(tmp_path):
    """A SIGINT that arrives while a file is being written is held until the writer returns (a C library
    interrupted mid-write can hang), then raised: the temporary file is removed and the target never made."""
    import signal as sig

    from sosmc.io.files import atomic_write

    target = tmp_path / "out.nc"
    finished = []

    def writer(p):
        os.kill(os.getpid(), sig.SIGINT)  # Ctrl-C in the middle of the write
        time.sleep(0.05)
        Path(p).write_text("complete")
        finished.append(True)

    # Python's own Ctrl-C handler, whatever the test runner inherited (a background job starts with SIGINT ignored)
    previous = sig.signal(sig.SIGINT, sig.default_int_handler)
    try:
        with pytest.raises(KeyboardInterrupt):
            atomic_write(target, writer)
    finally:
        sig.signal(sig.SIGINT, previous)
    assert finished == [True]  # the writer was not cut short
    assert sorted(q.name for q in tmp_path.iterdir()) == []  # no output, no temporary file


def test_a_ctrl_c_is_told_from_an_error_inside_a_jax_callback():
    """JAX hands a callback's exception on as an error whose text is its traceback: a KeyboardInterrupt there is
    the user's Ctrl-C, any other exception (even one whose message names KeyboardInterrupt) is an error."""
    import jax
    import jax.numpy as jnp

    from sosmc.errors import interrupted_in_callback

    def raised(exc):
        def cb(x):
            raise exc
        f = jax.jit(lambda x: jax.pure_callback(cb, jax.ShapeDtypeStruct((2,), jnp.float64), x))
        try:
            f(jnp.ones(2)).block_until_ready()
        except Exception as caught:  # noqa: BLE001 -- whatever JAX hands on
            return caught
        raise AssertionError("the callback's exception was not handed on")

    assert interrupted_in_callback(raised(KeyboardInterrupt()))
    assert not interrupted_in_callback(raised(ValueError("not a KeyboardInterrupt")))
    assert not interrupted_in_callback(RuntimeError("KeyboardInterrupt"))


def test_the_api_takes_paths_and_numpy_numbers_and_raises_its_own_errors():
    """sosmc.simulate / plan: a pathlib.Path scenario and NumPy integers are taken; a scenario of another type,
    a time that is not a number (a bool included), an unknown option (with the near name) and an empty name are
    one-line ConfigErrors, where they were AttributeError or TypeError from deep inside."""
    import numpy as np

    from sosmc.studies.run import plan

    path = Path(sosmc.__file__).parent / "scenarios" / "heading.toml"
    assert plan(path, t_final=1.0).scenario.name == "heading"
    p = plan("heading", uncertainty="random", seed=np.int64(3), record_every=np.int64(2), t_final=1.0)
    assert p.scenario.seed == 3 and p.kwargs["record_every"] == 2
    for kwargs, needle in ((dict(scenario=5), "the scenario must be a Scenario"),
                           (dict(scenario=None), "the scenario must be a Scenario"),
                           (dict(dt="0.01"), "dt must be a number of seconds"),
                           (dict(t_final=[1]), "t_final must be a number of seconds"),
                           (dict(dt=True), "dt must be a number of seconds (got True)"),
                           (dict(scenario=""), "the scenario's name is empty"),
                           (dict(tfinal=1.0), "unknown option 'tfinal' of simulate; did you mean 't_final'?")):
        kwargs = {"scenario": "heading", **kwargs}
        with pytest.raises(ConfigError) as info:
            sosmc.simulate(kwargs.pop("scenario"), **kwargs)
        assert needle in str(info.value) and "\n" not in str(info.value), (kwargs, info.value)


def test_writing_a_run_where_it_cannot_go_is_a_one_line_sosmc_error(tmp_path):
    """Run.to_netcdf into a folder, under a missing folder, or of a run without records: SosmcErrors naming the
    path the user gave (the missing folder's error named the temporary file), and nothing is left behind."""
    run = sosmc.simulate("heading", "smc", t_final=0.5)
    for target, needle in ((tmp_path, "is a folder"), (tmp_path / "no" / "x.nc", "does not exist; create it")):
        with pytest.raises(sosmc.SosmcError) as info:
            run.to_netcdf(target)
        assert needle in str(info.value) and str(target) in str(info.value), info.value
    with pytest.raises(ConfigError, match="simulated with record=False"):
        sosmc.simulate("heading", "smc", t_final=0.5, record=False).to_netcdf(tmp_path / "x.nc")
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("content", ["[]", "{}", '{"spec": 3}'])
def test_resuming_a_study_whose_settings_file_is_damaged_says_so(tmp_path, content):
    """A study.json that parses but holds no settings (a list, an empty object) ended in an AttributeError, or
    in "started with other settings"."""
    (tmp_path / "mc" / "chunks").mkdir(parents=True)
    (tmp_path / "mc" / "chunks" / "study.json").write_text(content)
    r = invoke("montecarlo", "depth", "--runs", "2", "--resume", "--t-final", "1", "--out", tmp_path / "mc")
    assert_clean_error(r, "study.json' is damaged (it holds no study settings)", "to start the study afresh")


def test_an_atomic_write_through_a_dangling_link_makes_no_folder_and_names_the_file(tmp_path):
    """Written through, a link's target folder must exist, as for open(): the folders of the target are not
    made, and the error names the file the link leads to, not the temporary one."""
    from sosmc.io.files import atomic_write_text

    link = tmp_path / "out.json"
    link.symlink_to(tmp_path / "nowhere" / "x.json")
    with pytest.raises(OSError) as info:
        atomic_write_text(link, "{}")
    assert info.value.filename == str(tmp_path / "nowhere" / "x.json")
    assert not (tmp_path / "nowhere").exists() and link.is_symlink()
