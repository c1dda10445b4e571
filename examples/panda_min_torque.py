"""Low-effort Franka Panda trajectory through Cartesian waypoints, with gravity and URDF limits.

A real robot (``panda.urdf`` of example-robot-data) moves its tool centre point
``panda_hand_tcp`` from rest at the "ready" pose through three Cartesian waypoints, 0.7 s
apart, and comes to rest at the last one.  The joint trajectory is a quartic uniform B-spline
(:class:`~torchcmtm.trajectory.BSplineTrajectory`, knots every 0.15 s) whose start position and
rest ends (zero velocity and acceleration) hold exactly by construction.  Sampled every 10 ms,
it minimises

    E + w_v V,   E = int sum_j (tau_j / tau_max_j)^2 dt,   V = int sum_j (qdot_j / v_max_j)^2 dt

where the torques ``tau = InverseDynamics(q, qdot, qddot)`` include gravity (eqs. 13, 38, 39)
and ``E`` is the effort normalised by the URDF's torque limits.  The speed term ``w_v V``
(``--speed-weight``, default 0.2) makes the problem well posed: without it the effort of a
redundant arm under gravity keeps decreasing, slowly, as the optimiser swings the arm at its
velocity limits through ever lower-gravity postures between the waypoints, and no optimum is
reached in minutes.  The waypoints and the joint position, velocity and torque limits enter as
squared penalties (paper eq. (1)): waypoint errors in centimetres, and the excess of each
normalised quantity beyond ``1 - margin`` (2 % inside each limit).

Minimiser: L-BFGS with a strong-Wolfe line search, in rounds.  Each round changes variables to
``z = z0 + L^-T y`` with ``L L^T`` the Gauss-Newton Hessian of the cost at the round's start,
built from the analytical torque Jacobian (:func:`~torchcmtm.torque_jacobian`, eq. 78), so
L-BFGS starts well scaled (about four times fewer iterations than plain L-BFGS here).  The
penalty weight grows tenfold whenever a round ends stationary with a constraint violated; the
run stops once every constraint holds and the cost has converged.

The two finger joints (the second mimics the first in the URDF; torchcmtm keeps it
independent) are held at 2 cm: only the seven arm joints are optimised, while the dynamics are
those of the whole 9-joint model (the fingers load the arm; their holding forces are checked
against their limits too).

Outputs in ``--out`` (default ``out/panda_min_torque/``):

- ``trajectory.npz``: ``t (T,)`` and ``q``, ``qd``, ``qdd``, ``tau``, each ``(T, nv)`` with
  nv = 9 in the URDF's joint order (also Pinocchio's: the Panda has no continuous joints);
- ``metrics.json``: waypoint targets, reached positions and errors, worst torque / velocity /
  position ratios (1 = at the limit), effort, iterations, wall time, settings;
- ``ee_path.png`` (3D tool path and waypoints), ``torques.png`` (joint torques and limits vs
  time), ``limit_ratios.png`` (normalised positions, velocities and torques vs time).

Run ``python examples/panda_min_torque.py [--out DIR] [--iterations N] [--speed-weight W]``
(10-20 s on two CPU cores), or with ``--quick`` for the shortened setting of the
tests (samples every 50 ms).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
import warnings
from collections.abc import Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

import torchcmtm as tc
from torchcmtm.costs import limit_penalty, waypoint_penalty
from torchcmtm.trajectory import BSplineTrajectory

URDF = "panda_description/urdf/panda.urdf"
EE_FRAME = "panda_hand_tcp"
N_ARM = 7
ARM_READY = (0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785)
FINGER_POSITION = 0.02  # m, both fingers
# (time [s], tool position [m] in the base frame); the first waypoint, at t = 0, is the ready
# pose's tool position.
WAYPOINTS = (
    (0.7, (0.50, 0.30, 0.20)),
    (1.4, (0.50, -0.30, 0.20)),
    (2.1, (0.30, 0.00, 0.70)),
)


@dataclass(frozen=True)
class Settings:
    """Problem and optimiser settings."""

    dt: float = 0.01  # sample spacing, s
    spacing: float = 0.15  # B-spline knot spacing, s
    degree: int = 4
    speed_weight: float = 0.2  # w_v of the speed term
    margin: float = 0.02  # the limit penalties act beyond (1 - margin) of each limit
    waypoint_scale: float = 1e-2  # m; the waypoint penalty counts errors in these units
    waypoint_tol: float = 1e-4  # m; a waypoint counts as met within this distance
    weight0: float = 0.1  # penalty weight of the first round
    rounds: int = 50  # at most
    iterations: int = 1000  # L-BFGS iterations in all, at most
    round_iterations: int = 50  # at most per round (then the metric is rebuilt)
    chunk: int = 10  # L-BFGS iterations per progress line
    rel_tol: float = 1e-4  # relative cost change over a round that counts as converged


QUICK = Settings(dt=0.05, iterations=300)


# --------------------------------------------------------------------------- the robot


def panda_urdf() -> Path:
    """``panda.urdf`` of the installed example-robot-data package."""
    for entry in sys.path:
        path = Path(entry) / "cmeel.prefix/share/example-robot-data/robots" / URDF
        if path.is_file():
            return path
    raise RuntimeError("example-robot-data is not installed: pip install example-robot-data")


def load_panda() -> tc.Model:
    """The Panda model, without the expected mimic warning.

    The URDF's ``panda_finger_joint2`` mimics ``panda_finger_joint1``; torchcmtm keeps it as
    an independent joint (as Pinocchio does) and this example holds both fingers fixed.
    """
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="mimic joints are treated as independent")
        return tc.Model.from_urdf(panda_urdf())


class Panda:
    """The 9-joint model driven by its 7 arm joints, the fingers held at ``FINGER_POSITION``."""

    def __init__(self, model: tc.Model):
        if model.nv != N_ARM + 2 or any(model.continuous):
            raise RuntimeError(f"unexpected Panda model: nv = {model.nv}, continuous joints "
                               f"{[n for n, c in zip(model.joint_names, model.continuous) if c]}")
        self.model = model
        self.dynamics = tc.InverseDynamics(model, coords="q")
        self.fk = tc.ForwardKinematics(model, [EE_FRAME])
        self.fingers = torch.full((model.nv - N_ARM,), FINGER_POSITION, dtype=model.dtype)
        self.mid = 0.5 * (model.q_upper + model.q_lower)
        self.half_range = 0.5 * (model.q_upper - model.q_lower)

    def full_q(self, q_arm: Tensor) -> Tensor:
        """``(*, 7)`` arm positions -> ``(*, 9)`` positions with the fixed fingers."""
        return torch.cat((q_arm, self.fingers.expand(*q_arm.shape[:-1], -1)), dim=-1)

    def full_rate(self, x_arm: Tensor) -> Tensor:
        """``(*, 7)`` arm velocities or accelerations -> ``(*, 9)`` (fingers at rest)."""
        return torch.cat((x_arm, x_arm.new_zeros(*x_arm.shape[:-1], self.model.nv - N_ARM)),
                         dim=-1)

    def tool_position(self, q_arm: Tensor) -> Tensor:
        """World position ``(*, 3)`` of the tool frame."""
        return self.fk.position(self.full_q(q_arm))[..., 0, :]


def inverse_kinematics(robot: Panda, target: Tensor, seed: Tensor, margin: float,
                       tol: float = 1e-9, max_iter: int = 200) -> Tensor:
    """Arm configuration ``(7,)`` that puts the tool at ``target``, by damped least squares.

    Starts from ``seed`` and stays ``margin`` (a fraction of each half range) inside the joint
    position limits.  Raises ``RuntimeError`` when the target is not reached to ``tol`` metres.
    """
    lo = (robot.mid - (1 - margin) * robot.half_range)[:N_ARM]
    hi = (robot.mid + (1 - margin) * robot.half_range)[:N_ARM]
    q, err = seed.clone(), math.inf
    for _ in range(max_iter):
        e = target - robot.tool_position(q)
        err = float(e.norm())
        if err < tol:
            return q
        J = torch.autograd.functional.jacobian(robot.tool_position, q)
        dq = J.T @ torch.linalg.solve(J @ J.T + 1e-6 * torch.eye(3, dtype=q.dtype), e)
        q = torch.minimum(torch.maximum(q + dq, lo), hi)
    raise RuntimeError(f"waypoint {target.tolist()} is not reachable within the joint limits "
                       f"(IK error {err:.2e} m)")


# --------------------------------------------------------------------------- the problem


@dataclass
class Evaluation:
    """Cost terms and constraint measures of one trajectory (0-d tensors unless noted)."""

    cost: Tensor  # objective + penalties
    objective: Tensor  # effort + speed_weight * speed term
    effort: Tensor
    waypoint_errors: Tensor  # (W,) m
    ratio_q: Tensor  # worst |q - mid| / half range
    ratio_v: Tensor  # worst |qd| / v_limit
    ratio_tau: Tensor  # worst |tau| / tau_limit

    @property
    def worst_ratio(self) -> float:
        return max(float(self.ratio_q), float(self.ratio_v), float(self.ratio_tau))


class Problem:
    """Cost of the spline with free coefficients ``z (n_free, 7)`` (see the module docstring).

    ``traj`` supplies the bases and the exact start and rest constraints; its parameter is
    replaced by the ``z`` passed to :meth:`arm` (``torch.func.functional_call``), so the
    optimiser may work in any coordinates of ``z``.
    """

    def __init__(self, robot: Panda, settings: Settings, traj: BSplineTrajectory, t: Tensor,
                 t_wp: Tensor, targets: Tensor):
        self.robot, self.s, self.traj = robot, settings, traj
        self.t, self.t_wp, self.targets = t, t_wp, targets
        dt = torch.diff(t)
        self.w_t = torch.cat((dt[:1], dt[1:] + dt[:-1], dt[-1:])) / 2  # trapezoid rule (T,)

    def arm(self, z: Tensor, t: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Arm ``(q, qdot, qddot)``, each ``(len(t), 7)``, of the spline with coefficients z."""
        return torch.func.functional_call(self.traj, {"z": z}, (t,))

    def states(self, z: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """``(q, qd, qdd, tau)``, each ``(T, 9)``, at the sample times."""
        r = self.robot
        q, qd, qdd = self.arm(z, self.t)
        q, qd, qdd = r.full_q(q), r.full_rate(qd), r.full_rate(qdd)
        return q, qd, qdd, r.dynamics(q, qd, qdd)

    def tool_at_waypoints(self, z: Tensor) -> Tensor:
        """Tool positions ``(W, 3)`` at the waypoint times."""
        return self.robot.tool_position(self.arm(z, self.t_wp)[0])

    def ratios(self, q: Tensor, qd: Tensor, tau: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Limit ratios ``(T, 9)``: ``(q - mid) / half range``, ``qd / v_limit``,
        ``tau / tau_limit``; a joint is within its limits where ``|ratio| <= 1``."""
        m = self.robot.model
        return (q - self.robot.mid) / self.robot.half_range, qd / m.v_limit, tau / m.tau_limit

    def evaluate(self, z: Tensor, weight: float) -> Evaluation:
        """Cost with penalty weight ``weight``, and the constraint measures."""
        s = self.s
        q, qd, _, tau = self.states(z)
        ratios = self.ratios(q, qd, tau)
        effort = self.w_t @ ratios[2].square().sum(-1)
        objective = effort + s.speed_weight * (self.w_t @ ratios[1].square().sum(-1))
        bound = 1.0 - s.margin
        excess = sum(self.w_t @ limit_penalty(r, -bound, bound, reduction="none").sum(-1)
                     for r in ratios) / s.margin**2
        p_wp = self.tool_at_waypoints(z)
        reach = waypoint_penalty(p_wp / s.waypoint_scale, self.targets / s.waypoint_scale)
        return Evaluation(objective + weight * (reach + excess), objective, effort,
                          (p_wp - self.targets).norm(dim=-1), *(r.abs().max() for r in ratios))

    @torch.no_grad()
    def metric(self, z: Tensor, weight: float) -> Tensor:
        """Gauss-Newton Hessian ``(n, n)`` of :meth:`evaluate`'s cost w.r.t. ``z.flatten()``.

        Every term is a weighted sum of squares: the torque ratios (effort), the velocity
        ratios (speed term), the active limit excesses and the waypoint errors.  The ratios
        move with ``z`` through the spline bases ``B_k Z`` (``k``-th time derivative) and,
        for the torques, the analytical torque Jacobian (:func:`~torchcmtm.torque_jacobian`,
        eq. 78): ``d tau(t) / dz = sum_k dtau/dx_k (t) B_k(t) Z`` for ``x = (q, qdot, qddot)``.
        """
        s, m, T = self.s, self.robot.model, len(self.t)
        q, qd, qdd, tau = self.states(z)
        bases = [b @ self.traj.null_basis for b in self.traj.basis_matrices(self.t)]  # (T, F)
        jac = tc.torque_jacobian(m, q, qd, qdd, coords="q")
        arm = torch.eye(m.nv, N_ARM, dtype=m.dtype)  # arm joint j -> row j of the 9 joints
        d_ratios = (  # d ratio(t, i) / d z(f, j), each (T, 9, F, 7)
            torch.einsum("ij,tf->tifj", arm / self.robot.half_range[:, None], bases[0]),
            torch.einsum("ij,tf->tifj", arm / m.v_limit[:, None], bases[1]),
            sum(torch.einsum("tij,tf->tifj", d[..., :N_ARM], b) for d, b in zip(jac, bases))
            / m.tau_limit[:, None, None],
        )
        objective_weights = (0.0, s.speed_weight, 1.0)
        H = 0.0
        for d, r, w_obj in zip(d_ratios, self.ratios(q, qd, tau), objective_weights):
            active = (r.abs() > 1.0 - s.margin).to(m.dtype)
            c = 2.0 * self.w_t[:, None] * (w_obj + weight / s.margin**2 * active)  # (T, 9)
            d = d.reshape(T * m.nv, -1)
            H = H + d.T @ (c.reshape(-1, 1) * d)
        with torch.enable_grad():
            J = torch.autograd.functional.jacobian(self.tool_at_waypoints, z)
        J = J.reshape(-1, z.numel()) / s.waypoint_scale
        H = H + 2.0 * weight * J.T @ J
        return H + 1e-8 * H.diagonal().mean() * torch.eye(len(H), dtype=H.dtype)

    def feasible(self, ev: Evaluation) -> bool:
        """Every waypoint within ``waypoint_tol`` and every limit ratio <= 1."""
        return float(ev.waypoint_errors.max()) < self.s.waypoint_tol and ev.worst_ratio <= 1.0


def progress_line(round_: int, weight: float, iteration: int, ev: Evaluation) -> str:
    return (f"round {round_:2d}  weight {weight:7.1e}  iter {iteration:4d}  "
            f"cost {float(ev.cost):.6e}  effort {float(ev.effort):.6e}  worst violation: "
            f"waypoint {1e3 * float(ev.waypoint_errors.max()):7.4f} mm, limits "
            f"{max(ev.worst_ratio - 1.0, 0.0):.1e} (worst ratio {ev.worst_ratio:.3f})")


def optimise(problem: Problem, z: Tensor) -> tuple[Tensor, dict]:
    """Rounds of preconditioned L-BFGS from ``z``; returns the optimised ``z`` and a log.

    Round ``k`` minimises over ``y`` in ``z = z_k + L^-T y``, with ``L L^T`` the Gauss-Newton
    Hessian at the round's start (:meth:`Problem.metric`).  A round ends after
    ``round_iterations`` or when L-BFGS meets its tolerances; it is stationary if so, or if
    the cost changed by less than ``rel_tol`` (relative).  A stationary round ends the run when
    every constraint holds, and multiplies the penalty weight by 10 otherwise.
    """
    s = problem.s
    weight, total, evals_total, log, converged = s.weight0, 0, 0, [], False
    max_eval = 5 * s.chunk
    with torch.no_grad():
        cost_prev = float(problem.evaluate(z, weight).cost)
    for k in range(s.rounds):
        z0 = z.detach()
        L = torch.linalg.cholesky(problem.metric(z0, weight))
        y = torch.zeros(z0.numel(), dtype=z0.dtype, requires_grad=True)

        def z_of(y: Tensor, z0: Tensor = z0, L: Tensor = L) -> Tensor:
            return z0 + torch.linalg.solve_triangular(L.mT, y[:, None], upper=True).view_as(z0)

        opt = torch.optim.LBFGS([y], lr=1.0, max_iter=s.chunk, max_eval=max_eval,
                                history_size=50, line_search_fn="strong_wolfe",
                                tolerance_grad=1e-10, tolerance_change=1e-13)

        def closure(y: Tensor = y, opt: torch.optim.LBFGS = opt, z_of=z_of,
                    weight: float = weight) -> Tensor:
            opt.zero_grad()
            cost = problem.evaluate(z_of(y), weight).cost
            cost.backward()
            return cost

        done, state, lbfgs_done = 0, opt.state[y], False
        while done < s.round_iterations and total < s.iterations:
            n_iter, n_eval = state.get("n_iter", 0), state.get("func_evals", 0)
            opt.step(closure)
            steps, evals = state["n_iter"] - n_iter, state["func_evals"] - n_eval
            done, total, evals_total = done + steps, total + steps, evals_total + evals
            with torch.no_grad():
                z = z_of(y)
                ev = problem.evaluate(z, weight)
            print(progress_line(k + 1, weight, total, ev), flush=True)
            lbfgs_done = steps < s.chunk and evals < max_eval  # L-BFGS met its tolerances
            if lbfgs_done:
                break
        cost, feasible = float(ev.cost), problem.feasible(ev)
        log.append(dict(round=k + 1, weight=weight, iterations=done, cost=cost,
                        effort=float(ev.effort), feasible=feasible))
        stationary = lbfgs_done or abs(cost - cost_prev) <= s.rel_tol * abs(cost)
        if stationary and feasible:
            converged = True
            break
        if total >= s.iterations:
            break
        if stationary:
            weight *= 10.0
            with torch.no_grad():
                cost = float(problem.evaluate(z, weight).cost)
        cost_prev = cost
    return z.detach(), dict(iterations=total, evaluations=evals_total, rounds=log,
                            converged=converged)


# --------------------------------------------------------------------------- outputs


def plot(out: Path, robot: Panda, t: np.ndarray, tool: np.ndarray, targets: np.ndarray,
         ratios: Sequence[np.ndarray], tau: np.ndarray) -> list[str]:
    """Write the figures; returns their file names."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    m = robot.model
    names = [n.replace("panda_", "") for n in m.joint_names]
    fig = plt.figure(figsize=(6, 5))
    ax = fig.add_subplot(projection="3d")
    ax.plot(*tool.T, label=f"tool path ({EE_FRAME})")
    ax.scatter(*targets.T, color="tab:red", s=40, label="waypoints")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_zlabel("z [m]")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "ee_path.png", dpi=120)
    plt.close(fig)

    tau_max = m.tau_limit.numpy()
    fig, axes = plt.subplots(4, 2, figsize=(9, 9), sharex=True)
    for j, ax in enumerate(axes.flat[:N_ARM]):
        ax.plot(t, tau[:, j])
        for sign in (-1, 1):
            ax.axhline(sign * tau_max[j], color="tab:red", ls="--", lw=1)
        ax.set_ylabel(f"{names[j]} [Nm]")
    ax = axes.flat[N_ARM]
    ax.plot(t, tau[:, N_ARM:])
    ax.legend(names[N_ARM:], fontsize=7)
    ax.set_ylabel("fingers [N]")
    for ax in axes[-1]:
        ax.set_xlabel("t [s]")
    fig.suptitle("joint torques (dashed: URDF limits)")
    fig.tight_layout()
    fig.savefig(out / "torques.png", dpi=120)
    plt.close(fig)

    labels = ("(q - mid) / half range", "qd / v_limit", "tau / tau_limit")
    fig, axes = plt.subplots(3, 1, figsize=(8, 8), sharex=True)
    for ax, r, label in zip(axes, ratios, labels):
        ax.plot(t, r[:, :N_ARM], lw=1)
        for sign in (-1, 1):
            ax.axhline(sign, color="tab:red", ls="--", lw=1)
        ax.set_ylabel(label)
    axes[0].legend(names[:N_ARM], ncol=4, fontsize=7)
    axes[0].set_title("arm joints relative to their limits (dashed)")
    axes[-1].set_xlabel("t [s]")
    fig.tight_layout()
    fig.savefig(out / "limit_ratios.png", dpi=120)
    plt.close(fig)
    return ["ee_path.png", "torques.png", "limit_ratios.png"]


# --------------------------------------------------------------------------- main


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("out/panda_min_torque"),
                        help="output folder (default: out/panda_min_torque)")
    parser.add_argument("--iterations", type=int, default=None,
                        help=f"L-BFGS iterations in all, at most (default {Settings.iterations}"
                             f", --quick {QUICK.iterations})")
    parser.add_argument("--speed-weight", type=float, default=None,
                        help=f"weight w_v of the speed term (default {Settings.speed_weight}; "
                             f"0: effort only, which converges very slowly)")
    parser.add_argument("--quick", action="store_true",
                        help=f"shortened setting for the tests: samples every {QUICK.dt} s")
    args = parser.parse_args(argv)
    if args.iterations is not None and args.iterations < 1:
        parser.error("--iterations must be >= 1")
    if args.speed_weight is not None and not args.speed_weight >= 0.0:
        parser.error("--speed-weight must be >= 0")
    return args


