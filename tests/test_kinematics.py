"""Forward kinematics (eqs. 40-48) against Pinocchio, pytorch-kinematics and time
derivatives of the pose; frame motion; batching, dtypes and argument checks."""

from __future__ import annotations

import functools
import math

import numpy as np
import pinocchio as pin
import pytest
import robots as rb
import torch

from torchcmtm import (
    JointType,
    Model,
    classical_acceleration,
    forward_kinematics,
    frame_motion,
    integrate,
    inverse_dynamics,
)
from torchcmtm.spatial import so3_exp, so3_log

F64 = torch.float64
ROBOTS = list(rb.ROBOT_FILES)
N_STATES = 3


def close(a, b, tol: float) -> None:
    err = rb.rel_err(a, b)
    assert err <= tol, f"relative error {err:.3e} > {tol:.1e}"


def check_fk(model, pm, q, qd, qdd, tol=1e-13):
    kin = forward_kinematics(model, q, qd, qdd)
    R, p, v, a = rb.pin_kinematics(pm, model, q, qd, qdd)
    close(kin.R, R, tol)
    close(kin.p, p, tol)
    close(kin.v, v, tol)
    close(kin.vd, a, tol)
    return kin


@pytest.mark.filterwarnings("ignore:URDF links without <inertial>", "ignore:mimic joints")
@pytest.mark.parametrize("source", ["pinocchio", "urdf"])
@pytest.mark.parametrize("name", ROBOTS)
def test_fk_matches_pinocchio(name, source):
    pm = rb.cached_pin_model(name)
    model = rb.torch_model(name) if source == "pinocchio" else Model.from_urdf(
        rb.urdf_path(name), floating_base=rb.is_floating(name))
    for seed in range(N_STATES):
        check_fk(model, pm, *rb.random_state(model, seed))


def test_fk_joint_quantities_match_pinocchio():
    """R_rel, p_rel = data.liMi; v_rel = K psi = data.v[i] - A^-1 v_parent (joint twist)."""
    model, pm, _ = rb.tree("floating_branched", seed=1)
    q, qd, qdd = rb.random_state(model, 2)
    kin = forward_kinematics(model, q, qd, qdd)
    data = pm.createData()
    pin.forwardKinematics(pm, data, rb.pin_config(model, q), rb.np64(qd), rb.np64(qdd))
    for i in range(1, pm.njoints):
        close(kin.R_rel[i - 1], np.array(data.liMi[i].rotation), 1e-14)
        close(kin.p_rel[i - 1], np.array(data.liMi[i].translation), 1e-14)
        close(kin.v_rel[i - 1], np.array(data.joints[i].v.vector), 1e-14)
    close(kin.a_rel.flatten(), model.K_full @ qdd, 0)


@pytest.mark.parametrize("name", list(rb.TREES))
def test_fk_random_trees_match_pinocchio(name):
    """Trees of every joint type, built with ModelBuilder and with Model.from_pinocchio."""
    for seed in range(2):
        built, pm, converted = rb.tree(name, seed)
        for model in (built, converted):
            check_fk(model, pm, *rb.random_state(model, 10 + seed))


def test_fk_tree_in_non_depth_first_order():
    """Model order only needs parents[i] < i (Pinocchio's FK works on such trees too)."""
    types = ["revolute", "spherical", "fixed", "prismatic", "continuous", "spherical", "revolute"]
    spec = rb.random_spec(types, [-1, 0, 1, 2, 1, 4, 3], seed=3, dfs=False)
    assert [j.parent for j in spec.joints] != sorted(j.parent for j in spec.joints)
    model, pm = rb.build_torch(spec), rb.build_pin(spec)
    check_fk(model, pm, *rb.random_state(model, 4))


@pytest.mark.parametrize("angle", [0.0, 1e-9, 1e-4])
def test_fk_spherical_near_identity(angle):
    model, pm, _ = rb.tree("serial_spherical", seed=5)
    q, qd, qdd = rb.random_state(model, 6)
    q = q / torch.linalg.norm(q.view(-1, 3), dim=-1).repeat_interleave(3) * angle \
        if angle > 0 else torch.zeros_like(q)
    check_fk(model, pm, q, qd, qdd)


# --- time derivatives of the pose ------------------------------------------------------------


def _stencil(f, h):
    """(f'(0), f''(0)) by 5-point central differences."""
    fm2, fm1, f0, fp1, fp2 = (f(k * h) for k in (-2, -1, 0, 1, 2))
    d1 = (fm2 - 8 * fm1 + 8 * fp1 - fp2) / (12 * h)
    d2 = (-fm2 + 16 * fm1 - 30 * f0 + 16 * fp1 - fp2) / (12 * h**2)
    return d1, d2


