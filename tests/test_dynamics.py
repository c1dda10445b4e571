"""Inverse dynamics (eqs. 13, 38, 39) against pinocchio.rnea, with gravity and external
wrenches; the recursion's definitions; batching, dtypes and argument checks."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest
import robots as rb
import torch

from torchcmtm import Model, frame_motion, inverse_dynamics
from torchcmtm.spatial import A_matrix, motion_cross

F64 = torch.float64
ROBOTS = list(rb.ROBOT_FILES)


def close(a, b, tol: float) -> None:
    err = rb.rel_err(a, b)
    assert err <= tol, f"relative error {err:.3e} > {tol:.1e}"


def wrenches(model, seed: int, batch=()) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return 10 * torch.randn(batch + (model.n_links, 6), generator=g, dtype=F64)


def check_rnea(model, pm, seed, with_fext, tol=1e-13):
    q, qd, qdd = rb.random_state(model, seed)
    f = wrenches(model, seed) if with_fext else None
    dyn = inverse_dynamics(model, q, qd, qdd, f_ext=f)
    tau, fj = rb.pin_rnea(pm, model, q, qd, qdd, f)
    close(dyn.tau, tau, tol)
    close(dyn.f_joint, fj, tol)
    return dyn


@pytest.mark.filterwarnings("ignore:URDF links without <inertial>", "ignore:mimic joints")
@pytest.mark.parametrize("with_fext", [False, True], ids=["no_fext", "fext"])
@pytest.mark.parametrize("source", ["pinocchio", "urdf"])
@pytest.mark.parametrize("name", ROBOTS)
def test_rnea_matches_pinocchio(name, source, with_fext):
    pm = rb.cached_pin_model(name)
    model = rb.torch_model(name) if source == "pinocchio" else Model.from_urdf(
        rb.urdf_path(name), floating_base=rb.is_floating(name))
    for seed in range(3):
        check_rnea(model, pm, seed, with_fext)


@pytest.mark.parametrize("name", list(rb.TREES))
def test_rnea_random_trees_match_pinocchio(name):
    for seed in range(2):
        built, pm, converted = rb.tree(name, seed)
        for model in (built, converted):
            check_rnea(model, pm, 20 + seed, with_fext=True)


def test_rnea_tree_in_non_depth_first_order():
    types = ["revolute", "spherical", "fixed", "prismatic", "continuous", "spherical", "revolute"]
    spec = rb.random_spec(types, [-1, 0, 1, 2, 1, 4, 3], seed=3, floating=True, dfs=False)
    check_rnea(rb.build_torch(spec), rb.build_pin(spec), 4, with_fext=True)


def test_fext_changes_the_torques():
    model, pm = rb.torch_model("solo12"), rb.cached_pin_model("solo12")
    a = check_rnea(model, pm, 5, with_fext=False)
    b = check_rnea(model, pm, 5, with_fext=True)
    assert rb.rel_err(a.tau, b.tau) > 1e-2


@pytest.mark.parametrize("gravity", [None, (0.3, -1.2, -9.0)], ids=["none", "tilted"])
def test_gravity_argument(gravity):
    model = rb.torch_model("talos_reduced")
    pm = pin.Model(rb.cached_pin_model("talos_reduced"))
    pm.gravity = pin.Motion(np.concatenate((np.zeros(3) if gravity is None else gravity,
                                            np.zeros(3))))
    q, qd, qdd = rb.random_state(model, 6)
    dyn = inverse_dynamics(model, q, qd, qdd, gravity=gravity)
    tau, fj = rb.pin_rnea(pm, model, q, qd, qdd)
    close(dyn.tau, tau, 1e-13)
    close(dyn.f_joint, fj, 1e-13)


def test_batched_gravity():
    model = rb.torch_model("ur5")
    q, qd, qdd = rb.random_state(model, 7)
    g = torch.tensor([[0.0, 0.0, -9.81], [1.0, 2.0, 3.0]], dtype=F64)
    tau = inverse_dynamics(model, q, qd, qdd, gravity=g).tau
    assert tau.shape == (2, model.nv)
    for k in range(2):
        close(tau[k], inverse_dynamics(model, q, qd, qdd, gravity=g[k]).tau, 1e-15)
    # the kinematics carry the batch gravity adds, (*B, L, ...) as documented
    kin, L = inverse_dynamics(model, q, qd, qdd, gravity=g).kin, model.n_links
    assert kin.R.shape == kin.R_rel.shape == (2, L, 3, 3)
    assert kin.p.shape == kin.p_rel.shape == (2, L, 3)
    assert kin.v.shape == kin.vd.shape == (2, L, 6)
    frame = sorted(model.frames)[0]
    fm = frame_motion(model, kin, frame)
    for k in range(2):
        one = inverse_dynamics(model, q, qd, qdd, gravity=g[k]).kin
        close(fm.vd[k], frame_motion(model, one, frame).vd, 1e-15)


def test_kinematics_of_the_dynamics_include_gravity():
    """dyn.kin.vd is Pinocchio's data.a_gf after rnea (gravity as base acceleration)."""
    model, pm = rb.torch_model("solo12"), rb.cached_pin_model("solo12")
    q, qd, qdd = rb.random_state(model, 8)
    dyn = inverse_dynamics(model, q, qd, qdd)
    data = pm.createData()
    pin.rnea(pm, data, rb.pin_config(model, q), rb.np64(qd), rb.np64(qdd))
    a = np.stack([np.array(data.a_gf[i].vector) for i in range(1, pm.njoints)])
    close(dyn.kin.vd, a, 1e-13)
    close(dyn.kin.v, np.stack([np.array(data.v[i].vector) for i in range(1, pm.njoints)]),
          1e-13)


