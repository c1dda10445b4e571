"""Throughput of the full torque Jacobian (and inverse dynamics) on real robots.

For panda, ur5, solo12 and talos_reduced (example-robot-data; free-flyer roots for the legged
ones) this times, per sample, at several batch sizes and dtypes:

* ``analytical``: ``torchcmtm.torque_jacobian(model, q, qd, qdd)`` (tangent coordinates, all
  three blocks ``dtau/dq``, ``dtau/dqd``, ``dtau/dqdd``), eager;
* ``compiled``: ``torch.compile`` of ``torque_jacobian(..., chunk_size=None)`` called on
  chunks of samples in a Python loop on CPUs (whole batch on GPUs): the library chunks
  nothing while dynamo traces, so the chunks are the benchmark's.  Each chunk size of
  ``--compile-chunk`` (default 1024 and 4096) is compiled and timed, one row each, and the
  summary takes the fastest per robot.  On CPUs inductor gets
  ``torchcmtm.compile_options("cpu")`` (``cpp.simdlen`` 128, fused multiply-adds).  Only with
  ``--compile``: compiling takes seconds to about a minute per shape on a 2-core CPU
  (most for talos_reduced and inductor's default options), and the compile
  time (first call) is recorded, the timing repeats warm calls, and the first chunk's
  result is compared with eager (``max_abs_diff``);
  ``--compile-default`` also times inductor's default options (``compiled_default``);
* ``jacfwd`` / ``jacrev``: ``torch.func.vmap`` of ``jacfwd`` / ``jacrev`` of torchcmtm's own
  ``inverse_dynamics``, differentiated w.r.t. a tangent perturbation ``q + T(q) dtheta``
  (``T = I`` for 1-DoF joints, ``blkdiag(R, J_r(r)^-1)`` for a free root: Pinocchio's and
  the analytical method's coordinates, checked against them), ``qd`` and ``qdd``;
* ``pinocchio``: ``pin.computeRNEADerivatives`` in a Python loop over the samples, copying
  ``dtau_dq``, ``dtau_dv`` and ``M`` into preallocated arrays (float64 only, always CPU);
* ``adam``: adam-robotics' PyTorch backend (``pip install "adam-robotics[pytorch]"``, an
  optional extra; the rows say ``skipped`` without it): ``vmap(jacrev)`` of its floating-base
  dynamics ``tau = M(q) [a_base; qdd] + h(q, nu)`` (``KinDynComputationsBatch``, body-fixed
  velocities, the same tangent perturbation as ``jacrev``; fixed-base robots as a base at rest
  at the origin, joint rows), checked against the analytical Jacobian; a robot whose URDF
  adam cannot build gets its error as status;

and inverse dynamics alone (``id_torchcmtm`` vs ``id_pinocchio``, ``pin.rnea`` in a loop).
Peak memory: each method runs in a fresh subprocess on CPU; for each batch the peak resident
set size is reset (``/proc/self/clear_refs``) and the result is ``VmHWM`` after the call minus
``VmRSS`` before it; on CUDA the growth of ``torch.cuda.max_memory_allocated``.

    python bench/throughput.py                  # default (~14 min on 2 CPU cores)
    python bench/throughput.py --quick          # < 2 min
    python bench/throughput.py --compile --compile-default --compile-batches 1 4096 \
        --batches 1 64 4096 --dtypes float64 --no-memory    # the README's compile run
    python bench/throughput.py --device cuda    # on a GPU machine
    python bench/throughput.py --profile talos_reduced   # torch.profiler top ops, batch 1, 4096

Writes ``bench/results/throughput{,_quick,_compile}{,_cuda}.{csv,json,png}`` (``_t1`` etc.
for other thread counts; ``profile_<robot>_t<threads>.txt``).
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import os
import resource
import subprocess
import sys
import tempfile
import time
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import torch
from _common import (
    RESULTS,
    ROBOT_FILES,
    first_call,
    interleaved,
    load_robot,
    machine_info,
    print_table,
    random_state,
    result_stem,
    robots_dir,
    save_results,
    set_threads,
    write_results,
)

import torchcmtm
from torchcmtm import JointType
from torchcmtm.spatial import so3_exp, so3_right_jacobian

ROBOTS = ("panda", "ur5", "solo12", "talos_reduced")
BATCHES = (1, 64, 1024, 4096)
DTYPES = ("float64", "float32")
FUNC_FULL_MAX = 1024      # above this batch only the faster torch.func variant, float64, runs
MEMORY_METHOD = ("CPU: a fresh subprocess per (robot, method); for each batch the peak RSS is "
                 "reset (/proc/self/clear_refs), and the result is VmHWM after the call minus "
                 "VmRSS before it; CUDA: growth of torch.cuda.max_memory_allocated")


# --- the methods ---------------------------------------------------------------------------


def tangent_map(model: torchcmtm.Model, q: torch.Tensor) -> torch.Tensor:
    """``T(q)`` (*B, nv, nv) with ``q + T dtheta`` the first-order tangent perturbation:
    identity for 1-DoF joints, ``R`` (position) and ``J_r(r)^{-1}`` (rotation vector) for a
    free root, ``J_r(q)^{-1}`` for a spherical joint."""
    T = torch.eye(model.nv, dtype=q.dtype, device=q.device).expand(
        q.shape[:-1] + (model.nv, model.nv)).clone()
    for i, t in enumerate(model.joint_types):
        s = model.v_start[i]
        if t == JointType.FREE:
            r = q[..., s + 3:s + 6]
            T[..., s:s + 3, s:s + 3] = so3_exp(r)
            T[..., s + 3:s + 6, s + 3:s + 6] = torch.linalg.inv(so3_right_jacobian(r))
        elif t == JointType.SPHERICAL:
            T[..., s:s + 3, s:s + 3] = torch.linalg.inv(so3_right_jacobian(q[..., s:s + 3]))
    return T


def func_jacobian(model, kind: str, tau_fn=None):
    """``(q, qd, qdd, T) -> (dq, dqd, dqdd)`` by ``vmap(jacfwd | jacrev)`` of the torques
    ``tau_fn(q, qd, qdd)`` of one sample (default: torchcmtm's ``inverse_dynamics``)."""
    if tau_fn is None:
        def tau_fn(q, qd, qdd):
            return torchcmtm.inverse_dynamics(model, q, qd, qdd).tau

    def tau(dth, qd, qdd, q, T):
        return tau_fn(q + T @ dth, qd, qdd)

    jac = {"jacfwd": torch.func.jacfwd, "jacrev": torch.func.jacrev}[kind]
    f = torch.func.vmap(jac(tau, argnums=(0, 1, 2)))

    def run(q, qd, qdd, T):
        return f(torch.zeros_like(qd), qd, qdd, q, T)

    return run


def adam_urdf(path: Path) -> str:
    """The URDF at ``path`` with an explicit identity ``<origin/>`` in every ``<inertial>``
    that has none: the URDF default, which adam-robotics' parser does not apply (it fails on
    talos_reduced's links without one); the model is unchanged."""
    root = ET.parse(path).getroot()
    for inertial in root.iter("inertial"):
        if inertial.find("origin") is None:
            ET.SubElement(inertial, "origin", xyz="0 0 0", rpy="0 0 0")
    return ET.tostring(root, encoding="unicode")


class AdamTorques:
    """Joint torques of one sample by adam-robotics' PyTorch backend, in torchcmtm's state
    layout: ``M(q) [a_base; qdd] + h(q, nu)`` of its floating-base model with body-fixed
    base velocities (Pinocchio's free-flyer ``v``, ``a``); a fixed-base robot is a base at
    rest at the origin and only the joint rows are returned."""

    def __init__(self, robot: str, pm, model):
        from adam import Representations
        from adam.pytorch import KinDynComputationsBatch

        rel, self.floating = ROBOT_FILES[robot]
        joints = [pm.names[i] for i in range(1, pm.njoints) if pm.joints[i].nv == 1]
        gravity = torch.tensor((*torchcmtm.dynamics.GRAVITY, 0.0, 0.0, 0.0), dtype=model.dtype)
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / Path(rel).name
            path.write_text(adam_urdf(robots_dir() / rel))
            self.kd = KinDynComputationsBatch(str(path), joints, device=model.device,
                                              dtype=model.dtype, gravity=gravity.to(model.device))
        self.kd.set_frame_velocity_representation(Representations.BODY_FIXED_REPRESENTATION)

    def __call__(self, q, qd, qdd):
        q, qd, qdd = q[None], qd[None], qdd[None]                       # adam wants a batch
        if self.floating:
            R, p = so3_exp(q[:, 3:6]), q[:, :3]
            H = torch.cat((torch.cat((R, p[..., None]), -1),
                           torch.eye(4, dtype=q.dtype, device=q.device)[None, 3:]), -2)
            nu, s, sd, acc = qd[:, :6], q[:, 6:], qd[:, 6:], qdd
        else:
            H = torch.eye(4, dtype=q.dtype, device=q.device)[None]
            nu = torch.zeros(1, 6, dtype=q.dtype, device=q.device)
            s, sd, acc = q, qd, torch.cat((nu, qdd), -1)
        tau = (self.kd.mass_matrix(H, s) @ acc[..., None])[..., 0] + self.kd.bias_force(
            H, s, nu, sd).reshape(acc.shape)
        return (tau if self.floating else tau[:, 6:])[0]


class PinLoop:
    """Pinocchio in a Python loop over the samples (float64, CPU), results copied out."""

    def __init__(self, pm, model, q, qd, qdd):
        import pinocchio as pin

        self.pin, self.pm, self.data = pin, pm, pm.createData()
        self.q = np.ascontiguousarray(model.q_to_pinocchio(q.double().cpu()).numpy())
        self.v = np.ascontiguousarray(qd.double().cpu().numpy())
        self.a = np.ascontiguousarray(qdd.double().cpu().numpy())
        B, nv = self.v.shape
        self.out = [np.empty((B, nv, nv)) for _ in range(3)]
        self.tau = np.empty((B, nv))

    def jacobian(self):
        pin, pm, d = self.pin, self.pm, self.data
        dq, dv, da = self.out
        for i in range(self.v.shape[0]):
            pin.computeRNEADerivatives(pm, d, self.q[i], self.v[i], self.a[i])
            dq[i] = d.dtau_dq
            dv[i] = d.dtau_dv
            da[i] = d.M
        return self.out

    def rnea(self):
        pin, pm, d = self.pin, self.pm, self.data
        for i in range(self.v.shape[0]):
            self.tau[i] = pin.rnea(pm, d, self.q[i], self.v[i], self.a[i])
        return self.tau


def adam_status() -> str | None:
    """None if adam-robotics' PyTorch backend imports, else why not."""
    try:
        import adam.pytorch  # noqa: F401
    except ImportError as e:
        return (f"skipped: adam-robotics not installed ({e.msg}); "
                'pip install "adam-robotics[pytorch]" adds it')
    return None


COMPILED = ("compiled", "compiled_default", "compiled_cpp_wrapper")


def compile_options(method: str, device) -> dict | None:
    """Inductor options of a compiled method: ``torchcmtm.compile_options`` (``compiled``),
    inductor's defaults (``compiled_default``), or the library's with inductor's C++
    wrapper, which cuts the fixed cost per call (``compiled_cpp_wrapper``)."""
    if method == "compiled_default":
        return None
    options = torchcmtm.compile_options(device)
    return {**options, "cpp_wrapper": True} if method == "compiled_cpp_wrapper" else options


def make_callable(method: str, model, pm, q, qd, qdd, compiled_cache: dict,
                  chunk: int = 256, robot: str | None = None):
    """A zero-argument callable running one method on the whole batch (``compiled``: in
    calls on ``chunk`` samples on CPUs; ``adam`` needs the ``robot`` name for its URDF)."""
    if method == "analytical":
        return functools.partial(torchcmtm.torque_jacobian, model, q, qd, qdd)
    if method == "id_torchcmtm":
        return functools.partial(torchcmtm.inverse_dynamics, model, q, qd, qdd)
    if method in COMPILED:                            # timed on chunks of the batch
        fn = compiled_cache.setdefault((id(model), method), torch.compile(
            lambda q, qd, qdd: tuple(torchcmtm.torque_jacobian(model, q, qd, qdd,
                                                               chunk_size=None)),
            dynamic=False, options=compile_options(method, q.device)))
        n = q.shape[0]
        chunk = n if q.device.type != "cpu" else min(n, chunk)
        if n % chunk:
            raise ValueError(f"--compile-chunk {chunk} must divide the batch {n}")
        return lambda: [fn(q[i:i + chunk], qd[i:i + chunk], qdd[i:i + chunk])
                        for i in range(0, n, chunk)]
    if method in ("jacfwd", "jacrev"):
        return functools.partial(func_jacobian(model, method), q, qd, qdd, tangent_map(model, q))
    if method == "adam":
        fn = func_jacobian(model, "jacrev", AdamTorques(robot, pm, model))
        return functools.partial(fn, q, qd, qdd, tangent_map(model, q))
    if method == "pinocchio":
        return PinLoop(pm, model, q, qd, qdd).jacobian
    if method == "id_pinocchio":
        return PinLoop(pm, model, q, qd, qdd).rnea
    raise KeyError(method)


# --- correctness of the comparison -----------------------------------------------------------


def check_agreement(robot: str, device) -> dict:
    """Max |difference| of each method's Jacobian from the analytical one (float64, 3
    samples), and of torchcmtm's torques from pin.rnea."""
    model, pm = load_robot(robot)
    model = model.to(device=device)
    q, qd, qdd = random_state(model, (3,), seed=1)
    ref = [x.cpu() for x in torchcmtm.torque_jacobian(model, q, qd, qdd)]
    out = {}
    pl = PinLoop(pm, model, q, qd, qdd)
    pj = [torch.from_numpy(x) for x in pl.jacobian()]
    out["pinocchio"] = max(float((a - b).abs().max()) for a, b in zip(pj, ref))
    for kind in ("jacfwd", "jacrev"):
        fj = func_jacobian(model, kind)(q, qd, qdd, tangent_map(model, q))
        out[kind] = max(float((a.cpu() - b).abs().max()) for a, b in zip(fj, ref))
    if adam_status() is None:
        try:
            aj = make_callable("adam", model, pm, q, qd, qdd, {}, robot=robot)()
            out["adam"] = max(float((a.cpu() - b).abs().max()) for a, b in zip(aj, ref))
        except Exception as e:   # adam cannot build every robot
            out["adam"] = f"failed: {type(e).__name__}: {str(e)[:300]}"
    tau = torchcmtm.inverse_dynamics(model, q, qd, qdd).tau.cpu()
    out["id_pinocchio"] = float((torch.from_numpy(pl.rnea()) - tau).abs().max())
    out["jacobian_scale"] = max(float(x.abs().max()) for x in ref)
    return out


def assert_agreement(agree: dict, rtol: float = 1e-12) -> None:
    """Every method that ran computes the analytical Jacobian (torques: pin.rnea's) to
    ``rtol`` of the Jacobian's largest entry; a method that could not run (a string) is
    reported, not compared."""
    for robot, diffs in agree.items():
        scale = diffs["jacobian_scale"]
        bad = {k: v for k, v in diffs.items()
               if k != "jacobian_scale" and not isinstance(v, str) and v > rtol * scale}
        assert not bad, f"{robot}: methods disagree with the analytical Jacobian: {bad}"


def compiled_difference(fn, model, q, qd, qdd) -> float:
    """Max |difference| of the compiled Jacobian (the first chunk of ``fn``'s batch) from
    eager ``torque_jacobian``."""
    got = fn()[0]
    n = got[0].shape[0]
    want = torchcmtm.torque_jacobian(model, q[:n], qd[:n], qdd[:n])
    return max(float((a - b).abs().max()) for a, b in zip(got, want))


# --- timing ---------------------------------------------------------------------------------


def time_points(fns: dict, batch: int, budget_s: float, device) -> dict:
    """Per-call and per-sample seconds of each callable of ``fns``, their repeats interleaved.

    Each callable is called once (``first_call_s``).  One whose call takes more than
    ``budget_s / 2`` is timed by one more call; the others by
    :func:`_common.interleaved`.  Median and min over the repeats.  A callable that raises
    gets the message ``"failed: ..."`` instead of its timings.
    """
    out: dict = {}
    first: dict = {}
    for k, fn in fns.items():
        try:
            first[k], _ = first_call(fn, device)
        except Exception as e:
            out[k] = f"failed: {type(e).__name__}: {str(e)[:300]}"
    for k in [k for k in first if first[k] > budget_s / 2]:   # one more call is the timing
        t, _ = first_call(fns[k], device)
        out[k] = {"median_s": t, "min_s": t, "repeats": 1, "number": 1}
    out.update(interleaved({k: fns[k] for k in first if k not in out}, first, budget_s, device))
    for k, r in out.items():
        if isinstance(r, dict):
            out[k] = {"first_call_s": first[k], "per_call_s": r["median_s"],
                      "per_call_min_s": r["min_s"], "per_sample_us": r["median_s"] / batch * 1e6,
                      "per_sample_min_us": r["min_s"] / batch * 1e6, "repeats": r["repeats"],
                      "number": r["number"]}
    return out


def run_timings(args, device) -> list[dict]:
    rows = []
    adam = adam_status()
    compiled_cache: dict = {}
    for robot in args.robots:
        base, pm = load_robot(robot)
        for dname in args.dtypes:
            dtype = getattr(torch, dname)
            model = base.to(dtype=dtype, device=device)
            func_ps: dict[str, float] = {}         # torch.func us per sample, latest batch
            for B in args.batches:
                q, qd, qdd = random_state(model, (B,), seed=B)
                methods = [("analytical", None), ("id_torchcmtm", None)]
                if args.compile and B in args.compile_batches:
                    chunks = args.compile_chunk if device.type == "cpu" else [B]
                    chunks = list(dict.fromkeys(min(c, B) for c in chunks))
                    methods += [("compiled", c) for c in chunks]
                    if args.compile_default:
                        methods += [("compiled_default", c) for c in chunks]
                methods += [("jacfwd", None), ("jacrev", None)]
                if dname == "float64":
                    methods += [("pinocchio", None), ("id_pinocchio", None)]
                methods.append(("adam", None))
                here, fns = [], {}
                for method, chunk in methods:
                    row = {"robot": robot, "nv": model.nv, "dtype": dname, "batch": B,
                           "method": method, "device": str(device),
                           "quantity": "inverse_dynamics" if method.startswith("id_")
                           else "torque_jacobian"}
                    if chunk is not None:
                        row["chunk"] = chunk
                    status = "ok"
                    if method == "adam":
                        status = adam or "ok"
                    elif method in ("jacfwd", "jacrev"):
                        faster = min(func_ps, key=func_ps.get) if func_ps else None
                        est = func_ps.get(method, 0.0) * B * 1e-6
                        if B > FUNC_FULL_MAX and not args.func_all and (
                                dname != "float64" or method != faster):
                            status = (f"skipped: torch.func above batch {FUNC_FULL_MAX} runs "
                                      "only for the faster variant in float64 (--func-all)")
                        elif est > args.func_limit:
                            status = (f"skipped: estimated {est:.0f} s per call > "
                                      f"--func-limit {args.func_limit:.0f} s")
                    if status == "ok":
                        try:
                            fn = make_callable(method, model, pm, q, qd, qdd, compiled_cache,
                                               chunk or B, robot=robot)
                            if method.startswith("compiled"):   # compile, time warm calls
                                row["compile_s"], _ = first_call(fn, device)
                                row["max_abs_diff"] = compiled_difference(fn, model, q, qd,
                                                                          qdd)
                            fns[len(here)] = fn
                        except Exception as e:  # a failing method is a result too
                            status = f"failed: {type(e).__name__}: {str(e)[:300]}"
                    row["status"] = status
                    here.append(row)
                for i, t in time_points(fns, B, args.budget, device).items():
                    if isinstance(t, str):
                        here[i]["status"] = t
                    else:
                        here[i].update(t)
                for row in here:
                    method, status = row["method"], row["status"]
                    if status == "ok" and method in ("jacfwd", "jacrev"):
                        func_ps[method] = row["per_sample_us"]    # latest batch's cost
                    rows.append(row)
                    label = method if "chunk" not in row else f"{method}/{row['chunk']}"
                    if status == "ok":
                        print(f"{robot:14s} {dname:8s} B={B:5d} {label:13s} "
                              f"{row['per_sample_us']:12.2f} us/sample", flush=True)
                    else:
                        print(f"{robot:14s} {dname:8s} B={B:5d} {label:13s} {status}",
                              flush=True)
    return rows


# --- peak memory ----------------------------------------------------------------------------


def memory_probe(robot: str, method: str, dname: str, batches, device, threads: int) -> None:
    """(Subprocess entry) print one JSON line per batch: peak-memory growth in bytes."""
    set_threads(threads)
    base, pm = load_robot(robot)
    model = base.to(dtype=getattr(torch, dname), device=device)
    cuda = torch.device(device).type == "cuda"
    q, qd, qdd = random_state(model, (1,))
    make_callable(method, model, pm, q, qd, qdd, {})()     # one-time allocations first
    for B in sorted(batches):
        q, qd, qdd = random_state(model, (B,), seed=B)
        fn = make_callable(method, model, pm, q, qd, qdd, {})
        if cuda:
            torch.cuda.synchronize()
            torch.cuda.reset_peak_memory_stats()
            before = torch.cuda.memory_allocated()
            fn()
            torch.cuda.synchronize()
            peak = torch.cuda.max_memory_allocated() - before
            how = "torch.cuda.max_memory_allocated growth"
        elif _reset_peak_rss():
            before = _rss_kib("VmRSS")
            fn()
            peak = (_rss_kib("VmHWM") - before) * 1024
            how = "VmHWM - VmRSS before the call, peak reset by /proc/self/clear_refs"
        else:   # ru_maxrss: not reset by exec, batches run increasing
            before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
            fn()
            peak = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before) * 1024
            how = "ru_maxrss growth"
        print(json.dumps({"batch": B, "peak_bytes": peak, "how": how}), flush=True)


