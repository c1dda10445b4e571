"""Shared helpers of the benchmark scripts: timing, machine info, robots, result files."""

from __future__ import annotations

import csv
import datetime
import hashlib
import importlib.metadata
import json
import math
import os
import platform
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import torch

import torchcmtm

RESULTS = Path(__file__).resolve().parent / "results"
REPO = Path(__file__).resolve().parent.parent

ROBOT_FILES = {
    "panda": ("panda_description/urdf/panda.urdf", False),
    "ur5": ("ur_description/urdf/ur5_robot.urdf", False),
    "solo12": ("solo_description/robots/solo12.urdf", True),
    "talos_reduced": ("talos_data/robots/talos_reduced.urdf", True),
}


# --- timing ------------------------------------------------------------------------------


def synchronizer(device: torch.device | str) -> Callable[[], None]:
    """``torch.cuda.synchronize`` on CUDA, a no-op elsewhere."""
    if torch.device(device).type == "cuda":
        return torch.cuda.synchronize
    return lambda: None


def first_call(fn: Callable[[], object], device: torch.device | str = "cpu"
               ) -> tuple[float, object]:
    """Seconds of one call of ``fn``, and its result."""
    sync = synchronizer(device)
    sync()
    t0 = time.perf_counter()
    out = fn()
    sync()
    return time.perf_counter() - t0, out


