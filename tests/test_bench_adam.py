"""bench/throughput.py's ``adam_urdf``: the URDF adam-robotics is given is the same model."""

from __future__ import annotations

import importlib.util
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest
from robots import urdf_path

BENCH = Path(__file__).resolve().parent.parent / "bench"


def _throughput():
    sys.path.insert(0, str(BENCH))                 # throughput.py imports bench/_common.py
    try:
        spec = importlib.util.spec_from_file_location("bench_throughput", BENCH / "throughput.py")
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
    finally:
        sys.path.remove(str(BENCH))
    return module


def _without_origin(root: ET.Element) -> int:
    return sum(inertial.find("origin") is None for inertial in root.iter("inertial"))


@pytest.mark.parametrize("robot", ["talos_reduced", "ur5"])
def test_adam_urdf_writes_the_default_origin_and_keeps_the_model(robot):
    path = urdf_path(robot)
    text = _throughput().adam_urdf(path)
    assert _without_origin(ET.parse(path).getroot()) == (4 if robot == "talos_reduced" else 0)
    assert _without_origin(ET.fromstring(text)) == 0
    a, b = pin.buildModelFromUrdf(str(path)), pin.buildModelFromXML(text)
    assert list(a.names) == list(b.names)
    assert [f.name for f in a.frames] == [f.name for f in b.frames]
    for i in range(a.njoints):
        assert np.array_equal(a.inertias[i].toDynamicParameters(),
                              b.inertias[i].toDynamicParameters())
        assert np.array_equal(a.jointPlacements[i].homogeneous, b.jointPlacements[i].homogeneous)
    rng = np.random.default_rng(0)
    q = pin.randomConfiguration(a, -np.ones(a.nq), np.ones(a.nq))
    v, w = rng.standard_normal(a.nv), rng.standard_normal(a.nv)
    assert np.array_equal(pin.rnea(a, a.createData(), q, v, w),
                          pin.rnea(b, b.createData(), q, v, w))
