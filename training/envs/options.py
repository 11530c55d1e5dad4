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
from onboard.course import Course, load_course
from training.envs.core import EnvConfig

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
    course = options.pop("course", None)
    c = course if isinstance(course, Course) else load_course(course)
    for name in _COURSE_DEFAULTS:
        if options.get(name) is None:
            options[name] = getattr(c, name)
    if "randomise" in options:
        options["randomise"] = bool(options["randomise"])
    return EnvConfig(scenario=Scenario(**sc), course=c, **options)


def env_kwargs(scenario: Scenario, **options: Any) -> dict[str, Any]:
    """The keyword options of ``scenario``'s world with ``options`` on top, as a run's
    config.json records them: gates, start, the options, and the actions in 2D only (3D is
    continuous only). The dims are the env id's (``kfrl/Gates{2,3}D-v0``)."""
    check_options(options)
    kw: dict[str, Any] = {"gates": scenario.gates, "start": scenario.start, **options}
    if scenario.dims == "2d":
        kw["actions"] = scenario.actions
    return kw
