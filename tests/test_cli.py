"""Every bad input gets one clean line and exit status 2; outputs are never half-written."""

import importlib.resources as res
import os

import pytest
import xarray as xr


from clihelp import assert_clean_error, invoke, runner


def builtin_text(name):
    return (res.files("sosmc") / "scenarios" / f"{name}.toml").read_text()


def vehicle_text():
    return (res.files("sosmc") / "presets" / "auv150.toml").read_text()


def test_scenarios_lists_the_paper_scenarios():
    r = invoke("scenarios")
    assert r.exit_code == 0
    for name in ("depth", "heading", "lawnmower_25x15", "lawnmower_20x10", "lawnmower_30x20"):
        assert name in r.output


def test_run_prints_metrics_and_writes_netcdf(tmp_path):
    out = tmp_path / "run.nc"
    r = invoke("run", "heading", "--controller", "sosmc", "--t-final", "2", "--out", out)
    assert r.exit_code == 0, r.output
    assert "effort" in r.output and "path_error_avg_mm" in r.output
    ds = xr.open_dataset(out, decode_times=False)
    assert ds.attrs["controller"] == "sosmc" and ds.attrs["costate"] == "windowed"
    assert ds.attrs["t_final"] == 2.0 and ds.attrs["dt"] == 0.01 and ds.attrs["uncertainty"] == "reference"
    assert ds.time.attrs["units"].startswith("seconds since") and ds.time.values[-1] == 2.0
    assert ds.f_X.attrs["units"] == "N" and ds.f_N.attrs["units"] == "N m"
    for v in ("x", "psi", "u", "r", "x_d", "psi_d", "u_d", "r_d", "path_error", "yaw_error", "f_X", "f1_Y", "f2_N",
              "f3_X", "sigma_r", "costate_u", "costate_psi"):
        assert v in ds, v
    assert ds.sizes["time"] == 201
    ds.close()


@pytest.mark.parametrize(
    "args,needle",
    [
        (["run", "nosuch"], "unknown scenario 'nosuch'"),
        (["run", "missing.toml"], "does not exist"),
        (["run", "heading", "--controller", "lqr"], "unknown controller 'lqr'"),
        (["run", "heading", "--costate", "forward"], "unknown costate mode 'forward'"),
        (["run", "heading", "-c", "smc", "--costate", "receding"], "--costate applies to SOSMC only"),
        (["run", "heading", "--costate", ""], "unknown costate mode ''"),  # an empty one ran the scenario's
        (["run", "heading", "--uncertainty", ""], "unknown uncertainty ''"),
        (["run", "heading", "--seed", "5"], "--seed draws the 'random' uncertainty, but this run's is 'reference'"),
        (["run", "heading", "-c", "lqr", "--costate", "windowed"], "unknown controller 'lqr'"),
        (["run", "heading", "--uncertainty", "huge", "--seed", "1"], "unknown uncertainty 'huge'"),
        (["run", "heading", "--uncertainty", "huge"], "unknown uncertainty 'huge'"),
        (["run", "heading", "--dt", "0"], "--dt must be a finite number > 0"),
        (["run", "heading", "--dt", "-0.01"], "--dt must be a finite number > 0"),
        (["run", "heading", "--t-final", "0"], "--t-final must be a finite number > 0"),
        (["run", "heading", "--t-final", "-5"], "--t-final must be a finite number > 0"),
        (["run", "heading", "--t-final", "inf"], "--t-final must be a finite number > 0"),
        (["run", "heading", "--t-final", "1e308", "--dt", "1e-300"],
         "more than the 1e+09 a run may have; use a smaller '--t-final' or a larger --dt"),
        (["run", "heading", "--out", "/nonexistent_dir_sosmc/x.nc"], "does not exist; create it first"),
        (["run", "heading", "--dt", "0.03", "--t-final", "1"], "'--t-final' = 1 must be a whole multiple of --dt = 0.03"),
        (["run", "heading", "--numerics", "simulink"], "unknown --numerics 'simulink'"),
        (["reproduce", "--numerics", "authors"], "unknown --numerics 'authors'"),
        (["montecarlo", "heading", "--runs", "2", "--numerics", "simulink"], "unknown --numerics 'simulink'"),
    ],
)
def test_bad_command_line_values(args, needle):
    assert_clean_error(invoke(*args), needle)


