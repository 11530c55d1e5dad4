"""Everything a flight needs that needs no vehicle, the daemon's exit codes, and ``--check``.

``load_setup`` reads the course, the expected parameter file and the model (whose manifest,
contract and load-time self-test ``OnnxPolicy`` checks), derives the safety layer's limits and
builds the pipeline with the estimator the policy was trained with. Anything refused is a
``FlightAbort(EXIT_CONFIG, why)`` before any link is opened (F8, F9, F10 at load time).
``check`` is the same without flying (``daemon.check_vehicle`` also compares a reachable
vehicle's parameters, F12, and never arms: it needs the link and a timeout).

Exit codes (``kfrl-onboard``):

    0  flight completed, or stopped by SIGINT/SIGTERM (vehicle in Hold/Land)
    1  internal error (vehicle left in Hold)
    2  configuration, course, parameter file or model refused (F8, F9, or a non-finite action on
       the model's load-time self-test: F10)
    3  no autopilot with the configured system id on the link
    4  vehicle not ready (no position / home) in time
    5  vehicle parameters differ from firmware_params (F12); --force overrides
    6  no gate track within timeouts.track_wait_s: never armed (F7)
    7  arming refused (F14)
    8  take-off failed
    9  offboard refused after the retries (F13)
    10 flight ended by a failsafe (safety hold, watchdog, link loss, deadline misses)
    11 operator takeover (F15): we stopped commanding and did not touch the mode
"""

from __future__ import annotations

import logging
from dataclasses import asdict, dataclass, replace
from typing import Any

from onboard import contract, contract_v2, flightlog, params
from onboard.calibration import CalibrationError, calibrated, load_calibration
from onboard.config import FlightConfig
from onboard.course import Course, CourseError, load_course
from onboard.detection import GateDetector
from onboard.pipeline import Pipeline, tracker_for_policy
from onboard.pipeline_v2 import PipelineV2
from onboard.policy import OnnxPolicy, PolicyError
from onboard.realtime import realtime_refusal
from onboard.safety import Safety, SafetyConfig

log = logging.getLogger("onboard.daemon")  # a part of the daemon: its log lines read as before

EXIT_OK = 0
EXIT_INTERNAL = 1
EXIT_CONFIG = 2
EXIT_CONNECT = 3
EXIT_NOT_READY = 4
EXIT_PARAMS = 5
EXIT_NO_TRACK = 6
EXIT_ARM = 7
EXIT_TAKEOFF = 8
EXIT_OFFBOARD = 9
EXIT_FAILSAFE = 10
EXIT_TAKEOVER = 11



class FlightAbort(Exception):
    def __init__(self, code: int, reason: str) -> None:
        super().__init__(reason)
        self.code = code
        self.reason = reason


@dataclass(frozen=True)
class Setup:
    """Everything that needs no vehicle (also what ``--check`` validates)."""

    course: Course
    expected_params: dict[str, params.ExpectedParam]
    policy: OnnxPolicy
    safety_cfg: SafetyConfig
    tracker: Any  # pipeline.TrackerChoice: kind, cfg, ekf_cfg
    pipeline: Pipeline
    detector: GateDetector | None


def load_setup(cfg: FlightConfig) -> Setup:
    """Course, parameter file, model, safety limits and pipeline; FlightAbort(EXIT_CONFIG) on
    anything refused."""
    try:
        # v2 geometry is read here and refused below unless the model flies contract v2.
        course = load_course(cfg.course_file, v2_geometry=True)
    except CourseError as e:
        raise FlightAbort(EXIT_CONFIG, f"course: {e}") from None
    try:
        expected = params.load_params(cfg.params_file)
    except params.ParamsError as e:
        raise FlightAbort(EXIT_CONFIG, f"parameters: {e}") from None
    try:
        policy = OnnxPolicy(cfg.resolved_model_path())
    except (PolicyError, contract.ContractError) as e:
        raise FlightAbort(EXIT_CONFIG, f"model: {e}") from None
    refuse_v1_on_v2_course(course, policy)
    if cfg.limits.v_max_m_s != contract.V_MAX_M_S:
        raise FlightAbort(EXIT_CONFIG, f"limits.v_max_m_s: {cfg.limits.v_max_m_s} differs from "
                          f"the contract's V_MAX_M_S {contract.V_MAX_M_S}")
    f = cfg.failsafe
    safety_cfg = SafetyConfig.from_box(
        course.world, params.velocity_limits(expected), cfg.limits.v_max_m_s,
        geofence_margin_m=cfg.limits.geofence_margin_m,
        brake_accel_m_s2=cfg.limits.brake_accel_m_s2,
        max_nonfinite=cfg.limits.max_nonfinite_actions,
        coast_s=f.coast_s, lost_zero_s=f.lost_zero_s,
    )
    # The estimator the policy was trained with, from the model's metadata.
    tracker = tracker_for_policy(policy, policy.scenario, course)
    pipeline: Pipeline
    if policy.v2:
        pipeline = PipelineV2(course, policy, Safety(safety_cfg), tracker.cfg,
                              cfg.limits.v_max_m_s, cfg.plan.stop_after_gate_s,
                              tracker_kind=tracker.kind, ekf_cfg=tracker.ekf_cfg)
        yaw_max = expected.get("MPC_YAWRAUTO_MAX")  # until the vehicle's own is read
        pipeline.set_yaw_rate_limit(None if yaw_max is None else float(yaw_max.value))
    else:
        pipeline = Pipeline(course, policy.scenario, policy, Safety(safety_cfg), tracker.cfg,
                            cfg.limits.v_max_m_s, cfg.plan.stop_after_gate_s,
                            tracker_kind=tracker.kind, ekf_cfg=tracker.ekf_cfg)
    detector = None
    if cfg.camera.source in ("udp-frames", "opencv"):
        import cv2

        # One OpenCV thread: its worker threads competed with the control loop's pre-deadline
        # spin for the two cores (docs/onboard.md has the image-path numbers).
        cv2.setNumThreads(1)
        detector = GateDetector(_detector_course(course, cfg))
    return Setup(course, expected, policy, safety_cfg, tracker, pipeline, detector)


