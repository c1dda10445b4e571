"""The Panda minimum-effort example (examples/panda_min_torque.py) in its --quick setting.

One run of ``main(["--quick", "--out", DIR])`` is checked for its files, array shapes and
metrics, and its saved trajectory is re-evaluated independently with Pinocchio: ``rnea`` with
gravity at every sample for the torques and the worst torque ratio, ``forwardKinematics`` and
``updateFramePlacements`` for the tool positions at the waypoints, and the URDF limits as
Pinocchio reads them for the velocity and position ratios.
"""

from __future__ import annotations

import contextlib
import importlib.util
import io
import json
import sys
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest
from robots import urdf_path

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "panda_min_torque.py"
NV = 9
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _load_example():
    spec = importlib.util.spec_from_file_location("panda_min_torque_example", EXAMPLE)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up while it executes
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def example():
    return _load_example()


@pytest.fixture(scope="module")
def run(example, tmp_path_factory):
    """``(metrics returned, metrics.json, trajectory arrays, stdout, out dir)`` of one run."""
    out = tmp_path_factory.mktemp("panda_min_torque")
    stdout = io.StringIO()
    with contextlib.redirect_stdout(stdout):
        returned = example.main(["--quick", "--out", str(out)])
    metrics = json.loads((out / "metrics.json").read_text())
    with np.load(out / "trajectory.npz") as data:
        arrays = {k: data[k] for k in data.files}
    return returned, metrics, arrays, stdout.getvalue(), out


@pytest.fixture(scope="module")
def pin_panda():
    model = pin.buildModelFromUrdf(str(urdf_path("panda")))
    return model, model.createData()


def test_files_keys_and_shapes(run):
    returned, metrics, arrays, _, out = run
    assert returned == metrics
    assert sorted(arrays) == ["q", "qd", "qdd", "t", "tau"]
    T = metrics["n_samples"]
    assert T == round(metrics["duration"] / metrics["settings"]["dt"]) + 1
    assert arrays["t"].shape == (T,)
    for key in ("q", "qd", "qdd", "tau"):
        assert arrays[key].shape == (T, NV), key
        assert arrays[key].dtype == np.float64 and np.isfinite(arrays[key]).all(), key
    np.testing.assert_allclose(arrays["t"], np.linspace(0.0, metrics["duration"], T),
                               rtol=0, atol=1e-12)
    for key in ("waypoint_errors", "worst_torque_ratio", "worst_velocity_ratio",
                "worst_position_ratio", "iterations", "wall_time_s", "effort"):
        assert key in metrics, key
    assert metrics["figures"] == ["ee_path.png", "torques.png", "limit_ratios.png"]
    for name in metrics["figures"]:
        assert (out / name).read_bytes()[:8] == PNG_SIGNATURE, name


def test_converges_and_meets_the_constraints(run, example):
    _, metrics, _, stdout, _ = run
    assert metrics["converged"] and metrics["constraints_met"]
    assert 0 < metrics["iterations"] <= example.QUICK.iterations
    assert len(metrics["waypoint_errors"]) == len(example.WAYPOINTS) + 1
    assert metrics["max_waypoint_error"] == max(metrics["waypoint_errors"])
    assert metrics["max_waypoint_error"] < 5e-3  # the example's requirement (its tol: 0.1 mm)
    assert metrics["max_waypoint_error"] < metrics["settings"]["waypoint_tol"]
    for kind in ("torque", "velocity", "position"):
        assert 0.0 < metrics[f"worst_{kind}_ratio"] <= 1.0, kind
    assert 0.0 < metrics["effort"] < metrics["objective"]
    # the progress display: one line per chunk of L-BFGS iterations, then a summary
    progress = [line for line in stdout.splitlines() if line.startswith("round")]
    assert len(progress) >= metrics["iterations"] // metrics["settings"]["chunk"]
    assert all("cost" in line and "worst violation" in line for line in progress)
    assert "converged" in stdout.splitlines()[-1]


