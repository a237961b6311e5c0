"""Every parameter checked where it enters: a TOML file's key or a CLI flag with a wrong type, range or choice is one
line naming it, exit 2; random numbers on every numeric flag give exit 0 or 2, never a traceback."""

import math

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from parkingtwin.cli import main
from tests.conftest import ICPARK
from tests.osm.maps import osm_lot_without_floor


def _err(capsys) -> str:
    lines = [x for x in capsys.readouterr().err.strip().splitlines() if not x.startswith("warning:")]
    assert len(lines) == 1 and lines[0].startswith("parkingtwin: error: "), lines
    return lines[0]


@pytest.mark.parametrize("section, line, fragment", [
    ("geometry", 'ceiling = "no"', "[geometry] ceiling: must be true or false, not 'no'"),
    ("geometry", 'voxel_m = "0.2"', "[geometry] voxel_m: must be a number, not '0.2'"),
    ("fusion", 'max_width_px = "640"', "[fusion] max_width_px: must be a whole number"),
    ("fusion", "max_width_px = 640.5", "[fusion] max_width_px: must be a whole number"),
    ("geometry", "voxel_m = -0.1", "[geometry] voxel_m: must be >= 0.02 and <= 2, not -0.1"),
    ("dynamic", 'rule = "bogus"', "[dynamic] rule: must be one of paper, paper_dilate, edge_seeded, core"),
    ("dynamic", "height_m = [2.5, 0.5]", "[dynamic] height_m: must be two increasing numbers"),
    ("service", "queue = 0", "[service] queue: must be >= 1"),
    ("service", "bake_share = 0", "[service] bake_share: must be > 0 and <= 1"),
    ("weights", "angle_zero_deg = 20.0", "angle_full_deg: must be below angle_zero_deg (20)"),
    ("map", "max_extent_m = nan", "[map] max_extent_m: must be a finite number"),
    ("fusion", 'colour_mode = "D"', "[fusion] colour_mode: must be one of A, B, C, not 'D'"),
])
def test_a_wrong_value_in_a_parameter_file(tmp_path, capsys, section, line, fragment):
    p = tmp_path / "p.toml"
    p.write_text(f"[{section}]\n{line}\n")
    assert main(["params", "--params", str(p)]) == 2
    err = _err(capsys)
    assert str(p) in err and fragment in err, err


@pytest.mark.parametrize("flag, value, fragment", [
    ("--voxel", "0", "--voxel: must be >= 0.02"), ("--floor-texel", "0", "--floor-texel: must be >= 0.005"),
    ("--tile-size", "0", "--tile-size: must be >= 2"), ("--tile-size", "-16", "--tile-size: must be >= 2"),
    ("--metres-per-unit", "nan", "--metres-per-unit: must be a finite number"),
    ("--metres-per-unit", "inf", "--metres-per-unit: must be a finite number"),
    ("--metres-per-unit", "-5", "--metres-per-unit: must be > 0"),
    ("--metres-per-unit", "1", "the floor spans only"), ("--metres-per-unit", "1e7", "more than max_extent_m"),
])
def test_a_wrong_number_on_a_geometry_flag(tmp_path, capsys, flag, value, fragment):
    assert main(["geometry", str(ICPARK), "--out", str(tmp_path / "s.zarr"), flag, value]) == 2
    assert fragment in _err(capsys)


def test_a_wrong_camera_height(tmp_path, capsys):
    assert main(["reconstruct", str(tmp_path), "--store", str(tmp_path / "s.zarr"), "--camera-height", "-2"]) == 2
    assert "--camera-height: must be >= 0.05" in _err(capsys)


_LOT = {}


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(flag=st.sampled_from(["--voxel", "--floor-texel", "--tile-size", "--slot-width", "--metres-per-unit"]),
       value=st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.floats(0.001, 100.0),
                       st.sampled_from([0.0, -1.0, 1e-300, 1e300])))
def test_random_numbers_on_geometry_flags_exit_0_or_2(tmp_path_factory, capsys, flag, value):
    if "map" not in _LOT:
        _LOT["map"] = osm_lot_without_floor(tmp_path_factory.mktemp("lot") / "lot.osm", per_row=4)[0]
    out = tmp_path_factory.mktemp("s") / "s.zarr"
    text = repr(value) if math.isfinite(value) else str(value)
    code = main(["geometry", str(_LOT["map"]), "--out", str(out), f"{flag}={text}", "--json"])
    assert code in (0, 2)
    if code == 2:
        _err(capsys)
    else:
        capsys.readouterr()


def test_the_colour_mode_is_a_parameter_with_the_flag_on_top(tmp_path):
    """``[fusion] colour_mode`` in the file, ``--colour-mode`` over it, C where neither says."""
    import argparse

    from parkingtwin.options import add_colour_mode_flag, add_params_flag, params_from_args
    from parkingtwin.params import ColourMode

    p = argparse.ArgumentParser()
    add_params_flag(p)
    add_colour_mode_flag(p)
    toml = tmp_path / "p.toml"
    toml.write_text('[fusion]\ncolour_mode = "A"\n')
    mode = lambda *argv: params_from_args(p.parse_args(list(argv))).fusion.colour_mode  # noqa: E731
    assert mode() is ColourMode.C
    assert mode("--params", str(toml)) is ColourMode.A
    assert mode("--params", str(toml), "--colour-mode", "B") is ColourMode.B