def main(argv: Sequence[str] | None = None) -> dict:
    """Run the example (command-line arguments ``argv``); returns the metrics it writes."""
    args = parse_args(argv)
    s = QUICK if args.quick else Settings()
    if args.iterations is not None:
        s = replace(s, iterations=args.iterations)
    if args.speed_weight is not None:
        s = replace(s, speed_weight=args.speed_weight)
    torch.set_num_threads(1)  # many small tensors: one thread is fastest on a few cores
    start = time.perf_counter()

    robot = Panda(load_panda())
    dtype = robot.model.dtype
    duration = WAYPOINTS[-1][0]
    n_samples = round(duration / s.dt) + 1
    n_segments = round(duration / s.spacing)
    if not math.isclose(n_segments * s.spacing, duration, rel_tol=1e-12):
        raise RuntimeError(f"the duration {duration} s must be a multiple of the knot spacing")
    t = torch.linspace(0.0, duration, n_samples, dtype=dtype)
    t_wp = torch.tensor([0.0] + [tw for tw, _ in WAYPOINTS], dtype=dtype)
    wp_index = [int(k) for k in torch.searchsorted(t, t_wp - 1e-9)]
    if not torch.allclose(t[wp_index], t_wp, rtol=0.0, atol=1e-9):
        raise RuntimeError(f"the waypoint times {t_wp.tolist()} must be sample times")
    q_ready = torch.tensor(ARM_READY, dtype=dtype)
    targets = torch.cat((robot.tool_position(q_ready)[None].detach(),
                         torch.tensor([p for _, p in WAYPOINTS], dtype=dtype)))

    # Reachability and warm start: IK of each waypoint from the previous one, then the spline
    # fitted to the piecewise-linear joint path through those configurations.
    q_wp = [q_ready]
    for target in targets[1:]:
        q_wp.append(inverse_kinematics(robot, target, q_wp[-1], s.margin))
    q_wp = torch.stack(q_wp)
    seg = torch.searchsorted(t_wp, t, right=True).clamp(1, len(t_wp) - 1)
    u = ((t - t_wp[seg - 1]) / (t_wp[seg] - t_wp[seg - 1]))[:, None]
    traj = BSplineTrajectory.with_rest_ends(n_segments + s.degree, N_ARM, spacing=s.spacing,
                                            degree=s.degree, constraints=[(0.0, 0, q_ready)],
                                            dtype=dtype)
    traj.fit(t, (1 - u) * q_wp[seg - 1] + u * q_wp[seg])
    print(f"Panda: {N_ARM} arm joints optimised (fingers fixed at {FINGER_POSITION} m), "
          f"{n_samples} samples over {duration} s, {traj.n_basis} B-spline bases "
          f"({traj.n_free} free per joint); the {len(WAYPOINTS)} waypoints are reachable (IK)",
          flush=True)

    problem = Problem(robot, s, traj, t, t_wp, targets)
    z, result = optimise(problem, traj.z.detach())
    with torch.no_grad():
        ev = problem.evaluate(z, 0.0)
        q, qd, qdd, tau = problem.states(z)
        ratios = problem.ratios(q, qd, tau)
        tool = robot.tool_position(q[:, :N_ARM])
    optimisation_time = time.perf_counter() - start

    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    np.savez(out / "trajectory.npz", t=t.numpy(), q=q.numpy(), qd=qd.numpy(), qdd=qdd.numpy(),
             tau=tau.numpy())
    figures = plot(out, robot, t.numpy(), tool.numpy(), targets.numpy(),
                   [r.numpy() for r in ratios], tau.numpy())
    feasible = problem.feasible(ev)
    metrics = dict(
        robot="panda", urdf=str(panda_urdf()), ee_frame=EE_FRAME,
        joint_names=list(robot.model.joint_names), finger_position=FINGER_POSITION,
        duration=duration, n_samples=n_samples,
        waypoint_times=t_wp.tolist(), waypoint_indices=wp_index,
        waypoint_targets=targets.tolist(), waypoint_positions=tool[wp_index].tolist(),
        waypoint_errors=ev.waypoint_errors.tolist(),
        max_waypoint_error=float(ev.waypoint_errors.max()),
        worst_torque_ratio=float(ev.ratio_tau), worst_velocity_ratio=float(ev.ratio_v),
        worst_position_ratio=float(ev.ratio_q),
        ratio_definitions=dict(torque="max |tau| / tau_limit", velocity="max |qd| / v_limit",
                               position="max |q - (lower + upper) / 2| / ((upper - lower) / 2)"),
        effort=float(ev.effort), objective=float(ev.objective),
        cost_definition="int sum_j (tau_j / tau_limit_j)^2 dt + speed_weight * "
                        "int sum_j (qd_j / v_limit_j)^2 dt (trapezoid rule over the samples)",
        constraints_met=feasible, converged=result["converged"],
        iterations=result["iterations"], evaluations=result["evaluations"],
        rounds=result["rounds"], optimisation_time_s=optimisation_time, figures=figures,
        settings=asdict(s),
    )
    metrics["wall_time_s"] = time.perf_counter() - start
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2))
    print(f"{'converged' if result['converged'] else 'stopped'} after {result['iterations']} "
          f"iterations in {metrics['wall_time_s']:.1f} s; waypoint errors "
          f"{', '.join(f'{1e3 * e:.3f}' for e in metrics['waypoint_errors'])} mm; worst "
          f"ratios: torque {metrics['worst_torque_ratio']:.3f}, velocity "
          f"{metrics['worst_velocity_ratio']:.3f}, position {metrics['worst_position_ratio']:.3f}"
          f"; constraints {'met' if feasible else 'NOT met'}; results in {out}/")
    return metrics


if __name__ == "__main__":
    main()
