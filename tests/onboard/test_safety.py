"""The safety layer: finite, clamped, fenced, and Hold when it must."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from onboard.params import VelocityLimits
from onboard.safety import Safety, SafetyConfig

LIM = VelocityLimits(xy_m_s=5.0, up_m_s=3.0, down_m_s=1.5, acc_hor_m_s2=3.0)
CENTRE = np.array([8.0, 0.0, -2.5])
STILL = np.zeros(3)


def _safety(**kw) -> Safety:
    base = {"limits": LIM, "v_max_m_s": 3.0, "world_min_m": (-4.0, -6.0, -6.0),
            "world_max_m": (20.0, 6.0, 0.0), "geofence_margin_m": 0.5, "brake_accel_m_s2": 2.0,
            "max_nonfinite": 3, "coast_s": 0.6, "lost_zero_s": 0.5}
    base.update(kw)
    return Safety(SafetyConfig(**base))


def test_nominal_command_passes_unchanged() -> None:
    d = _safety().decide(np.array([3.0, 0.0, 0.0]), CENTRE, STILL, 0.0)
    assert d.velocity_m_s == (3.0, 0.0, 0.0) and not d.hold and d.reason == "ok"


def test_k_nonfinite_outputs_in_a_row_lead_to_hold_each_tick_zero() -> None:
    s = _safety(max_nonfinite=3)
    for k in range(1, 4):
        d = s.decide(np.array([math.nan, 0.0, 0.0]), CENTRE, STILL, 0.0)
        assert d.velocity_m_s == (0.0, 0.0, 0.0)
        assert d.reason == "policy_nonfinite"
        assert d.hold == (k == 3)
    assert s.nonfinite_total == 3


def test_a_finite_output_resets_the_streak() -> None:
    s = _safety(max_nonfinite=2)
    s.decide(np.array([math.inf, 0, 0]), CENTRE, STILL, 0.0)
    s.decide(np.array([1.0, 0, 0]), CENTRE, STILL, 0.0)
    d = s.decide(np.array([math.inf, 0, 0]), CENTRE, STILL, 0.0)
    assert not d.hold and s.nonfinite_total == 2


def test_vertical_limits_are_asymmetric() -> None:
    s = _safety(v_max_m_s=10.0)
    assert s.decide(np.array([0, 0, 5.0]), CENTRE, STILL, 0.0).velocity_m_s[2] == 1.5
    assert s.decide(np.array([0, 0, -5.0]), CENTRE, STILL, 0.0).velocity_m_s[2] == -3.0


def test_horizontal_speed_is_clamped_keeping_direction() -> None:
    d = _safety(v_max_m_s=10.0).decide(np.array([6.0, 8.0, 0.0]), CENTRE, STILL, 0.0)
    assert math.hypot(*d.velocity_m_s[:2]) == pytest.approx(5.0)
    assert d.velocity_m_s[1] / d.velocity_m_s[0] == pytest.approx(8.0 / 6.0)
    assert d.reason == "clamped"


def test_soft_fence_brakes_towards_a_face_with_the_braking_margin() -> None:
    s = _safety()
    near = np.array([19.0, 0.0, -2.5])  # 1 m from the x face, margin 0.5: room 0.5 m
    d = s.decide(np.array([3.0, 0.0, 0.0]), near, STILL, 0.0)
    assert d.velocity_m_s[0] == pytest.approx(math.sqrt(2 * 2.0 * 0.5))
    assert d.reason == "fenced" and not d.hold
    # Moving away from the face is not limited.
    assert s.decide(np.array([-3.0, 0.0, 0.0]), near, STILL, 0.0).velocity_m_s[0] == -3.0


def test_breach_leads_to_hold() -> None:
    d = _safety().decide(np.array([1.0, 0, 0]), np.array([21.0, 0.0, -2.0]), STILL, 0.0)
    assert d.hold and d.reason == "geofence_breach" and d.velocity_m_s == (0.0, 0.0, 0.0)


def test_detection_age_coast_then_zero_then_hold() -> None:
    s = _safety(coast_s=0.6, lost_zero_s=0.5)
    cmd = np.array([3.0, 0.0, 0.0])
    d = s.decide(cmd, CENTRE, STILL, 0.3)
    assert d.coasting and d.velocity_m_s == (3.0, 0.0, 0.0) and not d.hold
    d = s.decide(cmd, CENTRE, STILL, 0.8)
    assert d.velocity_m_s == (0.0, 0.0, 0.0) and not d.hold and d.reason == "detection_stale"
    d = s.decide(cmd, CENTRE, STILL, 1.2)
    assert d.hold and d.reason == "detection_lost"


def test_nonfinite_state_holds() -> None:
    d = _safety().decide(np.array([1.0, 0, 0]), np.array([math.nan, 0, 0]), STILL, 0.0)
    assert d.hold and d.reason == "state_nonfinite"


finite = st.floats(-1e6, 1e6, allow_nan=False)
anyf = st.floats(allow_nan=True, allow_infinity=True)


@given(st.tuples(anyf, anyf, anyf), st.tuples(finite, finite, finite), st.floats(0, 2))
def test_output_always_finite_and_within_limits(cmd, pos, age) -> None:
    d = _safety().decide(np.array(cmd), np.array(pos), STILL, age)
    v = d.velocity_m_s
    assert all(math.isfinite(x) for x in v)
    assert math.hypot(v[0], v[1]) <= 3.0 + 1e-9
    assert -3.0 <= v[2] <= 1.5
