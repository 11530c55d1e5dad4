"""The env keyword options, spelled once: the scenario's four and ``EnvConfig``'s own fields.

``GatesEnv``, ``GatesVecEnv``, a run's ``env_kwargs`` (config.json) and the exporter's tracker
settings all go through :func:`make_config`, so an option exists exactly when ``EnvConfig`` has
the field; any other name is a ``TypeError``.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import fields
from typing import Any

from onboard.contract import Scenario
from onboard.course import Course, bundled_course_names, load_bundled_course, load_course
from training.envs.core import EnvConfig, GatesCore

#: ``course="random"``: a new random course per episode (contract v2, ``random_course``).
RANDOM_COURSE = "random"
#: The template a random course takes its camera, reach radius and detection noise from.
RANDOM_TEMPLATE = "thesis"

#: The scenario's keyword options; the dims usually come from the env id (``kfrl/Gates3D-v0``).
SCENARIO_OPTIONS = ("dims", "gates", "start", "actions")
_SCENARIO_DEFAULTS = {"dims": "3d", "gates": "dynamic", "start": "random", "actions": None}
#: Every env keyword option: the scenario's, then ``EnvConfig``'s own fields. ``GatesEnv``,
#: ``GatesVecEnv``, a run's ``env_kwargs`` and the exporter all take exactly these.
ENV_OPTIONS: tuple[str, ...] = SCENARIO_OPTIONS + tuple(
    f.name for f in fields(EnvConfig) if f.name != "scenario"
)
#: Options whose ``None`` means "the course's value".
_COURSE_DEFAULTS = ("detection_noise_m", "detection_noise_per_m", "detection_dropout")


def check_options(options: Mapping[str, Any]) -> None:
    """``TypeError`` naming any option that is not one of ``ENV_OPTIONS``."""
    unknown = sorted(set(options) - set(ENV_OPTIONS))
    if unknown:
        raise TypeError(f"unknown env option(s) {', '.join(unknown)}; the options are "
                        f"{', '.join(ENV_OPTIONS)}")


def make_config(**options: Any) -> EnvConfig:
    """Resolve the env keyword options (``ENV_OPTIONS``): ``actions=None`` is discrete in 2D and
    continuous in 3D (the thesis), ``course`` a path or ``None`` (bundled default), the
    detection noise ``None`` the course's; the rest are ``EnvConfig``'s fields and defaults."""
    check_options(options)
    sc = {k: options.pop(k, d) for k, d in _SCENARIO_DEFAULTS.items()}
    if sc["actions"] is None:
        sc["actions"] = "discrete" if sc["dims"] == "2d" else "continuous"
    c, contract, random_courses = resolve_course(options.pop("course", None),
                                                 options.pop("contract", None))
    options["contract"] = contract
    options["random_courses"] = random_courses
    for name in _COURSE_DEFAULTS:
        if options.get(name) is None:
            options[name] = getattr(c, name)
    if "randomise" in options:
        options["randomise"] = bool(options["randomise"])
    return EnvConfig(scenario=Scenario(**sc), course=c, **options)


def resolve_course(course: Any, contract: str | None) -> tuple[Course, str, bool]:
    """(course, contract, random courses) of the ``course`` option: ``None`` the v1 default;
    ``"random"`` random courses; a bundled name (``thesis``, ``slalom``, ``loop``) or a path, loaded
    with v2 geometry; or a ``Course``. ``contract`` ``None`` means v2 for random courses, bundled
    names and courses that need v2 geometry, else v1 (every v1 world stays what it was)."""
    if course == RANDOM_COURSE:
        if contract not in (None, "v2"):
            raise ValueError(f"course: {RANDOM_COURSE!r} needs contract v2, got {contract!r}")
        return load_bundled_course(RANDOM_TEMPLATE, v2_geometry=True), "v2", True
    if isinstance(course, Course):
        c = course
    elif course is None:
        c = load_course(None)
    elif isinstance(course, str) and course in bundled_course_names():
        c = load_bundled_course(course, v2_geometry=True)
        contract = contract or "v2"
    else:
        c = load_course(course, v2_geometry=True)
    if contract is None:
        contract = "v2" if c.v2_features() else "v1"
    if contract == "v1" and c.v2_features():
        raise ValueError(f"course {c.name!r}: needs v2 geometry ({c.v2_features()[0]}), which "
                         "contract v1 does not fly; use contract='v2'")
    return c, contract, False


def make_core(n: int, cfg: EnvConfig) -> Any:
    """The batched world of ``cfg``'s contract: ``GatesCore`` (v1) or ``GatesCoreV2``."""
    if cfg.contract == "v2":
        from training.envs.core_v2 import GatesCoreV2

        return GatesCoreV2(n, cfg)
    return GatesCore(n, cfg)


def env_kwargs(scenario: Scenario, **options: Any) -> dict[str, Any]:
    """The keyword options of ``scenario``'s world with ``options`` on top, as a run's
    config.json records them: gates, start, the options, and the actions in 2D only (3D is
    continuous only). The dims are the env id's (``kfrl/Gates{2,3}D-v0``)."""
    check_options(options)
    kw: dict[str, Any] = {"gates": scenario.gates, "start": scenario.start, **options}
    if scenario.dims == "2d":
        kw["actions"] = scenario.actions
    return kw