@pytest.mark.parametrize("name", ["serial_spherical", "floating_serial"])
def test_velocity_and_acceleration_are_time_derivatives_of_the_pose(name):
    """v, vd of every link equal d/dt of its pose along the joint trajectory with
    body rates psi, psidot: R_i(t) = R_i exp(psi t + psidot t^2/2) (spherical, free root),
    p(t) = p + R (c1 t + c2 t^2/2) with c1 = v_lin, c2 = vd_lin + w x v_lin (free root),
    q + qd t + qdd t^2/2 otherwise.

    Link motion from the poses: v_lin = d/dt R0^T (p(t) - p0), w = d/dt log(R0^T R(t)),
    vd_lin = d2/dt2 R0^T (p - p0) - w x v_lin, vd_ang = d2/dt2 log(R0^T R(t)).
    5-point stencils, h = 5e-4 for v (accuracy ~1e-12) and 2e-3 for vd (~1e-10).
    """
    model, _, _ = rb.tree(name, seed=7)
    q, qd, qdd = rb.random_state(model, 8, max_angle=2.5)

    def q_of(t):
        parts = []
        for i, jt in enumerate(model.joint_types):
            s = slice(model.v_start[i], model.v_start[i] + model.link_nv[i])
            qi, wi, ai = q[s], qd[s], qdd[s]
            if jt == JointType.SPHERICAL:
                parts.append(so3_log(so3_exp(qi) @ so3_exp(wi * t + ai * t**2 / 2)))
            elif jt == JointType.FREE:
                R0 = so3_exp(qi[3:])
                c2 = ai[:3] + torch.linalg.cross(wi[3:], wi[:3])
                parts.append(qi[:3] + R0 @ (wi[:3] * t + c2 * t**2 / 2))
                parts.append(so3_log(R0 @ so3_exp(wi[3:] * t + ai[3:] * t**2 / 2)))
            else:
                parts.append(qi + wi * t + ai * t**2 / 2)
        return torch.cat(parts)

    kin = forward_kinematics(model, q, qd, qdd)
    R0, p0 = kin.R, kin.p

    def pose_error(t):
        k = forward_kinematics(model, q_of(t))
        dp = (R0.mT @ (k.p - p0)[..., None])[..., 0]
        return torch.cat((dp, so3_log(R0.mT @ k.R)), dim=-1)

    d1 = _stencil(pose_error, 5e-4)[0]
    d2 = _stencil(pose_error, 2e-3)[1]
    close(kin.v, d1, 1e-11)
    w = d1[..., 3:]
    vd_ref = torch.cat((d2[..., :3] - torch.linalg.cross(w, d1[..., :3]), d2[..., 3:]), -1)
    close(kin.vd, vd_ref, 1e-8)


# --- pytorch-kinematics --------------------------------------------------------------------


def _named_poses(model, kin, names):
    """World poses of links or named frames, as (R (n,3,3), p (n,3))."""
    links = [n for n in names if n in model.link_names]
    frames = [n for n in names if n not in model.link_names]
    out = {}
    for n in links:
        i = model.link_names.index(n)
        out[n] = (kin.R[i], kin.p[i])
    if frames:
        fm = frame_motion(model, kin, frames)
        for k, n in enumerate(frames):
            out[n] = (fm.R[k], fm.p[k])
    return out


@pytest.mark.parametrize("name", ["ur5", "panda"])
def test_fk_matches_pytorch_kinematics(name):
    """pytorch-kinematics' chain tensors are float32: compare at 1e-5 (absolute, metres)."""
    pk = pytest.importorskip("pytorch_kinematics")
    chain = pk.build_chain_from_urdf(rb.urdf_path(name).read_bytes())
    model = rb.torch_model(name)
    assert list(chain.get_joint_parameter_names()) == list(model.joint_names)
    for seed in range(N_STATES):
        q = rb.random_state(model, seed)[0]
        if name == "panda":  # keep the fingers equal (one of them mimics the other)
            q[8] = q[7] = 0.02 * (seed + 1)
        ret = chain.forward_kinematics(q.float())
        kin = forward_kinematics(model, q)
        common = [n for n in ret if n in model.link_names or n in model.frames]
        assert len(common) >= model.n_links + 2
        ours = _named_poses(model, kin, common)
        for n in common:
            T = ret[n].get_matrix()[0].double()
            R, p = ours[n]
            assert float((T[:3, :3] - R).abs().max()) < 1e-5, n
            assert float((T[:3, 3] - p).abs().max()) < 1e-5, n


