"""The Monte Carlo study fails cleanly: a bad seed, a damaged chunk on --resume, a lost Dask worker or
scheduler, a study too long for --max-hours, an unwritable output folder and a missing extra each end in
one line (exit status 2) and leave nothing that blocks a rerun; the local cluster listens on loopback only;
``run`` never imports the optional packages.

The Dask tests use only 127.0.0.1, bound every wait and kill every process they start.
"""

from __future__ import annotations

import json
import math
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import pytest
from typer.testing import CliRunner

from sosmc.cli import app
from sosmc.io import files
from sosmc.errors import ConfigError, SosmcError
from sosmc.studies.montecarlo import STUDY_FILE, chunk_path, make_spec, run_study
from sosmc.studies.montecarlo import cluster as mc_cluster
from sosmc.studies.montecarlo import study as mc_study
from sosmc.studies.montecarlo.cluster import Timing
from sosmc.studies.montecarlo.spec import SEED_BOUND

SCN = "lawnmower_25x15"
T_FINAL = 0.3


def spec(**kw):
    base = dict(runs=5, seed=3, chunk_size=2, t_final=T_FINAL)
    base.update(kw)
    return make_spec(SCN, **base)


def one_line(text: str) -> str:
    lines = text.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in text, text
    return lines[0]


def cli(*args, env_prelude: str = "", timeout: float = 120) -> subprocess.CompletedProcess:
    """``sosmc ARGS`` in a fresh interpreter (after ``env_prelude``), its stdout and stderr apart."""
    code = env_prelude + "\nfrom sosmc.cli import main\nmain()\n"
    return subprocess.run([sys.executable, "-c", code, *map(str, args)], capture_output=True, text=True,
                          timeout=timeout)


# --- the seed -----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("seed", [SEED_BOUND, 2**64 + 5, -1])
def test_seed_out_of_range_is_one_line_and_leaves_nothing(tmp_path, seed):
    out = tmp_path / "s"
    r = CliRunner().invoke(app, ["montecarlo", SCN, "--runs", "2", "--seed", str(seed), "--out", str(out)])
    assert r.exit_code == 2
    assert "--seed" in one_line(r.output) and "2**63" in r.output
    assert not out.exists()  # the plain rerun with a good seed is not blocked


def test_largest_seed_is_a_valid_distinct_key():
    """Every seed below 2**63 is accepted and gives its own key (PRNGKey takes a signed 64-bit integer)."""
    import jax

    assert make_spec(SCN, runs=1, seed=SEED_BOUND - 1).seed == SEED_BOUND - 1
    keys = {tuple(int(k) for k in jax.random.PRNGKey(s)) for s in (0, 2**32 - 1, 2**32, SEED_BOUND - 1)}
    assert len(keys) == 4
    with pytest.raises(ConfigError, match="--seed"):
        make_spec(SCN, runs=1, seed=SEED_BOUND)
    with pytest.raises(ConfigError, match="--runs"):
        make_spec(SCN, runs=2**32 + 1)


# --- a damaged chunk on --resume -------------------------------------------------------------------------


