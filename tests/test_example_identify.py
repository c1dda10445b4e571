"""The identification example (examples/identify_panda.py), its default run re-done with
Pinocchio.

One run of ``main(["--out", DIR])`` (about 10 s) is checked for its files, and its numbers
are recomputed independently: Pinocchio's ``computeJointTorqueRegressor`` on the example's
trajectory gives the number of base parameters (the rank of the stacked regressor), their
true values (from Pinocchio's own ``toDynamicParameters`` of the URDF inertias) and, with the
example's noise draw and Pinocchio's ``rnea`` torques, the least-squares estimates.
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
import torch
from robots import urdf_path

from torchcmtm.regressor import base_columns

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "identify_panda.py"
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def example():
    spec = importlib.util.spec_from_file_location("identify_panda_example", EXAMPLE)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def run(example, tmp_path_factory):
    """``(metrics returned, metrics.json, out dir)`` of one default run."""
    out = tmp_path_factory.mktemp("identify_panda")
    with contextlib.redirect_stdout(io.StringIO()):
        returned = example.main(["--out", str(out)])
    return returned, json.loads((out / "metrics.json").read_text()), out


def test_run_writes_metrics_and_figure(run):
    returned, metrics, out = run
    assert (out / "identify_panda.png").read_bytes()[:8] == PNG_SIGNATURE
    assert metrics == json.loads(json.dumps(returned))
    assert len(metrics["base_parameters"]) == metrics["n_base_parameters"]


def test_base_parameters_and_estimates_agree_with_pinocchio(example, run):
    _, metrics, _ = run
    model = example.load_panda()
    pm = pin.buildModelFromUrdf(str(urdf_path("panda")))
    data = pm.createData()
    assert [pm.names[i] for i in range(1, pm.njoints)] == list(model.joint_names)
    q, qd, qdd = (x.numpy() for x in example.fourier_trajectory(model, seed=metrics["seed"]))
    q_pin = model.q_to_pinocchio(torch.as_tensor(q)).numpy()
    W = np.concatenate([pin.computeJointTorqueRegressor(pm, data, q_pin[i], qd[i], qdd[i])
                        .copy() for i in range(len(q))])
    tau = np.stack([pin.rnea(pm, data, q_pin[i], qd[i], qdd[i]).copy() for i in range(len(q))])
    p = np.concatenate([pm.inertias[i].toDynamicParameters() for i in range(1, pm.njoints)])
    assert np.abs(W @ p - tau.reshape(-1)).max() < 1e-10
    assert np.linalg.matrix_rank(W) == metrics["n_base_parameters"] == 51

    bp = base_columns(torch.from_numpy(W))
    idx_b, idx_d, beta = bp.independent.numpy(), bp.dependent.numpy(), bp.beta.numpy()
    truth = p[idx_b] + beta @ p[idx_d]
    rows = metrics["base_parameters"]
    np.testing.assert_allclose([r["truth"] for r in rows], truth, rtol=1e-9, atol=1e-12)

    noise = np.random.default_rng(metrics["seed"] + 1).standard_normal(tau.shape)
    estimate = np.linalg.lstsq(W[:, idx_b], (tau + metrics["sigma"] * noise).reshape(-1),
                               rcond=None)[0]
    np.testing.assert_allclose([r["estimate"] for r in rows], estimate, rtol=1e-7, atol=1e-9)
    # what README says of the default run
    err = np.abs(estimate - truth)
    std = np.array([r["std"] for r in rows])
    assert (err < 3 * std).all() and metrics["within_3_std"] == len(rows)
    significant = np.abs(truth) >= metrics["significant_threshold"]
    assert np.median(err[significant] / np.abs(truth[significant])) < 0.01
