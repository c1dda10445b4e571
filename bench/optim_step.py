"""Time per L-BFGS iteration of the spherical-arm motion optimisation: analytical vs autograd.

The paper's Sec. V problem: a 5-link arm of spherical joints (each link: joint offset
``p = [0, 0, 0.2]`` from the previous joint, m = 3 kg, centre of mass ``[0, 0, 0.1]``,
``I = diag(11.2, 11.2, 2.4) 1e-3``), no gravity, angle-axis joint coordinates on a quartic
B-spline of 24 bases 0.1 s apart (2 s, resting at both ends), sampled at 2001 instants
(1 ms).  The cost is the torque effort plus penalties for the torque limits
(|tau_1| < 0.1, |tau_j| < 20) and for the end-effector waypoints ([0, 1, 0] at 1 s,
[1, 0, 0] at 2 s).  The gradient reaches the B-spline parameters through

* ``analytical``: :func:`torchcmtm.layers.inverse_dynamics_ad` (``coords="q"``), whose
  backward is the O(N) vector-Jacobian product :func:`torchcmtm.torque_vjp`;
* ``autograd``: plain autograd through :func:`torchcmtm.inverse_dynamics` (the same call
  with ``analytical_grad=False``).

Both runs start from the same parameters in the same process; the script reports time per
cost evaluation (forward + backward; median of 15 repeats, the two methods' repeats
interleaved round by round) and per L-BFGS iteration (strong-Wolfe line search; median of
5 runs from the same start, interleaved in the same way), and checks that the two
gradients agree.  ``python bench/optim_step.py [--quick]`` writes
``bench/results/optim_step{,_quick}.{csv,json,png}``.
"""

from __future__ import annotations

import argparse
import functools
import statistics
import time

import torch
from _common import machine_info, print_table, result_stem, save_results, set_threads

import torchcmtm
from torchcmtm.layers import inverse_dynamics_ad
from torchcmtm.trajectory import BSplineTrajectory

N_LINKS = 5
TAU_LIMITS = (0.1, 20.0, 20.0, 20.0, 20.0)
WAYPOINTS = ((1.0, (0.0, 1.0, 0.0)), (2.0, (1.0, 0.0, 0.0)))


def spherical_arm() -> torchcmtm.Model:
    """Five spherical joints in a line along z, 0.2 m apart, tip frame ``ee``."""
    b = torchcmtm.ModelBuilder(name="spherical_arm")
    b.add_root("base")
    inertia = torch.diag(torch.tensor([11.2, 11.2, 2.4], dtype=torch.float64)) * 1e-3
    parent = "base"
    for i in range(N_LINKS):
        b.add_joint(f"s{i}", parent, f"link{i}", "spherical",
                    p=(0.0, 0.0, 0.2 if i else 0.0), mass=3.0, com=(0.0, 0.0, 0.1),
                    inertia=inertia)
        parent = f"link{i}"
    b.add_frame("ee", parent, p=(0.0, 0.0, 0.2))
    return b.build()


def make_problem(n_samples: int, analytical: bool):
    model = spherical_arm()
    g = torch.Generator().manual_seed(0)
    init = 0.05 * torch.randn(24, 3 * N_LINKS, generator=g, dtype=torch.float64)
    traj = BSplineTrajectory.with_rest_ends(24, 3 * N_LINKS, spacing=0.1, degree=4, init=init)
    t = torch.linspace(0.0, 2.0, n_samples, dtype=torch.float64)
    dt = 2.0 / (n_samples - 1)
    limits = torch.tensor([x for x in TAU_LIMITS for _ in range(3)], dtype=torch.float64)
    t_way = torch.tensor([w[0] for w in WAYPOINTS], dtype=torch.float64)
    p_way = torch.tensor([w[1] for w in WAYPOINTS], dtype=torch.float64)

    def cost() -> torch.Tensor:
        q, qdot, qddot = traj(t)                            # (T, 15) angle-axis and rates
        tau = inverse_dynamics_ad(model, q, qdot, qddot, gravity=None, coords="q",
                                  analytical_grad=analytical)
        effort = (tau * tau).sum() * dt
        over = torch.relu(tau.abs() - limits)
        qw = traj(t_way)[0]
        p_ee = torchcmtm.frame_motion(model, torchcmtm.forward_kinematics(model, qw),
                                      ["ee"]).p[:, 0]
        return effort + 1e3 * (over * over).sum() * dt + 1e2 * ((p_ee - p_way) ** 2).sum()

    return traj, cost


def interleaved(fns: dict, repeats: int) -> dict:
    """Median and min seconds per call of each callable of ``fns``: after one untimed call
    of each, ``repeats`` rounds in which every callable is timed once in turn, so that a
    slow phase of a shared machine hits all of them alike."""
    for fn in fns.values():
        fn()
    times: dict = {k: [] for k in fns}
    for _ in range(repeats):
        for k, fn in fns.items():
            t0 = time.perf_counter()
            fn()
            times[k].append(time.perf_counter() - t0)
    return {k: {"median_s": statistics.median(v), "min_s": min(v)} for k, v in times.items()}


