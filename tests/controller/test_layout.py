"""The code's map (docs/architecture.md, "The code's map") holds: each folder of
``controller/`` imports only the folders it is allowed to, at module level and inside
functions alike, and nothing in ``controller/`` imports ``app/`` or ``web/``."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

CONTROLLER = Path(__file__).resolve().parents[2] / "controller"

#: folder -> the folders it may import (besides its own). Exceptions by module below.
ALLOWED: dict[str, set[str]] = {
    "core": set(),
    "estimator": {"core"},
    "adaptation": {"core", "estimator"},
    "recording": {"core"},
    "control": {"core", "estimator", "adaptation", "recording"},
    "hardware": {"core"},
    "runtime": {"core", "estimator", "adaptation", "recording", "control", "hardware"},
    "sim": {"core", "control", "hardware"},
    "research": {"core", "estimator", "adaptation", "recording", "control", "sim"},
}

#: The few imports across the map, each with its reason (module -> imported modules).
EXCEPTIONS: dict[str, set[str]] = {
    # The configuration validates against the tables it names.
    "core/config.py": {"controller.adaptation.replay", "controller.hardware.motor_models"},
    # The loop sleeps with the canary's waiter and checks its own parent.
    "control/loop.py": {"controller.runtime.canary", "controller.runtime.workers"},
    # Building the shipped torque profiles (offline) reads the normative data.
    "control/torque.py": {"controller.sim"},
    # Bring-up's pulse goes through the loop's torque guard (one guard for every torque).
    "hardware/bringup.py": {"controller.control.safety"},
    # The simulated device is a runtime device and a worker process.
    "sim/link.py": {
        "controller.runtime.devices",
        "controller.runtime.workers",
        "controller.runtime.realtime",
    },
    "sim/device.py": {"controller.runtime.workers"},
    # Exporting a trained model to NumPy loads it with the training code.
    "estimator/export.py": {"controller.research.training"},
}


def _imports(path: Path) -> set[str]:
    names: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
        elif isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
    return names


def _modules() -> list[Path]:
    return sorted(p for p in CONTROLLER.rglob("*.py") if p.parent != CONTROLLER)


def test_every_folder_is_in_the_map() -> None:
    folders = {p.name for p in CONTROLLER.iterdir() if (p / "__init__.py").exists()}
    assert folders == set(ALLOWED), folders ^ set(ALLOWED)
    flat = sorted(p.name for p in CONTROLLER.glob("*.py") if p.name != "__init__.py")
    assert flat == [], f"modules outside the map's folders: {flat}"


@pytest.mark.parametrize("path", _modules(), ids=lambda p: str(p.relative_to(CONTROLLER)))
def test_a_module_imports_only_what_its_folder_may(path: Path) -> None:
    rel = path.relative_to(CONTROLLER)
    folder = rel.parts[0]
    allowed = ALLOWED[folder] | {folder}
    excepted = EXCEPTIONS.get(rel.as_posix(), set())
    wrong = []
    for name in _imports(path):
        top = name.split(".")[0]
        assert top not in {"app", "web"}, f"{rel} imports {name}: controller/ never imports it"
        if top != "controller" or name == "controller":
            continue
        target = name.split(".")[1]
        if target not in allowed and not any(
            name == e or name.startswith(e + ".") for e in excepted
        ):
            wrong.append(name)
    assert wrong == [], f"{rel} ({folder}/) imports {wrong}; it may import {sorted(allowed)}"


def test_every_exception_is_still_needed() -> None:
    for rel, names in EXCEPTIONS.items():
        have = _imports(CONTROLLER / rel)
        for name in names:
            assert any(h == name or h.startswith(name + ".") for h in have), (rel, name)
