"""examples/spherical_arm.py in a shortened setting, re-checked by Pinocchio's inverse dynamics."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

ROOT = Path(__file__).resolve().parent.parent


def load_example(name):
    spec = importlib.util.spec_from_file_location(name, ROOT / "examples" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def pin_arm():
    """The same arm built independently as a Pinocchio model."""
    model = pin.Model()
    inertia = pin.Inertia(3.0, np.array([0, 0, 0.1]), np.diag([11.2, 11.2, 2.4]) * 1e-3)
    parent = 0
    for j in range(5):
        placement = pin.SE3(np.eye(3), np.array([0, 0, 0.0 if j == 0 else 0.2]))
        parent = model.addJoint(parent, pin.JointModelSpherical(), placement, f"joint{j + 1}")
        model.appendBodyToJoint(parent, inertia, pin.SE3.Identity())
    model.gravity = pin.Motion.Zero()
    return model


def pin_state(q, qdot, qddot, h):
    """Quaternion configuration and local angular velocity/acceleration of each joint."""
    qs, vs = [], []
    for k in range(q.shape[0]):
        quat, w = [], []
        for j in range(5):
            r = q[k, 3 * j:3 * j + 3]
            quat.append(pin.Quaternion(pin.exp3(r)).coeffs())
            w.append(pin.Jexp3(r) @ qdot[k, 3 * j:3 * j + 3])
        qs.append(np.concatenate(quat))
        vs.append(np.concatenate(w))
    return np.array(qs), np.array(vs)


def test_spherical_arm_quick_run_and_independent_check(tmp_path):
    example = load_example("spherical_arm")
    metrics = example.main(["--quick", "--out", str(tmp_path)])
    for name in ("trajectory.npz", "metrics.json", "snapshots.png", "torques.png"):
        assert (tmp_path / name).is_file()
    data = np.load(tmp_path / "trajectory.npz")
    assert set(data.files) == {"t", "q", "qd", "qdd"}
    assert data["q"].shape == (2001, 15) and data["t"].shape == (2001,)
    saved = json.loads((tmp_path / "metrics.json").read_text())
    assert saved["all_constraints_met"] == metrics["all_constraints_met"]
    # independent inverse dynamics: psi = J_r(q) qdot, psidot by central differences of psi
    t, q, qdot, qddot = data["t"], data["q"], data["qd"], data["qdd"]
    h = t[1] - t[0]
    qp, psi = pin_state(q, qdot, qddot, h)
    psid = np.gradient(psi, h, axis=0)
    pm = pin_arm()
    pd = pm.createData()
    tau = np.array([pin.rnea(pm, pd, qp[k], psi[k], psid[k]) for k in range(2, len(t) - 2)])
    limits = np.repeat([0.1, 20, 20, 20, 20], 3)
    ratio = (np.abs(tau) / limits).max(0).reshape(5, 3).max(-1)
    assert ratio == pytest.approx(metrics["worst_torque_ratio_per_joint"], rel=2e-2)
    # end effector at the waypoints by Pinocchio's forward kinematics
    for (tw, target), err in zip(example.WAYPOINTS, metrics["waypoint_errors_m"]):
        k = int(round(tw / h))
        pin.forwardKinematics(pm, pd, qp[k])
        tip = pd.oMi[5].act(np.array([0, 0, 0.2]))
        assert np.linalg.norm(tip - np.array(target)) == pytest.approx(err, abs=1e-9)