def test_a_file_that_is_not_a_scenario_is_named_for_what_it_is(tmp_path):
    """A vehicle file, a device, a pipe and a dangling link given as the scenario: each said for what it is (a
    pipe used to be read, which waits for a writer); and a dangling link as --out names the folder it leads to."""
    vehicle = tmp_path / "veh.toml"
    vehicle.write_text(vehicle_text())
    assert_clean_error(invoke("run", vehicle), "describes a vehicle, not a scenario")
    assert_clean_error(invoke("run", "/dev/null"), "is not a regular file")
    os.mkfifo(tmp_path / "pipe.toml")
    assert_clean_error(invoke("run", tmp_path / "pipe.toml"), "is not a regular file")
    (tmp_path / "link.toml").symlink_to(tmp_path / "gone.toml")
    assert_clean_error(invoke("run", tmp_path / "link.toml"), "is a symbolic link to nothing")
    (tmp_path / "out.nc").symlink_to("/nonexistent_dir_sosmc/x.nc")
    assert_clean_error(invoke("run", "heading", "--out", tmp_path / "out.nc"),
                       "the folder '/nonexistent_dir_sosmc' does not exist")


def test_an_out_that_is_a_link_is_written_through_and_a_loop_of_links_refused(tmp_path):
    """--out a symbolic link: the file it points to is written and the link kept (the write replaced the link,
    while the checks looked where it pointed); a loop of links is one line (it was a RuntimeError traceback)."""
    (tmp_path / "data").mkdir()
    link = tmp_path / "run.nc"
    link.symlink_to(tmp_path / "data" / "real.nc")
    r = invoke("run", "heading", "-c", "smc", "--t-final", "0.5", "--out", link)
    assert r.exit_code == 0, r.output
    assert link.is_symlink() and (tmp_path / "data" / "real.nc").is_file()
    (tmp_path / "a.nc").symlink_to(tmp_path / "b.nc")
    (tmp_path / "b.nc").symlink_to(tmp_path / "a.nc")
    assert_clean_error(invoke("run", "heading", "--out", tmp_path / "a.nc"), "is a loop of symbolic links")
    (tmp_path / "c").symlink_to(tmp_path / "d")
    (tmp_path / "d").symlink_to(tmp_path / "c")
    assert_clean_error(invoke("optimal", "heading", "--out", tmp_path / "c" / "o"), "is a loop of symbolic links")


def test_usage_error_for_a_non_number_is_status_2():
    r = invoke("run", "heading", "--dt", "abc")
    assert r.exit_code == 2 and "Traceback" not in r.output


@pytest.mark.parametrize(
    "edit,needle",
    [
        (lambda s: s.replace("[reference]", "[reference\n"), "not valid TOML"),
        (lambda s: s.replace("t_final = 30.0", "t_final = 30.0\ntfinal = 3"), "unknown key 'tfinal'"),
        (lambda s: s.replace("gamma = 1.5", "gamma = 1.5\ngama = 2"), "unknown key 'controller.gama'"),
        (lambda s: s.replace("t_final = 30.0", "t_final = -1.0"), "'t_final' must be > 0"),
        (lambda s: s.replace("dt = 0.01", "dt = 0.0"), "'dt' must be > 0"),
        (lambda s: s.replace('kind = "heading"', 'kind = "spiral"'), "'reference.kind' = 'spiral' is unknown"),
        (lambda s: s.replace('costate = "windowed"', 'costate = "x"'), "'controller.costate'"),
        (lambda s: s.replace("t_final = 30.0", 't_final = 30.0\nnumerics = "rk45"'), "'numerics' = 'rk45' is unknown"),
        (lambda s: s.replace("lambda = [1.0, 1.0, 8.0, 1.0, 3.0, 1.0]", "lambda = [1.0, 2.0]"),
         "'controller.lambda' must have 6 entries"),
        (lambda s: s.replace('vehicle = "auv150"', 'vehicle = "auv999"'), "unknown vehicle 'auv999'"),
        (lambda s: s.replace('vehicle = "auv150"', 'vehicle = "nothere.toml"'), "does not exist"),
        (lambda s: s.replace("attitude_deg = [0.0, 0.0, 0.0]", "attitude_deg = [10.0, 0.0, 0.0]"),
         "'initial.attitude_deg' must be 0 on the vehicle's locked angles"),
        (lambda s: s.replace("position = [0.0, 0.0, 0.0]", "from_reference = 1"),
         "'initial.from_reference' must be true or false"),
        (lambda s: s + "\nzz = " + "[" * 5000 + "]" * 5000 + "\n", "nests arrays or tables too deeply"),
        (lambda s: s.replace("t_final = 30.0", "t_final = 30.0\ncontrol_dt = 40.0"),
         "'control_dt' = 40 s is longer than the run ('t_final' = 30 s)"),
        (lambda s: s + "\n[sensors]\ndt = 40.0\n", "'sensors.dt' = 40 s is longer than the run"),
        (lambda s: s + "\n[current]\nvelocity = [1e300, 0.0, 0.0]\n", "'current.velocity' = [1e+300, 0, 0] m/s"),
        (lambda s: s.replace("t_final = 30.0", "t_final = 30.0\ncontrol_dt = 1e300"),
         "more than the 1e+09 a run may have; use a smaller 'control_dt' or a larger dt"),  # not "a shorter run"
    ],
)
def test_bad_scenario_files(tmp_path, edit, needle):
    path = tmp_path / "bad.toml"
    path.write_text(edit(builtin_text("heading")))
    assert_clean_error(invoke("run", path), needle)


