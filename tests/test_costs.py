"""Tests for torchcmtm.costs (smooth penalty terms)."""

from __future__ import annotations

import math

import pytest
import torch

from torchcmtm.costs import (
    distances,
    limit_penalty,
    max_violation,
    min_distance_penalty,
    nonadjacent_pairs,
    waypoint_penalty,
)

F64 = torch.float64


def _gen(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _t(values) -> torch.Tensor:
    return torch.tensor(values, dtype=F64)


# ------------------------------------------------------------------------------- waypoint
def test_waypoint_hand_values():
    p = _t([[1.0, 2.0, 3.0], [0.0, 0.0, 1.0]])
    target = _t([0.0, 0.0, 0.0])
    # 2 * (1 + 4 + 9) = 28 and 2 * 1 = 2
    assert torch.equal(waypoint_penalty(p, target, weight=2.0, reduction="none"), _t([28.0, 2.0]))
    assert waypoint_penalty(p, target, weight=2.0).item() == 30.0
    per_point = waypoint_penalty(p, target, weight=_t([1.0, 0.5]), reduction="none")
    assert torch.equal(per_point, _t([14.0, 0.5]))
    assert waypoint_penalty(p, p.clone()).item() == 0.0


def test_waypoint_gradcheck():
    p = torch.randn(2, 4, 3, generator=_gen(1), dtype=F64, requires_grad=True)
    target = torch.randn(4, 3, generator=_gen(2), dtype=F64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda a, b: waypoint_penalty(a, b, weight=0.7), (p, target))
    grad = torch.autograd.grad(waypoint_penalty(p, target, weight=0.7), p)[0]
    torch.testing.assert_close(grad, 1.4 * (p - target), rtol=1e-14, atol=1e-14)


# --------------------------------------------------------------------------------- limits
def test_limit_hand_values():
    x = _t([-2.0, 0.0, 3.0])
    # below by 1, inside, above by 2: 0.5 * (1 + 0 + 4) = 2.5
    assert limit_penalty(x, -1.0, 1.0, weight=0.5).item() == 2.5
    assert torch.equal(limit_penalty(x, -1.0, 1.0, reduction="none"), _t([1.0, 0.0, 4.0]))
    assert torch.equal(limit_penalty(x, upper=1.0, reduction="none"), _t([0.0, 0.0, 4.0]))
    assert torch.equal(limit_penalty(x, lower=-1.0, reduction="none"), _t([1.0, 0.0, 0.0]))
    assert limit_penalty(x, -2.0, 3.0).item() == 0.0  # boundary values are feasible
    # per-joint tensor limits broadcast over the trajectory axis
    q = _t([[0.0, 5.0], [-3.0, 1.0]])
    lo, hi = _t([-1.0, 0.0]), _t([1.0, 4.0])
    assert torch.equal(limit_penalty(q, lo, hi, reduction="none"), _t([[0.0, 1.0], [4.0, 0.0]]))


def test_max_violation_hand_values():
    x = _t([-2.0, 0.0, 3.0])
    assert max_violation(x, -1.0, 1.0).item() == 2.0
    assert max_violation(x, lower=-1.0).item() == 1.0
    assert max_violation(x, -2.0, 3.0).item() == 0.0
    assert max_violation(torch.zeros(0, dtype=F64), -1.0, 1.0).item() == 0.0
    assert max_violation(x, -1.0, 1.0).shape == ()


def test_limit_gradcheck():
    # values well away from the bounds and on both sides of them (squared hinge is C^1)
    x = _t([-2.3, -0.4, 0.2, 1.7, 2.9]).requires_grad_(True)
    lo = _t([-1.0, -1.0, -1.0, 0.0, 0.0]).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda a, b: limit_penalty(a, b, 1.5, weight=3.0), (x, lo))
    grad = torch.autograd.grad(limit_penalty(x, lo, 1.5, weight=3.0), x)[0]
    expect = 3.0 * 2 * (torch.relu(x - 1.5) - torch.relu(lo - x))
    torch.testing.assert_close(grad, expect, rtol=1e-14, atol=1e-14)


