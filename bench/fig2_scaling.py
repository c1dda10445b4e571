"""Fig. 2 of the paper: time of the first joint's torque Jacobian on serial chains of N joints.

For chains of N revolute joints (random axes, offsets and inertias, seeded; gravity on) this
times ``d tau_0 / d(q, qd, qdd)`` by

* CMTM: ``torchcmtm.torque_jacobian(model, q, qd, qdd, rows=[0])``, O(N);
* conventional: :class:`conventional.ConventionalJacobian`, the joint-by-joint
  differentiated Newton-Euler recursion of the paper's reference [25], O(N^2) (its model
  tables built before the timing, as the Model's are for CMTM),

checks that both give the same row, and fits log-log slopes of time against N, for one state
and for a batch of states.  Run from the repository root::

    python bench/fig2_scaling.py              # N = 4 ... 256, batches 1 and 1024 (~4 min)
    python bench/fig2_scaling.py --quick      # N <= 64 (~1 min)

Writes ``bench/results/fig2_scaling{,_quick}.{csv,json,png}``.
"""

from __future__ import annotations

import argparse
import functools
import math
import time

import torch
from _common import (
    first_call,
    interleaved,
    machine_info,
    print_table,
    result_stem,
    save_results,
    set_threads,
)
from conventional import ConventionalJacobian

import torchcmtm

NS = (4, 8, 16, 32, 64, 128, 256)
BATCHES = (1, 1024)
ASYMPTOTIC_N = 32          # slopes are also fitted over N >= this


def random_chain(n: int, seed: int = 0) -> torchcmtm.Model:
    """A serial chain of n revolute joints with random axes, placements and inertias."""
    g = torch.Generator().manual_seed(1000 * n + seed)

    def rnd(*shape):
        return torch.randn(*shape, generator=g, dtype=torch.float64)

    b = torchcmtm.ModelBuilder(name=f"chain{n}")
    b.add_root("base")
    parent = "base"
    for i in range(n):
        R = torch.linalg.qr(rnd(3, 3))[0]
        R = R * torch.linalg.det(R)                          # a proper rotation
        Q = torch.linalg.qr(rnd(3, 3))[0]
        second = 0.0025 + 0.0075 * torch.rand(3, generator=g, dtype=torch.float64)
        principal = second.sum() - second                    # triangle inequality holds
        b.add_joint(f"j{i}", parent, f"l{i}", "revolute", axis=rnd(3), p=0.15 * rnd(3), R=R,
                    mass=0.5 + 1.5 * float(torch.rand(1, generator=g)), com=0.05 * rnd(3),
                    inertia=Q @ torch.diag(principal) @ Q.T)
        parent = f"l{i}"
    return b.build()


def slope(ns, ts) -> float:
    """Least-squares slope of log t against log N."""
    x = torch.tensor([math.log(n) for n in ns], dtype=torch.float64)
    y = torch.tensor([math.log(t) for t in ts], dtype=torch.float64)
    x = x - x.mean()
    return float((x * (y - y.mean())).sum() / (x * x).sum())


def run(ns, batches, budget_s: float) -> list[dict]:
    """Time both methods at every N, batch by batch.

    Both methods are first warmed up on a two-joint chain (the process's one-time costs
    would otherwise land in the first call at the smallest N, from which the number of
    calls per repeat is chosen).  Each (method, N) is then called once, and the two rows
    are checked equal.  A first call longer than ``budget_s / 2`` is that point's single
    timing; the other points of the batch are timed together by
    :func:`_common.interleaved`, round by round across all N and both methods, so that a
    slow phase of the machine does not fall on one N alone and bend the fitted slopes.
    """
    rows = []
    for B in batches:
        warm = random_chain(2)
        state = torch.zeros(B, 2, dtype=torch.float64)
        torchcmtm.torque_jacobian(warm, state, state, state, rows=[0])
        ConventionalJacobian(warm)(state, state, state)
        fns, first, checks = {}, {}, {}
        for n in ns:
            model = random_chain(n)
            g = torch.Generator().manual_seed(n)
            q, qd, qdd = (torch.randn(B, n, generator=g, dtype=torch.float64)
                          for _ in range(3))
            fns[n, "cmtm"] = functools.partial(torchcmtm.torque_jacobian, model, q, qd, qdd,
                                               rows=[0])
            fns[n, "conventional"] = functools.partial(ConventionalJacobian(model), q, qd, qdd)
            first[n, "cmtm"], J_cmtm = first_call(fns[n, "cmtm"])
            first[n, "conventional"], J_conv = first_call(fns[n, "conventional"])
            scale = max(float(x.abs().max()) for x in J_cmtm)
            err = max(float((a[..., :1, :] - b).abs().max()) for a, b in zip(J_conv, J_cmtm))
            assert err <= 1e-10 * max(scale, 1.0), \
                f"N={n}, batch {B}: conventional and CMTM rows differ by {err:.3g} " \
                f"(scale {scale:.3g})"
            checks[n] = {"max_abs_diff": err, "jacobian_scale": scale}
            del J_cmtm, J_conv
            print(f"batch {B}, N = {n}: first calls {first[n, 'cmtm']:.3g} s (CMTM), "
                  f"{first[n, 'conventional']:.3g} s (conventional); rows agree to {err:.3g}",
                  flush=True)
        times = {k: {"median_s": t, "min_s": t, "repeats": 1, "number": 1}
                 for k, t in first.items() if t > budget_s / 2}
        times.update(interleaved({k: f for k, f in fns.items() if k not in times}, first,
                                 budget_s))
        failed = {k: t for k, t in times.items() if isinstance(t, str)}
        if failed:
            raise RuntimeError(f"batch {B}: a timed call failed after its first call: {failed}")
        for n in ns:
            t_cmtm, t_conv = times[n, "cmtm"], times[n, "conventional"]
            rows.append({"batch": B, "N": n,
                         "cmtm_s": t_cmtm["median_s"], "cmtm_min_s": t_cmtm["min_s"],
                         "cmtm_repeats": t_cmtm["repeats"],
                         "conventional_s": t_conv["median_s"],
                         "conventional_min_s": t_conv["min_s"],
                         "conventional_repeats": t_conv["repeats"],
                         "ratio": t_conv["median_s"] / t_cmtm["median_s"], **checks[n]})
    return rows