# --- named frames --------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["panda", "talos_reduced", "tree"])
def test_frame_motion_matches_pinocchio(name):
    """Placement (updateFramePlacements), LOCAL frame velocity and acceleration."""
    if name == "tree":
        _, pm, model = rb.tree("branched_mixed", seed=9)
    else:
        pm, model = rb.cached_pin_model(name), rb.torch_model(name)
    names = list(model.frames)
    assert len(names) >= 5
    q, qd, qdd = rb.random_state(model, 10)
    fm = frame_motion(model, forward_kinematics(model, q, qd, qdd), names)
    data = pm.createData()
    pin.forwardKinematics(pm, data, rb.pin_config(model, q), rb.np64(qd), rb.np64(qdd))
    pin.updateFramePlacements(pm, data)
    for k, n in enumerate(names):
        fid = pm.getFrameId(n)
        close(fm.R[k], np.array(data.oMf[fid].rotation), 1e-13)
        close(fm.p[k], np.array(data.oMf[fid].translation), 1e-13)
        close(fm.v[k], np.array(pin.getFrameVelocity(pm, data, fid, pin.LOCAL).vector), 1e-13)
        close(fm.vd[k], np.array(pin.getFrameAcceleration(pm, data, fid, pin.LOCAL).vector),
              1e-13)
        close(classical_acceleration(fm.v[k], fm.vd[k]), np.array(
            pin.getFrameClassicalAcceleration(pm, data, fid, pin.LOCAL).vector), 1e-13)


@pytest.mark.parametrize("name", ["solo12", "tree"])
def test_classical_acceleration_is_the_second_derivative_of_the_position(name):
    """``R [a + w x u]`` is ``p''`` along ``q(t) = q (+) (t qd + t^2/2 qdd)`` (forward-mode AD
    twice in t; a free root and spherical joints included), and with the kinematics of the
    inverse dynamics the first half is ``R^T (p'' - g)``, an accelerometer's reading."""
    model = rb.torch_model(name) if name != "tree" else rb.tree("branched_mixed", seed=9)[2]
    names = [n for n, f in model.frames.items() if f.link >= 0]
    q, qd, qdd = rb.random_state(model, 13)

    def position(t):
        qt = integrate(model, q, t * qd + 0.5 * t * t * qdd)
        return frame_motion(model, forward_kinematics(model, qt), names).p

    t0 = torch.zeros((), dtype=F64)
    p_dd = torch.func.jacfwd(torch.func.jacfwd(position))(t0)
    fm = frame_motion(model, forward_kinematics(model, q, qd, qdd), names)
    a = classical_acceleration(fm.v, fm.vd)
    close((fm.R @ a[..., :3, None])[..., 0], p_dd, 1e-12)
    close(a[..., 3:], fm.vd[..., 3:], 0)
    g = torch.tensor([0.3, -0.2, -9.81], dtype=F64)
    dyn = frame_motion(model, inverse_dynamics(model, q, qd, qdd, gravity=g).kin, names)
    close(classical_acceleration(dyn.v, dyn.vd)[..., :3],
          (fm.R.transpose(-1, -2) @ (p_dd - g)[..., None])[..., 0], 1e-12)


def test_classical_acceleration_batches_and_refuses_bad_input():
    v = torch.randn(4, 1, 6, dtype=F64)
    vd = torch.randn(3, 6, dtype=F64)
    out = classical_acceleration(v, vd)
    assert out.shape == (4, 3, 6)
    close(out[2, 1], classical_acceleration(v[2, 0], vd[1]), 0)
    close(out[2, 1, :3], vd[1, :3] + torch.linalg.cross(v[2, 0, 3:], v[2, 0, :3]), 1e-15)
    with pytest.raises(ValueError, match=r"vd must have shape \(\*, 6\), got \(3, 3\)"):
        classical_acceleration(v, vd[:, :3])
    with pytest.raises(TypeError, match="v must be a floating-point tensor"):
        classical_acceleration([0.0] * 6, vd)
    with pytest.raises(TypeError, match="one dtype"):
        classical_acceleration(v.float(), vd)
    with pytest.raises(ValueError, match=r"v of shape \(4, 1, 6\) and vd of shape \(2, 2, 6\) "
                                         "do not broadcast"):
        classical_acceleration(v, torch.zeros(2, 2, 6, dtype=F64))