# ------------------------------------------------------------------------------ distances
def test_min_distance_hand_values():
    points = _t([[0.0, 0.0, 0.0], [3.0, 4.0, 0.0], [0.0, 1.0, 0.0]])
    pairs = [[0, 1], [0, 2], [1, 2]]
    # |(3,4,0)| = 5, |(0,1,0)| = 1, |(3,3,0)| = sqrt(18)
    torch.testing.assert_close(distances(points, pairs), _t([5.0, 1.0, math.sqrt(18.0)]))
    # only pair (0, 2) is closer than 2: 3 * (2 - 1)^2 = 3
    assert min_distance_penalty(points, pairs, 2.0, weight=3.0).item() == 3.0
    per_pair = min_distance_penalty(points, torch.tensor(pairs), 2.0, reduction="none")
    assert torch.equal(per_pair, _t([0.0, 1.0, 0.0]))
    assert min_distance_penalty(points, pairs, 0.5).item() == 0.0
    batched = torch.stack([points, 2 * points])  # second: distances 10, 2, sqrt(72)
    expect = _t([[0.0, 4.0, 0.0], [0.0, 1.0, 0.0]])
    assert torch.equal(min_distance_penalty(batched, pairs, 3.0, reduction="none"), expect)


def test_min_distance_gradcheck():
    points = torch.randn(2, 5, 3, generator=_gen(3), dtype=F64, requires_grad=True)
    pairs = nonadjacent_pairs(5)
    d = distances(points, pairs).detach()
    d_min = float(d.median())  # some pairs active, some inactive
    assert torch.autograd.gradcheck(lambda p: min_distance_penalty(p, pairs, d_min), (points,))
    assert torch.autograd.gradcheck(lambda p: distances(p, pairs), (points,))


def test_min_distance_finite_gradient_at_coincident_points():
    points = _t([[1.0, 2.0, 3.0], [1.0, 2.0, 3.0], [0.0, 0.0, 0.0]]).requires_grad_(True)
    pen = min_distance_penalty(points, [[0, 1], [0, 2]], 1.0)
    assert pen.item() == 1.0  # (1 - 0)^2 for the coincident pair
    grad = torch.autograd.grad(pen, points)[0]
    assert torch.isfinite(grad).all()
    dist_grad = torch.autograd.grad(distances(points, [[0, 1]]).sum(), points)[0]
    assert torch.isfinite(dist_grad).all()
    assert distances(points, [[0, 1]]).item() == 0.0


def test_nonadjacent_pairs():
    expect = [[0, 2], [0, 3], [0, 4], [1, 3], [1, 4], [2, 4]]
    got = nonadjacent_pairs(5, min_gap=2)
    assert got.dtype == torch.int64
    assert got.tolist() == expect
    assert nonadjacent_pairs(5, min_gap=1).shape == (10, 2)
    assert nonadjacent_pairs(2).shape == (0, 2)
    with pytest.raises(ValueError, match="min_gap must be an int >= 1"):
        nonadjacent_pairs(5, min_gap=0)
    with pytest.raises(TypeError, match="n_points must be an int"):
        nonadjacent_pairs(5.0)


# -------------------------------------------------------------------------- dtype and errors
def test_float32():
    p = torch.randn(4, 3, generator=_gen(4), dtype=torch.float32, requires_grad=True)
    for value in (
        waypoint_penalty(p, torch.zeros(3), weight=2.0),
        limit_penalty(p, -0.5, 0.5),
        min_distance_penalty(p, nonadjacent_pairs(4, min_gap=1), 5.0),
        max_violation(p, -0.5, 0.5),
    ):
        assert value.dtype == torch.float32 and value.shape == ()
    ref = min_distance_penalty(p.double(), nonadjacent_pairs(4, min_gap=1), 5.0)
    torch.testing.assert_close(
        min_distance_penalty(p, nonadjacent_pairs(4, min_gap=1), 5.0).double(), ref, rtol=1e-5,
        atol=1e-5
    )