def _reset_peak_rss() -> bool:
    """Reset the process's peak RSS (Linux: write 5 to /proc/self/clear_refs)."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


def _rss_kib(field: str) -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1])
    raise KeyError(field)


def run_memory(args, device) -> list[dict]:
    rows = []
    methods = ["analytical", "jacfwd", "jacrev", "pinocchio", "id_torchcmtm", "id_pinocchio"]
    for robot in args.robots:
        for method in methods:
            batches = [b for b in args.memory_batches
                       if method not in ("jacfwd", "jacrev") or b <= FUNC_FULL_MAX]
            if not batches:
                continue
            cmd = [sys.executable, str(Path(__file__).resolve()), "--_memory-probe", robot,
                   method, "float64", *map(str, batches), "--device", str(device),
                   "--threads", str(args.threads)]
            p = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
            got = [json.loads(line) for line in p.stdout.splitlines() if line.startswith("{")]
            for r in got:
                rows.append({"robot": robot, "method": method, "dtype": "float64",
                             "batch": r["batch"], "peak_MiB": r["peak_bytes"] / 2**20,
                             "how": r["how"]})
                print(f"memory {robot:14s} {method:13s} B={r['batch']:5d} "
                      f"{r['peak_bytes'] / 2**20:9.1f} MiB", flush=True)
            if p.returncode != 0:
                rows.append({"robot": robot, "method": method, "dtype": "float64",
                             "status": f"failed: {p.stderr.strip().splitlines()[-1:]}"})
    return rows


# --- profile --------------------------------------------------------------------------------


def profile(robot: str, batches, device, threads: int) -> Path:
    """torch.profiler top ops of the analytical torque Jacobian (float64)."""
    from torch.profiler import ProfilerActivity
    from torch.profiler import profile as tprofile

    model, _ = load_robot(robot)
    model = model.to(device=device)
    acts = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA]
                                     if torch.device(device).type == "cuda" else [])
    meta = machine_info(device)
    lib = meta["torchcmtm"]
    text = [f"# {meta['date_utc']}, {meta['cpu_model']} ({meta['cpu_count']} cores), torch "
            f"{meta['torch_version']}, torchcmtm at {lib['git_head']} (uncommitted: "
            f"{lib['git_dirty_files'] + lib['bench_dirty_files'] or 'none'}), load average "
            f"{meta['loadavg_at_start'][0]:.1f} at start"]
    for B in batches:
        q, qd, qdd = random_state(model, (B,), seed=B)
        fn = functools.partial(torchcmtm.torque_jacobian, model, q, qd, qdd)
        t = time_points({"fn": fn}, B, 10.0, device)["fn"]
        n = max(1, min(50, math.ceil(0.5 / t["per_call_s"])))
        with tprofile(activities=acts) as prof:
            for _ in range(n):
                fn()
        table = prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=25)
        head = (f"== {robot}, batch {B}, float64, {threads} threads: "
                f"{t['per_call_s'] * 1e3:.3f} ms per call (median), profiled {n} calls ==")
        text += [head, table]
        print(head)
        print(table, flush=True)
    RESULTS.mkdir(parents=True, exist_ok=True)
    path = RESULTS / f"profile_{robot}_t{threads}.txt"
    path.write_text("\n".join(text) + "\n")
    return path


# --- summary and plot -----------------------------------------------------------------------


def summary(rows: list[dict]) -> list[dict]:
    """Per robot, dtype and batch: per-sample us of each method and the target ratios."""
    out = []
    keys = sorted({(r["robot"], r["dtype"], r["batch"]) for r in rows},
                  key=lambda k: (ROBOTS.index(k[0]) if k[0] in ROBOTS else 99, k[1], k[2]))
    for robot, dname, B in keys:
        here = [r for r in rows if (r["robot"], r["dtype"], r["batch"]) == (robot, dname, B)
                and r["status"] == "ok"]
        ok: dict[str, float] = {}
        for r in here:                     # compiled: the fastest of its chunk sizes
            ok[r["method"]] = min(ok.get(r["method"], math.inf), r["per_sample_us"])
        pin_us = ok.get("pinocchio") or next(
            (r["per_sample_us"] for r in rows if r["robot"] == robot and r["batch"] == B
             and r["method"] == "pinocchio" and r["status"] == "ok"), None)
        func = [ok[m] for m in ("jacfwd", "jacrev") if m in ok]
        s = {"robot": robot, "dtype": dname, "batch": B}
        if "compiled" in ok:
            s["compiled_chunk"] = next(r["chunk"] for r in here if r["method"] == "compiled"
                                       and r["per_sample_us"] == ok["compiled"])
        for m in ("analytical", "compiled", "compiled_default", "jacfwd", "jacrev", "pinocchio",
                  "id_torchcmtm", "id_pinocchio"):
            s[f"{m}_us"] = ok.get(m)
        if "compiled" in ok and "compiled_default" in ok:
            s["compiled_default/compiled"] = ok["compiled_default"] / ok["compiled"]
        a = ok.get("analytical")
        s["analytical/pinocchio(f64)"] = a / pin_us if a and pin_us else None
        s["compiled/pinocchio(f64)"] = ok["compiled"] / pin_us if "compiled" in ok and pin_us \
            else None
        s["func_best/analytical"] = min(func) / a if func and a else None
        s["func_best/compiled"] = min(func) / ok["compiled"] if func and "compiled" in ok \
            else None
        if ok.get("id_torchcmtm") and ok.get("id_pinocchio"):
            s["id_torchcmtm/id_pinocchio"] = ok["id_torchcmtm"] / ok["id_pinocchio"]
        out.append(s)
    return out


def plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    robots = [r for r in ROBOTS if any(x["robot"] == r for x in rows)]
    fig, axes = plt.subplots(1, len(robots), figsize=(4.2 * len(robots), 4.0), squeeze=False)
    styles = {"analytical": ("tab:blue", "o"), "compiled": ("tab:cyan", "D"),
              "compiled_default": ("tab:purple", "d"),
              "jacfwd": ("tab:orange", "s"), "jacrev": ("tab:red", "^"),
              "pinocchio": ("black", "x"), "id_torchcmtm": ("tab:green", "."),
              "id_pinocchio": ("gray", "+")}
    for ax, robot in zip(axes[0], robots):
        for dname, ls in (("float64", "-"), ("float32", ":")):
            for m, (c, mk) in styles.items():
                pts = sorted((r["batch"], r["per_sample_us"]) for r in rows
                             if r["robot"] == robot and r["dtype"] == dname
                             and r["method"] == m and r["status"] == "ok")
                if pts:
                    ax.loglog(*zip(*pts), ls, color=c, marker=mk,
                              label=f"{m} {dname}" if robot == robots[0] else None)
        ax.set_title(robot)
        ax.set_xlabel("batch size")
        ax.grid(True, which="both", alpha=0.3)
    axes[0][0].set_ylabel("time per sample [us] (median)")
    fig.legend(loc="lower center", ncol=5, fontsize=7)
    fig.tight_layout(rect=(0, 0.14, 1, 1))
    fig.savefig(path, dpi=110)
    plt.close(fig)


# --- main -----------------------------------------------------------------------------------


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--robots", nargs="+", default=None, choices=ROBOTS)
    ap.add_argument("--batches", type=int, nargs="+", default=None)
    ap.add_argument("--dtypes", nargs="+", default=None, choices=DTYPES)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--threads", type=int, default=2, help="torch.set_num_threads (2)")
    ap.add_argument("--quick", action="store_true", help="float64, batches 1 and 256, no "
                    "memory probe (< 2 min)")
    ap.add_argument("--compile", action="store_true", help="also time torch.compile")
    ap.add_argument("--compile-batches", type=int, nargs="+", default=[4096])
    ap.add_argument("--compile-chunk", type=int, nargs="+", default=[1024, 4096],
                    help="samples per compiled call on CPUs, each timed (divisors of the "
                         "batches; default 1024 4096)")
    ap.add_argument("--compile-default", action="store_true",
                    help="with --compile, also time inductor's default options on CPUs "
                         "(compiled_default; compiled uses torchcmtm.compile_options)")
    ap.add_argument("--func-all", action="store_true",
                    help=f"run both torch.func variants in every dtype above batch "
                         f"{FUNC_FULL_MAX}")
    ap.add_argument("--func-limit", type=float, default=90.0,
                    help="skip a torch.func call estimated to take longer (s, 90)")
    ap.add_argument("--budget", type=float, default=6.0,
                    help="rough seconds per timed point (6)")
    ap.add_argument("--memory-batches", type=int, nargs="+", default=[64, 1024, 4096])
    ap.add_argument("--no-memory", action="store_true")
    ap.add_argument("--memory-only", action="store_true",
                    help="only the peak-memory probes (results/throughput_memory*.json)")
    ap.add_argument("--profile", metavar="ROBOT", default=None,
                    help="only profile the analytical Jacobian of ROBOT at batches 1, 4096")
    ap.add_argument("--_memory-probe", nargs="+", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    device = torch.device(args.device)
    if args._memory_probe:
        robot, method, dname, *batches = args._memory_probe
        memory_probe(robot, method, dname, [int(b) for b in batches], device, args.threads)
        return
    threads = set_threads(args.threads)
    if args.profile:
        print(f"wrote {profile(args.profile, args.batches or (1, 4096), device, threads)}")
        return
    if args.quick:
        args.robots = args.robots or list(ROBOTS)
        args.batches = args.batches or [1, 256]
        args.dtypes = args.dtypes or ["float64"]
        args.no_memory = True
        args.budget = min(args.budget, 2.0)
        args.func_limit = min(args.func_limit, 8.0)
    args.robots = args.robots or list(ROBOTS)
    args.batches = args.batches or list(BATCHES)
    args.dtypes = args.dtypes or list(DTYPES)
    if args.compile:
        for name in ("cache_size_limit", "recompile_limit"):
            if hasattr(torch._dynamo.config, name):
                setattr(torch._dynamo.config, name, 256)
    meta = machine_info(device)
    meta.update(threads_requested=args.threads, threads=threads, robots=args.robots,
                batches=args.batches, dtypes=args.dtypes, budget_s=args.budget,
                what="seconds per sample = median seconds per call / batch, the repeats of "
                     "all methods at one (robot, dtype, batch) interleaved round by round; the "
                     "full torque Jacobian (dq, dqd, dqdd blocks) or the torques alone",
                torch_func_coordinates="tangent: q + T(q) dtheta (T = I for 1-DoF joints, "
                                       "blkdiag(R, J_r^-1) for the free root), qd, qdd",
                pinocchio_note="computeRNEADerivatives / rnea per sample in a Python loop, "
                               "float64 on the CPU whatever --device is")
    t0 = time.perf_counter()
    if args.memory_only:
        mem = run_memory(args, device)
        meta["memory_method"] = MEMORY_METHOD
        print_table(mem, ["robot", "method", "batch", "peak_MiB"],
                    title="peak memory growth (float64)")
        tag = None if device.type == "cpu" else device.type
        print(f"wrote {write_results(result_stem('throughput_memory', threads, tag), mem, meta)}")
        return
    if args.compile:
        meta["compile_options"] = torchcmtm.compile_options(device)
    meta["agreement_max_abs_diff"] = agree = {r: check_agreement(r, device) for r in args.robots}
    assert_agreement(agree)
    rows = run_timings(args, device)
    mem = [] if args.no_memory else run_memory(args, device)
    meta["memory"] = mem
    meta["memory_method"] = MEMORY_METHOD
    summ = summary(rows)
    meta["summary"] = summ
    meta["wall_s"] = time.perf_counter() - t0
    print()
    print_table(summ, ["robot", "dtype", "batch", "analytical_us", "compiled_us",
                       "compiled_chunk", "jacfwd_us",
                       "jacrev_us", "pinocchio_us", "analytical/pinocchio(f64)",
                       "compiled/pinocchio(f64)", "func_best/analytical", "func_best/compiled",
                       "compiled_default_us", "compiled_default/compiled"],
                title=f"torque Jacobian, us per sample (median), {threads} threads, {device}")
    print()
    print_table(summ, ["robot", "dtype", "batch", "id_torchcmtm_us", "id_pinocchio_us",
                       "id_torchcmtm/id_pinocchio"], title="inverse dynamics, us per sample")
    if mem:
        print()
        print_table(mem, ["robot", "method", "batch", "peak_MiB"],
                    title="peak memory growth (float64)")
    print()
    print("agreement with the analytical Jacobian (max abs diff):",
          json.dumps(meta["agreement_max_abs_diff"], indent=1))
    tag = "_".join(t for t in ("quick" if args.quick else "compile" if args.compile else "",
                               "" if device.type == "cpu" else device.type) if t) or None
    csv_path, json_path, png = save_results(result_stem("throughput", threads, tag), rows, meta,
                                            plot)
    print(f"\nwrote {csv_path}, {json_path}, {png} in {meta['wall_s']:.0f} s "
          f"(load average now {os.getloadavg()})")


if __name__ == "__main__":
    main()