def test_frame_motion_builder_frames_and_world_frames():
    """ModelBuilder frames (incl. on the fixed root, i.e. the world) against Pinocchio."""
    built, pm, _ = rb.tree("branched_mixed", seed=11)
    names = list(built.frames)
    assert built.frames["base"].link == -1
    q, qd, qdd = rb.random_state(built, 12)
    fm = frame_motion(built, forward_kinematics(built, q, qd, qdd), names)
    data = pm.createData()
    pin.forwardKinematics(pm, data, rb.pin_config(built, q), rb.np64(qd), rb.np64(qdd))
    pin.updateFramePlacements(pm, data)
    for k, n in enumerate(names):
        fid = pm.getFrameId(n) if n != "base" else None
        if fid is None:  # the root link is the world frame, at rest
            close(fm.R[k], torch.eye(3, dtype=F64), 0)
            close(torch.cat((fm.p[k], fm.v[k], fm.vd[k])), torch.zeros(15, dtype=F64), 0)
            continue
        close(fm.R[k], np.array(data.oMf[fid].rotation), 1e-13)
        close(fm.p[k], np.array(data.oMf[fid].translation), 1e-13)
        close(fm.v[k], np.array(pin.getFrameVelocity(pm, data, fid, pin.LOCAL).vector), 1e-13)


def test_frame_motion_unknown_frame():
    model = rb.torch_model("ur5")
    kin = forward_kinematics(model, torch.zeros(6, dtype=F64))
    with pytest.raises(KeyError, match="no_such_frame"):
        frame_motion(model, kin, ["tool0", "no_such_frame"])


# --- batching, dtypes, inputs -------------------------------------------------------------


@pytest.mark.parametrize("batch", [(), (5,), (3, 4)])
def test_batch_shapes_equal_looping(batch):
    _, _, model = rb.tree("floating_branched", seed=13)
    q, qd, qdd = rb.random_state(model, 14, batch=batch)
    kin = forward_kinematics(model, q, qd, qdd)
    names = list(model.frames)[:4]
    fm = frame_motion(model, kin, names)
    L = model.n_links
    assert kin.R.shape == batch + (L, 3, 3) and kin.p.shape == batch + (L, 3)
    assert kin.v.shape == kin.vd.shape == kin.v_rel.shape == batch + (L, 6)
    assert fm.R.shape == batch + (4, 3, 3) and fm.v.shape == batch + (4, 6)
    flat = [x.reshape((-1,) + x.shape[len(batch):]) for x in (q, qd, qdd)]
    outs = [x.reshape((-1,) + x.shape[len(batch):]) for x in (*kin, *fm)]
    for k in range(flat[0].shape[0]):
        one = forward_kinematics(model, flat[0][k], flat[1][k], flat[2][k])
        for got, ref in zip(outs, (*one, *frame_motion(model, one, names))):
            close(got[k], ref, 1e-15)


def test_broadcasting_and_defaults():
    model = rb.torch_model("solo12")
    q, qd, qdd = rb.random_state(model, 15, batch=(4,))
    kin = forward_kinematics(model, q, qd[0], qdd[0])
    ref = forward_kinematics(model, q, qd[0].expand(4, -1), qdd[0].expand(4, -1))
    for a, b in zip(kin, ref):
        close(a, b, 0)
    kin0 = forward_kinematics(model, q)
    ref0 = forward_kinematics(model, q, torch.zeros_like(q), torch.zeros_like(q))
    for a, b in zip(kin0, ref0):
        close(a, b, 0)


def test_float32_agrees_with_float64():
    """float32 FK: poses and velocities within 1e-5 relative of float64."""
    model = rb.torch_model("talos_reduced")
    m32 = model.to(torch.float32)
    for seed in range(2):
        q, qd, qdd = rb.random_state(model, seed)
        k64 = forward_kinematics(model, q, qd, qdd)
        k32 = forward_kinematics(m32, q.float(), qd.float(), qdd.float())
        assert k32.R.dtype == torch.float32
        for a, b in zip(k32[:4], k64[:4]):
            close(a, b, 1e-5)


def test_inputs_are_not_mutated():
    model = rb.torch_model("solo12")
    q, qd, qdd = rb.random_state(model, 16, batch=(2,))
    copies = [x.clone() for x in (q, qd, qdd)]
    kin = forward_kinematics(model, q, qd, qdd)
    frame_motion(model, kin, list(model.frames)[:3])
    for x, c in zip((q, qd, qdd), copies):
        assert torch.equal(x, c)
    params = {k: v.clone() for k, v in model.parameters().items()}
    for k, v in model.parameters().items():
        assert torch.equal(v, params[k])