def test_inputs_not_mutated():
    g = _gen(5)
    p, target, lo, pairs = (
        torch.randn(3, 3, generator=g, dtype=F64),
        torch.randn(3, generator=g, dtype=F64),
        _t([-0.1, -0.2, -0.3]),
        torch.tensor([[0, 2]]),
    )
    copies = [x.clone() for x in (p, target, lo, pairs)]
    waypoint_penalty(p, target)
    limit_penalty(p, lo, 0.5)
    max_violation(p, lo, 0.5)
    min_distance_penalty(p, pairs, 1.0)
    for x, c in zip((p, target, lo, pairs), copies):
        assert torch.equal(x, c)


@pytest.mark.parametrize(
    ("call", "exc", "match"),
    [
        (lambda: limit_penalty(_t([0.0]), 1.0, -1.0), ValueError, "lower must be <= upper"),
        (
            lambda: limit_penalty(_t([0.0, 0.0]), _t([0.0, 2.0]), 1.0),
            ValueError,
            "lower must be <= upper",
        ),
        (lambda: max_violation(_t([0.0]), 1.0, -1.0), ValueError, "lower must be <= upper"),
        (lambda: limit_penalty(_t([0.0])), ValueError, "at least one of lower, upper"),
        (
            lambda: limit_penalty(torch.zeros(2, 3, dtype=F64), _t([0.0, 1.0])),
            ValueError,
            r"lower must broadcast to shape \(2, 3\), got shape \(2,\)",
        ),
        (
            lambda: limit_penalty(torch.zeros(3, dtype=torch.int64), 0.0),
            TypeError,
            "x must be a floating-point tensor, got dtype torch.int64",
        ),
        (lambda: limit_penalty([0.0, 1.0], 0.0), TypeError, "x must be a torch.Tensor"),
        (lambda: limit_penalty(_t([0.0]), 0.0, reduction="mean"), ValueError, "reduction"),
        (
            lambda: waypoint_penalty(torch.zeros(4, 3, dtype=F64), torch.zeros(2)),
            ValueError,
            r"target must broadcast to shape \(4, 3\), got shape \(2,\)",
        ),
        (
            lambda: waypoint_penalty(torch.zeros(4, 3, dtype=F64), torch.zeros(3), weight=-1.0),
            ValueError,
            "weight must be finite and >= 0",
        ),
        (
            lambda: waypoint_penalty(torch.zeros(4, 3, dtype=F64), torch.zeros(3),
                                     weight=_t([1.0, 2.0])),
            ValueError,
            r"weight must broadcast to shape \(4,\), got shape \(2,\)",
        ),
        (
            lambda: distances(torch.zeros(4, 3, dtype=F64), [[0, 1, 2]]),
            ValueError,
            r"pairs must have shape \(n_pairs, 2\), got shape \(1, 3\)",
        ),
        (
            lambda: distances(torch.zeros(4, 3, dtype=F64), [[0, 4]]),
            ValueError,
            r"pairs entries must lie in \[0, P\) = \[0, 4\), got values in \[0, 4\]",
        ),
        (
            lambda: distances(torch.zeros(4, 3, dtype=F64), [[0.0, 1.5]]),
            TypeError,
            "pairs must hold integers",
        ),
        (
            lambda: distances(torch.zeros(3, dtype=F64), [[0, 1]]),
            ValueError,
            r"points must have at least 2 dimension\(s\), got shape \(3,\)",
        ),
        (
            lambda: min_distance_penalty(torch.zeros(4, 3, dtype=F64), [[0, 1]], -0.1),
            ValueError,
            "d_min must be finite and >= 0",
        ),
    ],
)
def test_bad_inputs(call, exc, match):
    with pytest.raises(exc, match=match):
        call()


def test_empty_pairs():
    points = torch.randn(4, 3, generator=_gen(6), dtype=F64)
    assert distances(points, []).shape == (0,)
    assert min_distance_penalty(points, [], 1.0).item() == 0.0


