"""The paper's Sec. V example: a five-spherical-joint arm reorients with ~zero angular momentum.

Problem (paper Sec. V, Figs. 3-4).  Five spherical joints in series, no gravity; every link is
``p = [0, 0, 0.2]`` m from the previous joint (joint 1 at the world origin), ``m = 3`` kg,
centre of mass ``[0, 0, 0.1]`` m, inertia ``diag(11.2, 11.2, 2.4)e-3`` kg m^2 about the centre
of mass; the end effector is the tip of link 5, so the three waypoints lie at full reach.  The
motion lasts 2 s, sampled every 1 ms; each joint's angle-axis coordinates are a quartic
B-spline with 24 bases 0.1 s apart.  The end effector starts at ``[0, 0, 1]`` and stops at
``[1, 0, 0]`` with zero joint velocity and acceleration, and passes ``[0, 1, 0]`` at 1 s;
``|tau_1k| < 0.1`` N m, ``|tau_jk| < 20`` N m (j = 2..5; components in each joint's frame,
as ``pinocchio.rnea``) and ``||p_k - p_l|| >= 0.1`` m for the non-adjacent pairs of the six
points (joint origins and the tip).  Constraints become squared-hinge penalties (eq. (1)),
minimised by ``torch.optim.LBFGS``.

Physics.  With no gravity and a fixed base, ``tau_1`` is the rate of change of the arm's
angular momentum about the origin, so ``|tau_1| < 0.1`` keeps that momentum near zero: the arm
must turn 90 degrees twice (up -> +y -> +x) by shape changes alone, like a falling cat (a
geometric phase).  The solutions found curl the arm into a compact fold near the base, where
the distance constraints bind, and unfold it towards the next target.  Penalties on the full
problem from ``q = 0`` do not find this: at rest every first-order shape change gives zero net
rotation (the rotation is second order, an enclosed area in shape space), and a homotopy on
the joint-1 limit stalls with the other limits violated.  The example solves it in stages.

1. Zero-momentum shape search.  The shape (joints 2-5) is a coarser B-spline (14 bases 0.2 s
   apart: a subspace of the 24-basis space), straight (all ``q_j = 0``) at 0, 1 and 2 s, so
   the end effector is at ``R_1 e_z`` there.  Joint 1 is not a variable: its body angular
   velocity ``w1 = -A^-1 b`` makes the angular momentum ``A w1 + b`` vanish (``A``: locked
   inertia about the origin, ``b``: the shape's contribution, both in link 1's frame), and
   ``R_1(t)`` is its integral (trapezoidal rule on 5 ms steps, a log-depth product scan).
   ``tau_1 = 0`` holds exactly; ``w1d`` follows from ``tau_1 = A w1d + tau_1(w1d = 0) = 0``
   and the torques of joints 2-5 from one more inverse-dynamics call (10 ms samples).
   Penalties: the waypoints, the torques of joints 2-5 (18 N m), the distances (0.11 m) and
   ``|w1| <= 5`` rad/s (keeps joint 1's motion smooth enough for the 24-basis spline).  Plain
   L-BFGS from a small seeded random shape; the waypoint errors enter in decimetres, then
   centimetres, then millimetres (6 rounds each): with millimetres from the start the first
   steps fold the arm tightly to reach the targets at any cost, and the search then often
   ends in a fold with too little clearance.
2. Joint 1 as a spline.  ``R_1(t)`` at 1 ms, as a continuous (unwrapped) rotation vector, is
   fitted by the 24-basis spline; the shape is copied into the 24-basis spline exactly.
3. Polish of all 15 joint splines on the full problem, tau from
   :class:`~torchcmtm.layers.InverseDynamics` (``coords="q"``), on 10 ms and then 2 ms
   samples (the torque of joint 1, a small residual of large cancelling terms, varies on a
   ~30 ms scale).  Penalty targets lie inside the limits: ``|tau_1| <= 0.095`` N m (the norm,
   so that its components in any frame obey the limit; ``--tau1-bound components`` bounds the
   components in joint 1's frame instead), 19.5 N m, 0.1025 m, waypoint errors in
   millimetres.  Each round changes variables to ``theta = theta_0 + C^-T y`` with ``C C^T``
   the Gauss-Newton matrix of the penalties at ``theta_0``, built from the analytical torque
   Jacobian (:func:`~torchcmtm.torque_jacobian`, eqs. 39, 78) and link Jacobians
   (:func:`~torchcmtm.link_motion_jacobian`, eqs. 57, 59) chained with the B-spline bases;
   L-BFGS then starts on a well-scaled problem.  The L-BFGS gradients come from plain
   autograd through the layer by default; its analytical backward (``--grad analytical``)
   takes about as long on CPUs (within 20 %, bench/optim_step.py).  Stage 3 stops once
   the 1 ms check holds with margins (0.097 N m, 19.7 N m, 0.101 m, 1 mm).

If stage 1 misses its targets or stage 3 is not accepted, the next seed of ``Settings.seeds``
is tried (seeds 0, 1 and 2 each meet every constraint on their own).  Finally every
constraint is evaluated at every 1 ms sample against the problem's own limits; metrics.json
and the last lines of the output say which hold: nothing is claimed that this check does not
show.

Outputs in ``--out`` (default ``out/spherical_arm/``): ``trajectory.npz`` (``t (T,)``, and
``q``, ``qd``, ``qdd`` of shape ``(T, 15)``: angle-axis coordinates and their time derivatives,
columns ``3j..3j+2`` for joint ``j+1``, base to tip), ``metrics.json`` (waypoint errors, worst
torque ratio per joint, minimum distance, iterations, wall time, per-constraint verdicts),
``snapshots.png`` (3D stick figures, end-effector path and targets, like Fig. 3) and
``torques.png`` (joint 1's torque components with the +-0.1 limits, like Fig. 4, and the
worst component of joints 2-5 with the 20 N m limit).

Run ``python examples/spherical_arm.py [--out DIR] [--seed N] [--tau1-bound norm|components]
[--grad autograd|analytical]`` (1-2 min on one CPU core), or with ``--quick`` for the
shortened setting of the tests (seconds; it does not converge).
"""

