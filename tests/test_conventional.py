"""The Fig. 2 baseline (bench/conventional.py) equals torchcmtm.torque_jacobian."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest
import torch

import torchcmtm

_PATH = Path(__file__).resolve().parent.parent / "bench" / "conventional.py"
_spec = importlib.util.spec_from_file_location("bench_conventional", _PATH)
conventional = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(conventional)


def random_tree(n: int, seed: int, branching: bool, prismatic: bool) -> torchcmtm.Model:
    """n 1-DoF joints with random axes, placements and inertias; a chain unless branching."""
    g = torch.Generator().manual_seed(seed)

    def rnd(*shape):
        return torch.randn(*shape, generator=g, dtype=torch.float64)

    b = torchcmtm.ModelBuilder()
    b.add_root("base")
    links = ["base"]
    for i in range(n):
        parent = links[int(torch.randint(len(links), (1,), generator=g))] if branching \
            else links[-1]
        R = torch.linalg.qr(rnd(3, 3))[0]
        R = R * torch.linalg.det(R)
        Q = torch.linalg.qr(rnd(3, 3))[0]
        s = 0.01 + 0.1 * torch.rand(3, generator=g, dtype=torch.float64)  # second moments
        b.add_joint(f"j{i}", parent, f"l{i}", "prismatic" if prismatic and i % 3 == 1
                    else "revolute", axis=rnd(3), p=0.3 * rnd(3), R=R,
                    mass=0.5 + float(torch.rand(1, generator=g)), com=0.2 * rnd(3),
                    inertia=Q @ torch.diag(s.sum() - s) @ Q.T)
        links.append(f"l{i}")
    return b.build()


@pytest.mark.parametrize("n, branching, prismatic", [(1, False, False), (6, False, False),
                                                     (7, False, True), (8, True, True)])
@pytest.mark.parametrize("gravity", [(0.0, 0.0, -9.81), None])
def test_conventional_equals_cmtm(n, branching, prismatic, gravity):
    model = random_tree(n, seed=n, branching=branching, prismatic=prismatic)
    g = torch.Generator().manual_seed(100 + n)
    q, qd, qdd = (torch.randn(3, n, generator=g, dtype=torch.float64) for _ in range(3))
    jacobian = conventional.ConventionalJacobian(model)        # tables built once, reused
    conv = jacobian(q, qd, qdd, gravity=gravity)
    ref = torchcmtm.torque_jacobian(model, q, qd, qdd, gravity=gravity)
    for a, b in zip(conv, ref):
        assert a.shape == b.shape == (3, n, n)
        torch.testing.assert_close(a, b, rtol=0, atol=1e-12 * max(1.0, float(b.abs().max())))
    row0 = torchcmtm.torque_jacobian(model, q[0], qd[0], qdd[0], rows=[0], gravity=gravity)
    for a, b in zip(jacobian(q[0], qd[0], qdd[0], gravity=gravity), row0):
        torch.testing.assert_close(a[:1], b, rtol=0, atol=1e-12 * max(1.0, float(b.abs().max())))


def test_conventional_rejects_multi_dof_joints():
    b = torchcmtm.ModelBuilder()
    b.add_root("base")
    b.add_joint("ball", "base", "l0", "spherical", mass=1.0)
    q = torch.zeros(3, dtype=torch.float64)
    with pytest.raises(ValueError, match="1-DoF"):
        conventional.conventional_torque_jacobian(b.build(), q, q, q)
