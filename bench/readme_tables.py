"""Markdown tables for the main README from the saved benchmark results.

Reads ``bench/results/{fig2_scaling,throughput,throughput_compile,optim_step}.json`` (the
default 2-thread runs; ``--suffix _t1`` for the 1-thread files) and prints the tables the
README quotes, with the machine, thread count and date of each run, so that every number
there comes from a script's output.

    python bench/readme_tables.py
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "results"
README_ROBOTS = (("panda", (1, 4096)), ("ur5", (4096,)), ("solo12", (4096,)),
                 ("talos_reduced", (1, 4096)))


def load(stem: str) -> dict | None:
    path = RESULTS / f"{stem}.json"
    return json.loads(path.read_text()) if path.is_file() else None


def fmt(x: float | None, digits: int = 3) -> str:
    if x is None:
        return ""
    if x >= 100:
        return f"{x:.0f}"
    return f"{x:.{digits}g}"


def seconds(x: float) -> str:
    return f"{x * 1e3:.{3}g} ms" if x < 1 else f"{x:.3g} s"


def source(meta: dict) -> str:
    lib = meta["torchcmtm"]
    dirty = " with uncommitted changes" if lib["git_dirty_files"] else ""
    return (f"{meta['cpu_model']}, {meta['cpu_count']} cores, {meta['torch_threads']} torch "
            f"threads, torch {meta['torch_version']}, {meta['date_utc'][:10]}, load average "
            f"{meta['loadavg_at_start'][0]:.1f} at start, torchcmtm at {lib['git_head']}{dirty}")


def fig2(data: dict) -> str:
    rows = {(r["batch"], r["N"]): r for r in data["rows"]}
    ns = sorted({n for _, n in rows})
    out = [f"Source: `bench/results/fig2_scaling.json` ({source(data['meta'])}).", "",
           "| N | CMTM, 1 state | conventional | ratio | CMTM, 1024 states | conventional | "
           "ratio |", "|---|---|---|---|---|---|---|"]
    for n in ns:
        cells = [str(n)]
        for b in (1, 1024):
            r = rows.get((b, n))
            cells += ([seconds(r["cmtm_s"]), seconds(r["conventional_s"]), fmt(r["ratio"])]
                      if r else ["", "", ""])
        out.append("| " + " | ".join(cells) + " |")
    out += ["", "| batch | N range | slope CMTM | slope conventional | ratio at N = 128 |",
            "|---|---|---|---|---|"]
    for f in data["meta"]["fits"]:
        out.append(f"| {f['batch']} | {f['N_range']} | {f['slope_cmtm']:.2f} | "
                   f"{f['slope_conventional']:.2f} | {f['ratio_at_N128']:.1f} |")
    return "\n".join(out)


def float64_row(rows: list[dict], robot: str, batch: int, method: str) -> dict | None:
    """The float64 row of a method at a point (None if it was not run)."""
    for r in rows:
        if (r["robot"], r["batch"], r["method"], r["dtype"]) == (robot, batch, method,
                                                                  "float64"):
            return r
    return None


def per_sample(rows: list[dict], robot: str, batch: int, method: str) -> float | None:
    r = float64_row(rows, robot, batch, method)
    return r["per_sample_us"] if r is not None and r["status"] == "ok" else None


def compiled_best(rows: list[dict], robot: str, batch: int) -> tuple[float, int] | None:
    """The fastest compiled row (per-sample us, chunk size) of ``rows``, or None."""
    best = [(r["per_sample_us"], r["chunk"]) for r in rows
            if (r["robot"], r["batch"], r["method"], r["dtype"]) == (robot, batch, "compiled",
                                                                      "float64")
            and r["status"] == "ok"]
    return min(best) if best else None


def fastest(rows: list[dict], robot: str, batch: int) -> float | None:
    """The faster torch.func variant's time per sample in ``rows`` (None if neither ran)."""
    times = [per_sample(rows, robot, batch, m) for m in ("jacrev", "jacfwd")]
    times = [x for x in times if x is not None]
    return min(times) if times else None