def test_nan_points_and_bounds_are_not_read_as_valid():
    """NaN points gave distance 0 (a finite penalty); NaN bounds and weights passed the
    ``lower <= upper`` and ``>= 0`` checks; a pair (a, a) is a constant zero distance."""
    import torchcmtm as tc

    points = _t([[0.0, 0.0, 0.0], [float("nan"), 0.0, 0.0], [1.0, 0.0, 0.0]])
    d = distances(points, [[0, 1], [0, 2]])
    assert math.isnan(d[0].item()) and d[1].item() == 1.0
    assert math.isnan(min_distance_penalty(points, [[0, 1]], 0.5).item())
    with tc.check_finite(), pytest.raises(ValueError, match="points contains NaN"):
        distances(points, [[0, 2]])
    with pytest.raises(ValueError, match="pairs must join two different points"):
        distances(points, [[1, 1]])
    x = _t([0.0, 1.0])
    for kw, match in [(dict(lower=float("nan"), upper=1.0), "lower must be a number"),
                      (dict(lower=0.0, upper=_t([float("nan"), 1.0])), "upper must not contain"),
                      (dict(lower=0.0, weight=float("nan")), "weight must be a number"),
                      (dict(lower=0.0, weight=float("inf")), "weight must be finite")]:
        with pytest.raises(ValueError, match=match):
            limit_penalty(x, **kw)
    with pytest.raises(ValueError, match="d_min must be a number"):
        min_distance_penalty(points[[0, 2]], [[0, 1]], float("nan"))
    # coincident points keep a zero value and a finite (zero) gradient
    p = _t([[1.0, 2.0, 3.0], [1.0, 2.0, 3.0]]).requires_grad_(True)
    (g,) = torch.autograd.grad(distances(p, [[0, 1]]).sum(), p)
    assert torch.equal(g, torch.zeros_like(g))


def test_check_finite_covers_every_penalty_input():
    """NaN values propagate as NaN; under check_finite every penalty refuses them by name, as
    distances does for points."""
    import torchcmtm as tc

    x = _t([0.5, float("nan")])
    p = _t([[0.0, float("inf"), 0.0]])
    assert math.isnan(limit_penalty(x, 0.0, 1.0).item())
    assert math.isnan(max_violation(x, 0.0, 1.0).item())
    assert math.isinf(waypoint_penalty(p, _t([0.0, 0.0, 0.0])).item())
    with tc.check_finite():
        with pytest.raises(ValueError, match="x contains NaN or Inf"):
            limit_penalty(x, 0.0, 1.0)
        with pytest.raises(ValueError, match="x contains NaN or Inf"):
            max_violation(x, 0.0, 1.0)
        with pytest.raises(ValueError, match="p contains NaN or Inf"):
            waypoint_penalty(p, _t([0.0, 0.0, 0.0]))
        with pytest.raises(ValueError, match="target contains NaN or Inf"):
            waypoint_penalty(p[:, [0, 0, 2]], _t([0.0, float("-inf"), 0.0]))
        assert limit_penalty(_t([0.5, 2.0]), 0.0, 1.0).item() == 1.0


def test_nonadjacent_pairs_takes_numpy_integers():
    import numpy as np

    assert torch.equal(nonadjacent_pairs(np.int64(5), min_gap=np.int32(2)),
                       nonadjacent_pairs(5, min_gap=2))
    with pytest.raises(TypeError, match="n_points must be an int"):
        nonadjacent_pairs(np.float64(5.0))


@pytest.mark.parametrize("call", [
    lambda w: min_distance_penalty(torch.zeros(3, 3, dtype=F64), [[0, 1]], 0.5, weight=w),
    lambda w: limit_penalty(torch.zeros(3, dtype=F64), -1.0, 1.0, weight=w),
    lambda w: waypoint_penalty(torch.zeros(2, 3, dtype=F64), torch.zeros(3, dtype=F64), weight=w),
], ids=["min_distance", "limit", "waypoint"])
@pytest.mark.parametrize("weight", [-1.0, "tensor"])
def test_negative_weights_are_refused_by_every_penalty(call, weight):
    """A negative weight (number or tensor) would turn a penalty into a reward."""
    w = torch.tensor(-0.5, dtype=F64) if weight == "tensor" else weight
    with pytest.raises(ValueError, match="weight must be finite and >= 0"):
        call(w)