def test_gradients_flow_to_inputs_and_parameters():
    """Gradients of a weighted sum of the kinematics w.r.t. the state and the joint offsets
    equal central differences along random directions."""
    model = rb.torch_model("ur5")
    state = rb.random_state(model, 17)
    gen = torch.Generator().manual_seed(18)
    kin0 = forward_kinematics(model, *state)
    w = [torch.randn(x.shape, generator=gen, dtype=torch.float64) for x in
         (kin0.R, kin0.p, kin0.v, kin0.vd)]

    def total(q, qd, qdd, p_off):
        kin = forward_kinematics(model.replace(p_off=p_off), q, qd, qdd)
        return sum((a * b).sum() for a, b in zip(w, (kin.R, kin.p, kin.v, kin.vd)))

    x0 = [*state, model.p_off]
    x = [t.clone().requires_grad_() for t in x0]
    grads = torch.autograd.grad(total(*x), x)
    for i, g in enumerate(grads):
        d = torch.randn(x0[i].shape, generator=gen, dtype=torch.float64)
        plus, minus = ([t + s * 1e-6 * d if k == i else t for k, t in enumerate(x0)]
                       for s in (1, -1))
        fd = (total(*plus) - total(*minus)) / 2e-6
        assert abs(float((g * d).sum() - fd)) <= 1e-7 * max(1.0, abs(float(fd)))


def test_tree_sums_under_vmap_match_the_ancestor_table():
    """Under torch.func transforms the tree sums take their out-of-place branch; it equals
    the definitions with the model's ancestor table, as the in-place branch does."""
    from torchcmtm.kinematics import ancestor_sum, subtree_sum

    model = rb.tree("floating_branched")[0]
    L = model.n_links
    x = torch.randn(3, L, 7, generator=torch.Generator().manual_seed(5), dtype=torch.float64)
    anc = model.ancestors.to(torch.float64)                        # anc[j, k]: k in P^(j)
    for fn, table in ((lambda y: subtree_sum(model, y, -2), anc.T),
                      (lambda y: ancestor_sum(model, y, -2), anc - torch.eye(L)),
                      (lambda y: ancestor_sum(model, y, -2, inclusive=True), anc)):
        want = torch.einsum("jk,bkf->bjf", table.to(torch.float64), x)
        assert rb.rel_err(torch.func.vmap(fn)(x), want) <= 1e-15
        assert rb.rel_err(fn(x), want) <= 1e-15


BAD_INPUTS = {
    "q_last_dim": (lambda m, q: forward_kinematics(m, q[..., :-1]), ValueError, r"\bq must"),
    "qd_last_dim": (lambda m, q: forward_kinematics(m, q, q[..., :-1]), ValueError,
                    r"\bqd must"),
    "qdd_last_dim": (lambda m, q: forward_kinematics(m, q, q, q[..., :-2]), ValueError,
                     r"\bqdd must"),
    "q_scalar": (lambda m, q: forward_kinematics(m, q[0]), ValueError, r"\bq must"),
    "int_dtype": (lambda m, q: forward_kinematics(m, q.long()), TypeError, r"\bq has dtype"),
    "float32_q": (lambda m, q: forward_kinematics(m, q.float()), TypeError, r"\bq has dtype"),
    "qd_dtype": (lambda m, q: forward_kinematics(m, q, q.float()), TypeError, r"\bqd has dtype"),
    "not_a_tensor": (lambda m, q: forward_kinematics(m, q.tolist()), TypeError,
                     r"\bq must be a torch.Tensor"),
    "batch_mismatch": (lambda m, q: forward_kinematics(m, q.expand(3, -1), q.expand(2, -1)),
                       ValueError, "do not broadcast"),
}


@pytest.mark.parametrize("case", list(BAD_INPUTS))
def test_bad_inputs_raise(case):
    fn, exc, match = BAD_INPUTS[case]
    model = rb.torch_model("ur5")
    with pytest.raises(exc, match=match):
        fn(model, torch.zeros(model.nq, dtype=F64))


def test_large_rotation_vectors_are_periodic():
    """A spherical rotation vector and its 2 pi-shifted twin give the same pose."""
    model, pm, _ = rb.tree("serial_spherical", seed=18)
    q, qd, qdd = rb.random_state(model, 19)
    r = q.view(-1, 3)
    n = torch.linalg.norm(r, dim=-1, keepdim=True)
    q2 = (r - 2 * math.pi * r / n).flatten()
    k1, k2 = forward_kinematics(model, q), forward_kinematics(model, q2)
    close(k1.R, k2.R, 1e-14)
    close(k1.p, k2.p, 1e-14)


