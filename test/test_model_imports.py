"""model/ and core/ import no rclpy and no *_msgs package (checked in a fresh interpreter)."""
from __future__ import annotations

import pkgutil
import subprocess
import sys

import zipmvs_ros.core
import zipmvs_ros.model


def test_model_and_core_do_not_import_ros() -> None:
    modules = [f"zipmvs_ros.model.{m.name}" for m in pkgutil.iter_modules(zipmvs_ros.model.__path__)]
    modules += [f"zipmvs_ros.core.{m.name}" for m in pkgutil.iter_modules(zipmvs_ros.core.__path__)]
    code = (
        "import importlib, sys\n"
        f"for m in {modules!r}: importlib.import_module(m)\n"
        "bad = sorted(n for n in sys.modules if n.split('.')[0] == 'rclpy' or n.split('.')[0].endswith('_msgs'))\n"
        "print(','.join(bad))\n"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert len(modules) > 10
    assert result.stdout.strip() == "", f"ROS modules imported: {result.stdout}"
