"""The import table of shared/design/ARCHITECTURE.md, enforced on the source, plus the promise that
the onboard daemon never loads torch."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
OURS = ("onboard", "sitl", "training")

# Which of our modules each package may import (a prefix match on the dotted name).
ALLOWED_OURS = {
    "onboard": ("onboard",),
    # onboard.params: the one .params parser (the mock serves what the daemon checks against);
    # onboard.gateframe: the one gate geometry (poses, swing, crossing) for course schema v2
    "sitl": ("sitl", "onboard.course", "onboard.contract", "onboard.params", "onboard.gateframe"),
    "training": (
        "training",
        "onboard.contract",
        "onboard.contract_v2",
        "onboard.course",
        "onboard.course_layout",  # the course's v2 layout rules (random courses are checked)
        "onboard.course_toml",
        "onboard.gateframe",
        "onboard.estimation",  # the batched trackers, for vector envs
        "onboard.policy",
        "sitl.world",
    ),
}
# Third-party packages the onboard daemon may use: exactly its base dependencies.
ONBOARD_THIRD_PARTY = {"numpy", "filterpy", "onnxruntime", "cv2", "mavsdk"}
SITL_THIRD_PARTY = {"numpy", "pymavlink", "cv2"}
# Optional extras, each in the one module that imports it inside a function (the import test
# below proves the daemon never loads them): the plot extra's matplotlib.
ONBOARD_OPTIONAL = {"matplotlib": "onboard/plot.py"}


def _imports(path: Path) -> list[tuple[int, str]]:
    tree = ast.parse(path.read_text(), filename=str(path))
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            found.append((node.lineno, node.module))
            # `from onboard import estimation` imports onboard.estimation
            found += [(node.lineno, f"{node.module}.{a.name}") for a in node.names
                      if node.module in OURS]
    return found


def _allowed(name: str, prefixes: tuple[str, ...]) -> bool:
    return any(name == p or name.startswith(p + ".") for p in prefixes)


def _violations(package: str) -> list[str]:
    out = []
    for path in sorted((ROOT / package).rglob("*.py")):
        for lineno, name in _imports(path):
            top = name.split(".")[0]
            where = f"{path.relative_to(ROOT)}:{lineno} imports {name}"
            if top in OURS:
                if not _allowed(name, ALLOWED_OURS[package]) and not (
                    # `from onboard import course` yields both "onboard" and "onboard.course"
                    name == top and package != top
                ):
                    out.append(where)
            elif package in ("onboard", "sitl") and top not in sys.stdlib_module_names:
                allowed = ONBOARD_THIRD_PARTY if package == "onboard" else SITL_THIRD_PARTY
                optional = package == "onboard" and ONBOARD_OPTIONAL.get(top) == str(
                    path.relative_to(ROOT))
                if top not in allowed and not optional:
                    out.append(where)
    return out


@pytest.mark.parametrize("package", OURS)
def test_import_table(package: str) -> None:
    assert _violations(package) == []


def test_import_checker_catches_a_violation(tmp_path: Path) -> None:
    bad = tmp_path / "m.py"
    bad.write_text("import torch\nfrom sitl import mock_px4\nfrom training.envs import x\n")
    names = [n for _, n in _imports(bad)]
    assert "torch" in names and "sitl.mock_px4" in names
    assert not _allowed("sitl.mock_px4", ALLOWED_OURS["training"])
    assert _allowed("sitl.world", ALLOWED_OURS["training"])


def test_importing_onboard_never_loads_torch() -> None:
    """A fresh interpreter imports every onboard module and must not have torch (or the training
    stack) in sys.modules afterwards."""
    modules = sorted(
        ".".join(p.relative_to(ROOT).with_suffix("").parts)
        for p in (ROOT / "onboard").rglob("*.py")
        if p.name != "__main__.py"
    )
    code = (
        "import importlib, sys\n"
        f"for m in {modules!r}:\n"
        "    importlib.import_module(m)\n"
        "bad = sorted(m for m in sys.modules if m.split('.')[0] in "
        "('torch', 'gymnasium', 'stable_baselines3', 'training', 'sitl', 'matplotlib'))\n"
        "print(','.join(bad))\n"
    )
    res = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120
    )
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == ""