from __future__ import annotations

import argparse
import json
import math
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

import torchcmtm as tc
from torchcmtm.costs import distances, nonadjacent_pairs
from torchcmtm.layers import InverseDynamics
from torchcmtm.spatial import skew, so3_exp, so3_log, so3_right_jacobian
from torchcmtm.trajectory import BSplineTrajectory, bspline_basis

DTYPE = torch.float64
WAYPOINTS = ((0.0, (0.0, 0.0, 1.0)), (1.0, (0.0, 1.0, 0.0)), (2.0, (1.0, 0.0, 0.0)))
TAU_LIMITS = (0.1, 20.0, 20.0, 20.0, 20.0)  # N m, per joint (every component)
D_MIN = 0.1  # m, non-adjacent joint origins and the tip
WAYPOINT_TOL = 5e-3  # m
DURATION, DT = 2.0, 1e-3
N_BASIS, SPACING, DEGREE = 24, 0.1, 4
LINK = 0.2
TIP = (0.0, 0.0, LINK)
E_Z = (0.0, 0.0, 1.0)


@dataclass(frozen=True)
class Settings:
    """All tunable numbers of the three stages (see the module docstring)."""

    # stage 1: zero-momentum shape search
    shape_basis: int = 14
    seeds: tuple[int, ...] = (0, 1, 2, 3)
    init_scale: float = 0.05
    s1_dt: float = 5e-3
    s1_torque_stride: int = 2
    s1_waypoint_units: tuple[float, ...] = (0.1, 0.01, 1e-3)
    s1_rounds_per_unit: int = 6
    s1_rounds: int = 40
    s1_evals: int = 50
    s1_weight: float = 1e3
    s1_tau: float = 18.0
    s1_dmin: float = 0.11
    s1_w1_max: float = 5.0
    s1_reg: float = 1e-2
    # stage 3: polish on the full problem
    tau1_target: float = 0.095
    tau1_norm: bool = True  # bound |tau_1| (any frame's components) rather than its components
    tau_target: float = 19.5
    dmin_target: float = 0.1025
    polish_dt: tuple[float, ...] = (1e-2, 2e-3)
    polish_weight: tuple[float, ...] = (1e4, 1e5)
    polish_rounds: tuple[int, ...] = (20, 80)
    polish_iterations: int = 20
    polish_reg: float = 1e-3
    gn_damping: float = 1e-6
    # acceptance of the 1 ms check (early stop of stage 3)
    accept_tau1: float = 0.097
    accept_tau: float = 19.7
    accept_dmin: float = 0.101
    accept_waypoint: float = 1e-3


QUICK = Settings(seeds=(0,), s1_waypoint_units=(1e-3,), s1_rounds=3, s1_evals=20,
                 polish_dt=(2e-2,), polish_weight=(1e4,), polish_rounds=(3,), polish_iterations=10)


# --------------------------------------------------------------------------------- the arm


def spherical_arm() -> tc.Model:
    """The paper's arm: five spherical joints, links 0.2 m, 3 kg, the tip frame ``"ee"``."""
    b = tc.ModelBuilder("spherical_arm")
    b.add_root("base")
    inertia = torch.diag(torch.tensor([11.2, 11.2, 2.4], dtype=DTYPE)) * 1e-3
    parent = "base"
    for j in range(5):
        b.add_joint(f"joint{j + 1}", parent, f"link{j + 1}", "spherical",
                    p=(0.0, 0.0, 0.0 if j == 0 else LINK), mass=3.0, com=(0.0, 0.0, 0.1),
                    inertia=inertia)
        parent = f"link{j + 1}"
    b.add_frame("ee", "link5", p=TIP)
    return b.build()


def constraint_points(kin: tc.Kinematics) -> Tensor:
    """The six points of the distance constraints, ``(*, 6, 3)``: joint origins and the tip."""
    tip = kin.p[..., -1, :] + (kin.R[..., -1, :, :] @ kin.p.new_tensor(TIP)[:, None])[..., 0]
    return torch.cat((kin.p, tip[..., None, :]), dim=-2)


def time_grid(dt: float) -> Tensor:
    n = round(DURATION / dt)
    if not math.isclose(n * dt, DURATION, rel_tol=1e-12):
        raise ValueError(f"the duration {DURATION} s must be a multiple of dt = {dt}")
    return torch.linspace(0.0, DURATION, n + 1, dtype=DTYPE)


def joint1_spline() -> BSplineTrajectory:
    """Joint 1 (3 columns): rest at both ends, ``q_1(0) = 0``."""
    return BSplineTrajectory.with_rest_ends(N_BASIS, 3, spacing=SPACING, degree=DEGREE,
                                            constraints=[(0.0, 0, 0.0)])


def shape_spline(n_basis: int = N_BASIS) -> BSplineTrajectory:
    """Joints 2-5 (12 columns): rest at both ends, straight (``q = 0``) at the waypoint times."""
    return BSplineTrajectory.with_rest_ends(
        n_basis, 12, spacing=DURATION / (n_basis - DEGREE), degree=DEGREE,
        constraints=[(tw, 0, 0.0) for tw, _ in WAYPOINTS])


