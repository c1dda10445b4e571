"""The Python code blocks of README.md run as written (robot files from example-robot-data)."""

from __future__ import annotations

import re
import warnings
from pathlib import Path

from robots import urdf_path

README = Path(__file__).resolve().parent.parent / "README.md"
FILES = {"ur5_robot.urdf": "ur5", "talos_reduced.urdf": "talos_reduced", "panda.urdf": "panda"}


def python_blocks() -> list[str]:
    return re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)


def test_readme_blocks_run_in_order():
    """The blocks share one namespace, as a reader pasting them in turn would."""
    blocks = python_blocks()
    assert blocks
    namespace: dict = {}
    for index, code in enumerate(blocks):
        for name, robot in FILES.items():
            code = code.replace(f'"{name}"', repr(str(urdf_path(robot))))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)
            exec(compile(code, f"README block {index}", "exec"), namespace)  # noqa: S102