@pytest.mark.parametrize("name", ["serial_revolute", "serial_spherical", "branched_mixed",
                                  "floating_branched"])
def test_subtree_and_ancestor_sums_match_the_ancestor_table(name):
    """The level-wise subtree and ancestor sums equal their definitions (eq. 33)."""
    from torchcmtm.kinematics import ancestor_sum, subtree_sum

    model = rb.tree(name)[0]
    L = model.n_links
    g = torch.Generator().manual_seed(5)
    x = torch.randn(3, L, 7, dtype=torch.float64, generator=g)
    anc = model.ancestors.to(torch.float64)               # anc[j, k]: k in P^(j)
    strict = anc - torch.eye(L, dtype=torch.float64)
    want = torch.einsum("kj,bkf->bjf", anc, x)            # sum over the subtree of j
    want_anc = torch.einsum("jk,bkf->bjf", strict, x)     # sum over strict ancestors
    want_path = torch.einsum("jk,bkf->bjf", anc, x)       # ... and the link itself
    assert torch.allclose(subtree_sum(model, x, -2), want, rtol=0, atol=1e-14)
    assert torch.allclose(ancestor_sum(model, x, -2), want_anc, rtol=0, atol=1e-14)
    assert torch.allclose(ancestor_sum(model, x, -2, inclusive=True), want_path, rtol=0,
                          atol=1e-14)
    # links along another dimension; the input is not modified
    xt = x.movedim(1, -1)
    copy = xt.clone()
    assert torch.allclose(subtree_sum(model, xt, -1), want.movedim(1, -1), rtol=0, atol=1e-14)
    assert torch.allclose(ancestor_sum(model, xt, -1), want_anc.movedim(1, -1), rtol=0,
                          atol=1e-14)
    assert torch.equal(xt, copy)
    assert torch.allclose(ancestor_sum(model, xt, -1), want_anc.movedim(1, -1), rtol=0,
                          atol=1e-14)


@pytest.mark.parametrize("name", ["serial_revolute", "branched_mixed", "floating_branched"])
def test_compiled_subtree_and_ancestor_sums_equal_the_level_sums(name):
    """Under torch.compile the sums are one per link (``_per_link_sums``) instead of
    level-wise ``index_add_``; both give the same values, along any dimension."""
    from torchcmtm.kinematics import ancestor_sum, subtree_sum

    model = rb.tree(name)[0]
    x = torch.randn(3, 5, model.n_links, dtype=torch.float64,
                    generator=torch.Generator().manual_seed(6))
    torch._dynamo.reset()
    sums = (functools.partial(subtree_sum, model), functools.partial(ancestor_sum, model),
            functools.partial(ancestor_sum, model, inclusive=True))
    for dim, xx in ((-1, x), (-2, x.movedim(-1, -2))):
        for fn in sums:
            compiled = torch.compile(fn, backend="aot_eager", fullgraph=True)
            assert torch.allclose(compiled(xx, dim=dim), fn(xx, dim=dim), rtol=0, atol=1e-14)


@pytest.mark.parametrize("name", ["serial_spherical", "branched_mixed", "floating_branched"])
def test_world_motion_equals_the_local_kinematics_seen_from_the_world(name):
    """world_motion's path sums equal A_j applied to the local recursion's twists (eqs. 46,
    48), with a base acceleration, on trees with spherical and free joints; world_motion
    takes positions and twists about the first link's origin."""
    from torchcmtm.kinematics import base_acceleration, kinematics, world_motion
    from torchcmtm.spatial import A_vec

    model = rb.tree(name)[0]
    q, qd, qdd = rb.random_state(model, 6, batch=(4,))
    g = base_acceleration(model, (0.4, -0.3, -9.81))
    kin, wm = kinematics(model, q, qd, qdd, g), world_motion(model, q, qd, qdd, g)
    close(wm.R, kin.R, 1e-15)
    p = kin.p - kin.p[..., :1, :]
    close(wm.p, p, 1e-15)
    for got, local in ((wm.nu, kin.v), (wm.alpha, kin.vd), (wm.sigma, kin.v_rel),
                       (wm.varsigma, kin.a_rel)):
        close(got, A_vec(kin.R, p, local), 1e-13)