def hinge(x: Tensor, limit: float) -> Tensor:
    """Signed excess of ``x`` beyond ``[-limit, limit]`` in units of ``limit`` (0 inside)."""
    return torch.relu(x / limit - 1.0) - torch.relu(-x / limit - 1.0)


def cumulative_rotation(E: Tensor) -> Tensor:
    """Products ``E_0 E_1 ... E_k`` for every k, ``(n, 3, 3)`` (log-depth prefix scan)."""
    P, step = E, 1
    while step < E.shape[0]:
        P = torch.cat((P[:step], P[:-step] @ P[step:]), dim=0)
        step *= 2
    return P


def unwrap_rotation_vectors(r: Tensor) -> Tensor:
    """Continuous rotation vectors ``(T, 3)`` for the rotations ``exp(r_k)``, ``|r_k| <= pi``.

    Where a path crosses ``|r| = pi``, :func:`~torchcmtm.spatial.so3_log` jumps to the
    antipodal axis; the continuous angle-axis coordinates go on past pi instead.  The branch
    (``r + 2 pi n u`` along the axis ``u``) is chosen without gradient, the values keep it.
    """
    with torch.no_grad():
        theta = r.norm(dim=-1)
        u = r / theta.clamp_min(1e-12)[:, None]
        flip = (u[1:] * u[:-1]).sum(-1) < 0
        flip = flip & (theta[1:] > 1e-6) & (theta[:-1] > 1e-6)
        sign = torch.cat((r.new_ones(1), torch.where(flip, -1.0, 1.0))).cumprod(0)
        phi = sign * theta
        turns = torch.cat((r.new_zeros(1), torch.round(-(phi[1:] - phi[:-1]) / (2 * math.pi))))
        n = turns.cumsum(0) * sign
    return r + (2 * math.pi * n / r.norm(dim=-1).clamp_min(1e-12))[:, None] * r


# ------------------------------------------------------- stage 1: zero-momentum shape search