@pytest.mark.parametrize(
    "edit,needle",
    [
        (lambda s: s.replace("quadratic = [120.0,", "quadratic = [-120.0,"), "'damping.quadratic' entries must be >= 0"),
        (lambda s: s.replace("mass = 490.0", "mass = -1.0"), "'rigid_body.mass' must be > 0"),
        (lambda s: s.replace("inertia = [17.1, 632.0, 630.0]", "inertia = [17.1, 632.0]"),
         "'rigid_body.inertia' must have 3 entries"),
        (lambda s: s.replace("diagonal = [49.0, 836.0, 836.0, 0.0, 1204.0, 1204.0]",
                             "matrix = [[49,0,0,0,0,1],[0,836,0,0,0,0],[0,0,836,0,0,0],[0,0,0,0,0,0],"
                             "[0,0,0,0,1204,0],[0,0,0,0,0,1204]]"), "must be symmetric"),
        (lambda s: s.replace('locked = ["roll"]', "locked = []"), "fully actuated"),
        (lambda s: s.replace('locked = ["roll"]', 'locked = ["rol"]'), "unknown degree of freedom 'rol'"),
        (lambda s: s.replace('locked = ["roll"]', 'locked = ["roll", "roll"]'), "names 'roll' more than once"),
        (lambda s: s.replace('locked = ["roll"]', 'locked = ["surge", "sway", "heave", "roll", "pitch", "yaw"]'),
         "locks all six DOFs"),
        (lambda s: s.replace('locked = ["roll"]', 'locked = ["roll"]\nB = [[1,0,0,0,0],[0,1,0,0,0],[0,0,1,0,0],'
                             '[0,0.5,0,0,0],[0,0,0,1,0],[0,0,0,0,1]]'), "non-zero rows for the locked DOF(s) roll"),
        (lambda s: s.replace("r_G = [0.0, 0.0, 0.012]", "r_G = [0.0, 0.0, 0.012]\nrg = 1"),
         "unknown key 'rigid_body.rg'"),
        (lambda s: s.replace("diagonal = [49.0, 836.0, 836.0, 0.0, 1204.0, 1204.0]",
                             "diagonal = [49.0, 836.0, 836.0, 0.0, 1204.0, 1204.0]\nmatrix = ["
                             + ",".join(["[0,0,0,0,0,0]"] * 6) + "]"),
         "'added_mass' gives both 'diagonal' and 'matrix'; give one of them"),
        (lambda s: s.replace("inertia = [17.1, 632.0, 630.0]", "inertia = 600.0"),
         "'rigid_body.inertia' must be a list of 3 numbers (got the single number 600.0)"),
    ],
)
def test_invalid_vehicle_files(tmp_path, edit, needle):
    (tmp_path / "veh.toml").write_text(edit(vehicle_text()))
    (tmp_path / "scn.toml").write_text(builtin_text("heading").replace('vehicle = "auv150"', 'vehicle = "veh.toml"'))
    assert_clean_error(invoke("run", tmp_path / "scn.toml"), needle)


def test_non_positive_definite_mass_matrix_is_rejected(tmp_path):
    text = vehicle_text().replace("diagonal = [49.0, 836.0, 836.0, 0.0, 1204.0, 1204.0]",
                                  "matrix = [[49,0,0,0,0,0],[0,836,0,0,0,0],[0,0,836,0,0,0],[0,0,0,0,0,0],"
                                  "[0,0,0,0,-2000,0],[0,0,0,0,0,1204]]")
    (tmp_path / "veh.toml").write_text(text)
    (tmp_path / "scn.toml").write_text(builtin_text("heading").replace('vehicle = "auv150"', 'vehicle = "veh.toml"'))
    assert_clean_error(invoke("run", tmp_path / "scn.toml"), "not positive definite")


def test_divergence_is_a_clean_error_and_leaves_an_existing_output_untouched(tmp_path):
    out = tmp_path / "run.nc"
    out.write_bytes(b"previous results")
    r = invoke("run", "heading", "--controller", "smc", "--dt", "1.0", "--out", out)
    assert_clean_error(r, "simulation diverged in the step from t =")
    assert out.read_bytes() == b"previous results"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run.nc"]