def fits(rows) -> list[dict]:
    out = []
    for B in sorted({r["batch"] for r in rows}):
        rs = [r for r in rows if r["batch"] == B]
        for lo in (min(r["N"] for r in rs), ASYMPTOTIC_N):
            sel = [r for r in rs if r["N"] >= lo]
            if len(sel) < 2:
                continue
            ns = [r["N"] for r in sel]
            at128 = [r["ratio"] for r in rs if r["N"] == 128]
            out.append({"batch": B, "N_range": f"{min(ns)}-{max(ns)}",
                        "slope_cmtm": slope(ns, [r["cmtm_s"] for r in sel]),
                        "slope_conventional": slope(ns, [r["conventional_s"] for r in sel]),
                        "ratio_at_N128": at128[0] if at128 else None})
    return out


def plot(rows, path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.8))
    colors = {"cmtm_s": "tab:blue", "conventional_s": "tab:red"}
    labels = {"cmtm_s": "CMTM (torque_jacobian rows=[0])",
              "conventional_s": "conventional [25] (joint-by-joint NE)"}
    for B, style in zip(sorted({r["batch"] for r in rows}), ("-o", "--s", ":^")):
        rs = sorted((r for r in rows if r["batch"] == B), key=lambda r: r["N"])
        ns = [r["N"] for r in rs]
        for key in ("cmtm_s", "conventional_s"):
            ax.loglog(ns, [r[key] for r in rs], style, color=colors[key],
                      label=f"{labels[key]}, batch {B}")
    ax.set_xlabel("number of joints N")
    ax.set_ylabel("time per Jacobian of tau_0 [s] (median)")
    ax.set_title("Fig. 2: first joint's torque Jacobian, serial chains")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--ns", type=int, nargs="+", default=None, help=f"chain sizes {NS}")
    ap.add_argument("--batches", type=int, nargs="+", default=None, help=f"{BATCHES}")
    ap.add_argument("--threads", type=int, default=2, help="torch.set_num_threads (2)")
    ap.add_argument("--budget", type=float, default=15.0,
                    help="rough seconds per (method, N, batch) point (15)")
    ap.add_argument("--quick", action="store_true", help="N <= 64 only, smaller budget")
    args = ap.parse_args()
    ns = args.ns or ([n for n in NS if n <= 64] if args.quick else NS)
    batches = args.batches or BATCHES
    budget = min(args.budget, 3.0) if args.quick else args.budget
    threads = set_threads(args.threads)
    meta = machine_info()
    meta.update(threads_requested=args.threads, threads=threads, dtype="float64",
                gravity=(0.0, 0.0, -9.81), budget_s=budget,
                what="seconds per Jacobian of the first joint's torque w.r.t. (q, qd, qdd) of "
                     "all N joints, median of repeats; the whole batch per call")
    t0 = time.perf_counter()
    rows = run(ns, batches, budget)
    fit = fits(rows)
    meta["wall_s"] = time.perf_counter() - t0
    meta["fits"] = fit
    print()
    print_table(rows, ["batch", "N", "cmtm_s", "cmtm_repeats", "conventional_s",
                       "conventional_repeats", "ratio", "max_abs_diff"],
                title=f"Fig. 2 timings ({threads} threads, float64, median seconds per call)")
    print()
    print_table(fit, ["batch", "N_range", "slope_cmtm", "slope_conventional", "ratio_at_N128"],
                title="log-log slopes (targets: CMTM <= 1.2, conventional >= 1.8, "
                      "ratio at N=128 >= 10)")
    csv_path, json_path, png = save_results(
        result_stem("fig2_scaling", threads, "quick" if args.quick else None), rows, meta, plot)
    print(f"\nwrote {csv_path}, {json_path}, {png} in {meta['wall_s']:.0f} s")


if __name__ == "__main__":
    main()