class ZeroMomentumShape:
    """Stage 1: shape (joints 2-5) trajectories with joint 1 moving at zero angular momentum.

    ``residuals(theta)``: penalty residuals of the shape coordinates ``theta`` (the spline's
    free parameters, flattened), cost ``= |r|^2``.  ``rollout(theta, t)`` returns the motion.
    """

    def __init__(self, model: tc.Model, s: Settings):
        self.model, self.s = model, s
        self.spline = shape_spline(s.shape_basis)
        self.t = time_grid(s.s1_dt)
        self.pairs = nonadjacent_pairs(6, min_gap=2)
        self.targets = torch.tensor([p for _, p in WAYPOINTS[1:]], dtype=DTYPE)
        self.k_wp = [round(tw / s.s1_dt) for tw, _ in WAYPOINTS[1:]]
        self.unit = s.s1_waypoint_units[-1]  # m: waypoint errors enter as (error / unit)^2

    def initial(self, seed: int) -> Tensor:
        gen = torch.Generator().manual_seed(seed)
        return self.s.init_scale * torch.randn(self.spline.z.shape, generator=gen,
                                               dtype=DTYPE).reshape(-1)

    def rollout(self, theta: Tensor, t: Tensor, stride: int) -> dict[str, Tensor]:
        """Shape at ``t``, joint 1 by zero momentum; torques and points every ``stride``.

        Returns ``R1 (T, 3, 3)``, ``w1 (T, 3)`` (body angular velocity of link 1), ``q_shape
        (T, 12)``, and at ``t[::stride]``: ``tau (T', 15)``, ``points (T', 6, 3)``.
        """
        model, sp = self.model, self.spline
        a = sp.a_p + sp.null_basis @ theta.reshape(sp.z.shape)
        b0, b1, b2 = (bspline_basis(t, sp.n_basis, degree=DEGREE, t0=0.0, spacing=sp.spacing,
                                    derivative=r) for r in range(3))
        zero = t.new_zeros(t.shape[0], 3)
        q = torch.cat((zero, b0 @ a), -1)
        psi, psid = tc.velocity_from_qdot(model, q, torch.cat((zero, b1 @ a), -1),
                                          torch.cat((zero, b2 @ a), -1))
        # angular momentum about the origin in link 1's frame (q_1 = 0): L = A w1 + b
        kin = tc.forward_kinematics(model, q, psi)
        R, com = kin.R, model.com
        c = kin.p + (R @ com[..., None])[..., 0]
        w_world = (R @ kin.v[..., 3:, None])[..., 0]
        c_dot = (R @ (kin.v[..., :3] + torch.cross(kin.v[..., 3:], com.expand_as(kin.p),
                                                   dim=-1))[..., None])[..., 0]
        I_world = R @ model.inertia @ R.mT
        m = model.mass[:, None, None]
        eye = torch.eye(3, dtype=DTYPE)
        A = (m * ((c * c).sum(-1)[..., None, None] * eye - c[..., :, None] * c[..., None, :])
             + I_world).sum(-3)
        b = (model.mass[:, None] * torch.cross(c, c_dot, dim=-1)
             + (I_world @ w_world[..., None])[..., 0]).sum(-2)
        w1 = -torch.linalg.solve(A, b[..., None])[..., 0]
        h = float(t[1] - t[0])
        R1 = torch.cat((eye[None], cumulative_rotation(so3_exp(0.5 * h * (w1[1:] + w1[:-1])))))
        k = slice(None, None, stride)
        psi_k = torch.cat((w1[k], psi[k, 3:]), -1)
        tau0 = tc.inverse_dynamics(model, q[k], psi_k, torch.cat((zero[k], psid[k, 3:]), -1),
                                   gravity=None).tau
        w1d = -torch.linalg.solve(A[k], tau0[:, :3, None])[..., 0]
        dyn = tc.inverse_dynamics(model, q[k], psi_k, torch.cat((w1d, psid[k, 3:]), -1),
                                  gravity=None)
        return dict(R1=R1, w1=w1, q_shape=q[:, 3:], psi=psi_k, tau=dyn.tau,
                    points=constraint_points(kin)[k])

    def residuals(self, theta: Tensor) -> Tensor:
        s = self.s
        r = self.rollout(theta, self.t, s.s1_torque_stride)
        ez = torch.tensor(E_Z, dtype=DTYPE)
        ee = torch.stack([r["R1"][k] @ ez for k in self.k_wp])
        tau, n = r["tau"], r["tau"].shape[0]
        w = math.sqrt(s.s1_weight / n)
        return torch.cat((
            ((ee - self.targets) / self.unit).reshape(-1),
            w * hinge(tau[:, 3:], s.s1_tau).reshape(-1),
            w * torch.relu(1.0 - distances(r["points"], self.pairs) / s.s1_dmin).reshape(-1),
            math.sqrt(s.s1_weight / len(self.t)) * torch.relu(r["w1"].norm(dim=-1)
                                                              / s.s1_w1_max - 1.0),
            math.sqrt(s.s1_reg / (12 * n)) * (tau[:, 3:] / TAU_LIMITS[1]).reshape(-1),
            math.sqrt(s.s1_reg / (15 * n)) * (r["psi"] / 10.0).reshape(-1)))

    @torch.no_grad()
    def report(self, theta: Tensor) -> dict[str, float]:
        r = self.rollout(theta, self.t, self.s.s1_torque_stride)
        ez = torch.tensor(E_Z, dtype=DTYPE)
        ee = torch.stack([r["R1"][k] @ ez for k in self.k_wp])
        return dict(waypoint=float((ee - self.targets).norm(dim=-1).max()),
                    tau=float(r["tau"][:, 3:].abs().max()),
                    dmin=float(distances(r["points"], self.pairs).min()),
                    w1=float(r["w1"].norm(dim=-1).max()))

    def reached(self, rep: dict[str, float]) -> bool:
        s = self.s
        return (rep["waypoint"] < 2e-4 and rep["tau"] < s.s1_tau + 0.1
                and rep["dmin"] > s.s1_dmin - 2e-3 and rep["w1"] < 1.01 * s.s1_w1_max)

    def run_seed(self, seed: int, log) -> tuple[Tensor, float, dict, dict]:
        """L-BFGS rounds from the seed's start until the targets are reached.

        Continuation on the waypoint unit (``Settings.s1_waypoint_units``, a fresh L-BFGS
        memory for each): with millimetres from the start, the first steps fold the arm
        tightly to reach the targets at any cost and the search often ends in folds with too
        little clearance; approaching the targets from decimetres avoids that.
        """
        s = self.s
        theta = self.initial(seed).requires_grad_(True)
        units = s.s1_waypoint_units
        counts = dict(iterations=0, evaluations=0)
        k = 0
        for i, unit in enumerate(units):
            self.unit, last = unit, i == len(units) - 1
            opt = torch.optim.LBFGS([theta], lr=1.0, max_iter=s.s1_evals, history_size=50,
                                    line_search_fn="strong_wolfe", tolerance_grad=1e-12,
                                    tolerance_change=1e-15)
            closure = self._closure(theta, opt)
            for _ in range(s.s1_rounds - k if last else s.s1_rounds_per_unit):
                k += 1
                opt.step(closure)
                with torch.no_grad():
                    cost = float(self.residuals(theta).square().sum())
                rep = self.report(theta.detach())
                st = opt.state[theta]
                log(f"stage 1 (seed {seed}, waypoint unit {self.unit * 1e3:g} mm) round {k}: "
                    f"iteration {counts['iterations'] + st['n_iter']}, cost {cost:.4e}, worst: "
                    f"waypoint {rep['waypoint'] * 1e3:.3f} mm, |tau_2..5| {rep['tau']:.2f} N m, "
                    f"distance {rep['dmin']:.4f} m, |w1| {rep['w1']:.2f} rad/s")
                if last and self.reached(rep):
                    break
            counts["iterations"] += st["n_iter"]
            counts["evaluations"] += st["func_evals"]
        return theta.detach(), cost, rep, counts

    def _closure(self, theta: Tensor, opt: torch.optim.LBFGS):
        def closure():
            opt.zero_grad()
            cost = self.residuals(theta).square().sum()
            cost.backward()
            return cost

        return closure

    @torch.no_grad()
    def to_splines(self, theta: Tensor) -> tuple[BSplineTrajectory, BSplineTrajectory]:
        """Stage 2: joint 1 fitted to the zero-momentum motion at 1 ms; the shape copied."""
        t = time_grid(DT)
        r = self.rollout(theta, t, t.shape[0] - 1)
        joint1 = joint1_spline().fit(t, unwrap_rotation_vectors(so3_log(r["R1"])))
        shape = shape_spline().fit(t, r["q_shape"])
        return joint1, shape


# ----------------------------------------------------------------- stage 3: the full problem


class Grid:
    """Sample times and the spline bases mapped to the free parameters ``theta``."""

    def __init__(self, t: Tensor, joint1: BSplineTrajectory, shape: BSplineTrajectory):
        self.t = t
        B = [bspline_basis(t, N_BASIS, degree=DEGREE, t0=0.0, spacing=SPACING, derivative=r)
             for r in range(3)]
        self.B = B
        self.BZ1 = [b @ joint1.null_basis for b in B]  # d q_1^(r) / d z_1, (T, n1)
        self.BZs = [b @ shape.null_basis for b in B]  # d q_s^(r) / d z_s, (T, ns)


