"""Per-call time of the compiled torque Jacobian for single states: inductor's Python wrapper
against its C++ wrapper.

For one state a compiled call is mostly fixed cost: dynamo's guards, the AOT runtime wrapper
and inductor's generated Python wrapper, which allocates and views each buffer; the kernels
take a few microseconds.  Inductor's ``cpp_wrapper`` option generates that wrapper in C++.
For panda, ur5, solo12 and talos_reduced (float64, CPU) this times the full torque Jacobian
(all three blocks) on a batch of ``--batch`` states (default 1), per call:

* ``analytical``: eager ``torchcmtm.torque_jacobian``;
* ``compiled``: ``torch.compile`` of ``torque_jacobian(..., chunk_size=None)`` with
  ``torchcmtm.compile_options("cpu")`` (as ``bench/throughput.py``);
* ``compiled_cpp_wrapper``: the same with ``{**compile_options("cpu"), "cpp_wrapper": True}``;
* ``pinocchio``: ``pin.computeRNEADerivatives`` in a Python loop, results copied out.

The repeats of the four are interleaved (``throughput.time_points``); each compiled row
records its compile time (first call) and its largest difference from eager.
``python bench/compile_latency.py`` writes ``bench/results/compile_latency.{csv,json,png}``.
"""

from __future__ import annotations

import argparse
import time

from _common import (
    first_call,
    load_robot,
    machine_info,
    print_table,
    random_state,
    result_stem,
    save_results,
    set_threads,
)
from throughput import ROBOTS, compiled_difference, make_callable, time_points

METHODS = ("analytical", "compiled", "compiled_cpp_wrapper", "pinocchio")


def run(robots, batch: int, budget: float) -> list[dict]:
    rows = []
    for robot in robots:
        model, pm = load_robot(robot)
        q, qd, qdd = random_state(model, (batch,), seed=batch)
        fns, here = {}, []
        for k, method in enumerate(METHODS):
            row = {"robot": robot, "nv": model.nv, "batch": batch, "method": method}
            fn = make_callable(method, model, pm, q, qd, qdd, {}, batch)
            if method.startswith("compiled"):
                row["compile_s"], _ = first_call(fn, "cpu")
                row["max_abs_diff"] = compiled_difference(fn, model, q, qd, qdd)
            fns[k] = fn
            here.append(row)
        for k, t in time_points(fns, batch, budget, "cpu").items():
            here[k].update(t)
        for row in here:
            print(f"{robot:14s} {row['method']:21s} {row['per_call_s'] * 1e6:10.1f} us per call"
                  + (f"  (compile {row['compile_s']:.1f} s)" if "compile_s" in row else ""),
                  flush=True)
        rows += here
    return rows


def summary(rows: list[dict]) -> list[dict]:
    """Per robot: per-call microseconds of each method and the same-run ratios."""
    out = []
    for robot in dict.fromkeys(r["robot"] for r in rows):
        us = {r["method"]: r["per_call_s"] * 1e6 for r in rows if r["robot"] == robot}
        comp = {r["method"]: r["compile_s"] for r in rows
                if r["robot"] == robot and "compile_s" in r}
        out.append({"robot": robot, **{f"{m}_us": us[m] for m in METHODS},
                    "compiled/cpp_wrapper": us["compiled"] / us["compiled_cpp_wrapper"],
                    "cpp_wrapper/pinocchio": us["compiled_cpp_wrapper"] / us["pinocchio"],
                    "compile_s": comp["compiled"],
                    "compile_cpp_wrapper_s": comp["compiled_cpp_wrapper"]})
    return out


def plot(rows: list[dict], path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    robots = list(dict.fromkeys(r["robot"] for r in rows))
    fig, ax = plt.subplots(figsize=(7.5, 4.4))
    width = 0.8 / len(METHODS)
    for i, m in enumerate(METHODS):
        ys = [next(r["per_call_s"] * 1e6 for r in rows if r["robot"] == rb and r["method"] == m)
              for rb in robots]
        ax.bar([x + (i - 1.5) * width for x in range(len(robots))], ys, width, label=m)
    ax.set_xticks(range(len(robots)), robots)
    ax.set_yscale("log")
    ax.set_ylabel("time per call [us] (median)")
    ax.set_title(f"torque Jacobian, batch {rows[0]['batch']}, float64")
    ax.grid(True, axis="y", which="both", alpha=0.3)
    ax.legend(fontsize=8, ncol=len(METHODS), loc="upper center", bbox_to_anchor=(0.5, -0.08))
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--robots", nargs="+", default=list(ROBOTS), choices=ROBOTS)
    ap.add_argument("--batch", type=int, default=1)
    ap.add_argument("--threads", type=int, default=2, help="torch.set_num_threads (2)")
    ap.add_argument("--budget", type=float, default=4.0,
                    help="seconds of timing per robot, all methods (4)")
    args = ap.parse_args()
    threads = set_threads(args.threads)
    meta = machine_info("cpu")
    meta.update(threads=threads, dtype="float64", batch=args.batch)
    t0 = time.perf_counter()
    rows = run(args.robots, args.batch, args.budget)
    meta["summary"] = summary(rows)
    meta["wall_s"] = time.perf_counter() - t0
    print()
    print_table(meta["summary"], ["robot", *(f"{m}_us" for m in METHODS), "compiled/cpp_wrapper",
                                  "cpp_wrapper/pinocchio", "compile_s", "compile_cpp_wrapper_s"],
                title=f"torque Jacobian per call, batch {args.batch} ({threads} threads)")
    for r in rows:
        if "max_abs_diff" in r:
            assert r["max_abs_diff"] <= 1e-9, r     # FMA contraction: about 1e-11 at most
    stem = result_stem("compile_latency", threads,
                       None if args.batch == 1 else f"b{args.batch}")
    csv_path, json_path, png = save_results(stem, rows, meta, plot)
    print(f"wrote {csv_path}, {json_path}, {png}")


if __name__ == "__main__":
    main()
