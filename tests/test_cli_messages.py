"""Messages a new user's sweep found untrue or unclear: a Δ line with no pair run, duplicate or empty items in the
frontier's comma lists, an --out that is a dangling symbolic link, a scenario name given twice, and lines wrapped at
80 columns when the output is piped."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

from sosmc.errors import SosmcError

from clihelp import assert_clean_error, invoke

SRC = str(Path(__file__).resolve().parents[1] / "src")


@pytest.mark.parametrize("controller", ["smc", "sosmc"])
def test_energy_with_one_controller_prints_no_delta(tmp_path, controller):
    """One controller ran: no pair, so neither a Δ row nor the line explaining Δ."""
    res = invoke("energy", "depth", "-c", controller, "--conditions", "ideal", "--t-final", "0.1", "--no-figures",
                 "--out", tmp_path / "e")
    assert res.exit_code == 0, res.output
    assert "Δ" not in res.output and "SOSMC - SMC" not in res.output
    assert f"{controller.upper()} only, no paired difference (--controller both runs SMC and SOSMC" in res.output


FRONTIER = ("frontier", "depth", "--no-tune", "--no-report")


@pytest.mark.parametrize("option, value, needles", [
    ("--delta-scales", "1,,1", ("--delta-scales has an empty item in '1,,1'",)),
    ("--delta-scales", "0.5,1,", ("--delta-scales has an empty item",)),
    ("--delta-scales", "1,1", ("--delta-scales", "'1' is given twice", "give each value once")),
    ("--delta-scales", "1,1.0", ("--delta-scales", "'1' is given twice")),
    ("--lambda-scales", "2,1,2", ("--lambda-scales", "'2' is given twice")),
    ("--q-scales", "1,1,1", ("--q-scales", "'1' is given 3 times")),
    ("--bandwidth-scales", ",1", ("--bandwidth-scales has an empty item",)),
    ("--nmpc-scales", "3,3", ("--nmpc-scales", "'3' is given twice")),
    ("--controllers", "smc,,sosmc", ("--controllers has an empty item",)),
    ("--controllers", "smc,sosmc,smc", ("--controllers", "controller 'smc' is given twice")),
    ("--costates", "windowed,windowed", ("--costates", "costate mode 'windowed' is given twice")),
])
def test_frontier_comma_lists_refuse_empty_items_and_duplicates(tmp_path, option, value, needles):
    assert_clean_error(invoke(*FRONTIER, option, value, "--out", tmp_path / "f"), *needles)
    assert not (tmp_path / "f").exists()  # refused before any work


def test_frontier_comma_lists_still_accept_a_plain_list():
    from sosmc.cli._options import parse_floats, split_list

    assert parse_floats(" 0, 0.5 ,2", "--delta-scales") == (0.0, 0.5, 2.0)
    assert split_list("smc, sosmc", "--controllers") == ("smc", "sosmc")
    assert split_list("", "--costates") == ()  # empty: the caller's own "--costates is empty"
    with pytest.raises(SosmcError, match="--delta-scales must hold non-negative numbers"):
        parse_floats("", "--delta-scales")


@pytest.mark.skipif(os.name != "posix", reason="symbolic links")
@pytest.mark.parametrize("command", [
    ("montecarlo", "depth", "--runs", "2"),
    ("montecarlo", "depth", "--runs", "2", "--resume"),
    ("energy", "depth", "--conditions", "ideal", "--t-final", "0.1"),
    FRONTIER,
    ("optimal", "depth"),
])
def test_out_that_is_a_dangling_link_is_named(tmp_path, command):
    link = tmp_path / "out"
    link.symlink_to(tmp_path / "missing" / "x")
    assert_clean_error(invoke(*command, "--out", link), f"--out '{link}' is a symbolic link to "
                       f"'{tmp_path / 'missing' / 'x'}', which does not exist", "remove the link",
                       "create its target folder", "choose another --out")
    assert link.is_symlink() and not link.exists()
    # a folder below the link: the link is named
    assert_clean_error(invoke(*command, "--out", link / "sub"), f"'{link}' is a symbolic link", "remove the link")
    (tmp_path / "a").symlink_to(tmp_path / "b")  # a loop of links keeps its own message
    (tmp_path / "b").symlink_to(tmp_path / "a")
    assert_clean_error(invoke(*command, "--out", tmp_path / "a"), "is a loop of symbolic links")


@pytest.mark.skipif(os.name != "posix", reason="symbolic links")
def test_energy_library_names_a_dangling_out_link(tmp_path):
    from sosmc.studies.energy import make_spec, run_energy

    link = tmp_path / "out"
    link.symlink_to(tmp_path / "missing")
    with pytest.raises(SosmcError, match="is a symbolic link to .* which does not exist; remove the link"):
        run_energy(make_spec("depth", conditions="ideal", controller="smc", t_final=0.1), link, figures=False)


def test_frontier_scenario_given_twice(tmp_path):
    assert_clean_error(invoke("frontier", "depth", "depth", "--out", tmp_path / "f"),
                       "the scenario 'depth' is given 2 times; give each scenario once")
    copy = tmp_path / "mine.toml"  # another file, the same name inside it
    copy.write_text((Path(SRC) / "sosmc" / "scenarios" / "depth.toml").read_text())
    assert_clean_error(invoke("frontier", "depth", copy, "--out", tmp_path / "f"),
                       f"the scenarios 'depth' and '{copy}' have the same name 'depth'", "give each scenario once",
                       "another 'name'")
    assert not (tmp_path / "f").exists()


def _piped(*args, cwd):
    env = {k: v for k, v in os.environ.items() if k not in ("COLUMNS", "LINES")}
    env["PYTHONPATH"] = SRC + os.pathsep + os.environ.get("PYTHONPATH", "")
    return subprocess.run([sys.executable, "-m", "sosmc.cli", *args], stdout=subprocess.PIPE,
                          stderr=subprocess.PIPE, stdin=subprocess.DEVNULL, text=True, env=env, cwd=cwd, timeout=300)


def test_piped_output_is_not_wrapped_at_80_columns(tmp_path):
    p = _piped("run", "depth", "-c", "smc", "--t-final", "0.1", "--out", "r.nc", cwd=tmp_path)
    assert p.returncode == 0, p.stderr
    pose = [ln for ln in p.stdout.splitlines() if ln.startswith("final pose:")]
    assert len(pose) == 1 and len(pose[0]) > 80, p.stdout
    assert pose[0].endswith(" deg") and "psi = " in pose[0], p.stdout  # the whole line, unbroken
    # a long one-line error stays one line
    long = tmp_path / ("a_rather_long_folder_name_" * 4) / "out"
    p = _piped("frontier", "depth", "--delta-scales", "1,,1", "--out", str(long), cwd=tmp_path)
    assert p.returncode == 2 and p.stdout == ""
    lines = p.stderr.rstrip("\n").split("\n")
    assert len(lines) == 1 and lines[0].startswith("error: --delta-scales has an empty item"), p.stderr
