"""Expected parameters: the bundled file parses; each difference is listed with both values."""

from __future__ import annotations

from pathlib import Path

import pytest

from onboard.params import (
    PARAM_TYPE_INT32,
    ParamsError,
    compare,
    default_params_path,
    load_params,
    parse_params,
    velocity_limits,
)


def test_bundled_file_parses_with_types() -> None:
    p = load_params(None)
    assert p["COM_OBL_RC_ACT"].param_type == PARAM_TYPE_INT32
    assert isinstance(p["COM_OBL_RC_ACT"].value, int)
    assert isinstance(p["MPC_XY_VEL_MAX"].value, float)
    lim = velocity_limits(p)
    assert lim.xy_m_s == p["MPC_XY_VEL_MAX"].value
    assert lim.down_m_s == p["MPC_Z_VEL_MAX_DN"].value


def _vehicle_values(expected: dict) -> dict:
    # What MAVSDK returns: ints for INT32, float32-rounded floats for REAL32.
    import numpy as np

    return {n: (e.value if e.param_type == PARAM_TYPE_INT32 else float(np.float32(e.value)))
            for n, e in expected.items()}


def test_identical_vehicle_has_no_differences_despite_float32_rounding() -> None:
    expected = load_params(None)
    assert compare(expected, _vehicle_values(expected)) == []


def test_each_difference_is_reported_with_name_expected_found() -> None:
    expected = load_params(None)
    found = _vehicle_values(expected)
    found["MPC_XY_VEL_MAX"] = 12.0
    found["COM_OBL_RC_ACT"] = 0
    del found["NAV_DLL_ACT"]
    diffs = {d.name: d for d in compare(expected, found)}
    assert set(diffs) == {"MPC_XY_VEL_MAX", "COM_OBL_RC_ACT", "NAV_DLL_ACT"}
    assert diffs["MPC_XY_VEL_MAX"].found == 12.0
    assert diffs["MPC_XY_VEL_MAX"].expected == expected["MPC_XY_VEL_MAX"].value
    assert diffs["NAV_DLL_ACT"].found is None
    assert "missing" in str(diffs["NAV_DLL_ACT"])
    assert "expected" in str(diffs["COM_OBL_RC_ACT"]) and "found 0" in str(diffs["COM_OBL_RC_ACT"])


def test_int_param_reported_as_float_is_a_difference() -> None:
    expected = parse_params("1\t1\tCOM_OBL_RC_ACT\t5\t6\n")
    assert compare(expected, {"COM_OBL_RC_ACT": 5.0}) != []
    assert compare(expected, {"COM_OBL_RC_ACT": 5}) == []


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ("1 1 A 1\n", "5 columns"),
        ("1 1 A 1.5 6\n", "does not fit"),
        ("1 1 A nan 9\n", "does not fit"),
        ("1 1 A 2147483648 6\n", "does not fit"),  # INT32_MAX + 1
        ("1 1 A -2147483649 6\n", "does not fit"),
        ("1 1 A 1e39 9\n", "does not fit"),  # beyond float32
        ("1 1 A -3.5e38 9\n", "does not fit"),
        ("1 1 A 1 4\n", "type 4"),
        ("1 1 A 1 6\n1 1 A 2 6\n", "twice"),
        ("1 1 AVERYLONGPARAMNAME 1 6\n", "16 characters"),
    ],
)
def test_bad_lines_are_refused_naming_the_line(text: str, needle: str) -> None:
    with pytest.raises(ParamsError, match=needle) as e:
        parse_params(text, "f.params")
    assert "f.params:" in str(e.value)


def test_the_type_limits_themselves_are_accepted() -> None:
    p = parse_params("1 1 A 2147483647 6\n1 1 B -2147483648 6\n1 1 C 3.4028234e38 9\n")
    assert p["A"].value == 2**31 - 1 and p["B"].value == -(2**31)
    assert p["C"].value == pytest.approx(3.4028234e38)


def test_one_file_parses_the_same_for_the_daemon_and_the_mock(tmp_path: Path) -> None:
    from sitl import params as px

    text = ("# Vehicle-Id\tComponent-Id\tName\tValue\tType\n"
            "1\t1\tCOM_OF_LOSS_T\t0.700000000000000000\t9\n"
            "1 1 COM_OBL_RC_ACT 5.000000 6\n"  # QGC's integral float for an INT32
            "1\t1\tMPC_XY_VEL_MAX\t-3.4028234e38\t9\n"
            "1\t1\tNAV_DLL_ACT\t-2147483648\t6\n")
    path = tmp_path / "x.params"
    path.write_text(text)
    for source in (path, default_params_path()):
        daemon, mock = load_params(source), px.load_params(source)
        assert list(mock) == list(daemon)
        for name, p in daemon.items():
            value, ptype = mock[name]
            assert ptype == p.param_type
            assert type(value) is type(p.value)
            # the mock serves the float32 the wire carries; the daemon compares with that
            # tolerance, so what the mock serves is never a difference
            assert compare({name: p}, {name: value}) == []
    assert load_params(path)["COM_OBL_RC_ACT"].value == px.load_params(path)["COM_OBL_RC_ACT"][0]
    assert px.load_params(path)["COM_OBL_RC_ACT"][0] == 5
    # and one refusal, one message, for both
    bad = tmp_path / "bad.params"
    bad.write_text("1\t1\tFOO\t1.5\t6\n")
    with pytest.raises(ParamsError) as daemon_err:
        load_params(bad)
    with pytest.raises(px.ParamsError) as mock_err:
        px.load_params(bad)
    assert str(daemon_err.value) == str(mock_err.value)