def throughput(data: dict, compiled: dict | None) -> str:
    rows = data["rows"]
    crow = compiled["rows"] if compiled else []
    out = [f"Source: `bench/results/throughput.json` ({source(data['meta'])})"
           + (f"; compiled: `bench/results/throughput_compile.json` "
              f"({source(compiled['meta'])}), the fastest chunk size in parentheses, "
              "same-run Pinocchio in brackets and same-run torch.func in the last column"
              if compiled
              else "") + ".", "",
           "| robot (nv) | batch | torchcmtm eager | torch.compile | jacrev (vmap) | "
           "jacfwd (vmap) | Pinocchio loop | eager / Pinocchio | compiled / Pinocchio | "
           "faster torch.func / eager | faster torch.func / compiled |",
           "|---|---|---|---|---|---|---|---|---|---|---|"]
    nv = {r["robot"]: r["nv"] for r in rows}
    for robot, batches in README_ROBOTS:
        for b in batches:
            eager = per_sample(rows, robot, b, "analytical")
            pin = per_sample(rows, robot, b, "pinocchio")
            best = compiled_best(crow, robot, b)
            comp, chunk = best if best else (None, None)
            pin_c = per_sample(crow, robot, b, "pinocchio")
            rev = per_sample(rows, robot, b, "jacrev")
            fwd = per_sample(rows, robot, b, "jacfwd")
            func = fastest(rows, robot, b)
            func_c = fastest(crow, robot, b)
            cells = [f"{robot} ({nv[robot]})", str(b), fmt(eager),
                     f"{fmt(comp)} ({chunk}) [{fmt(pin_c)}]" if comp else "", fmt(rev), fmt(fwd),
                     fmt(pin), fmt(eager / pin) if eager and pin else "",
                     fmt(comp / pin_c) if comp and pin_c else "",
                     fmt(func / eager) if func and eager else "",
                     fmt(func_c / comp) if func_c and comp else ""]
            out.append("| " + " | ".join(cells) + " |")
    out += ["", "| robot | inverse dynamics, batch 4096 (us/sample) | pin.rnea loop | ratio |",
            "|---|---|---|---|"]
    for robot, _ in README_ROBOTS:
        a = per_sample(rows, robot, 4096, "id_torchcmtm")
        p = per_sample(rows, robot, 4096, "id_pinocchio")
        out.append(f"| {robot} | {fmt(a)} | {fmt(p)} | {fmt(a / p) if a and p else ''} |")
    out += ["", adam(rows)]
    return "\n".join(out)


def adam(rows: list[dict]) -> str:
    """adam-robotics' Jacobian against the same run's eager analytical one, batch 4096."""
    out = ["| robot | adam-robotics, vmap(jacrev) (us/sample, batch 4096) | torchcmtm eager | "
           "adam / eager |", "|---|---|---|---|"]
    for robot, _ in README_ROBOTS:
        a, e = per_sample(rows, robot, 4096, "adam"), per_sample(rows, robot, 4096, "analytical")
        if a is None:
            row = float64_row(rows, robot, 4096, "adam")
            why = (row["status"] if row else "not run")[:80].replace("|", "/")
            out.append(f"| {robot} | {why} | {fmt(e)} | |")
        else:
            out.append(f"| {robot} | {fmt(a)} | {fmt(e)} | {fmt(a / e) if e else ''} |")
    return "\n".join(out)


def memory(data: dict) -> str:
    """Peak-memory growth of the talos_reduced Jacobian (``meta["memory"]`` of a run)."""
    out = ["| robot | method | batch | peak memory growth |", "|---|---|---|---|"]
    for r in data["meta"].get("memory", []):
        if r["robot"] == "talos_reduced" and r["batch"] in (1024, 4096) and "peak_MiB" in r:
            out.append(f"| {r['robot']} | {r['method']} | {r['batch']} | "
                       f"{r['peak_MiB']:.0f} MiB |")
    return "\n".join(out)


def optim(data: dict) -> str:
    out = [f"Source: `bench/results/optim_step.json` ({source(data['meta'])}).", "",
           "| backward | samples | s per L-BFGS iteration | forward | backward |",
           "|---|---|---|---|---|"]
    for r in data["rows"]:
        out.append(f"| {r['backward']} | {r['samples']} | {r['per_iter_s']:.3f} | "
                   f"{r['forward_only_s']:.3f} | {r['backward_only_s']:.3f} |")
    return "\n".join(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--suffix", default="", help="result-file suffix, e.g. _t1")
    args = ap.parse_args()
    sections = [("Fig. 2", load(f"fig2_scaling{args.suffix}"), fig2),
                ("throughput", load(f"throughput{args.suffix}"),
                 lambda d: throughput(d, load(f"throughput_compile{args.suffix}"))),
                ("peak memory", load(f"throughput{args.suffix}"), memory),
                ("L-BFGS step", load(f"optim_step{args.suffix}"), optim)]
    for title, data, render in sections:
        if data is None:
            print(f"## {title}: no results file\n")
            continue
        print(f"## {title}\n\n{render(data)}\n")


if __name__ == "__main__":
    main()
