"""Every bad value of the realism inputs (a vehicle's [[thrusters]] and [power], a scenario's actuation,
[current] and [sensors]) ends `sosmc run` in one line naming the field and the fix, exit status 2."""

import re
from pathlib import Path

import numpy as np
import pytest

import sosmc

from clihelp import assert_clean_error, invoke

PKG = Path(sosmc.__file__).parent
VEHICLE = (PKG / "presets" / "auv150.toml").read_text()
SCENARIO = (PKG / "scenarios" / "depth.toml").read_text()


def once(old, new):
    def edit(text):
        assert old in text, old
        return text.replace(old, new, 1)
    return edit


def without_thrusters(text):
    """The preset with neither [[thrusters]] nor [power]."""
    return text[:text.index("[[thrusters]]")]


def without_thruster_blocks(text):
    """The preset's [[thrusters]] removed, its [power] kept."""
    return text[:text.index("[[thrusters]]")] + text[text.index("[power]"):]


def _files(tmp_path, vehicle=VEHICLE, top="", tables=""):
    veh = tmp_path / "veh.toml"
    veh.write_text(vehicle)
    scn = SCENARIO.replace('vehicle = "auv150"', f'vehicle = "{veh}"')
    scn = scn.replace("dt = 0.01 ", top + "\ndt = 0.01 ", 1)
    path = tmp_path / "scn.toml"
    path.write_text(scn + "\n" + tables)
    return path


POWER_CURVE = "efficiency = 0.45               # ASSUMED"

VEHICLE_CASES = {
    "missing key": (once("forward = 120.0                 # N, sized as above\n", ""),
                    ["missing required field 'thrusters[0].forward'"]),
    "unknown key": (once("diameter = 0.15 ", "diametre = 0.15\ndiameter = 0.15 "), ["thrusters[0]", "diametre"]),
    "zero direction": (once("direction = [1.0, 0.0, 0.0]", "direction = [0.0, 0.0, 0.0]"),
                       ["'thrusters[0].direction' is the zero vector"]),
    "direction length": (once("direction = [1.0, 0.0, 0.0]", "direction = [1.0, 0.0]"), ["thrusters[0].direction"]),
    "reverse zero": (once("reverse = 60.0 ", "reverse = 0.0 "), ["'thrusters[0].reverse'", "> 0"]),
    "reverse negative": (once("reverse = 60.0 ", "reverse = -60.0 "), ["'thrusters[0].reverse'", "> 0"]),
    "forward zero": (once("forward = 120.0 ", "forward = 0.0 "), ["'thrusters[0].forward'", "> 0"]),
    "efficiency above 1": (once("efficiency = 0.45 ", "efficiency = 1.5 "),
                           ["'thrusters[0].efficiency' = 1.5 must be in (0, 1]"]),
    "efficiency zero": (once("efficiency = 0.45 ", "efficiency = 0.0 "), ["'thrusters[0].efficiency'"]),
    "time constant zero": (once("time_constant = 0.15 ", "time_constant = 0.0 "),
                           ["'thrusters[0].time_constant'", "below 1 ms", ">= 1e-3 s"]),
    "time constant negative": (once("time_constant = 0.15 ", "time_constant = -0.15 "),
                               ["'thrusters[0].time_constant'", "below 1 ms", ">= 1e-3 s"]),
    "time constant tiny": (once("time_constant = 0.15 ", "time_constant = 1e-5 "),
                           ["'thrusters[0].time_constant'", "below 1 ms"]),
    "rate limit negative": (once("rate_limit = 600.0 ", "rate_limit = -600.0 "), ["'thrusters[0].rate_limit'"]),
    "diameter zero": (once("diameter = 0.15 ", "diameter = 0.0 "), ["'thrusters[0].diameter'"]),
    "diameter vanishing": (once("diameter = 0.15 ", "diameter = 1e-200 "),
                           ["'thrusters[0].diameter' = 1e-200 m must be in [0.001, 100] m"]),
    "position a kilometre off": (once("position = [-2.3, -0.2, 0.0]", "position = [-1e300, -0.2, 0.0]"),
                                 ["'thrusters[0].position'", "is more than 1000 m from the body origin"]),
    "weight zero": (once(POWER_CURVE, "weight = 0.0\n" + POWER_CURVE), ["'thrusters[0].weight'"]),
    "weight huge": (once(POWER_CURVE, "weight = 1e300\n" + POWER_CURVE),
                    ["'thrusters[0].weight' = 1e+300 must be in [1e-06, 1e+06]", "relative to each other"]),
    "no sway authority": (lambda s: s.replace("direction = [0.0, 1.0, 0.0]", "direction = [1.0, 0.0, 0.0]"),
                          ["cannot push in every free DOF", "sway"]),
    "no heave authority": (lambda s: s.replace("direction = [0.0, 0.0, 1.0]", "direction = [0.0, 1.0, 0.0]"),
                           ["cannot push in every free DOF", "heave"]),
    "power curve not increasing": (once(POWER_CURVE, "power_curve = [[-60.0, 100.0], [100.0, 50.0], [50.0, 400.0], "
                                                     "[120.0, 500.0]]\n" + POWER_CURVE),
                                   ["'thrusters[0].power_curve'", "increase strictly", "pair 2 has 50 N after 100 N"]),
    "power curve short of forward": (once(POWER_CURVE, "power_curve = [[-60.0, 100.0], [100.0, 400.0]]\n"
                                          + POWER_CURVE),
                                     ["'thrusters[0].power_curve' must cover", "[-60, 120] N"]),
    "power curve short of reverse": (once(POWER_CURVE, "power_curve = [[-30.0, 100.0], [120.0, 400.0]]\n"
                                          + POWER_CURVE), ["'thrusters[0].power_curve' must cover"]),
    "power curve one point": (once(POWER_CURVE, "power_curve = [[0.0, 1.0]]\n" + POWER_CURVE),
                              ["'thrusters[0].power_curve'", "at least 2"]),
    "power curve negative power": (once(POWER_CURVE, "power_curve = [[-60.0, -1.0], [120.0, 400.0]]\n"
                                        + POWER_CURVE), ["'thrusters[0].power_curve'", ">= 0 W", "pair 0 has -1 W at -60 N"]),
    "empty name": (once('name = "main_starboard"', 'name = ""'),
                   ["'thrusters[1].name' = '' is empty, but it names the netCDF variables thrust_<name>"]),
    "duplicate names": (once('name = "main_starboard"', 'name = "main_port"'),
                        ["'thrusters[1].name' = 'main_port' is used twice"]),
    "power without thrusters": (without_thruster_blocks, ["'power' is given but no '[[thrusters]]'"]),
    "missing battery": (once("battery = 4000.0 ", "# "), ["missing required field 'power.battery'"]),
    "battery zero": (once("battery = 4000.0 ", "battery = 0.0 "), ["'power.battery'", "> 0"]),
    "hotel negative": (once("hotel = 150.0 ", "hotel = -1.0 "), ["'power.hotel'"]),
    "water density zero": (once("water_density = 1025.0 ", "water_density = 0.0 "), ["'power.water_density'"]),
    "power unknown key": (once("hotel = 150.0 ", "hotel = 150.0\nvoltage = 48.0 "), ["power", "voltage"]),
    "thrusters not tables": (lambda s: "thrusters = 3\n" + without_thrusters(s), ["'thrusters' must be an array"]),
}


