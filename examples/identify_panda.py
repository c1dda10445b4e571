"""Identify the Franka Panda's base inertial parameters from a simulated exciting trajectory.

Steps:

1. load ``panda.urdf`` from example-robot-data with :meth:`torchcmtm.Model.from_urdf` (the
   mimic finger joint is treated as an independent prismatic joint: 9 DoFs, 9 links);
2. an exciting trajectory per joint, a 5-harmonic Fourier series (Swevers et al.) scaled into
   the joint position and velocity limits, sampled at 100 Hz for one 10 s period;
3. "measured" torques ``tau = Y(q, qd, qdd) pi + e``: the regressor of
   :func:`torchcmtm.regressor.joint_torque_regressor` times the URDF's parameters, plus
   Gaussian noise ``e ~ N(0, sigma^2)`` on every joint;
4. base parameters by :func:`torchcmtm.regressor.base_columns`: the columns of the stacked
   regressor ``W`` that are linearly independent of the preceding ones (diagonal of the QR
   factor of W), ``W_d = W_b beta``, so the identifiable combinations are
   ``pi_b = pi[independent] + beta pi[dependent]``;
5. least squares ``pi_b = argmin |W_b pi_b - tau|``, compared with the true ``pi_b``, and the
   torque prediction on a second (validation) trajectory.

Writes ``metrics.json`` and ``identify_panda.png`` to ``--out`` (default out/identify_panda).
Run: ``python examples/identify_panda.py [--out DIR] [--sigma 0.1] [--seed 0]``.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import torch

from torchcmtm import Model, inverse_dynamics
from torchcmtm.regressor import base_columns, inertial_parameters, joint_torque_regressor

PARAM_NAMES = ("m", "mc_x", "mc_y", "mc_z", "I_xx", "I_xy", "I_yy", "I_xz", "I_yz", "I_zz")
SIGNIFICANT = 1e-2  # relative errors are reported for base parameters with |truth| >= this


def panda_urdf() -> Path:
    """``panda_description/urdf/panda.urdf`` of the installed example-robot-data."""
    for entry in sys.path:
        d = Path(entry) / "cmeel.prefix" / "share" / "example-robot-data" / "robots"
        if (d / "panda_description" / "urdf" / "panda.urdf").is_file():
            return d / "panda_description" / "urdf" / "panda.urdf"
    raise SystemExit("example-robot-data is not installed: pip install example-robot-data")


def load_panda() -> Model:
    """The URDF model; its warnings printed as notes."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        model = Model.from_urdf(panda_urdf())
    for w in caught:
        print(f"  note: {w.message}")
    return model


def fourier_trajectory(model: Model, seed: int, period: float = 10.0, harmonics: int = 5,
                       rate: float = 100.0, margin: float = 0.9):
    """q, qd, qdd (N, nv) of a random finite Fourier series inside the joint limits.

    ``s_i(t) = sum_l a_il / (w l) sin(w l t) - b_il / (w l) cos(w l t)`` with ``w = 2 pi /
    period``, centred and scaled so that the positions stay within ``margin`` of each
    joint's half range and the velocities within ``margin`` of its velocity limit.
    """
    g = np.random.default_rng(seed)
    t = np.arange(0.0, period, 1.0 / rate)
    w = 2 * math.pi / period
    lo, hi = model.q_lower.numpy(), model.q_upper.numpy()
    vmax = model.v_limit.numpy()
    l = np.arange(1, harmonics + 1)
    a, b = g.standard_normal((2, model.nv, harmonics))
    wl = w * l
    arg = np.outer(t, wl)                                          # (N, H)
    s = (np.sin(arg) @ (a / wl).T) - (np.cos(arg) @ (b / wl).T)    # (N, nv)
    sd = np.cos(arg) @ a.T + np.sin(arg) @ b.T
    sdd = -np.sin(arg) @ (a * wl).T + np.cos(arg) @ (b * wl).T
    s = s - s.mean(0)
    scale = np.minimum(margin * 0.5 * (hi - lo) / np.abs(s).max(0),
                       margin * vmax / np.abs(sd).max(0))
    q = 0.5 * (lo + hi) + scale * s
    return tuple(torch.tensor(x, dtype=torch.float64) for x in (q, scale * sd, scale * sdd))