def test_recursion_definitions():
    """f_link = M vd - [v .]^T M v - f_ext (eq. 13); f_joint = f_link + children's joint
    wrenches mapped with A^-T (eq. 38); tau = K^T f_joint (eq. 39); dense algebra."""
    _, _, model = rb.tree("floating_branched", seed=9)
    q, qd, qdd = rb.random_state(model, 10)
    f = wrenches(model, 11)
    dyn = inverse_dynamics(model, q, qd, qdd, f_ext=f)
    kin, M = dyn.kin, model.M()
    f_link = (M @ kin.vd[..., None])[..., 0] - (motion_cross(kin.v).mT @ (
        M @ kin.v[..., None]))[..., 0] - f
    close(dyn.f_link, f_link, 1e-14)
    f_joint = f_link.clone()
    for j in reversed(range(model.n_links)):
        par = model.parents[j]
        if par >= 0:
            Ainv = torch.linalg.inv(A_matrix(kin.R_rel[j], kin.p_rel[j]))
            f_joint[par] = f_joint[par] + Ainv.mT @ f_joint[j]
    close(dyn.f_joint, f_joint, 1e-14)
    close(dyn.tau, f_joint.flatten() @ model.K_full, 1e-14)


def test_mass_matrix_from_inverse_dynamics_equals_crba():
    model, pm = rb.torch_model("talos_reduced"), rb.cached_pin_model("talos_reduced")
    q = rb.random_state(model, 12)[0]
    eye = torch.eye(model.nv, dtype=F64)
    M = inverse_dynamics(model, q.expand(model.nv, -1), None, eye, gravity=None).tau
    data = pm.createData()
    Mp = pin.crba(pm, data, rb.pin_config(model, q))
    Mp = np.triu(Mp) + np.triu(Mp, 1).T
    close(M, Mp, 1e-13)
    close(M, M.T, 1e-14)


def test_single_free_body_newton_euler():
    """One free body: f = [R^T m cddot; R^T (n about the frame origin)] (eq. 12 corrected,
    eq. 13), from the world-frame Newton-Euler equations of its centre of mass."""
    _, _, model = rb.tree("floating_serial", seed=13)
    keep = torch.zeros(model.n_links, dtype=F64)
    keep[0] = 1  # only the root body keeps its inertia
    body = model.replace(mass=model.mass * keep, inertia=model.inertia * keep[:, None, None])
    q, qd, qdd = rb.random_state(model, 14)
    dyn = inverse_dynamics(body, q, qd, qdd, gravity=None)
    v, w = qd[:3], qd[3:6]  # local twist of the root
    vdot, wdot = qdd[:3], qdd[3:6]
    m, c, Ic = body.mass[0], body.com[0], body.inertia[0]
    cross = torch.linalg.cross
    # classical acceleration of the centre of mass, in the body frame
    a_c = vdot + cross(w, v) + cross(wdot, c) + cross(w, cross(w, c))
    F = m * a_c
    n = Ic @ wdot + cross(w, Ic @ w) + cross(c, F)  # moment about the frame origin
    close(dyn.tau[:6], torch.cat((F, n)), 1e-14)
    close(dyn.f_joint[0], torch.cat((F, n)), 1e-14)


# --- batching, dtypes, inputs -------------------------------------------------------------