@pytest.mark.parametrize("case", list(VEHICLE_CASES))
def test_a_bad_thruster_layout_is_named(tmp_path, case):
    edit, needles = VEHICLE_CASES[case]
    bad = edit(VEHICLE)
    assert bad != VEHICLE
    assert_clean_error(invoke("run", _files(tmp_path, vehicle=bad)), *needles)


SCENARIO_CASES = {
    "actuation unknown": (dict(top='actuation = "magic"'), ["'actuation' = 'magic' is unknown", "ideal, thrusters"]),
    "actuation not a string": (dict(top="actuation = 1"), ["'actuation' must be a string"]),
    "thrusters without a layout": (dict(vehicle=without_thrusters(VEHICLE), top='actuation = "thrusters"'),
                                   ["has no '[[thrusters]]'", 'actuation = "ideal"']),
    "current unknown key": (dict(tables="[current]\nspeed = 0.3\n"), ["current", "speed"]),
    "current negative sigma": (dict(tables="[current]\nspeed_sigma = -0.1\n"), ["'current.speed_sigma'", ">= 0"]),
    "current negative direction sigma": (dict(tables="[current]\ndirection_sigma_deg = -1.0\n"),
                                         ["'current.direction_sigma_deg'", ">= 0"]),
    "current direction sigma above 180": (dict(tables="[current]\ndirection_sigma_deg = 200.0\n"),
                                          ["'current.direction_sigma_deg' = 200 deg must be <= 180"]),
    "current tau zero": (dict(tables="[current]\nspeed_tau = 0.0\n"), ["'current.speed_tau'", "> 0"]),
    "current huge velocity": (dict(tables="[current]\nvelocity = [10.0, 0.0, 0.0]\n"),
                              ["'current.velocity' = [10, 0, 0] m/s", "beyond 5 m/s"]),
    "current huge with sigma": (dict(tables="[current]\nvelocity = [4.0, 0.0, 0.0]\nspeed_sigma = 1.0\n"),
                                ["'current.velocity'", "beyond 5 m/s"]),
    "current velocity length": (dict(tables="[current]\nvelocity = [0.1, 0.2]\n"), ["'current.velocity'"]),
    "current known not bool": (dict(tables="[current]\nknown = 1\n"), ["'current.known' must be true or false"]),
    "current bad seed": (dict(tables="[current]\nseed = -1\n"), ["'current.seed'"]),
    "sensors dt not a multiple": (dict(tables="[sensors]\ndt = 0.015\n"), ["sensors.dt", "multiple"]),
    "sensors dt zero": (dict(tables="[sensors]\ndt = 0.0\n"), ["'sensors.dt'", "> 0"]),
    "sensors negative sigma": (dict(tables="[sensors]\nvelocity_sigma = [-0.1, 0.0, 0.0, 0.0, 0.0, 0.0]\n"),
                               ["'sensors.velocity_sigma'", ">= 0"]),
    "sensors negative pose sigma": (dict(tables="[sensors]\npose_sigma = [0.0, 0.0, -1.0, 0.0, 0.0, 0.0]\n"),
                                    ["'sensors.pose_sigma'", ">= 0"]),
    "sensors huge attitude noise": (dict(tables="[sensors]\npose_sigma = [0.0, 0.0, 0.0, 0.0, 0.0, 60.0]\n"),
                                    ["'sensors.pose_sigma' = [0, 0, 0, 0, 0, 60]", "45 deg", "degrees"]),
    "sensors huge position noise": (dict(tables="[sensors]\npose_sigma = [1e300, 0.0, 0.0, 0.0, 0.0, 0.0]\n"),
                                    ["'sensors.pose_sigma' = [1e+300, 0, 0, 0, 0, 0]", "position noise of 1000 m"]),
    "sensors huge velocity noise": (dict(tables="[sensors]\nvelocity_sigma = [0.0, 7.0, 0.0, 0.0, 0.0, 0.0]\n"),
                                    ["'sensors.velocity_sigma'", "a velocity noise of 5 m/s or more"]),
    "sensors huge turn-rate noise": (dict(tables="[sensors]\nvelocity_sigma = [0.0, 0.0, 0.0, 0.0, 0.0, 90.0]\n"),
                                     ["'sensors.velocity_sigma'", "a turn-rate noise of 45 deg/s", "in deg/s"]),
    "sensors sigma length": (dict(tables="[sensors]\nvelocity_sigma = [0.1, 0.1]\n"), ["'sensors.velocity_sigma'"]),
    "sensors unknown key": (dict(tables="[sensors]\nrate = 10.0\n"), ["sensors", "rate"]),
    "dt too long for the lag": (dict(vehicle=VEHICLE.replace("time_constant = 0.25 ", "time_constant = 0.015 ", 1),
                                     top='actuation = "thrusters"'),
                                ["dt = 0.01 s is too long for the thruster lag", "'vertical_fore'",
                                 "time_constant = 0.015 s", "dt <= 0.0075 s"]),
    "authors numerics with thrusters": (dict(top='numerics = "authors"\nactuation = "thrusters"'),
                                        ["numerics", "exact"]),
    "authors numerics with a current": (dict(top='numerics = "authors"', tables="[current]\nvelocity = [0.1, 0, 0]\n"),
                                        ["numerics", "exact"]),
}