def refuse_v1_on_v2_course(course: Course, policy: OnnxPolicy) -> None:
    """A kfrl-contract/1 model on a course that needs v2 geometry (a static gate, a heading, a
    tilt): FlightAbort(EXIT_CONFIG) naming every such feature. v1 observations are in the world
    frame with every gate facing north, so the model would fly those gates wrongly."""
    features = course.v2_features()
    if policy.v2 or not features:
        return
    raise FlightAbort(
        EXIT_CONFIG,
        f"model: {policy.path} is {policy.contract_version} (every gate facing north), but course "
        f"{course.name!r} ({course.source}) needs contract v2 geometry: {'; '.join(features)}. "
        f"Fly it with a {contract_v2.CONTRACT_VERSION} model (docs/onboard.md)")


def _detector_course(course: Course, cfg: FlightConfig) -> Course:
    """The course as the detector sees it: with ``[camera] calibration``'s intrinsics and
    distortion in place of the course's (only the detector uses them)."""
    if cfg.camera.calibration is None:
        return course
    try:
        cam = calibrated(course.camera, load_calibration(cfg.camera.calibration))
    except CalibrationError as e:
        raise FlightAbort(EXIT_CONFIG, f"camera.calibration: {e}") from None
    return replace(course, camera=cam)


def log_header(cfg: FlightConfig, s: Setup) -> dict[str, Any]:
    p = s.policy
    extra: dict[str, Any] = {
        "config": cfg.source, "camera_source": cfg.camera.source,
        "fly_through_s": cfg.plan.stop_after_gate_s,
        "tracker_kind": s.tracker.kind,
        "ekf": None if s.tracker.ekf_cfg is None else asdict(s.tracker.ekf_cfg),
        "contract_version": p.contract_version,
        "contract": (contract_v2.metadata(p.scenario_name, s.course.name) if p.v2
                     else contract.metadata(p.scenario)),
        "gates": flightlog.gates_from_above(s.course),
    }
    if isinstance(s.pipeline, PipelineV2):
        extra["yaw_rate_max_rad_s"] = s.pipeline.yaw_rate_max_rad_s
    return flightlog.header_for(
        s.course.source if cfg.course_file is not None else None,
        str(p.path), p.sha256, p.scenario_name, s.safety_cfg, s.tracker.cfg,
        cfg.limits.v_max_m_s, [g.x_m for g in s.course.gates], extra)



def refuse_differences(diffs: list[params.ParamDifference], cfg: FlightConfig, force: bool) -> None:
    """Each difference logged; any -> FlightAbort(EXIT_PARAMS) unless ``force`` (F12)."""
    for d in diffs:
        log.error("parameter differs: %s", d)
    if diffs and not force:
        listing = "; ".join(str(d) for d in diffs)
        raise FlightAbort(EXIT_PARAMS, f"{len(diffs)} parameter(s) differ from "
                          f"{cfg.params_file or params.default_params_path()}: {listing}")
    if diffs:
        log.warning("--force: flying with %d differing parameter(s)", len(diffs))


def check(cfg: FlightConfig) -> tuple[int, str]:
    """``--check`` without a vehicle: config, course, parameter file, model, and whether the
    configured real-time priority can be had (a warning, not a refusal: the flight would run
    at normal priority, as it says then too)."""
    try:
        s = load_setup(cfg)
    except FlightAbort as e:
        return e.code, e.reason
    msg = (f"ok: course {s.course.name!r} ({len(s.course.gates)} gates), model "
           f"{s.policy.path} ({s.policy.scenario_name}, {s.policy.contract_version}, sha256 "
           f"{s.policy.sha256[:12]}), "
           f"{len(s.expected_params)} expected parameters")
    prio = cfg.limits.realtime_priority
    if prio:
        why = realtime_refusal(prio)
        msg += (f"\nwarning: limits.realtime_priority = {prio} not available: {why}; the "
                "control loop would run at normal priority" if why else
                f"; limits.realtime_priority = {prio} available (SCHED_FIFO)")
    return EXIT_OK, msg
