"""F10: the policy outputs NaN in flight: zero velocity each time, K in a row -> Hold.

The model (``nan="band"``) is finite on OnnxPolicy's load-time self-test and everywhere else
except 2-5 m before a gate, so it loads, arms and flies, then fails mid-approach. (A model that
is NaN everywhere is refused at load: ``test_f08_f09_model_refused.py``.)"""

from __future__ import annotations

from pathlib import Path

import pytest

from onboard import daemon
from tests.onboard.pursuit_model import NAN_BAND_OBS0

from ._flight import assert_setpoints_safe, fly, is_zero

pytestmark = [pytest.mark.integration, pytest.mark.filterwarnings("ignore::ResourceWarning")]


def test_F10_policy_nonfinite(tmp_path: Path, model_paths, caplog) -> None:
    f = fly(tmp_path, model_paths["nan"], seed=2)
    assert f.code == daemon.EXIT_FAILSAFE and f.daemon.exit_reason == "hold:policy_nonfinite"
    k = f.daemon.cfg.limits.max_nonfinite_actions
    assert f.daemon.summary(f.code)["nonfinite_actions"] >= k
    finish = f.events("finish")[0]
    ticks = [r for r in f.records() if r.get("kind") == "tick" and r["phase"] == "fly"]
    reasons = [r["reason"] for r in ticks]
    first_bad = reasons.index("policy_nonfinite")
    # It flew first (finite, non-zero commands), then: counted, K in a row, Hold.
    assert first_bad >= 10 and any(r["sp"] != [0.0, 0.0, 0.0] for r in ticks[:first_bad])
    assert "policy_nonfinite" not in reasons[:first_bad]
    assert reasons[first_bad:] == ["policy_nonfinite"] * k
    assert all(r["sp"] == [0.0, 0.0, 0.0] for r in ticks[first_bad:])
    lo, hi = NAN_BAND_OBS0
    assert lo < ticks[first_bad]["obs"][0] < hi  # the model's poisoned band, reached in flight
    # At the vehicle: never a NaN, never out of limits, and from the first bad tick on (plus
    # one period for the send) only zeros.
    assert_setpoints_safe(f.setpoints)
    t_bad = ticks[first_bad]["t"]
    after = [sp for sp in f.setpoints if sp["t_s"] > t_bad + 0.05]
    assert after and all(is_zero(sp) for sp in after)
    assert any(not is_zero(sp) for sp in f.setpoints)
    assert not f.offboard_requests_after(finish["t"])
    assert f.final_mode == "HOLD"
    assert "flight ended by failsafe: hold:policy_nonfinite" in caplog.text