@pytest.mark.parametrize("case", list(SCENARIO_CASES))
def test_a_bad_realism_setting_is_named(tmp_path, case):
    files, needles = SCENARIO_CASES[case]
    assert_clean_error(invoke("run", _files(tmp_path, **files)), *needles)


def test_the_command_line_realism_options_are_checked(tmp_path):
    assert_clean_error(invoke("run", "depth", "--actuation", "magic"), "'magic' is unknown", "ideal, thrusters")
    assert_clean_error(invoke("run", "depth", "--numerics", "authors", "--actuation", "thrusters"),
                       "numerics", "exact")
    assert_clean_error(invoke("run", "depth", "--actuation", "thrusters", "--dt", "0.1"),
                       "dt = 0.1 s is too long for the thruster lag", "dt <= 0.075 s")
    plain = _files(tmp_path, vehicle=without_thrusters(VEHICLE))
    assert_clean_error(invoke("run", plain, "--actuation", "thrusters"), "has no '[[thrusters]]'")
    # the sensors' period must stay a multiple of a --dt given on the command line
    noisy = _files(tmp_path, tables="[sensors]\ndt = 0.05\n")
    assert_clean_error(invoke("run", noisy, "--dt", "0.02"), "sensors.dt")
    # --numerics authors (its 0.1 s step) with sensors: the cause is the numerics, not the sensors' period
    assert_clean_error(invoke("run", noisy, "--numerics", "authors"), "'[sensors]' run with numerics 'exact'")


def test_the_unedited_files_are_accepted(tmp_path):
    """The fixtures themselves are valid: each failure above comes from its one edit."""
    path = _files(tmp_path, top='actuation = "thrusters"',
                  tables="[current]\nvelocity = [0.2, 0.0, 0.0]\n[sensors]\ndt = 0.05\n")
    r = invoke("run", path, "--t-final", "0.1")
    assert r.exit_code == 0, r.output
    assert re.search(r"energy", r.output), r.output


def test_a_direction_of_huge_entries_is_normalised_without_overflow(tmp_path):
    """[1e308, 1e308, 0]: its norm overflowed to inf and the direction became zero, with only a warning."""
    from sosmc.io.vehicles import read_vehicle

    path = tmp_path / "v.toml"
    path.write_text(VEHICLE.replace("direction = [1.0, 0.0, 0.0]", "direction = [1e308, 1e308, 0.0]", 1))
    _, thr = read_vehicle(str(path))
    assert np.allclose(np.asarray(thr.T)[:3, 0], [np.sqrt(0.5), np.sqrt(0.5), 0.0])  # T = [d; r x d]