def test_truncated_chunk_is_recomputed_on_resume(tmp_path):
    """A chunk file cut in half (pyarrow's ArrowInvalid when read) is recomputed with a one-line note, and the
    table is the one an uninterrupted study gives (chunks are deterministic in the seed)."""
    whole = tmp_path / "whole"
    run_study(spec(), whole, figures=False, note=lambda _m: None)
    part = tmp_path / "part"
    assert run_study(spec(), part, figures=False, max_chunks=2, note=lambda _m: None)["complete"] is False
    bad = chunk_path(part, 1)
    data = bad.read_bytes()
    bad.write_bytes(data[: len(data) // 2])
    with pytest.raises(Exception):
        pd.read_parquet(bad)  # the damage is real
    notes = []
    done = []
    run_study(spec(), part, resume=True, figures=False, note=notes.append, progress=lambda d, t: done.append(d))
    damaged = [n for n in notes if "damaged" in n]
    assert len(damaged) == 1 and str(bad) in damaged[0] and "recomputing" in damaged[0]
    assert "\n" not in damaged[0]
    assert done[0] == 2  # only chunk 0 counted as done: chunk 1 was recomputed
    pd.testing.assert_frame_equal(pd.read_parquet(part / "runs.parquet"), pd.read_parquet(whole / "runs.parquet"))


def test_resume_where_no_study_is_says_it_starts_one(tmp_path):
    """--resume on an empty --out used to start the study without a word: a mistyped folder looked resumed."""
    notes = []
    summary = run_study(spec(runs=2), tmp_path / "new", resume=True, figures=False, note=notes.append)
    assert summary["complete"] is True
    assert notes == [f"--resume: '{tmp_path / 'new'}' holds no study yet; starting it"]


STUDY_CTRL_C = """
import sys
import sosmc.cli.montecarlo as mc

def interrupted(*a, **k):
    raise KeyboardInterrupt

mc.run_study = interrupted
from sosmc.cli import main
sys.argv = ['sosmc', 'montecarlo', 'lawnmower_25x15', '--runs', '4', '--out', sys.argv[1]]
main()
"""


def test_a_ctrl_c_in_a_study_names_resume_as_the_next_step(tmp_path):
    r = subprocess.run([sys.executable, "-c", STUDY_CTRL_C, str(tmp_path / "mc")], capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 2
    assert r.stderr.splitlines() == ["error: interrupted; outputs already written are complete, nothing was left "
                                     "half-written; the chunks finished are kept: the same command with --resume "
                                     "continues the study"], r.stderr


CTRL_C_IN_THE_COMPILED_LOOP = """
import sys
from pathlib import Path
MARK = sys.argv[2]
import sosmc.sim.batch
import sosmc.sim.native as native

def interrupted(self, *arrays):  # a Ctrl-C landing while the compiled loop runs (inside jax.pure_callback)
    Path(MARK).write_text("called")
    raise KeyboardInterrupt

native.Kernel.__call__ = interrupted
sosmc.sim.batch.NATIVE_MIN_WORK = 0  # the compiled loop even for a short study
from sosmc.cli import main
sys.argv = ['sosmc', 'montecarlo', 'depth', '--runs', '8', '--out', sys.argv[1]]
main()
"""


def test_a_ctrl_c_in_the_compiled_loop_is_one_line(tmp_path):
    """JAX logged the callback's KeyboardInterrupt with its traceback and handed it on as a ValueError naming
    it: 85 lines and status 1 for a Ctrl-C during a study's chunk."""
    mark = tmp_path / "called"
    env = dict(os.environ, SOSMC_NATIVE="1")
    r = subprocess.run([sys.executable, "-c", CTRL_C_IN_THE_COMPILED_LOOP, str(tmp_path / "mc"), str(mark)],
                       capture_output=True, text=True, timeout=300, env=env)
    if not mark.exists():
        pytest.skip(f"no compiled loop on this machine: {r.stderr[-200:]}")
    assert r.returncode == 2, r.stderr
    assert r.stderr.splitlines() == ["error: interrupted; outputs already written are complete, nothing was left "
                                     "half-written; the chunks finished are kept: the same command with --resume "
                                     "continues the study"], r.stderr


def test_chunk_of_an_older_table_layout_is_recomputed_on_resume(tmp_path):
    """A chunk written by an earlier sosmc (its column 'd_mass' still called 'mass') is not mixed into the
    table: it is recomputed with a one-line note, and the table is the uninterrupted study's."""
    whole = tmp_path / "whole"
    run_study(spec(), whole, figures=False, note=lambda _m: None)
    part = tmp_path / "part"
    run_study(spec(), part, figures=False, max_chunks=2, note=lambda _m: None)
    old = chunk_path(part, 0)
    pd.read_parquet(old).rename(columns={"d_mass": "mass"}).to_parquet(old, index=False)
    notes = []
    run_study(spec(), part, resume=True, figures=False, note=notes.append)
    stale = [n for n in notes if "recomputing" in n]
    assert len(stale) == 1 and str(old) in stale[0] and "mass" in stale[0], notes
    pd.testing.assert_frame_equal(pd.read_parquet(part / "runs.parquet"), pd.read_parquet(whole / "runs.parquet"))


# --- estimated time, --max-hours, writability --------------------------------------------------------------


def test_estimate_arithmetic_warns_and_refuses():
    """The estimate is the elapsed time plus the remaining chunks shared over the workers at the compiled
    speed (wall minus compile time); a warning beyond an hour, a refusal beyond max_hours with the numbers."""
    s = make_spec(SCN, runs=10_000, chunk_size=100, t_final=T_FINAL)
    timing = Timing(wall_s=130.0, compile_s=10.0, workers=4)  # 120 s per chunk once compiled
    notes = []
    mc_study._estimate(s, timing, 99, 130.0, 100.0, notes.append)
    want_s = 130.0 + math.ceil(99 / 4) * 120.0  # 3130 s: under an hour
    assert notes == [f"estimate: about {want_s / 60:.3g} min in all (100 chunks of 100 runs, 120 s each after "
                     "10 s compiling, on 4 workers)"]
    notes.clear()
    mc_study._estimate(s, timing._replace(workers=1), 99, 130.0, 100.0, notes.append)
    one_worker = f"{(130.0 + 99 * 120.0) / 3600:.3g} h"  # 3.34 h
    assert len(notes) == 1 and notes[0].startswith("warning: ") and f"about {one_worker} (" in notes[0]
    with pytest.raises(ConfigError, match=rf"about {one_worker} .*over --max-hours 2;.*raise --max-hours"):
        mc_study._estimate(s, timing._replace(workers=1), 99, 130.0, 2.0, notes.append)


def test_the_estimate_names_the_loop_that_ran(tmp_path):
    """A user could not tell whether a study ran installed C kernels, C compiled on the spot or JAX."""
    notes = []
    run_study(spec(), tmp_path / "mc", figures=False, note=notes.append)
    (line,) = [n for n in notes if n.startswith("estimate:")]
    assert line.endswith(", on 1 worker; loop: JAX)"), line  # the suite runs the JAX loop (tests/conftest.py)


def test_billion_runs_refused_after_one_chunk_nothing_kept(tmp_path):
    out = tmp_path / "big"
    r = CliRunner().invoke(app, ["montecarlo", SCN, "--runs", "1000000000", "--t-final", str(T_FINAL),
                                 "--chunk-size", "2", "--out", str(out), "--no-figures"])  # spec()'s compiled shape
    assert r.exit_code == 2
    line = [ln for ln in r.output.splitlines() if ln.startswith("error:")]
    assert len(line) == 1 and "Traceback" not in r.output
    assert "--runs 1000000000 would take about" in line[0] and "500000000 chunks of 2 runs" in line[0]
    assert "--max-hours 24" in line[0]
    assert not out.exists()  # a rerun with fewer runs is not blocked by a study.json


def test_unwritable_out_found_before_any_work(tmp_path, monkeypatch):
    def no_work(*_a, **_k):
        raise AssertionError("a chunk ran before the output folder was checked")

    monkeypatch.setattr(mc_cluster, "timed_chunk", no_work)
    blocker = tmp_path / "file"
    blocker.write_text("x")
    r = CliRunner().invoke(app, ["montecarlo", SCN, "--runs", "3", "--t-final", "0.1", "--out",
                                 str(blocker / "sub")])
    assert r.exit_code == 2 and "is not writable" in one_line(r.output) and "--out" in r.output

    ro = tmp_path / "ro"
    ro.mkdir()
    real = files.tempfile.TemporaryFile

    def read_only(*a, dir=None, **k):  # what a read-only file system (EROFS) answers, even to root
        if Path(dir).is_relative_to(ro):
            raise OSError(30, "Read-only file system")
        return real(*a, dir=dir, **k)

    monkeypatch.setattr(files.tempfile, "TemporaryFile", read_only)
    r = CliRunner().invoke(app, ["montecarlo", SCN, "--runs", "3", "--t-final", "0.1", "--out", str(ro)])
    assert r.exit_code == 2 and "Read-only file system" in one_line(r.output)
    assert list(ro.iterdir()) == []


@pytest.mark.skipif(os.name != "posix" or os.geteuid() == 0, reason="root writes through permission bits")
def test_read_only_folder_by_permissions(tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    try:
        with pytest.raises(ConfigError, match="not writable"):
            run_study(spec(), ro, figures=False)
    finally:
        ro.chmod(0o755)


# --- the optional packages -------------------------------------------------------------------------------


def test_run_imports_no_optional_package(tmp_path):
    code = ("import sys\nfrom sosmc.cli import main\nsys.argv = ['sosmc', 'run', 'depth', '--t-final', '1']\n"
            "try:\n    main()\nexcept SystemExit as e:\n    assert not e.code, e.code\n"
            "print(sorted(m for m in ('dask', 'distributed', 'pyarrow') if m in sys.modules))\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip().splitlines()[-1] == "[]"


@pytest.mark.parametrize("missing,args,extra", [
    ("distributed", ["montecarlo", SCN, "--runs", "4", "--chunk-size", "2", "--workers", "2"], "sosmc[dask]"),
    ("distributed", ["montecarlo", SCN, "--runs", "4", "--scheduler", "tcp://127.0.0.1:1"], "sosmc[dask]"),
    ("pyarrow", ["montecarlo", SCN, "--runs", "2"], "sosmc[parquet]"),
    ("pyarrow", ["frontier", SCN], "sosmc[parquet]"),
])
def test_missing_extra_is_named_in_one_line(tmp_path, missing, args, extra):
    r = cli(*args, "--out", tmp_path / "o", env_prelude=f"import sys\nsys.modules[{missing!r}] = None")
    assert r.returncode == 2, r.stderr
    line = one_line(r.stderr)
    assert missing in line and f"pip install '{extra}'" in line
    assert not (tmp_path / "o").exists()


# --- Dask: loopback only, lost workers, lost scheduler, failed start --------------------------------------


@pytest.fixture
def distributed():
    return pytest.importorskip("distributed")

# the study in a subprocess, with short watchdog limits
FAST = ("import sosmc.studies.montecarlo.cluster as c\nc.NO_WORKER_TIMEOUT_S = 3\nc.SCHEDULER_LOST_TIMEOUT_S = 2\n")


def _listening(pid: int) -> list[str]:
    psutil = pytest.importorskip("psutil")
    conns = psutil.Process(pid).net_connections(kind="inet")
    return [c.laddr.ip for c in conns if c.status == psutil.CONN_LISTEN]


def test_local_cluster_listens_on_loopback_only(distributed):
    with mc_cluster.local_cluster(2) as cluster:
        assert cluster.scheduler_address.startswith("tcp://127.0.0.1:")
        with distributed.Client(cluster, timeout=30) as client:
            client.wait_for_workers(2, timeout=60)
            info = client.scheduler_info()
            assert len(info["workers"]) == 2
            for addr, w in info["workers"].items():
                assert addr.startswith("tcp://127.0.0.1:") and w["nanny"].startswith("tcp://127.0.0.1:")
            pids = [os.getpid()] + list(client.run(os.getpid).values())
            # a Ctrl-C reaches the process group: the workers leave it to the command (each printed a traceback)
            assert set(client.run(lambda: signal.getsignal(signal.SIGINT)).values()) == {signal.SIG_IGN}
        for pid in pids:  # the sockets bound by this process (scheduler, nannies) and the worker processes
            ips = _listening(pid)
            assert ips and all(ip == "127.0.0.1" for ip in ips), (pid, ips)
        assert info["services"].get("dashboard") != 8787  # the scheduler's HTTP server: a free port, not 8787


def _spawn(*args) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", *args], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)


def _stop(*procs) -> None:
    for p in procs:
        if p is not None and p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait(timeout=30)


def _wait_processing(client, deadline_s: float = 120) -> None:
    """Until a chunk is running on a worker."""
    t0 = time.monotonic()
    while not any(client.processing().values()):
        assert time.monotonic() - t0 < deadline_s, "no chunk started on the worker"
        time.sleep(0.2)


def _worker(scheduler_file) -> subprocess.Popen:
    return _spawn("distributed.cli.dask_worker", "--scheduler-file", str(scheduler_file), "--no-nanny",
                  "--nthreads", "1", "--host", "127.0.0.1", "--no-dashboard")


def _study(out, address) -> subprocess.Popen:
    code = FAST + "from sosmc.cli import main\nmain()\n"
    return subprocess.Popen([sys.executable, "-c", code, "montecarlo", SCN, "--runs", "4", "--chunk-size", "2",
                             "--t-final", str(T_FINAL), "--controller", "smc", "--no-figures", "--out", str(out),
                             "--scheduler", address], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def test_killed_worker_stops_the_study_pointing_to_resume(tmp_path, distributed):
    """The only worker of a LocalCluster's scheduler is killed mid-chunk: the study stops within the watchdog's
    NO_WORKER_TIMEOUT_S (3 s here) plus polling, in one line naming the lost workers and --resume."""
    worker = study = None
    with mc_cluster.local_cluster(0) as cluster, distributed.Client(cluster, timeout=30) as client:
        sfile = tmp_path / "scheduler.json"
        sfile.write_text(json.dumps({"address": cluster.scheduler_address}))
        try:
            worker = _worker(sfile)
            client.wait_for_workers(1, timeout=120)
            study = _study(tmp_path / "mc", cluster.scheduler_address)
            _wait_processing(client)
            os.killpg(worker.pid, signal.SIGKILL)
            killed = time.monotonic()
            _, err = study.communicate(timeout=60)
            took = time.monotonic() - killed
        finally:
            _stop(worker, study)
    assert study.returncode == 2, err
    line = one_line(err)
    assert "lost the Dask workers" in line and "--resume" in line
    assert took < 3 + 15, took
    assert not (tmp_path / "mc" / "chunks" / STUDY_FILE).exists()  # no chunk saved: nothing blocks a rerun


def test_killed_scheduler_stops_the_study_blaming_the_scheduler(tmp_path, distributed):
    sfile = tmp_path / "scheduler.json"
    scheduler = worker = study = None
    try:
        scheduler = _spawn("distributed.cli.dask_scheduler", "--host", "127.0.0.1", "--port", "0",
                           "--no-dashboard", "--scheduler-file", str(sfile))
        t0 = time.monotonic()
        while not sfile.exists():
            assert time.monotonic() - t0 < 60 and scheduler.poll() is None, "the scheduler did not start"
            time.sleep(0.2)
        time.sleep(0.5)  # the file is written whole before the scheduler accepts clients
        address = json.loads(sfile.read_text())["address"]
        assert address.startswith("tcp://127.0.0.1:")
        worker = _worker(sfile)
        with distributed.Client(address, timeout=30) as client:
            client.wait_for_workers(1, timeout=120)
            study = _study(tmp_path / "mc", address)
            _wait_processing(client)
        os.killpg(scheduler.pid, signal.SIGKILL)
        killed = time.monotonic()
        _, err = study.communicate(timeout=60)
        took = time.monotonic() - killed
    finally:
        _stop(scheduler, worker, study)
    assert study.returncode == 2, err
    line = one_line(err)
    assert "lost the Dask scheduler" in line and "--resume" in line and "worker" not in line.split(";")[0]
    assert took < 2 + 15, took


def test_unreachable_scheduler_leaves_nothing(tmp_path, monkeypatch, distributed):
    monkeypatch.setattr(mc_cluster, "SCHEDULER_TIMEOUT_S", 2)
    out = tmp_path / "u"
    with pytest.raises(SosmcError, match="cannot reach the Dask scheduler"):
        run_study(spec(runs=2), out, scheduler="tcp://127.0.0.1:1", figures=False)
    assert not out.exists()


@pytest.mark.parametrize("args,needle", [
    (["optimal", "heading", "--q", "1e300"], "the cost's gradient is not finite at the start"),
    (["frontier", "heading", "--costates", "", "--no-tune", "--no-report"], "--costates is empty"),
    (["frontier", "heading", "--opt-dt", "0.7", "--no-tune", "--no-report"], "whole multiple of --opt-dt = 0.7"),
    (["montecarlo", "heading", "--runs", "2", "--t-final", "0.01"], "a run needs at least 2 steps"),
    (["montecarlo", "heading", "--runs", "2", "--controller", "smc", "--costate", "receding"],
     "--costate applies to SOSMC only"),
    (["montecarlo", "heading", "--runs", "2", "--scale", "0", "inf"], "both finite (got 0 inf)"),
    (["optimal", "heading", "--control-dt", "0"], "--control-dt must be a finite number > 0 (got 0)"),
    (["montecarlo", "heading", "--runs", "2", "--scheduler", ""], "--scheduler is empty"),
    (["optimal", "heading", "--t-final", "inf"], "--t-final must be a finite number > 0 (got inf)"),
    (["optimal", "heading", "--t-final", "0.005"], "error: '--t-final' = 0.005 must be a whole multiple of --dt = 0.1"),
    (["optimal", "heading", "--t-final", "0.03", "--dt", "0.01", "--control-dt", "0.02"],
     "error: '--t-final' = 0.03 must be a whole multiple of --control-dt = 0.02"),
    (["montecarlo", "heading", "--runs", "2", "--uncertainty", "table2", "--table2-scale", "inf"],
     "--table2-scale must be a finite number >= 0 (got inf)"),
    (["montecarlo", "heading", "--runs", "2", "--uncertainty", "table2", "--scale", "0.5", "1.5"],
     "--scale bounds the factor on the 'reference' coefficients, which --uncertainty table2 does not draw"),
])
def test_study_options_the_second_sweep_found_accepted_are_refused(tmp_path, args, needle):
    """Each was accepted: an optimum 'converged' with an infinite gradient, a frontier without its SOSMC sweep,
    an --opt-dt refused under another name after the sweeps had run, a one-step study, an ignored --costate."""
    from clihelp import assert_clean_error, invoke

    assert_clean_error(invoke(*args, "--out", tmp_path / "out"), needle)
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").rglob("*.parquet"))


@pytest.mark.parametrize("options,needle", [
    (dict(t_final="10"), "--t-final must be a number of seconds (got '10')"),
    (dict(dt=float("nan")), "--dt must be a finite number > 0 (got nan)"),
    (dict(t_final=float("inf")), "--t-final must be a finite number > 0 (got inf)"),
])
def test_a_studys_time_options_are_checked_as_the_runs_are(options, needle):
    """make_spec compared a string with 0 (a TypeError) and let inf through to a check under another name."""
    with pytest.raises(ConfigError, match=re.escape(needle)):
        make_spec("heading", 2, **options)


def test_tune_refuses_a_robust_set_it_cannot_simulate_at_every_step(tmp_path):
    """--robust 1e9 made a list of 1e9 plants before the first step: no output for minutes, then gigabytes."""
    from clihelp import assert_clean_error, invoke

    out = tmp_path / "t.toml"
    assert_clean_error(invoke("tune", "heading", "--path-error-mm", "5", "--robust", "1000000000", "--out", out),
                       "--robust must be 0 <= N <= 10000 (got 1000000000)")
    assert not out.exists()


def test_tune_refuses_to_overwrite_the_scenario_it_tunes(tmp_path):
    from clihelp import assert_clean_error, invoke

    scn = tmp_path / "mine.toml"
    text = (Path(__import__("sosmc").__file__).parent / "scenarios" / "heading.toml").read_text()
    scn.write_text(text)
    assert_clean_error(invoke("tune", scn, "--path-error-mm", "200", "--out", scn), "is the scenario being tuned")
    assert scn.read_text() == text


def test_resume_into_chunks_without_their_study_file_is_refused(tmp_path):
    """Chunk files with no study.json beside them were kept by --resume whatever their seed and settings: a
    study of another seed reported the old one's draws."""
    from clihelp import assert_clean_error, invoke

    (tmp_path / "mc" / "chunks").mkdir(parents=True)
    (tmp_path / "mc" / "chunks" / "chunk_0000.parquet").write_bytes(b"")
    r = invoke("montecarlo", "heading", "--runs", "2", "--resume", "--out", tmp_path / "mc")
    assert_clean_error(r, "holds chunk files but no study.json", "delete")
    assert not (tmp_path / "mc" / "chunks" / STUDY_FILE).exists()


def test_an_energy_study_that_fails_after_making_out_leaves_no_empty_folder(tmp_path, monkeypatch):
    """An error found after --out was made (the thrusters' lag at --dt 0.1; a run that raised) left an empty
    folder; a folder that was there before stays."""
    from sosmc.studies import energy

    res = CliRunner().invoke(app, ["energy", "depth", "--t-final", "1", "--runs", "2", "--dt", "0.1", "--out",
                                   str(tmp_path / "en")])
    assert res.exit_code == 2 and "too long for the thruster lag" in res.output, res.output
    assert not (tmp_path / "en").exists()

    def fail(*_a, **_k):
        raise ConfigError("a run failed")

    monkeypatch.setattr(energy, "_study", fail)
    spec = energy.make_spec("depth", conditions="ideal", controller="smc", t_final=0.1)
    with pytest.raises(ConfigError, match="a run failed"):
        energy.run_energy(spec, tmp_path / "a" / "b" / "c", figures=False)
    (tmp_path / "kept").mkdir()
    with pytest.raises(ConfigError, match="a run failed"):
        energy.run_energy(spec, tmp_path / "kept", figures=False)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["kept"]
