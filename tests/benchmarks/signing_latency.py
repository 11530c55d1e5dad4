"""The setpoint interval at the mock PX4 with and without the signing router, side by side.

Per flight, alternating the two paths so that the machine's load falls on both alike:

- **direct**: daemon -> MAVSDK -> the mock (no key);
- **signed**: daemon -> MAVSDK -> MAVProxy (signs with the key) -> the mock holding the key.

Measured at the mock (``tests.reliability._flight.tick_intervals_ms``): the interval between
arrivals of each new setpoint value on the kernel's receive stamp, from 0.2 s after
``begin_flight`` to ``finish``; p50, p99, max and the p99 deviation from the 50 ms period. The
router is one more Python process on the same two cores, so what it adds is its scheduling
delay, not the HMAC (a SHA-256 of ~60 bytes). Results go to docs/safety.md ("Signing").

    .venv/bin/python tests/benchmarks/signing_latency.py [--flights 2]
"""

from __future__ import annotations

import argparse
import logging
import sys
import tempfile
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from onboard import daemon, flightlog
from onboard.config import LinkConfig
from onboard.contract import DT_S
from onboard.demo import Mock, flight_config, free_udp_port
from sitl.control import MockControl
from sitl.signing import SigningRouter, key_from_passphrase, signing_timestamp_now, write_key_file
from tests.onboard.pursuit_model import build_pursuit_onnx
from tests.reliability._flight import tick_intervals_ms

PASSPHRASE = "kfrl-benchmark"


def one_flight(out: Path, model: Path, signed: bool, seed: int) -> dict:
    extra: list[str] = []
    if signed:
        out.mkdir(parents=True, exist_ok=True)
        key_path = out / "secret"
        write_key_file(key_path, key_from_passphrase(PASSPHRASE), signing_timestamp_now())
        extra = ["--signing-key", str(key_path)]
    mock = Mock(out / "mock", seed=seed, camera="detections", extra=extra)
    router = None
    try:
        ready = mock.wait_ready()
        cfg = flight_config(ready["api_port"], mock.camera_port, model, out,
                            "udp-detections", after_last_gate="hold")
        if signed:
            mavsdk_port = free_udp_port()
            router = SigningRouter(out / "router", PASSPHRASE, ready["api_port"],
                                   mavsdk_port).start()
            cfg = replace(cfg, link=LinkConfig(url=f"udpin://127.0.0.1:{mavsdk_port}"))
        code, d = daemon.run(cfg, log_dir=out / "log")
        with MockControl(mock.control_port) as ctl:
            sps = ctl.setpoints()
            status = ctl.status()
    finally:
        if router is not None:
            router.stop()
        mock.stop()
    rec = flightlog.read_log(out / "log")[1]
    begin = next(r["t"] for r in rec if r.get("event") == "begin_flight")
    finish = next(r["t"] for r in rec if r.get("event") == "finish")
    iv = np.asarray(tick_intervals_ms(sps, begin + 0.2, finish))
    iv = iv[iv < 500]
    return {"code": code, "outcome": d.exit_reason, "iv": iv, "signed": status["signing"],
            "rejected": status["counters"]["signature_rejected"]}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--flights", type=int, default=2, help="flights per path")
    a = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    results: dict[str, list[dict]] = {"direct": [], "signed": []}
    with tempfile.TemporaryDirectory() as tmp_s:
        tmp = Path(tmp_s)
        model = build_pursuit_onnx(tmp / "pursuit.onnx")
        for k in range(a.flights):
            for path in ("direct", "signed"):
                r = one_flight(tmp / f"{path}{k}", model, path == "signed", seed=k)
                results[path].append(r)
                print(f"  {path} flight {k}: exit {r['code']} {r['outcome']}, mock signing "
                      f"{r['signed']}, {len(r['iv'])} intervals, unsigned dropped "
                      f"{r['rejected']}", flush=True)
    period_ms = DT_S * 1e3
    print(f"\nsetpoint interval at the mock (kernel stamp), {a.flights} flight(s) per path, "
          f"period {period_ms:.0f} ms")
    print(f"{'path':8} {'n':>6} {'p50 ms':>8} {'p99 ms':>8} {'max ms':>8} {'p99 |dev| ms':>13}")
    for path, rs in results.items():
        iv = np.concatenate([r["iv"] for r in rs]) if rs else np.zeros(0)
        if not len(iv):
            print(f"{path:8} no intervals")
            continue
        dev99 = np.percentile(np.abs(iv - period_ms), 99)
        print(f"{path:8} {len(iv):6d} {np.percentile(iv, 50):8.2f} {np.percentile(iv, 99):8.2f}"
              f" {iv.max():8.2f} {dev99:13.2f}")
    ok = all(r["code"] == daemon.EXIT_OK for rs in results.values() for r in rs)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