def run(n_samples: int, lbfgs_iters: int, repeats: int, lbfgs_repeats: int
        ) -> tuple[list[dict], dict]:
    problems = {name: make_problem(n_samples, analytical)
                for name, analytical in (("analytical", True), ("autograd", False))}

    def fwd_bwd(traj, cost):
        traj.zero_grad()
        loss = cost()
        loss.backward()
        return loss

    grads, fns = {}, {}
    for name, (traj, cost) in problems.items():
        fwd_bwd(traj, cost)
        grads[name] = traj.z.grad.clone()
        fns[(name, "eval")] = functools.partial(fwd_bwd, traj, cost)
        fns[(name, "forward")] = lambda cost=cost: cost().detach()
    t = interleaved(fns, repeats)

    def lbfgs(traj, cost, z0, state):
        """One L-BFGS step of ``lbfgs_iters`` iterations from ``z0``; its counters into
        ``state``."""
        with torch.no_grad():
            traj.z.copy_(z0)
        opt = torch.optim.LBFGS(traj.parameters(), lr=1.0, max_iter=lbfgs_iters,
                                max_eval=4 * lbfgs_iters, tolerance_grad=0.0,
                                tolerance_change=0.0, history_size=10,
                                line_search_fn="strong_wolfe")
        opt.step(functools.partial(fwd_bwd, traj, cost))
        state.update(opt.state[traj.z])

    starts = {name: traj.z.detach().clone() for name, (traj, _) in problems.items()}
    loss_start = {name: float(cost().detach()) for name, (_, cost) in problems.items()}
    states: dict = {name: {} for name in problems}
    walls = interleaved({name: functools.partial(lbfgs, traj, cost, starts[name],
                                                 states[name])
                         for name, (traj, cost) in problems.items()}, lbfgs_repeats)
    rows = []
    for name, (_, cost) in problems.items():
        n_iter, n_eval = states[name]["n_iter"], states[name]["func_evals"]
        wall = walls[name]["median_s"]
        t_eval, t_fwd = t[(name, "eval")], t[(name, "forward")]
        rows.append({"backward": name, "samples": n_samples,
                     "eval_s": t_eval["median_s"], "eval_min_s": t_eval["min_s"],
                     "forward_only_s": t_fwd["median_s"],
                     "backward_only_s": t_eval["median_s"] - t_fwd["median_s"],
                     "lbfgs_iters": n_iter, "lbfgs_evals": n_eval, "lbfgs_wall_s": wall,
                     "per_iter_s": wall / max(n_iter, 1),
                     "loss_start": loss_start[name],
                     "loss_end": float(cost().detach())})
        print_table(rows[-1:], ["backward", "eval_s", "forward_only_s", "backward_only_s",
                                "lbfgs_iters", "lbfgs_evals", "per_iter_s", "loss_end"])
    a, b = grads["analytical"], grads["autograd"]
    check = {"grad_max_abs_diff": float((a - b).abs().max()),
             "grad_scale": float(b.abs().max())}
    return rows, check


def plot(rows, path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 3.8))
    names = [r["backward"] for r in rows]
    fwd = [r["forward_only_s"] for r in rows]
    bwd = [r["backward_only_s"] for r in rows]
    ax.bar(names, fwd, label="forward (cost)")
    ax.bar(names, bwd, bottom=fwd, label="backward")
    for i, r in enumerate(rows):
        ax.text(i, r["eval_s"], f"{r['per_iter_s']:.3f} s/iter", ha="center", va="bottom")
    ax.set_ylabel("seconds per cost evaluation (median)")
    ax.set_title(f"spherical arm, {rows[0]['samples']} samples: L-BFGS cost evaluation")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--samples", type=int, default=2001)
    ap.add_argument("--iters", type=int, default=10, help="L-BFGS iterations (10)")
    ap.add_argument("--repeats", type=int, default=15)
    ap.add_argument("--lbfgs-repeats", type=int, default=5,
                    help="L-BFGS runs per method, from the same start (5)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--quick", action="store_true",
                    help="3 iterations, 5 repeats, 2 L-BFGS runs")
    args = ap.parse_args()
    if args.quick:
        args.iters, args.repeats, args.lbfgs_repeats = 3, 5, 2
    threads = set_threads(args.threads)
    meta = machine_info()
    meta.update(threads=threads, dtype="float64", samples=args.samples,
                problem="5 spherical links, no gravity, B-spline 24 bases degree 4, coords q")
    t0 = time.perf_counter()
    rows, check = run(args.samples, args.iters, args.repeats, args.lbfgs_repeats)
    meta.update(check, wall_s=time.perf_counter() - t0)
    ratio = rows[1]["eval_s"] / rows[0]["eval_s"]
    meta["autograd/analytical_eval"] = ratio
    meta["autograd/analytical_backward"] = rows[1]["backward_only_s"] / rows[0]["backward_only_s"]
    print()
    print_table(rows, ["backward", "samples", "eval_s", "forward_only_s", "backward_only_s",
                       "lbfgs_iters", "lbfgs_evals", "per_iter_s", "loss_start", "loss_end"],
                title=f"L-BFGS on the spherical arm ({threads} threads, float64)")
    print(f"autograd / analytical: {ratio:.2f}x per evaluation, "
          f"{meta['autograd/analytical_backward']:.2f}x per backward; gradients differ by "
          f"{check['grad_max_abs_diff']:.3g} (scale {check['grad_scale']:.3g})")
    assert check["grad_max_abs_diff"] <= 1e-8 * max(1.0, check["grad_scale"]), check
    csv_path, json_path, png = save_results(
        result_stem("optim_step", threads, "quick" if args.quick else None), rows, meta, plot)
    print(f"wrote {csv_path}, {json_path}, {png}")


if __name__ == "__main__":
    main()
