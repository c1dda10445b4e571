"""examples/spherical_arm.py (the paper's Sec. V example) re-checked by Pinocchio.

The quick run (a few seconds, too short to converge) checks the outputs and that the metrics
the example reports agree with an independent evaluation: Pinocchio's RNEA and forward
kinematics on a separately built model.  The slow test runs the default setting (1-2 min) and
checks with Pinocchio that its trajectory meets every constraint at every 1 ms sample.
"""

from __future__ import annotations

import importlib.util
import json
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest
import torch

ROOT = Path(__file__).resolve().parent.parent


def load_example(name: str):
    spec = importlib.util.spec_from_file_location(name, ROOT / "examples" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


def pin_arm() -> pin.Model:
    """The paper's arm built directly as a Pinocchio model (five spherical joints, no gravity)."""
    model = pin.Model()
    inertia = pin.Inertia(3.0, np.array([0.0, 0.0, 0.1]), np.diag([11.2, 11.2, 2.4]) * 1e-3)
    parent = 0
    for j in range(5):
        placement = pin.SE3(np.eye(3), np.array([0.0, 0.0, 0.0 if j == 0 else 0.2]))
        parent = model.addJoint(parent, pin.JointModelSpherical(), placement, f"joint{j + 1}")
        model.appendBodyToJoint(parent, inertia, pin.SE3.Identity())
    model.gravity = pin.Motion.Zero()
    return model


def pinocchio_metrics(t, q, qdot, qddot) -> dict:
    """Torques and constraint points of an angle-axis trajectory, by Pinocchio only.

    Per joint: quaternion of ``exp3(r)``, local angular velocity ``psi = Jexp3(r) rdot`` and
    acceleration ``psidot = Jexp3(r) rddot + (d/dt Jexp3(r)) rdot`` (the time derivative of
    ``Jexp3`` by a central difference along ``rdot``).
    """
    model = pin_arm()
    data = model.createData()
    eps = 1e-6
    tau = np.zeros((len(t), 15))
    pts = np.zeros((len(t), 6, 3))
    for k in range(len(t)):
        config, v, a = [], [], []
        for j in range(5):
            r, rd, rdd = (x[k, 3 * j:3 * j + 3] for x in (q, qdot, qddot))
            J = pin.Jexp3(r)
            J_dot = (pin.Jexp3(r + eps * rd) - pin.Jexp3(r - eps * rd)) / (2 * eps)
            config.append(pin.Quaternion(pin.exp3(r)).coeffs())
            v.append(J @ rd)
            a.append(J @ rdd + J_dot @ rd)
        config = np.concatenate(config)
        tau[k] = pin.rnea(model, data, config, np.concatenate(v), np.concatenate(a))
        pin.forwardKinematics(model, data, config)
        pts[k, :5] = [data.oMi[j + 1].translation for j in range(5)]
        pts[k, 5] = data.oMi[5].act(np.array([0.0, 0.0, 0.2]))
    pairs = [(a, b) for a in range(6) for b in range(a + 2, 6)]
    d = np.stack([np.linalg.norm(pts[:, a] - pts[:, b], axis=-1) for a, b in pairs], -1)
    return dict(tau=tau, points=pts, distances=d)


@pytest.fixture(scope="module")
def example():
    return load_example("spherical_arm")


@pytest.fixture(scope="module")
def quick_run(example, tmp_path_factory):
    out = tmp_path_factory.mktemp("spherical_arm")
    metrics = example.main(["--quick", "--out", str(out)])
    return out, metrics


def test_quick_run_writes_the_outputs(quick_run):
    out, metrics = quick_run
    for name in ("trajectory.npz", "metrics.json", "snapshots.png", "torques.png"):
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    data = np.load(out / "trajectory.npz")
    assert set(data.files) == {"t", "q", "qd", "qdd"}
    np.testing.assert_allclose(data["t"], np.linspace(0.0, 2.0, 2001), rtol=0, atol=1e-14)
    for key in ("q", "qd", "qdd"):
        assert data[key].shape == (2001, 15) and data[key].dtype == np.float64
    saved = json.loads((out / "metrics.json").read_text())
    for key in ("waypoint_errors_m", "worst_torque_ratio_per_joint", "min_distance_m",
                "iterations", "wall_time_s", "constraints_met", "all_constraints_met"):
        assert key in saved, key
    assert len(saved["waypoint_errors_m"]) == 3 and len(saved["worst_torque_ratio_per_joint"]) == 5
    assert saved["iterations"] > 0 and saved["wall_time_s"] > 0
    assert saved["all_constraints_met"] == all(saved["constraints_met"].values())
    assert saved["waypoint_errors_m"] == metrics["waypoint_errors_m"]


def test_quick_run_structure_holds_exactly(quick_run):
    """Rest at both ends, start straight up, straight arm at 1 s and 2 s, by construction."""
    out, _ = quick_run
    data = np.load(out / "trajectory.npz")
    q, qd, qdd = data["q"], data["qd"], data["qdd"]
    for k in (0, -1):
        np.testing.assert_allclose(qd[k], 0.0, atol=1e-10)
        np.testing.assert_allclose(qdd[k], 0.0, atol=1e-9)
    np.testing.assert_allclose(q[0], 0.0, atol=1e-12)
    for k in (1000, 2000):
        np.testing.assert_allclose(q[k, 3:], 0.0, atol=1e-10)


def test_quick_run_metrics_agree_with_pinocchio(quick_run, example):
    out, metrics = quick_run
    data = np.load(out / "trajectory.npz")
    ref = pinocchio_metrics(data["t"], data["q"], data["qd"], data["qdd"])
    per_joint = np.abs(ref["tau"]).max(0).reshape(5, 3).max(-1)
    np.testing.assert_allclose(metrics["tau_max_abs_per_joint"], per_joint, rtol=1e-7)
    np.testing.assert_allclose(metrics["worst_torque_ratio_per_joint"],
                               per_joint / np.array(example.TAU_LIMITS), rtol=1e-7)
    assert metrics["tau1_max_norm"] == pytest.approx(
        np.linalg.norm(ref["tau"][:, :3], axis=-1).max(), rel=1e-7)
    assert metrics["min_distance_m"] == pytest.approx(ref["distances"].min(), abs=1e-12)
    targets = np.array([p for _, p in example.WAYPOINTS])
    errors = np.linalg.norm(ref["points"][[0, 1000, 2000], 5] - targets, axis=-1)
    np.testing.assert_allclose(metrics["waypoint_errors_m"], errors, rtol=0, atol=1e-12)
    assert errors[0] < 1e-12  # the start holds exactly
    assert errors.max() < 0.5  # the quick run approaches the targets (1.41 m away at q = 0)
    met = metrics["constraints_met"]
    assert met["waypoints"] == bool(errors.max() < 5e-3)
    assert met["tau_joint1"] == bool(per_joint[0] < 0.1)
    assert met["tau_joints2_5"] == bool((per_joint[1:] < 20).all())
    assert met["distances"] == bool(ref["distances"].min() >= 0.1)


def test_unwrap_rotation_vectors_continues_past_pi(example):
    t = torch.linspace(0.0, 1.0, 1001, dtype=torch.float64)
    axis = torch.stack((torch.sin(2 * t), 0.3 * torch.cos(2 * t), torch.ones_like(t)), -1)
    r = (5.5 * t - 0.3)[:, None] * axis / axis.norm(dim=-1, keepdim=True)  # through 0 and pi
    wrapped = example.so3_log(example.so3_exp(r))
    assert (wrapped - r).abs().max() > 1.0
    torch.testing.assert_close(example.unwrap_rotation_vectors(wrapped), r, rtol=0, atol=1e-12)


@pytest.mark.parametrize("tau1_norm", [True, False])
def test_penalty_jacobian_matches_forward_mode_autodiff(example, tau1_norm):
    """The analytical residual Jacobian (torque and link Jacobians) equals torch.func.jacfwd."""
    model = example.spherical_arm()
    gen = torch.Generator().manual_seed(0)
    joint1, shape = example.joint1_spline(), example.shape_spline()
    with torch.no_grad():
        joint1.z.copy_(0.2 * torch.randn(joint1.z.shape, generator=gen, dtype=torch.float64))
        shape.z.copy_(0.3 * torch.randn(shape.z.shape, generator=gen, dtype=torch.float64))
    # targets that make a part of every hinge active at this random trajectory
    s = replace(example.Settings(), tau1_target=20.0, tau_target=40.0, dmin_target=0.5,
                tau1_norm=tau1_norm)
    problem = example.ArmProblem(model, joint1, shape, s)
    grid = problem.grid(0.04)
    theta = problem.theta()
    r, J = problem.residuals(theta, grid, jacobian=True)
    n = grid.t.shape[0]
    hinges = r[6:6 + 15 * n].reshape(n, 15), r[6 + 15 * n:6 + 25 * n].reshape(n, 10)
    for h in (hinges[0][:, :3], hinges[0][:, 3:], hinges[1]):
        assert 0 < int((h != 0).sum()) < h.numel()
    J_ref = torch.func.jacfwd(lambda th: problem.residuals(th, grid))(theta)
    torch.testing.assert_close(J, J_ref, rtol=1e-10, atol=1e-10 * float(J_ref.abs().max()))


@pytest.mark.slow
def test_default_run_meets_every_constraint_by_pinocchio(example, tmp_path):
    metrics = example.main(["--out", str(tmp_path)])
    assert metrics["all_constraints_met"]
    data = np.load(tmp_path / "trajectory.npz")
    ref = pinocchio_metrics(data["t"], data["q"], data["qd"], data["qdd"])
    tau = ref["tau"]
    # |tau_1| < 0.1 bounds its components in any frame (the default --tau1-bound norm)
    assert np.linalg.norm(tau[:, :3], axis=-1).max() < 0.1
    assert np.abs(tau[:, 3:]).max() < 20.0
    assert ref["distances"].min() >= 0.1
    targets = np.array([p for _, p in example.WAYPOINTS])
    errors = np.linalg.norm(ref["points"][[0, 1000, 2000], 5] - targets, axis=-1)
    assert errors.max() < 1e-3  # the problem asks for 5 mm
    for k in (0, -1):  # at rest at both ends
        np.testing.assert_allclose(data["qd"][k], 0.0, atol=1e-10)
        np.testing.assert_allclose(data["qdd"][k], 0.0, atol=1e-9)