class ArmProblem:
    """Stage 3: penalties of all constraints on the 15 joint splines (eq. (1) as residuals).

    ``theta = [vec(z_1), vec(z_s)]`` holds the free parameters of the joint-1 spline
    ``(n1, 3)`` and of the shape spline ``(ns, 12)`` (row-major).  ``residuals(theta, grid)``
    is the vector ``r`` with cost ``|r|^2``: waypoint errors in mm, the weighted hinges of the
    torques and distances on the grid and a small regulariser (torques of joints 2-5 and
    joint rates); with ``jacobian=True`` also ``dr/dtheta`` from the analytical Jacobians.
    """

    def __init__(self, model: tc.Model, joint1: BSplineTrajectory, shape: BSplineTrajectory,
                 s: Settings, analytical_grad: bool = False):
        self.model, self.joint1, self.shape, self.s = model, joint1, shape, s
        self.idyn = InverseDynamics(model, gravity=None, coords="q",
                                    analytical_grad=analytical_grad)
        self.pairs = nonadjacent_pairs(6, min_gap=2)
        self.n1, self.ns = joint1.z.numel(), shape.z.numel()
        tw = torch.tensor([tw for tw, _ in WAYPOINTS[1:]], dtype=DTYPE)
        self.Bw = bspline_basis(tw, N_BASIS, degree=DEGREE, t0=0.0, spacing=SPACING)
        self.BwZ1 = self.Bw @ joint1.null_basis
        self.targets = torch.tensor([p for _, p in WAYPOINTS[1:]], dtype=DTYPE)
        self.weight = s.polish_weight[0]

    def theta(self) -> Tensor:
        return torch.cat((self.joint1.z.detach().reshape(-1), self.shape.z.detach().reshape(-1)))

    def control_points(self, theta: Tensor) -> Tensor:
        """Full control points ``(24, 15)``."""
        z1 = theta[:self.n1].reshape(self.joint1.z.shape)
        zs = theta[self.n1:].reshape(self.shape.z.shape)
        return torch.cat((self.joint1.a_p + self.joint1.null_basis @ z1,
                          self.shape.a_p + self.shape.null_basis @ zs), -1)

    def grid(self, dt: float) -> Grid:
        return Grid(time_grid(dt), self.joint1, self.shape)

    @torch.no_grad()
    def trajectory(self, theta: Tensor, g: Grid) -> tuple[Tensor, Tensor, Tensor]:
        """``q, qd, qdd`` (angle-axis coordinates and their rates), each ``(T, 15)``."""
        a = self.control_points(theta)
        return tuple(b @ a for b in g.B)

    def residuals(self, theta: Tensor, g: Grid, jacobian: bool = False):
        s, model = self.s, self.model
        a = self.control_points(theta)
        q, qd, qdd = (b @ a for b in g.B)
        tau = self.idyn(q, qd, qdd)
        kin = tc.forward_kinematics(model, q)
        P = constraint_points(kin)
        n = q.shape[0]
        w = math.sqrt(self.weight / n)
        lim = torch.tensor([s.tau1_target] * 3 + [s.tau_target] * 12, dtype=DTYPE)
        x = tau / lim
        diff = P[:, self.pairs[:, 0]] - P[:, self.pairs[:, 1]]
        d = diff.norm(dim=-1)
        q_wp = self.Bw @ a[:, :3]  # the shape is straight at the waypoints: EE = R_1 e_z
        R_wp = so3_exp(q_wp)
        ez = torch.tensor(E_Z, dtype=DTYPE)
        reg = math.sqrt(s.polish_reg / n)
        h = torch.relu(x - 1) - torch.relu(-x - 1)
        if s.tau1_norm:  # the vector relu(|tau_1| / limit - 1) tau_1 / |tau_1|
            n1 = tau[:, :3].norm(dim=-1, keepdim=True)
            h = torch.cat((torch.relu(n1 / s.tau1_target - 1) * tau[:, :3] / n1, h[:, 3:]), -1)
        r = torch.cat((((R_wp @ ez) - self.targets).reshape(-1) / 1e-3,
                       w * h.reshape(-1),
                       w * torch.relu(1 - d / s.dmin_target).reshape(-1),
                       reg * (tau[:, 3:] / TAU_LIMITS[1]).reshape(-1),
                       reg * (qd / 10.0).reshape(-1)))
        if not jacobian:
            return r
        return r, self._jacobian(g, q, qd, qdd, kin, x, lim, diff, d, q_wp, R_wp, w, reg)

    def _jacobian(self, g, q, qd, qdd, kin, x, lim, diff, d, q_wp, R_wp, w, reg) -> Tensor:
        """``dr/dtheta`` of :meth:`residuals` from the analytical Jacobians (no autograd).

        Equals ``torch.func.jacfwd(lambda th: self.residuals(th, g))(theta)``.
        """
        model, n = self.model, q.shape[0]
        n1, ns = self.n1, self.ns
        psi, psid = tc.velocity_from_qdot(model, q, qd, qdd)
        jt = tc.torque_jacobian(model, q, psi, psid, coords="q", gravity=None)

        def chain(J, BZ1, BZs):  # (T, rows, 15) per joint-coordinate -> (T, rows, n_theta)
            j1 = torch.einsum("krc,kf->krfc", J[..., :3], BZ1).flatten(-2)
            js = torch.einsum("krc,kf->krfc", J[..., 3:], BZs).flatten(-2)
            return torch.cat((j1, js), -1)

        J_tau = sum(chain(J, b1, bs) for J, b1, bs in zip((jt.dq, jt.dqd, jt.dqdd), g.BZ1, g.BZs))
        active = ((x > 1) | (x < -1)).to(DTYPE)
        J_h = (active / lim)[..., None] * J_tau
        if self.s.tau1_norm:
            tau1 = x[:, :3] * lim[:3]
            size = tau1.norm(dim=-1)[:, None, None]
            u = (tau1 / size[..., 0])[..., None]
            uu = u @ u.mT
            D = uu / lim[0] + (1 / lim[0] - 1 / size) * (torch.eye(3, dtype=DTYPE) - uu)
            J_h[:, :3] = (size > lim[0]).to(DTYPE) * (D @ J_tau[:, :3])
        rows = [w * J_h]
        # points: d p = R d alpha_lin, tip: R (d alpha_lin + d alpha_ang x tip)
        lm = tc.link_motion_jacobian(model, q, coords="q").dq[..., :6, :]
        R = kin.R
        dp = R @ lm[..., :3, :]
        tip = torch.tensor(TIP, dtype=DTYPE)[:, None].expand(n, 3, model.nv)
        dtip = R[:, -1] @ (lm[:, -1, :3, :] + torch.cross(lm[:, -1, 3:, :], tip, dim=-2))
        J_P = chain(torch.cat((dp, dtip[:, None]), 1).flatten(1, 2), g.BZ1[0], g.BZs[0])
        J_P = J_P.reshape(n, 6, 3, -1)
        dd = ((diff / d[..., None])[..., None] * (J_P[:, self.pairs[:, 0]]
                                                  - J_P[:, self.pairs[:, 1]])).sum(-2)
        near = (d < self.s.dmin_target).to(DTYPE)
        rows.append((-(w / self.s.dmin_target) * near)[..., None] * dd)
        # waypoints: d(R e_z) = -R [e_z x] J_r(q) dq_1
        ez = torch.tensor(E_Z, dtype=DTYPE).expand(2, 3)
        J_wp = -(R_wp @ skew(ez) @ so3_right_jacobian(q_wp)) / 1e-3
        J_wp = torch.einsum("wxc,wf->wxfc", J_wp, self.BwZ1).reshape(6, n1)
        J_wp = torch.cat((J_wp, J_wp.new_zeros(6, ns)), -1)
        rows.append((reg / TAU_LIMITS[1]) * J_tau[:, 3:])
        eye1, eyes = torch.eye(3, dtype=DTYPE), torch.eye(12, dtype=DTYPE)
        J_qd = torch.cat((
            torch.cat((torch.einsum("kf,cd->kcfd", g.BZ1[1], eye1).flatten(-2),
                       q.new_zeros(n, 3, ns)), -1),
            torch.cat((q.new_zeros(n, 12, n1),
                       torch.einsum("kf,cd->kcfd", g.BZs[1], eyes).flatten(-2)), -1)), 1)
        rows.append((reg / 10.0) * J_qd)
        return torch.cat([J_wp] + [r.reshape(-1, n1 + ns) for r in rows])

    def check(self, theta: Tensor, g: Grid) -> dict:
        return evaluate(self.model, g.t, *self.trajectory(theta, g))

    def accepted(self, m: dict) -> bool:
        s = self.s
        tau1 = m["tau1_max_norm"] if s.tau1_norm else m["tau1_max_abs"]
        return (max(m["waypoint_errors_m"]) < s.accept_waypoint
                and tau1 < s.accept_tau1
                and max(m["tau_max_abs_per_joint"][1:]) < s.accept_tau
                and m["min_distance_m"] > s.accept_dmin)

    def gauss_newton_round(self, theta: Tensor, g: Grid) -> tuple[Tensor, dict]:
        """One round: L-BFGS on ``y`` with ``theta = theta_0 + C^-T y``, ``C C^T = J^T J``."""
        s = self.s
        _, J = self.residuals(theta, g, jacobian=True)
        H = J.T @ J
        H = H + s.gn_damping * H.diagonal().mean() * torch.eye(H.shape[0], dtype=DTYPE)
        C = torch.linalg.cholesky(H)
        y = torch.zeros_like(theta, requires_grad=True)
        opt = torch.optim.LBFGS([y], lr=1.0, max_iter=s.polish_iterations, history_size=50,
                                line_search_fn="strong_wolfe", tolerance_grad=1e-12,
                                tolerance_change=1e-15)

        def point(y: Tensor) -> Tensor:
            return theta + torch.linalg.solve_triangular(C.mT, y[:, None], upper=True)[:, 0]

        def closure():
            opt.zero_grad()
            cost = self.residuals(point(y), g).square().sum()
            cost.backward()
            return cost

        opt.step(closure)
        st = opt.state[y]
        return point(y.detach()), dict(iterations=st["n_iter"], evaluations=st["func_evals"])

    def solve(self, log) -> tuple[Tensor, dict]:
        """Gauss-Newton-preconditioned L-BFGS rounds on the grids of ``Settings.polish_dt``;
        stops once the 1 ms check is accepted."""
        s = self.s
        theta = self.theta()
        fine = self.grid(DT)
        stats = dict(iterations=0, evaluations=0, rounds=0, accepted=False)
        for dt, weight, rounds in zip(s.polish_dt, s.polish_weight, s.polish_rounds):
            g, self.weight = self.grid(dt), weight
            for k in range(rounds):
                theta, st = self.gauss_newton_round(theta, g)
                stats["iterations"] += st["iterations"]
                stats["evaluations"] += st["evaluations"]
                stats["rounds"] += 1
                with torch.no_grad():
                    cost = float(self.residuals(theta, g).square().sum())
                m = self.check(theta, fine)
                log(f"stage 3 ({dt * 1e3:g} ms grid, weight {weight:g}) round {k + 1}: "
                    f"iteration {stats['iterations']}, cost {cost:.4e}, 1 ms check: "
                    + describe(m))
                if self.accepted(m):
                    stats["accepted"] = True
                    return theta, stats
        return theta, stats