def test_trajectory_is_one_spline_from_rest_to_rest(run, example):
    _, metrics, arrays, _, _ = run
    t, q, qd, qdd = (arrays[k] for k in ("t", "q", "qd", "qdd"))
    np.testing.assert_allclose(q[0, :7], example.ARM_READY, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(q[:, 7:], example.FINGER_POSITION)
    np.testing.assert_array_equal(qd[:, 7:], 0.0)
    np.testing.assert_array_equal(qdd[:, 7:], 0.0)
    for x in (qd, qdd):
        np.testing.assert_allclose(x[[0, -1]], 0.0, rtol=0, atol=1e-12)
    # q is quartic within each knot segment, which the sample intervals do not straddle, so
    # the trapezoid rule with its end correction integrates qd exactly:
    # q(t + h) - q(t) = h (qd(t) + qd(t + h)) / 2 + h^2 (qdd(t) - qdd(t + h)) / 12
    assert metrics["settings"]["spacing"] / metrics["settings"]["dt"] == pytest.approx(3.0)
    h = t[1] - t[0]
    step = h * (qd[1:] + qd[:-1]) / 2 + h**2 * (qdd[:-1] - qdd[1:]) / 12
    np.testing.assert_allclose(np.diff(q, axis=0), step, rtol=0, atol=1e-12)


def test_torques_and_limit_ratios_match_pinocchio(run, pin_panda, example):
    _, metrics, arrays, _, _ = run
    model, data = pin_panda
    # the Panda has revolute and prismatic joints only: Pinocchio's q is ours, entry by entry
    assert (model.nq, model.nv) == (NV, NV)
    assert not any(example.load_panda().continuous)
    assert list(model.names)[1:] == metrics["joint_names"]
    np.testing.assert_array_equal(model.gravity.linear, [0.0, 0.0, -9.81])
    q, qd, qdd = arrays["q"], arrays["qd"], arrays["qdd"]
    tau = np.stack([pin.rnea(model, data, q[k], qd[k], qdd[k]).copy() for k in range(len(q))])
    scale = np.abs(tau).max()
    np.testing.assert_allclose(arrays["tau"], tau, rtol=0, atol=1e-10 * scale)

    torque_ratio = (np.abs(tau) / model.effortLimit).max()
    velocity_ratio = (np.abs(qd) / model.velocityLimit).max()
    lo, hi = model.lowerPositionLimit, model.upperPositionLimit
    position_ratio = (np.abs(q - (lo + hi) / 2) / ((hi - lo) / 2)).max()
    assert metrics["worst_torque_ratio"] == pytest.approx(torque_ratio, rel=1e-6)
    assert metrics["worst_velocity_ratio"] == pytest.approx(velocity_ratio, rel=1e-6)
    assert metrics["worst_position_ratio"] == pytest.approx(position_ratio, rel=1e-6)


def test_waypoints_match_pinocchio_kinematics(run, pin_panda, example):
    _, metrics, arrays, _, _ = run
    model, data = pin_panda
    frame = model.getFrameId(metrics["ee_frame"])
    assert frame < model.nframes

    def tool(qk):
        pin.forwardKinematics(model, data, qk)
        pin.updateFramePlacements(model, data)
        return data.oMf[frame].translation.copy()

    t_wp = np.array([0.0] + [tw for tw, _ in example.WAYPOINTS])
    idx = np.array(metrics["waypoint_indices"])
    np.testing.assert_allclose(arrays["t"][idx], t_wp, rtol=0, atol=1e-12)
    np.testing.assert_allclose(metrics["waypoint_times"], t_wp, rtol=0, atol=1e-12)
    ready = np.concatenate((example.ARM_READY, [example.FINGER_POSITION] * 2))
    targets = np.vstack(([tool(ready)], [p for _, p in example.WAYPOINTS]))
    np.testing.assert_allclose(metrics["waypoint_targets"], targets, rtol=0, atol=1e-12)

    reached = np.stack([tool(arrays["q"][k]) for k in idx])
    np.testing.assert_allclose(metrics["waypoint_positions"], reached, rtol=0, atol=1e-12)
    errors = np.linalg.norm(reached - targets, axis=1)
    np.testing.assert_allclose(metrics["waypoint_errors"], errors, rtol=1e-6, atol=1e-12)
    assert errors.max() < 5e-3


def test_rejects_bad_arguments(example, capsys):
    for argv in (["--iterations", "0"], ["--speed-weight", "-1"], ["--speed-weight", "nan"]):
        with pytest.raises(SystemExit):
            example.main(argv)
    assert "--iterations must be >= 1" in capsys.readouterr().err