@pytest.mark.parametrize("batch", [(), (5,), (3, 4)])
def test_batch_shapes_equal_looping(batch):
    _, _, model = rb.tree("floating_branched", seed=15)
    q, qd, qdd = rb.random_state(model, 16, batch=batch)
    f = wrenches(model, 17, batch)
    dyn = inverse_dynamics(model, q, qd, qdd, f_ext=f)
    assert dyn.tau.shape == batch + (model.nv,)
    assert dyn.f_joint.shape == dyn.f_link.shape == batch + (model.n_links, 6)
    n = int(np.prod(batch)) if batch else 1
    flat = [x.reshape((n,) + x.shape[len(batch):]) for x in (q, qd, qdd, f)]
    outs = [x.reshape((n,) + x.shape[len(batch):]) for x in dyn[:3]]
    for k in range(n):
        one = inverse_dynamics(model, *(x[k] for x in flat[:3]), f_ext=flat[3][k])
        for got, ref in zip(outs, one[:3]):
            close(got[k], ref, 1e-15)


def test_f_ext_broadcasts_over_the_batch():
    model = rb.torch_model("solo12")
    q, qd, qdd = rb.random_state(model, 18, batch=(3,))
    f = wrenches(model, 19)
    a = inverse_dynamics(model, q, qd, qdd, f_ext=f).tau
    b = inverse_dynamics(model, q, qd, qdd, f_ext=f.expand(3, -1, -1)).tau
    close(a, b, 0)


def test_float32_agrees_with_float64():
    """float32 torques within 1e-4 relative (to max(1, |tau|)) of float64."""
    for name in ("panda", "talos_reduced"):
        model = rb.torch_model(name)
        m32 = model.to(torch.float32)
        q, qd, qdd = rb.random_state(model, 20)
        f = wrenches(model, 21)
        t64 = inverse_dynamics(model, q, qd, qdd, f_ext=f).tau
        t32 = inverse_dynamics(m32, q.float(), qd.float(), qdd.float(), f_ext=f.float()).tau
        assert t32.dtype == torch.float32
        close(t32, t64, 1e-4)


def test_inputs_are_not_mutated():
    model = rb.torch_model("solo12")
    q, qd, qdd = rb.random_state(model, 22, batch=(2,))
    f = wrenches(model, 23, (2,))
    g = torch.tensor([0.0, 0.1, -9.8], dtype=F64)
    copies = [x.clone() for x in (q, qd, qdd, f, g)]
    params = {k: v.clone() for k, v in model.parameters().items()}
    inverse_dynamics(model, q, qd, qdd, gravity=g, f_ext=f)
    for x, c in zip((q, qd, qdd, f, g), copies):
        assert torch.equal(x, c)
    for k, v in model.parameters().items():
        assert torch.equal(v, params[k])


def test_gradients_flow():
    model = rb.torch_model("ur5")
    q, qd, qdd = (x.requires_grad_(True) for x in rb.random_state(model, 24))
    f = wrenches(model, 25).requires_grad_(True)
    inverse_dynamics(model, q, qd, qdd, f_ext=f).tau.sum().backward()
    for x in (q, qd, qdd, f):
        assert x.grad is not None and torch.isfinite(x.grad).all() and x.grad.abs().sum() > 0


def _call(model, **kw):
    q = torch.zeros(model.nq, dtype=F64)
    args = dict(q=q, qd=None, qdd=None)
    args.update(kw)
    return inverse_dynamics(model, args.pop("q"), args.pop("qd"), args.pop("qdd"), **args)


BAD_INPUTS = {
    "q_last_dim": (dict(q=torch.zeros(5, dtype=F64)), ValueError, r"\bq must"),
    "qdd_last_dim": (dict(qdd=torch.zeros(7, dtype=F64)), ValueError, r"\bqdd must"),
    "int_q": (dict(q=torch.zeros(6, dtype=torch.int64)), TypeError, r"\bq has dtype"),
    "batch_mismatch": (dict(q=torch.zeros(3, 6, dtype=F64), qd=torch.zeros(2, 6, dtype=F64)),
                       ValueError, "do not broadcast"),
    "f_ext_shape": (dict(f_ext=torch.zeros(5, 6, dtype=F64)), ValueError, "f_ext"),
    "f_ext_not_tensor": (dict(f_ext=[[0.0] * 6] * 6), TypeError, r"f_ext must be a tensor .* "
                                                                 r"or None, got list"),
    "f_ext_dtype": (dict(f_ext=torch.zeros(6, 6, dtype=torch.float32)), TypeError, "f_ext"),
    "gravity_shape": (dict(gravity=(0.0, -9.81)), ValueError, "gravity"),
    "gravity_dtype": (dict(gravity=torch.zeros(3, dtype=torch.float32)), TypeError, "gravity"),
}


@pytest.mark.parametrize("case", list(BAD_INPUTS))
def test_bad_inputs_raise(case):
    kw, exc, match = BAD_INPUTS[case]
    with pytest.raises(exc, match=match):
        _call(rb.torch_model("ur5"), **kw)