def optimise(model: tc.Model, s: Settings, analytical_grad: bool, log) -> tuple[Tensor, dict]:
    """Stages 1-3 from the seeds of ``s.seeds`` in turn, until the 1 ms check is accepted.

    A seed whose stage 1 misses its targets is skipped (except the last one).  Returns the
    trajectory ``(q, qd, qdd)`` at 1 ms samples of the best run (lowest worst-constraint
    ratio) and the statistics of every run.
    """
    stage1 = ZeroMomentumShape(model, s)
    stats = dict(runs=[], iterations=0, evaluations=0)
    best = None
    for i, seed in enumerate(s.seeds):
        theta1, _, rep, st1 = stage1.run_seed(seed, log)
        run = dict(seed=seed, stage1=dict(st1, reached_targets=stage1.reached(rep), final=rep))
        stats["runs"].append(run)
        stats["iterations"] += st1["iterations"]
        stats["evaluations"] += st1["evaluations"]
        log(f"stage 1 (seed {seed}) done: targets reached: {stage1.reached(rep)}")
        if not stage1.reached(rep) and i < len(s.seeds) - 1:
            continue
        problem = ArmProblem(model, *stage1.to_splines(theta1), s, analytical_grad)
        theta, st3 = problem.solve(log)
        run["stage3"] = st3
        stats["iterations"] += st3["iterations"]
        stats["evaluations"] += st3["evaluations"]
        fine = problem.grid(DT)
        ratio = worst_ratio(problem.check(theta, fine))
        if best is None or ratio < best[0]:
            best = (ratio, seed, problem.trajectory(theta, fine))
        if st3["accepted"]:
            break
        if i < len(s.seeds) - 1:
            log(f"seed {seed}: the 1 ms check was not accepted; next seed")
    stats["seed"] = best[1]
    return best[2], stats


