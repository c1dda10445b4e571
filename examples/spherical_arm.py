"""The paper's Sec. V example: a 5-spherical-joint arm through three waypoints (main job).

Five spherical joints in series, no gravity; each link: offset p = [0, 0, 0.2] m from the
previous joint (joint 1 at the world origin), m = 3 kg, centre of mass [0, 0, 0.1] m,
inertia diag(11.2, 11.2, 2.4)e-3 kg m^2 about the centre of mass; the end effector at the
tip of link 5.  2 s sampled every 1 ms; angle-axis joint trajectories as quartic B-splines
with 24 bases 0.1 s apart, at rest (zero joint velocity and acceleration) at both ends.
The end effector starts at [0, 0, 1], passes [0, 1, 0] at t = 1 s and stops at [1, 0, 0];
|tau_1k| < 0.1, |tau_jk| < 20 (j = 2..5); ||p_k - p_l|| >= 0.1 between non-adjacent link
origins (joint origins and the tip).  Penalty method (eq. 1), torch.optim.LBFGS, gradients
through the analytical inverse-dynamics backward (torchcmtm.InverseDynamics, coords="q").

The joint-1 limit makes this a zero-angular-momentum reorientation (no gravity, fixed base:
tau_1 is the rate of the arm's angular momentum about the origin).  The optimiser runs a
homotopy on that limit (20 -> 0.09 N m) on a 10 ms grid, then the result is evaluated at
every 1 ms sample; metrics.json and the last line say whether each constraint is met.

    python examples/spherical_arm.py [--out DIR] [--quick]

Writes trajectory.npz (t, q, qd, qdd: angle-axis (T, 15)), metrics.json, snapshots.png
(like the paper's Fig. 3) and torques.png (joint 1's torque, like Fig. 4).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

import torchcmtm as tc
from torchcmtm.costs import distances, limit_penalty, nonadjacent_pairs
from torchcmtm.trajectory import BSplineTrajectory

TAU_LIMITS = (0.1, 20.0, 20.0, 20.0, 20.0)
WAYPOINTS = ((0.0, (0.0, 0.0, 1.0)), (1.0, (0.0, 1.0, 0.0)), (2.0, (1.0, 0.0, 0.0)))
D_MIN = 0.1


def spherical_arm() -> tc.Model:
    b = tc.ModelBuilder("spherical_arm")
    b.add_root("base")
    inertia = torch.diag(torch.tensor([11.2, 11.2, 2.4], dtype=torch.float64)) * 1e-3
    parent = "base"
    for j in range(5):
        b.add_joint(f"joint{j + 1}", parent, f"link{j + 1}", "spherical",
                    p=(0.0, 0.0, 0.0 if j == 0 else 0.2), mass=3.0, com=(0.0, 0.0, 0.1),
                    inertia=inertia)
        parent = f"link{j + 1}"
    b.add_frame("ee", "link5", p=(0.0, 0.0, 0.2))
    return b.build()


def ee_and_points(model: tc.Model, q: torch.Tensor) -> torch.Tensor:
    """Joint origins and the tip, (T, 6, 3): the points of the distance constraints."""
    kin = tc.forward_kinematics(model, q)
    tip = tc.frame_motion(model, kin, ["ee"]).p
    return torch.cat((kin.p, tip), dim=-2)


class Problem:
    """Penalties of eq. (1) on a B-spline trajectory sampled at ``t``."""

    def __init__(self, model, traj, t, limit1):
        self.model, self.traj, self.t = model, traj, t
        self.id = tc.InverseDynamics(model, gravity=None, coords="q")
        self.tw = torch.tensor([w[0] for w in WAYPOINTS], dtype=torch.float64)
        self.targets = torch.tensor([w[1] for w in WAYPOINTS], dtype=torch.float64)
        self.pairs = nonadjacent_pairs(6, 2)
        self.limit1 = limit1

    def evaluate(self, weight: float):
        q, qd, qdd = self.traj(self.t)
        tau = self.id(q, qd, qdd)
        lim = torch.tensor([self.limit1] * 3 + [0.95 * TAU_LIMITS[1]] * 12,
                           dtype=torch.float64)
        pts = ee_and_points(self.model, q)
        ee = ee_and_points(self.model, self.traj(self.tw)[0])[..., -1, :]
        c_wp = (((ee - self.targets) / 1e-3) ** 2).sum()
        c_tau = limit_penalty(tau / lim, -1.0, 1.0, reduction="none").sum(-1).mean()
        c_d = limit_penalty(distances(pts, self.pairs) / (1.05 * D_MIN), lower=1.0,
                            reduction="none").sum(-1).mean()
        effort = ((tau[:, 3:] / TAU_LIMITS[1]) ** 2).mean()
        cost = c_wp + weight * (c_tau + c_d) + 1e-2 * effort
        return cost


def evaluate_constraints(model, t, q, qd, qdd) -> dict:
    """Metrics of a trajectory sampled at t (independent of the optimisation weights)."""
    psi, psid = tc.velocity_from_qdot(model, q, qd, qdd)
    tau = tc.inverse_dynamics(model, q, psi, psid, gravity=None).tau
    pts = ee_and_points(model, q)
    idx = [int(round(w[0] / float(t[1] - t[0]))) for w in WAYPOINTS]
    targets = torch.tensor([w[1] for w in WAYPOINTS], dtype=torch.float64)
    wp_err = (pts[idx, -1, :] - targets).norm(dim=-1)
    limits = torch.tensor(TAU_LIMITS, dtype=torch.float64).repeat_interleave(3)
    ratio = (tau.abs() / limits).amax(0).reshape(5, 3).amax(-1)
    dmin = distances(pts, nonadjacent_pairs(6, 2)).min()
    return dict(waypoint_errors_m=wp_err.tolist(), worst_torque_ratio_per_joint=ratio.tolist(),
                min_distance_m=float(dmin),
                constraints_met=dict(waypoints_below_5mm=bool((wp_err < 5e-3).all()),
                                     torques=bool((ratio < 1).all()),
                                     distances=bool(dmin >= D_MIN)),
                tau=tau, pts=pts)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default="out/spherical_arm", help="output folder")
    ap.add_argument("--quick", action="store_true", help="short run for tests")
    ap.add_argument("--iterations", type=int, default=150, help="L-BFGS iterations per stage")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    model = spherical_arm()
    traj = BSplineTrajectory.with_rest_ends(24, 15, t0=0.0, spacing=0.1, degree=4)
    t_opt = torch.linspace(0.0, 2.0, 51 if args.quick else 201, dtype=torch.float64)
    stages = (20.0, 2.0) if args.quick else (20.0, 5.0, 2.0, 1.0, 0.5, 0.25, 0.15, 0.09)
    iters = 10 if args.quick else args.iterations
    start, total = time.perf_counter(), 0
    for stage, limit1 in enumerate(stages):
        problem = Problem(model, traj, t_opt, limit1)
        opt = torch.optim.LBFGS(traj.parameters(), lr=1.0, max_iter=iters, history_size=50,
                                line_search_fn="strong_wolfe", tolerance_grad=1e-12,
                                tolerance_change=1e-15)
        count = [0]

        def closure(problem=problem, opt=opt, count=count):
            opt.zero_grad()
            cost = problem.evaluate(1e3)
            cost.backward()
            count[0] += 1
            return cost

        opt.step(closure)
        total += opt.state[opt._params[0]]["n_iter"]
        with torch.no_grad():
            q, qd, qdd = traj(t_opt)
            m = evaluate_constraints(model, t_opt, q, qd, qdd)
            cost = float(problem.evaluate(1e3))
        worst = max(max(m["waypoint_errors_m"]) / 5e-3, max(m["worst_torque_ratio_per_joint"]),
                    D_MIN / max(m["min_distance_m"], 1e-12))
        print(f"stage {stage} (joint-1 limit {limit1:g}): iteration {total}, "
              f"cost {cost:.4e}, worst violation ratio {worst:.3f}, "
              f"{time.perf_counter() - start:.1f} s", flush=True)
    wall = time.perf_counter() - start
    t = torch.linspace(0.0, 2.0, 2001, dtype=torch.float64)
    with torch.no_grad():
        q, qd, qdd = traj(t)
        m = evaluate_constraints(model, t, q, qd, qdd)
    tau, pts = m.pop("tau"), m.pop("pts")
    np.savez(out / "trajectory.npz", t=t.numpy(), q=q.numpy(), qd=qd.numpy(), qdd=qdd.numpy())
    metrics = dict(m, iterations=int(total), wall_time_s=wall, samples=2001,
                   all_constraints_met=all(m["constraints_met"].values()))
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2))
    _figures(out, t.numpy(), pts.numpy(), tau.numpy())
    print(json.dumps({k: v for k, v in metrics.items()}, indent=1))
    print("all constraints met" if metrics["all_constraints_met"] else
          "constraints NOT met: see metrics.json", flush=True)
    return metrics


def _figures(out: Path, t, pts, tau) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=(7, 6))
    ax = fig.add_subplot(projection="3d")
    for k in range(0, len(t), 200):
        ax.plot(pts[k, :, 0], pts[k, :, 1], pts[k, :, 2], "-o", color=plt.cm.viridis(k / len(t)),
                ms=2, lw=1)
    ax.plot(pts[:, -1, 0], pts[:, -1, 1], pts[:, -1, 2], "k:", lw=1, label="end effector")
    for _, p in WAYPOINTS:
        ax.scatter(*p, color="r", s=30)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_zlabel("z [m]")
    ax.set_title("snapshots every 0.2 s (colour: time)")
    fig.savefig(out / "snapshots.png", dpi=110)
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(7, 3.5))
    for k in range(3):
        ax.plot(t, tau[:, k], label=f"tau_1{'xyz'[k]}")
    for s in (-1, 1):
        ax.axhline(s * TAU_LIMITS[0], color="r", ls="--", lw=1)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("joint 1 torque [N m]")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "torques.png", dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    main()