def interleaved(fns: dict, first: dict, budget_s: float, device: torch.device | str = "cpu"
                ) -> dict:
    """Median and min seconds per call of each callable of ``fns``, repeats interleaved.

    ``first`` holds each callable's first-call seconds.  In each round every callable runs
    ``number`` calls in a row (chosen from the first call so that one repeat lasts about
    ``min(0.2, budget_s / 20)`` s, like :mod:`timeit`'s autorange), for 3 to 7 repeats
    within about ``budget_s``; cycling through the callables round by round lets a slow
    phase of a shared machine hit all of them alike, so that same-run ratios are steadier.
    A callable that raises gets the message ``"failed: ..."`` instead of its timings.
    """
    sync = synchronizer(device)
    min_time = min(0.2, budget_s / 20)
    number = {k: max(1, min(10_000, math.ceil(min_time / max(first[k], 1e-9)))) for k in fns}
    repeats = {k: int(min(7, max(3, budget_s / max(first[k], 1e-9) / 2))) for k in fns}
    times: dict = {k: [] for k in fns}
    out: dict = {}
    for r in range(max(repeats.values(), default=0)):
        for k, fn in fns.items():
            if r >= repeats[k] or k in out:
                continue
            try:
                sync()
                t0 = time.perf_counter()
                for _ in range(number[k]):
                    fn()
                sync()
            except Exception as e:
                out[k] = f"failed: {type(e).__name__}: {str(e)[:300]}"
                continue
            times[k].append((time.perf_counter() - t0) / number[k])
    for k in fns:
        if k not in out:
            ts = sorted(times[k])
            n = len(ts)
            med = ts[n // 2] if n % 2 else 0.5 * (ts[n // 2 - 1] + ts[n // 2])
            out[k] = {"median_s": med, "min_s": ts[0], "repeats": n, "number": number[k]}
    return out


# --- environment -------------------------------------------------------------------------


def set_threads(n: int) -> int:
    """``torch.set_num_threads(n)``; returns what torch reports afterwards."""
    torch.set_num_threads(n)
    return torch.get_num_threads()


def _cpuinfo_field(name: str) -> str | None:
    """The first ``name : value`` of /proc/cpuinfo (Linux), or None."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.split(":", 1)[0].strip() == name:
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return None


def cpu_model() -> str:
    """The CPU model name (/proc/cpuinfo on Linux, else the platform's)."""
    return _cpuinfo_field("model name") or platform.processor() or "unknown"


def cpu_vector_flags() -> list[str]:
    """The x86 vector extensions the CPU reports (what inductor's and gcc's code can use)."""
    flags = set((_cpuinfo_field("flags") or "").split())
    return [f for f in ("avx", "avx2", "fma", "avx512f") if f in flags]


def _git(*args: str) -> str:
    try:
        return subprocess.run(["git", *args], cwd=REPO, capture_output=True, text=True,
                              timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return ""


def library_fingerprint() -> dict:
    """Where torchcmtm was imported from, git HEAD, whether its sources (and the benchmark
    scripts, results aside) differ from it, a hash of the library's sources."""
    pkg = Path(torchcmtm.__file__).resolve().parent
    h = hashlib.sha256()
    for f in sorted(pkg.glob("*.py")):
        h.update(f.name.encode())
        h.update(f.read_bytes())
    path = str(pkg.relative_to(REPO)) if pkg.is_relative_to(REPO) else "site-packages"
    return {"path": path, "git_head": _git("rev-parse", "--short", "HEAD"),
            "git_dirty_files": _git("status", "--porcelain", "--", "torchcmtm").splitlines(),
            "bench_dirty_files": _git("status", "--porcelain", "--", "bench",
                                      ":!bench/results").splitlines(),
            "sources_sha256": h.hexdigest()[:16]}


def machine_info(device: torch.device | str = "cpu") -> dict:
    """CPU model, cores, threads, versions, date, load average, library fingerprint."""
    info = {
        "date_utc": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "cpu_model": cpu_model(),
        "cpu_vector_flags": cpu_vector_flags(),
        "cpu_count": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "torch_interop_threads": torch.get_num_interop_threads(),
        "torch_version": torch.__version__,
        "python": platform.python_version(),
        "platform": platform.platform(),
        "loadavg_at_start": os.getloadavg(),
        "torchcmtm": library_fingerprint(),
        "argv": sys.argv,
        "device": str(device),
    }
    try:
        import pinocchio

        info["pinocchio_version"] = pinocchio.__version__
    except ImportError:
        info["pinocchio_version"] = None
    try:
        info["adam_version"] = importlib.metadata.version("adam-robotics")
    except importlib.metadata.PackageNotFoundError:
        info["adam_version"] = None
    if torch.device(device).type == "cuda":
        info["gpu"] = torch.cuda.get_device_name(torch.device(device))
    return info


# --- robots ------------------------------------------------------------------------------


def robots_dir() -> Path:
    """``cmeel.prefix/share/example-robot-data/robots`` of the installed package."""
    for entry in sys.path:
        d = Path(entry) / "cmeel.prefix" / "share" / "example-robot-data" / "robots"
        if d.is_dir():
            return d
    raise RuntimeError("example-robot-data is not installed (pip install example-robot-data)")


def load_robot(name: str):
    """``(torchcmtm.Model, pinocchio.Model)`` of an example-robot-data robot (float64);
    the legged robots get a free-flyer root."""
    import pinocchio as pin

    if name not in ROBOT_FILES:
        raise KeyError(f"unknown robot {name!r}; known: {sorted(ROBOT_FILES)}")
    rel, floating = ROBOT_FILES[name]
    path = str(robots_dir() / rel)
    pm = pin.buildModelFromUrdf(path, pin.JointModelFreeFlyer()) if floating else \
        pin.buildModelFromUrdf(path)
    return torchcmtm.Model.from_pinocchio(pm), pm


def random_state(model: torchcmtm.Model, batch: Sequence[int], seed: int = 0):
    """Seeded random ``(q, qd, qdd)`` (*batch, nv) in the model's dtype and device, with q
    inside finite joint limits."""
    g = torch.Generator().manual_seed(seed)
    shape = tuple(batch) + (model.nv,)
    lo = model.q_lower.cpu().clamp(min=-math.pi)
    hi = model.q_upper.cpu().clamp(max=math.pi)
    q = lo + (hi - lo) * torch.rand(shape, generator=g, dtype=torch.float64)
    qd = torch.randn(shape, generator=g, dtype=torch.float64)
    qdd = torch.randn(shape, generator=g, dtype=torch.float64)
    return tuple(x.to(dtype=model.dtype, device=model.device) for x in (q, qd, qdd))


# --- results -----------------------------------------------------------------------------


def result_stem(name: str, threads: int, tag: str | None = None) -> str:
    """File stem of a run: ``name[_tag][_t<threads>]`` (no thread suffix for the default 2)."""
    return name + (f"_{tag}" if tag else "") + (f"_t{threads}" if threads != 2 else "")


def save_results(stem: str, rows: list[dict], meta: dict,
                 plot: Callable[[list[dict], Path], None]) -> tuple[Path, Path, Path]:
    """:func:`write_results` plus the run's plot, ``results/<stem>.png``."""
    csv_path, json_path = write_results(stem, rows, meta)
    png = csv_path.with_suffix(".png")
    plot(rows, png)
    return csv_path, json_path, png


def write_results(stem: str, rows: list[dict], meta: dict) -> tuple[Path, Path]:
    """``results/<stem>.csv`` (one row per measurement) and ``results/<stem>.json``."""
    RESULTS.mkdir(parents=True, exist_ok=True)
    meta = dict(meta, loadavg_at_end=os.getloadavg())
    keys: list[str] = []
    for r in rows:
        keys += [k for k in r if k not in keys]
    csv_path = RESULTS / f"{stem}.csv"
    with open(csv_path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        w.writerows(rows)
    json_path = RESULTS / f"{stem}.json"
    json_path.write_text(json.dumps({"meta": meta, "rows": rows}, indent=1, default=str) + "\n")
    return csv_path, json_path


def print_table(rows: list[dict], columns: Sequence[str], title: str = "") -> str:
    """Print (and return) a fixed-width text table of some columns of ``rows``."""

    def fmt(x) -> str:
        if isinstance(x, float):
            return f"{x:.4g}"
        return "" if x is None else str(x)

    cells = [[fmt(r.get(c)) for c in columns] for r in rows]
    widths = [max([len(c)] + [len(row[i]) for row in cells]) for i, c in enumerate(columns)]
    lines = [title] if title else []
    lines.append("  ".join(c.rjust(w) for c, w in zip(columns, widths)))
    lines += ["  ".join(x.rjust(w) for x, w in zip(row, widths)) for row in cells]
    text = "\n".join(lines)
    print(text, flush=True)
    return text