# ------------------------------------------------------------------------- evaluation, output


@torch.no_grad()
def evaluate(model: tc.Model, t: Tensor, q: Tensor, qd: Tensor, qdd: Tensor) -> dict:
    """Every constraint of the problem at the samples ``t``; qd, qdd are angle-axis rates.

    Returns JSON-ready metrics plus ``tau (T, 15)`` and ``points (T, 6, 3)`` (tensors).
    """
    psi, psid = tc.velocity_from_qdot(model, q, qd, qdd)
    dyn = tc.inverse_dynamics(model, q, psi, psid, gravity=None)
    tau, pts = dyn.tau, constraint_points(dyn.kin)
    dt = float(t[1] - t[0])
    wp_index = [round(tw / dt) for tw, _ in WAYPOINTS]
    if not all(math.isclose(float(t[k]), tw, abs_tol=1e-9) for k, (tw, _) in zip(wp_index,
                                                                                WAYPOINTS)):
        raise ValueError("the waypoint times must be sample times")
    targets = torch.tensor([p for _, p in WAYPOINTS], dtype=DTYPE)
    wp_err = (pts[wp_index, -1] - targets).norm(dim=-1)
    per_joint = tau.abs().amax(0).reshape(5, 3).amax(-1)
    ratio = per_joint / torch.tensor(TAU_LIMITS, dtype=DTYPE)
    pairs = nonadjacent_pairs(6, min_gap=2)
    d = distances(pts, pairs)
    k_min = int(d.min(-1).values.argmin())
    met = dict(waypoints=bool((wp_err < WAYPOINT_TOL).all()),
               tau_joint1=bool(ratio[0] < 1), tau_joints2_5=bool((ratio[1:] < 1).all()),
               distances=bool(d.min() >= D_MIN))
    return dict(
        waypoint_errors_m=wp_err.tolist(),
        worst_torque_ratio_per_joint=ratio.tolist(),
        tau_max_abs_per_joint=per_joint.tolist(),
        tau1_max_abs=float(per_joint[0]),
        tau1_max_norm=float(tau[:, :3].norm(dim=-1).max()),
        min_distance_m=float(d.min()),
        min_distance_pair=pairs[int(d[k_min].argmin())].tolist(),
        min_distance_time_s=float(t[k_min]),
        constraints_met=met, all_constraints_met=all(met.values()),
        tau=tau, points=pts)


def worst_ratio(m: dict) -> float:
    """Largest of value / limit over the constraints (``D_MIN / d`` for distances), below 1
    when all are met (the verdicts are ``m["constraints_met"]``); inf if any is NaN."""
    ratios = [*(e / WAYPOINT_TOL for e in m["waypoint_errors_m"]),
              *m["worst_torque_ratio_per_joint"], D_MIN / max(m["min_distance_m"], 1e-12)]
    return math.inf if any(math.isnan(r) for r in ratios) else max(ratios)


def describe(m: dict) -> str:
    verdict = "all met" if m["all_constraints_met"] else "not all met"
    return (f"worst value/limit {worst_ratio(m):.4f} ({verdict}); "
            f"waypoint {max(m['waypoint_errors_m']) * 1e3:.3f} mm, "
            f"|tau_1k| {m['tau1_max_abs']:.4f} (|tau_1| {m['tau1_max_norm']:.4f}) N m, "
            f"|tau_2..5| {max(m['tau_max_abs_per_joint'][1:]):.3f} N m, "
            f"distance {m['min_distance_m']:.4f} m")