def describe(model: Model, idx_b, idx_d, beta) -> list[str]:
    """A readable name of every base parameter, e.g. ``I_zz[panda_link1] + 1.0 I_yy[...]``."""
    def name(k):
        return f"{PARAM_NAMES[k % 10]}[{model.link_names[k // 10]}]"

    out = []
    for r, k in enumerate(idx_b):
        terms = [name(k)] + [f"{beta[r, c]:+.4g} {name(j)}" for c, j in enumerate(idx_d)
                             if beta[r, c] != 0.0]
        out.append(" ".join(terms) if len(terms) < 5 else " ".join(terms[:4]) + " ...")
    return out


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("out/identify_panda"))
    parser.add_argument("--sigma", type=float, default=0.1,
                        help="torque noise standard deviation [N m or N] (default 0.1)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    start = time.perf_counter()
    torch.manual_seed(args.seed)

    print("[1/5] loading panda.urdf")
    model = load_panda()
    pi_true = inertial_parameters(model)
    print(f"  {model}, {pi_true.numel()} inertial parameters")

    print("[2/5] exciting trajectory (5-harmonic Fourier series, 10 s at 100 Hz)")
    q, qd, qdd = fourier_trajectory(model, seed=args.seed)
    n = q.shape[0]

    print(f"[3/5] regressor of {n} samples and noisy torques (sigma = {args.sigma})")
    Y = joint_torque_regressor(model, q, qd, qdd)                     # (N, nv, 10 L)
    tau_true = inverse_dynamics(model, q, qd, qdd).tau
    gap = float((Y @ pi_true - tau_true).abs().max())
    print(f"  max |Y pi - inverse_dynamics| = {gap:.2e}")
    rng = np.random.default_rng(args.seed + 1)
    tau_meas = tau_true.numpy() + args.sigma * rng.standard_normal(tau_true.shape)
    W = Y.reshape(-1, Y.shape[-1]).numpy()
    print(f"  stacked regressor W: {W.shape[0]} x {W.shape[1]}")

    print("[4/5] base parameters and least squares")
    bp = base_columns(torch.from_numpy(W))
    idx_b, idx_d, beta = bp.independent.numpy(), bp.dependent.numpy(), bp.beta.numpy()
    Wb = W[:, idx_b]
    pib_true = bp.reduce(pi_true).numpy()
    pib_hat, *_ = np.linalg.lstsq(Wb, tau_meas.reshape(-1), rcond=None)
    cond = float(np.linalg.cond(Wb))
    std = args.sigma * np.sqrt(np.diag(np.linalg.inv(Wb.T @ Wb)))
    err = np.abs(pib_hat - pib_true)
    z = err / std
    significant = np.abs(pib_true) >= SIGNIFICANT
    rel = np.where(significant, err / np.where(significant, np.abs(pib_true), 1.0), np.nan)
    names = describe(model, idx_b, idx_d, beta)
    print(f"  {len(idx_b)} base parameters, cond(W_b) = {cond:.3g}")
    print(f"  {'base parameter':<58} {'truth':>11} {'estimate':>11} {'std':>9}"
          f" {'rel.err':>9} {'|err|/std':>9}")
    for k in range(len(idx_b)):
        r = f"{rel[k]:9.2e}" if significant[k] else f"{'-':>9}"
        print(f"  {names[k][:58]:<58} {pib_true[k]:11.4g} {pib_hat[k]:11.4g} {std[k]:9.2e}"
              f" {r} {z[k]:9.2f}")

    print("[5/5] validation on a second trajectory")
    qv, qdv, qddv = fourier_trajectory(model, seed=args.seed + 100)
    Yv = joint_torque_regressor(model, qv, qdv, qddv).numpy()[..., idx_b]
    tau_v = inverse_dynamics(model, qv, qdv, qddv).tau.numpy()
    pred_v = Yv @ pib_hat
    pred_train = (Wb @ pib_hat).reshape(tau_meas.shape)
    rms_fit = float(np.sqrt(np.mean((pred_train - tau_meas) ** 2)))
    rms_v = np.sqrt(np.mean((pred_v - tau_v) ** 2, axis=0))
    print(f"  torque RMS: fit residual {rms_fit:.4f} (noise sigma {args.sigma}),"
          f" validation error vs truth {float(np.sqrt(np.mean(rms_v ** 2))):.2e}")
    print("  validation RMS per joint: " + " ".join(f"{x:.1e}" for x in rms_v))

    args.out.mkdir(parents=True, exist_ok=True)
    metrics = {
        "robot": model.name, "nv": model.nv, "n_links": model.n_links,
        "n_parameters": int(pi_true.numel()), "n_base_parameters": int(len(idx_b)),
        "samples": int(n), "rate_hz": 100.0, "duration_s": 10.0, "sigma": args.sigma,
        "seed": args.seed, "cond_Wb": cond, "max_abs_Ypi_minus_id": gap,
        "base_parameters": [
            {"name": names[k], "truth": float(pib_true[k]), "estimate": float(pib_hat[k]),
             "std": float(std[k]), "abs_error_over_std": float(z[k]),
             "relative_error": float(rel[k]) if significant[k] else None}
            for k in range(len(idx_b))],
        "significant_threshold": SIGNIFICANT,
        "n_significant": int(significant.sum()),
        "relative_error_median_significant": float(np.nanmedian(rel)),
        "relative_error_max_significant": float(np.nanmax(rel)),
        "abs_error_over_std_max": float(z.max()),
        "within_3_std": int((z < 3).sum()),
        "torque_rms_fit_residual": rms_fit,
        "torque_rms_validation_per_joint": [float(x) for x in rms_v],
        "torque_rms_validation": float(np.sqrt(np.mean(rms_v ** 2))),
        "runtime_s": None,
    }
    _plot(args.out / "identify_panda.png", tau_v, pred_v, rel, z)
    metrics["runtime_s"] = round(time.perf_counter() - start, 2)
    (args.out / "metrics.json").write_text(json.dumps(metrics, indent=2))
    print(f"  {int(significant.sum())} base parameters with |truth| >= {SIGNIFICANT}: median"
          f" relative error {metrics['relative_error_median_significant']:.2e}, max"
          f" {metrics['relative_error_max_significant']:.2e}")
    print(f"  {metrics['within_3_std']}/{len(idx_b)} estimates within 3 standard deviations"
          f" of the truth (max |err|/std = {metrics['abs_error_over_std_max']:.2f})")
    print(f"wrote {args.out / 'metrics.json'} and {args.out / 'identify_panda.png'}"
          f" ({metrics['runtime_s']} s)")
    return metrics


def _plot(path: Path, tau_v, pred_v, rel, z) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = np.arange(tau_v.shape[0]) / 100.0
    fig, axes = plt.subplots(1, 3, figsize=(16, 4.5))
    for j in range(7):
        axes[0].plot(t, tau_v[:, j], lw=1.5, label=f"joint {j + 1}")
        axes[0].plot(t, pred_v[:, j], "k--", lw=0.8)
    axes[0].set(xlabel="t [s]", ylabel="torque [N m]",
                title="validation: truth (colour), identified (dashed)")
    axes[0].legend(fontsize=7, ncol=2)
    k = np.arange(len(z))
    ok = ~np.isnan(rel)
    axes[1].semilogy(k[ok], rel[ok], "o")
    axes[1].set(xlabel="base parameter", ylabel="|estimate - truth| / |truth|",
                title=f"relative errors (|truth| >= {SIGNIFICANT})")
    axes[2].bar(k, z)
    axes[2].axhline(3.0, color="r", ls="--", lw=1, label="3 std")
    axes[2].set(xlabel="base parameter", ylabel="|estimate - truth| / std",
                title="errors in units of the estimate's standard deviation")
    axes[2].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    main()