def test_out_that_is_a_folder_is_rejected_before_simulating(tmp_path):
    (tmp_path / "d.nc").mkdir()
    assert_clean_error(invoke("run", "heading", "--t-final", "1", "--out", tmp_path / "d.nc"), "is a folder")


def test_outputs_have_the_usual_permissions(tmp_path):
    import os
    import stat

    out = tmp_path / "run.nc"
    assert invoke("run", "heading", "--t-final", "1", "--out", out).exit_code == 0
    umask = os.umask(0)
    os.umask(umask)
    assert stat.S_IMODE(out.stat().st_mode) == 0o666 & ~umask


def test_reproduce_rejects_a_file_as_output_folder(tmp_path):
    f = tmp_path / "afile"
    f.write_text("x")
    assert_clean_error(invoke("reproduce", "--out", f), "is not a folder")


def test_running_out_of_memory_inside_xla_is_one_line():
    """XLA's RESOURCE_EXHAUSTED (a JaxRuntimeError) or Python's MemoryError in any command: one line naming what
    to ask less of, status 2 (a study's chunk gave a traceback)."""
    from sosmc.cli.app import user_errors

    class JaxRuntimeError(RuntimeError):  # the name jax.errors gives it
        pass

    for exc in (JaxRuntimeError("RESOURCE_EXHAUSTED: Out of memory allocating 4000000040 bytes."), MemoryError()):
        @user_errors
        def command(exc=exc):
            raise exc

        r = runner.invoke(typer_app(command), [])
        assert_clean_error(r, "ran out of memory", "--t-final", "--chunk-size")

    @user_errors
    def other():
        raise JaxRuntimeError("INTERNAL: something else")

    with pytest.raises(JaxRuntimeError):  # anything else is not disguised
        other()


def typer_app(fn):
    import typer

    one = typer.Typer()
    one.command()(fn)
    return one


def test_paths_that_are_not_what_they_should_be_are_named_as_such(tmp_path):
    """A folder given as the scenario, an --out inside a file: the message says so (it said "does not exist")."""
    assert_clean_error(invoke("run", tmp_path), "is a folder; give the path of a .toml file")
    (tmp_path / "afile").write_text("")
    assert_clean_error(invoke("run", "heading", "--out", tmp_path / "afile" / "x.nc"), "'", "is a file, not a folder")
    assert_clean_error(invoke("optimal", "heading", "--t-final", "0.1"), "'--dt' = 0.1 s leaves 1 step in '--t-final' "
                       "= 0.1 s; a run needs at least 2 steps (--dt <= --t-final / 2")


def test_optimal_checks_its_horizon_against_its_own_step_not_the_scenarios(monkeypatch):
    """--t-final 0.015 --dt 0.005 was refused as no multiple of the scenario's dt (0.01), which the optimum
    does not step at. The solver is replaced by one that records what it was given (solving compiles for 30 s)."""
    import sosmc.cli.optimal as command

    given = {}

    class Solved(Exception):
        pass

    def solver(scn, **options):
        given.update(options, t_final=scn.t_final)
        raise Solved

    monkeypatch.setattr(command, "solve", solver)
    res = invoke("optimal", "heading", "--t-final", "0.015", "--dt", "0.005")
    assert isinstance(res.exception, Solved), res.output
    assert given["t_final"] == 0.015 and given["dt"] == given["control_dt"] == 0.005
    assert_clean_error(invoke("optimal", "heading", "--t-final", "0.0125", "--dt", "0.005"),
                       "'--t-final' = 0.0125 must be a whole multiple of --dt = 0.005")


def test_a_scenario_file_with_a_byte_order_mark_is_read(tmp_path):
    """Some Windows editors start a UTF-8 file with a byte-order mark, which TOML's parser calls invalid."""
    text = (res.files("sosmc") / "scenarios" / "heading.toml").read_text()
    (tmp_path / "bom.toml").write_bytes(b"\xef\xbb\xbf" + text.encode())
    from sosmc.io.scenarios import load_scenario

    assert load_scenario(str(tmp_path / "bom.toml")).to_dict() == load_scenario("heading").to_dict()


def test_the_python_api_refuses_options_that_do_not_apply():
    """The command line refused --costate without SOSMC and --seed without the random uncertainty, while
    sosmc.simulate with the same arguments ignored them."""
    import sosmc
    from sosmc.errors import ConfigError

    with pytest.raises(ConfigError, match="--costate applies to SOSMC only"):
        sosmc.simulate("heading", "smc", costate="receding", record=False)
    with pytest.raises(ConfigError, match="--seed draws the 'random' uncertainty"):
        sosmc.simulate("heading", "sosmc", seed=5, record=False)