def figures(out: Path, t: np.ndarray, pts: np.ndarray, tau: np.ndarray) -> None:
    """``snapshots.png`` (like Fig. 3) and ``torques.png`` (like Fig. 4)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=(12, 5.8))
    stride = round(0.125 / (t[1] - t[0]))
    half = len(t) // 2
    for i, frames in enumerate((range(0, half + 1, stride), range(half, len(t), stride))):
        ax = fig.add_subplot(1, 2, i + 1, projection="3d")
        for k in frames:
            ax.plot(pts[k, :, 0], pts[k, :, 1], pts[k, :, 2], "-o", ms=2.5, lw=1.5,
                    color=plt.cm.viridis(t[k] / t[-1]))
        seg = slice(frames.start, frames.stop)
        ax.plot(pts[seg, -1, 0], pts[seg, -1, 1], pts[seg, -1, 2], "k:", lw=1)
        for _, p in WAYPOINTS:
            ax.scatter(*p, color="r", s=40, marker="x")
        ax.set(xlabel="x [m]", ylabel="y [m]", zlabel="z [m]", xlim=(-0.3, 1), ylim=(-0.3, 1),
               zlim=(-0.3, 1), title=f"{t[frames.start]:.0f} s to {t[frames.stop - 1]:.0f} s")
        ax.view_init(elev=20, azim=30)
    sm = plt.cm.ScalarMappable(cmap="viridis", norm=plt.Normalize(t[0], t[-1]))
    fig.colorbar(sm, ax=fig.axes, shrink=0.6, label="t [s]")
    fig.suptitle("Snapshots every 0.125 s, end-effector path (dotted), targets (x)")
    fig.savefig(out / "snapshots.png", dpi=110)
    plt.close(fig)

    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(7, 6), sharex=True)
    for k in range(3):
        ax1.plot(t, tau[:, k], label=f"tau_1,{k + 1}")
    for sign in (-1, 1):
        ax1.axhline(sign * TAU_LIMITS[0], color="r", ls="--", lw=1)
    ax1.set(ylabel="joint 1 torque [N m]", title="Joint 1 (limits +-0.1 N m)")
    ax1.legend(fontsize=8, ncol=3)
    for j in range(1, 5):
        ax2.plot(t, np.abs(tau[:, 3 * j:3 * j + 3]).max(-1), label=f"joint {j + 1}")
    ax2.axhline(TAU_LIMITS[1], color="r", ls="--", lw=1)
    ax2.set(xlabel="t [s]", ylabel="max_k |tau_jk| [N m]", title="Joints 2-5 (limit 20 N m)")
    ax2.legend(fontsize=8, ncol=4)
    fig.tight_layout()
    fig.savefig(out / "torques.png", dpi=110)
    plt.close(fig)


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default="out/spherical_arm", help="output folder")
    ap.add_argument("--quick", action="store_true",
                    help="shortened setting for the tests (does not converge)")
    ap.add_argument("--grad", choices=("autograd", "analytical"), default="autograd",
                    help="backward of InverseDynamics in stage 3: plain autograd (default) "
                         "or the analytical vector-Jacobian product (torque_vjp); about as "
                         "fast on CPUs")
    ap.add_argument("--tau1-bound", choices=("norm", "components"), default="norm",
                    help="enforce the joint-1 limit on |tau_1| (default: then every component "
                         "in any frame is below it) or only on its components in joint 1's "
                         "frame (the literal constraint)")
    ap.add_argument("--seed", type=int, default=0,
                    help="first seed of the stage-1 start (seeds seed..seed+3 are tried)")
    ap.add_argument("--threads", type=int, default=1,
                    help="torch CPU threads (small tensors: one is fastest on a few cores)")
    return ap.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> dict:
    """Run the example (command-line arguments ``argv``); returns the metrics it writes."""
    args = parse_args(argv)
    s = QUICK if args.quick else Settings()
    s = replace(s, tau1_norm=args.tau1_bound == "norm",
                seeds=tuple(args.seed + k for k in range(len(s.seeds))))
    torch.set_num_threads(args.threads)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()

    def log(msg: str) -> None:
        print(f"[{time.perf_counter() - start:7.1f} s] {msg}", flush=True)

    model = spherical_arm()
    (q, qd, qdd), stats = optimise(model, s, args.grad == "analytical", log)
    t = time_grid(DT)
    m = evaluate(model, t, q, qd, qdd)
    wall = time.perf_counter() - start
    tau, pts = m.pop("tau"), m.pop("points")
    np.savez(out / "trajectory.npz", t=t.numpy(), q=q.numpy(), qd=qd.numpy(), qdd=qdd.numpy())
    metrics = dict(
        m, samples=int(t.shape[0]), tau_frame="joint (child link) frame, as pinocchio.rnea",
        iterations=stats["iterations"], function_evaluations=stats["evaluations"],
        seed=stats["seed"], runs=stats["runs"], wall_time_s=wall, quick=args.quick,
        grad=args.grad, tau1_bound=args.tau1_bound, settings=asdict(s))
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2))
    figures(out, t.numpy(), pts.numpy(), tau.numpy())
    log("1 ms check: " + describe(m))
    for name, ok in m["constraints_met"].items():
        log(f"  {name}: {'met' if ok else 'NOT met'}")
    log("all constraints met at every 1 ms sample" if m["all_constraints_met"] else
        f"constraints NOT met: see {out / 'metrics.json'}")
    return metrics


if __name__ == "__main__":
    main()
