"""Model loaders, builder, Pinocchio configuration interop and Model utilities."""

from __future__ import annotations

import copy
import math
import re
import warnings

import numpy as np
import pinocchio as pin
import pytest
import robots as rb
import torch

import torchcmtm as tc
import torchcmtm.model as model_module
from torchcmtm import JointType, Model, ModelBuilder, forward_kinematics, inverse_dynamics
from torchcmtm._cache import SharedCache
from torchcmtm.urdf import URDFError

F64 = torch.float64
ROBOTS = list(rb.ROBOT_FILES)


def close(a, b, tol: float) -> None:
    err = rb.rel_err(a, b)
    assert err <= tol, f"relative error {err:.3e} > {tol:.1e}"


def strip_mimic(text: str) -> str:
    """Remove ``<mimic .../>`` (Pinocchio ignores mimic tags unless asked)."""
    return re.sub(r"<mimic\b[^>]*/>", "", text)


def pin_params(pm):
    """Per-joint placements and inertias of a pinocchio model, in joint order."""
    js = range(1, pm.njoints)
    return dict(
        R_off=np.stack([pm.jointPlacements[i].rotation for i in js]),
        p_off=np.stack([pm.jointPlacements[i].translation for i in js]),
        mass=np.array([pm.inertias[i].mass for i in js]),
        com=np.stack([pm.inertias[i].lever for i in js]),
        inertia=np.stack([pm.inertias[i].inertia for i in js]),
    )


def check_against_pinocchio(model: Model, pm, tol: float = 1e-14) -> None:
    assert list(model.joint_names) == list(pm.names[1:])
    assert model.nv == model.nq == pm.nv
    assert list(model.parents) == [pm.parents[i] - 1 for i in range(1, pm.njoints)]
    for name, ref in pin_params(pm).items():
        close(getattr(model, name), ref, tol)


# --- loaders against Pinocchio ---------------------------------------------------------------


@pytest.mark.parametrize("name", ROBOTS)
def test_from_pinocchio_matches_pinocchio(name):
    pm = rb.cached_pin_model(name)
    model = Model.from_pinocchio(pm)
    check_against_pinocchio(model, pm, 0)
    assert model.dtype == F64
    assert (model.joint_types[0] == JointType.FREE) == rb.is_floating(name)


def test_from_pinocchio_carries_the_armature_and_warns_of_gravity():
    """The rotor inertias become Model.armature (tests/test_armature.py checks their
    dynamics); a non-default gravity is not part of a Model: said, not dropped silently."""
    pm = rb.pin_model("ur5")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        Model.from_pinocchio(pm)                                 # defaults: no warning
    pm.armature[:] = np.linspace(0.0, 0.5, pm.nv)
    model = Model.from_pinocchio(pm)
    assert torch.equal(model.armature, torch.as_tensor(pm.armature))
    q, qd, qdd = rb.random_state(model, 3)
    tau = inverse_dynamics(model, q, qd, qdd).tau
    data = pm.createData()
    want = pin.rnea(pm, data, rb.pin_config(model, q), rb.np64(qd), rb.np64(qdd))
    assert np.allclose(want, rb.np64(tau), rtol=0, atol=1e-12)
    pm = rb.pin_model("ur5")
    pm.gravity.linear = np.array([0.0, 0.0, -1.62])
    with pytest.warns(UserWarning, match=r"gravity \[0\.0, 0\.0, -1\.62, 0\.0, 0\.0, 0\.0\] "
                                         r"is not part of a Model"):
        Model.from_pinocchio(pm)


def test_from_pinocchio_refuses_the_inertias_model_builder_refuses():
    """Pinocchio stores any inertia; the conversion applies ModelBuilder's rule (a negative
    mass always, the triangle inequality unless check_inertia=False)."""
    pm = rb.pin_model("ur5")
    pm.inertias[3] = pin.Inertia(1.0, np.zeros(3), np.diag([1.0, 1.0, 5.0]))
    with pytest.raises(ValueError, match="from_pinocchio: joint 'elbow_joint': inertia is not "
                                         "physically consistent: .*triangle inequality"):
        Model.from_pinocchio(pm)
    model = Model.from_pinocchio(pm, check_inertia=False)
    close(model.inertia[2], np.diag([1.0, 1.0, 5.0]), 0)
    pm.inertias[3] = pin.Inertia(-1.0, np.zeros(3), np.eye(3))
    for check in (True, False):
        with pytest.raises(ValueError, match="joint 'elbow_joint': mass must be >= 0, got -1"):
            Model.from_pinocchio(pm, check_inertia=check)
    with pytest.raises(TypeError, match="check_inertia"):
        Model.from_pinocchio(pm, check_inertia="yes")


def test_model_builder_accepts_valid_inertias_rounded_to_float32():
    """The symmetry and triangle checks allow 1e-6 of the largest entry or moment: a thin
    plate (Izz = Ixx + Iyy) and a rotated inertia, both computed in float32, pass (they did
    not at 1e-9); a negative moment is still refused beyond 1e-12 (it would make the mass
    matrix indefinite)."""
    R = torch.linalg.matrix_exp(torch.tensor([[0.0, -0.3, 0.2], [0.3, 0.0, -0.1],
                                              [-0.2, 0.1, 0.0]]))
    plate = torch.diag(torch.tensor([0.1, 0.2, 0.3]))                    # float32
    rotated = R @ torch.diag(torch.tensor([0.02, 0.03, 0.04])) @ R.T     # float32, asymmetric
    assert (rotated - rotated.T).abs().max() > 1e-9 * rotated.abs().max()
    for inertia in (plate, plate.double(), rotated, rotated.numpy()):
        b = ModelBuilder()
        b.add_root("base")
        b.add_joint("j", "base", "l", "revolute", mass=1.0, inertia=inertia)
        close(b.build().inertia[0], (torch.as_tensor(inertia).double() + torch.as_tensor(
            inertia).double().T) / 2, 0)
    b = ModelBuilder()
    b.add_root("base")
    with pytest.raises(ValueError, match="triangle inequality"):
        b.add_joint("j", "base", "l", "revolute", mass=1.0,
                    inertia=torch.diag(torch.tensor([0.1, 0.2, 0.3 + 1e-5])))
    with pytest.raises(ValueError, match="positive semi-definite"):
        b.add_joint("j", "base", "l", "revolute", mass=1.0,
                    inertia=torch.diag(torch.tensor([1.0, 1.0, -5e-7], dtype=F64)))


@pytest.mark.filterwarnings("ignore:URDF links without <inertial>")
@pytest.mark.parametrize("name", ["ur5", "solo12", "talos_reduced"])
def test_from_urdf_matches_pinocchio(name):
    model = Model.from_urdf(rb.urdf_path(name), floating_base=rb.is_floating(name))
    pm = rb.cached_pin_model(name)
    check_against_pinocchio(model, pm, 1e-14)
    # both loaders give the same kinematics
    q, qd, qdd = rb.random_state(model, seed=1)
    k1, k2 = forward_kinematics(model, q, qd, qdd), forward_kinematics(rb.torch_model(name),
                                                                       q, qd, qdd)
    for a, b in zip(k1, k2):
        close(a, b, 1e-14)


@pytest.mark.filterwarnings("ignore:URDF links without <inertial>")
def test_from_urdf_panda_mimic_joint_is_independent_with_a_warning():
    """panda.urdf has a mimic joint (panda_finger_joint2); like Pinocchio (without
    mimic=True), from_urdf keeps it as an independent joint and warns, naming it."""
    with pytest.warns(UserWarning, match="mimic joints are treated as independent joints: "
                                         "panda_finger_joint2"):
        model = Model.from_urdf(rb.urdf_path("panda"))
    check_against_pinocchio(model, rb.cached_pin_model("panda"), 1e-14)


@pytest.mark.filterwarnings("ignore:URDF links without <inertial>")
def test_from_urdf_panda_mimic_error_mode_raises():
    with pytest.raises(URDFError, match="'panda_finger_joint2'.*mimic joints are not supported"):
        Model.from_urdf(rb.urdf_path("panda"), mimic="error")


@pytest.mark.filterwarnings("ignore:URDF links without <inertial>")
def test_from_urdf_panda_without_mimic_tag_matches_pinocchio():
    text = strip_mimic(rb.urdf_path("panda").read_text())
    with warnings.catch_warnings():
        warnings.filterwarnings("error", message="mimic")
        model = Model.from_urdf(text)
    check_against_pinocchio(model, rb.cached_pin_model("panda"), 1e-14)


# --- fixed-joint merging -------------------------------------------------------------------


def _link(name, m, xyz="0 0 0", rpy="0 0 0", inertia=(0.1, 0.01, 0.02, 0.2, 0.03, 0.25)):
    keys = ("ixx", "ixy", "ixz", "iyy", "iyz", "izz")
    attrs = " ".join(f'{k}="{v}"' for k, v in zip(keys, inertia))
    return (f'<link name="{name}"><inertial><origin xyz="{xyz}" rpy="{rpy}"/>'
            f'<mass value="{m}"/><inertia {attrs}/></inertial></link>')


def _joint(name, type, parent, child, xyz, rpy, axis=None, limit=False):
    body = f'<origin xyz="{xyz}" rpy="{rpy}"/>'
    if axis:
        body += f'<axis xyz="{axis}"/>'
    if limit:
        body += '<limit lower="-2" upper="2" effort="10" velocity="3"/>'
    return (f'<joint name="{name}" type="{type}"><parent link="{parent}"/>'
            f'<child link="{child}"/>{body}</joint>')


MERGE_URDF = "".join([
    '<robot name="merge">',
    _link("base", 2.0, "0.1 0 0"),
    _link("l1", 1.5, "0.01 0.02 0.3", "0.1 0.2 0.3"),
    _link("l1_tool", 0.7, "0.05 -0.02 0.1", "-0.3 0.4 0.2", (0.02, 0.001, -0.002, 0.03, 0.004,
                                                               0.04)),
    _link("l1_tip", 0.2, "0.01 0.01 0.01"),
    _link("l2", 0.9, "0 0.1 0"),
    _link("plate", 0.3, "0 0 -0.05"),
    _joint("j1", "revolute", "base", "l1", "0 0 0.2", "0.1 -0.2 0.3", "0 0 1", True),
    _joint("tool_joint", "fixed", "l1", "l1_tool", "0.1 0.2 0.3", "0.5 0.2 -0.4"),
    _joint("tip_joint", "fixed", "l1_tool", "l1_tip", "0 0.05 0.1", "0.3 0 0.1"),
    _joint("j2", "continuous", "l1_tip", "l2", "0.3 0 0.1", "0 0.3 0", "0 1 0"),
    _joint("plate_joint", "fixed", "base", "plate", "0 0 -0.1", "0 0 0.7"),
    "</robot>",
])


@pytest.mark.parametrize("floating", [False, True])
def test_fixed_joint_merging_matches_pinocchio(floating):
    model = Model.from_urdf(MERGE_URDF, floating_base=floating)
    pm = (pin.buildModelFromXML(MERGE_URDF, pin.JointModelFreeFlyer()) if floating
          else pin.buildModelFromXML(MERGE_URDF))
    check_against_pinocchio(model, pm, 1e-15)
    off = int(floating)
    # the merged links' mass sits on j1 (and, floating, the plate's on the root)
    close(model.mass[off], 1.5 + 0.7 + 0.2, 1e-15)
    moving_mass = sum(pm.inertias[i].mass for i in range(1, pm.njoints))
    close(model.mass.sum(), moving_mass, 1e-15)
    assert model.continuous[-1] and not model.continuous[off]
    # merged links are named frames on their moving ancestor with the composed placement
    data = pm.createData()
    for name in ("l1_tool", "l1_tip", "plate"):
        f = pm.frames[pm.getFrameId(name)]
        ours = model.frames[name]
        assert ours.link == f.parentJoint - 1
        close(ours.R, np.array(f.placement.rotation), 1e-14)
        close(ours.p, np.array(f.placement.translation), 1e-15)
    # and their world placement agrees with Pinocchio's updateFramePlacements
    from torchcmtm import frame_motion

    q = rb.random_state(model, seed=3)[0]
    pin.forwardKinematics(pm, data, rb.pin_config(model, q))
    pin.updateFramePlacements(pm, data)
    fm = frame_motion(model, forward_kinematics(model, q), ["l1_tool", "l1_tip", "plate"])
    for k, name in enumerate(("l1_tool", "l1_tip", "plate")):
        oMf = data.oMf[pm.getFrameId(name)]
        close(fm.R[k], np.array(oMf.rotation), 1e-14)
        close(fm.p[k], np.array(oMf.translation), 1e-14)


def test_zero_velocity_and_effort_limits_are_kept_as_pinocchio_keeps_them():
    xml = MERGE_URDF.replace('effort="10" velocity="3"', 'effort="0" velocity="0"')
    assert xml != MERGE_URDF
    pm = pin.buildModelFromXML(xml)
    ours, theirs = Model.from_urdf(xml), Model.from_pinocchio(pm)
    assert pm.velocityLimit[0] == pm.effortLimit[0] == 0.0
    assert torch.equal(ours.v_limit, theirs.v_limit)
    assert torch.equal(ours.tau_limit, theirs.tau_limit)
    assert ours.v_limit[0] == ours.tau_limit[0] == 0.0
    # no <limit> (the continuous joint) stays unbounded
    assert math.isinf(ours.v_limit[-1]) and math.isinf(ours.tau_limit[-1])


@pytest.mark.parametrize("name", ["root", "child"])
def test_link_named_world_on_a_floating_base(name):
    xml = MERGE_URDF.replace('"base"', '"__world__"') if name == "root" else \
        MERGE_URDF.replace('"plate"', '"__world__"')
    assert xml != MERGE_URDF
    model = Model.from_urdf(xml, floating_base=True)
    check_against_pinocchio(model, pin.buildModelFromXML(xml, pin.JointModelFreeFlyer()), 1e-15)
    b = ModelBuilder()
    b.add_root("base", floating=True, mass=1.0)
    with pytest.raises(KeyError, match="parent link '__world__' does not exist"):
        b.add_joint("j", "__world__", "l", "revolute")
    with pytest.raises(ValueError, match="'root_joint' is used twice; it is the free joint of "
                                         "the floating root"):
        b.add_joint("root_joint", "base", "l", "revolute")


def test_builder_fixed_merging_equals_pinocchio_appended_bodies():
    """ModelBuilder merges fixed joints like Pinocchio's appendBodyToJoint (random tree)."""
    spec = rb.random_spec(["revolute", "fixed", "fixed", "spherical", "fixed", "prismatic"],
                          [-1, 0, 1, 2, 3, 4], seed=4)
    check_against_pinocchio(rb.build_torch(spec), rb.build_pin(spec), 1e-14)


# --- Pinocchio configuration interop -------------------------------------------------------

MIXED = (["revolute", "spherical", "continuous", "prismatic", "spherical", "continuous"],
         [-1, 0, 1, 1, 3, 4])


def _mixed_model(floating=True):
    spec = rb.random_spec(*MIXED, seed=5, floating=floating)
    return rb.build_torch(spec), rb.build_pin(spec)


def test_pinocchio_models_with_continuous_joints_have_nq_two():
    model, pm = _mixed_model()
    assert pm.nq == model.nq + 1 + 2 + 2  # free (+1), 2 spherical (+1 each), 2 RUB (+1 each)
    assert sum(model.continuous) == 2


def test_q_to_and_from_pinocchio_round_trip():
    model, pm = _mixed_model()
    q = rb.random_state(model, seed=6, batch=(7,))[0]
    qp = model.q_to_pinocchio(q)
    assert qp.shape == (7, pm.nq)
    close(model.q_from_pinocchio(qp), q, 1e-15)
    for k in range(7):
        ref = rb.pin_config(model, q[k])  # Pinocchio's own exp3 -> quaternion, cos/sin
        got = qp[k].numpy()
        # quaternions may differ by sign only: compare as rotations through Pinocchio
        assert pm.nq == ref.size
        data1, data2 = pm.createData(), pm.createData()
        pin.forwardKinematics(pm, data1, ref)
        pin.forwardKinematics(pm, data2, got)
        for i in range(1, pm.njoints):
            close(data2.oMi[i].homogeneous, data1.oMi[i].homogeneous, 1e-14)
        assert pin.isNormalized(pm, got, 1e-14)


def test_q_from_pinocchio_ignores_quaternion_sign_and_matches_pinocchio_fk():
    model, pm = _mixed_model()
    pin.seed(7)                     # randomConfiguration draws from its own generator
    for _ in range(5):
        qp = pin.randomConfiguration(pm, -np.ones(pm.nq), np.ones(pm.nq))
        q = model.q_from_pinocchio(torch.from_numpy(qp))
        flipped = qp.copy()
        for i in range(1, pm.njoints):  # negate every quaternion
            jm = pm.joints[i]
            if jm.shortname() in ("JointModelSpherical", "JointModelFreeFlyer"):
                s = jm.idx_q + (3 if jm.shortname() == "JointModelFreeFlyer" else 0)
                flipped[s:s + 4] *= -1
        close(model.q_from_pinocchio(torch.from_numpy(flipped)), q, 1e-15)
        # our FK at q equals Pinocchio's FK at its own configuration
        data = pm.createData()
        pin.forwardKinematics(pm, data, qp)
        kin = forward_kinematics(model, q)
        for i in range(1, pm.njoints):
            close(kin.R[i - 1], np.array(data.oMi[i].rotation), 1e-14)
            close(kin.p[i - 1], np.array(data.oMi[i].translation), 1e-14)


def test_continuous_joint_angle_wraps():
    model, pm = _mixed_model(floating=False)
    q = rb.random_state(model, seed=8)[0]
    c = [i for i, cont in enumerate(model.continuous) if cont]
    q2 = q.clone()
    for i in c:
        q2[model.v_start[i]] += 2 * math.pi
    close(model.q_to_pinocchio(q2), model.q_to_pinocchio(q), 1e-14)
    back = model.q_from_pinocchio(model.q_to_pinocchio(q2))
    close(back, q, 1e-14)  # atan2 returns the angle in (-pi, pi]


def test_from_pinocchio_continuous_unaligned_axis():
    """A URDF continuous joint with a non-coordinate axis becomes Pinocchio's
    JointModelRevoluteUnboundedUnaligned, which from_pinocchio must convert."""
    xml = MERGE_URDF.replace('<axis xyz="0 1 0"/>', '<axis xyz="0 0.6 0.8"/>')
    pm = pin.buildModelFromXML(xml)
    assert pm.joints[2].shortname() == "JointModelRevoluteUnboundedUnaligned"
    model = Model.from_pinocchio(pm)
    close(model.axis[1], [0.0, 0.6, 0.8], 1e-15)
    check_against_pinocchio(model, pm, 1e-15)


# --- Model utilities ------------------------------------------------------------------------


def test_model_to_float32():
    model = rb.torch_model("solo12")
    m32 = model.to(torch.float32)
    assert m32.dtype == torch.float32
    for name, t in m32.parameters().items():
        assert t.dtype == torch.float32, name
    assert all(f.R.dtype == torch.float32 and f.p.dtype == torch.float32
               for f in m32.frames.values())
    assert m32.K_dof.dtype == m32.K_full.dtype == m32.q_lower.dtype == torch.float32
    assert model.dtype == F64  # the original is untouched
    q, qd, qdd = rb.random_state(model, seed=9)
    tau64 = inverse_dynamics(model, q, qd, qdd).tau
    tau32 = inverse_dynamics(m32, q.float(), qd.float(), qdd.float()).tau
    assert tau32.dtype == torch.float32
    close(tau32, tau64, 5e-5)                 # float32 rounding, 2.2e-6 measured
    close(m32.to(F64).mass, model.mass, 1e-7)


def test_model_to_rejects_integer_dtype():
    with pytest.raises(TypeError, match="floating"):
        rb.torch_model("ur5").to(torch.int64)


def test_replace_parameters_matches_pinocchio():
    name = "ur5"
    model, pm = rb.torch_model(name), pin.Model(rb.cached_pin_model(name))
    g = torch.Generator().manual_seed(10)
    mass = model.mass * (1 + torch.rand(model.n_links, generator=g, dtype=F64))
    com = model.com + 0.05 * torch.randn(model.n_links, 3, generator=g, dtype=F64)
    new = model.replace(mass=mass, com=com)
    assert new.mass is mass and new.com is com and new.inertia is model.inertia
    for i in range(1, pm.njoints):
        Y = pm.inertias[i]
        pm.inertias[i] = pin.Inertia(float(mass[i - 1]), com[i - 1].numpy(), Y.inertia)
    q, qd, qdd = rb.random_state(model, seed=11)
    tau_ref, _ = rb.pin_rnea(pm, model, q, qd, qdd)
    close(inverse_dynamics(new, q, qd, qdd).tau, tau_ref, 1e-14)
    assert rb.rel_err(inverse_dynamics(model, q, qd, qdd).tau, tau_ref) > 1e-3


def test_replace_batched_and_differentiable_parameters():
    model = rb.torch_model("ur5")
    g = torch.Generator().manual_seed(12)
    masses = model.mass * (1 + torch.rand(3, model.n_links, generator=g, dtype=F64))
    masses.requires_grad_(True)
    batched = model.replace(mass=masses)
    q, qd, qdd = rb.random_state(model, seed=13)
    tau = inverse_dynamics(batched, q, qd, qdd).tau
    assert tau.shape == (3, model.nv)
    for k in range(3):
        one = model.replace(mass=masses[k].detach())
        close(tau[k].detach(), inverse_dynamics(one, q, qd, qdd).tau, 1e-15)
    w = torch.randn(3, model.nv, generator=g, dtype=F64)
    (tau * w).sum().backward()
    ref = torch.func.jacfwd(
        lambda m: inverse_dynamics(model.replace(mass=m), q, qd, qdd).tau)(masses[0].detach())
    close(masses.grad[0], w[0] @ ref, 1e-13)


def _perturbed(model: Model, name: str, k: int, g: torch.Generator) -> torch.Tensor:
    """``k`` physical variants of one model parameter (*k, ...)."""
    x = getattr(model, name)
    if name == "R_off":
        from torchcmtm.spatial import so3_exp
        return x @ so3_exp(0.3 * torch.randn(k, *x.shape[:-2], 3, generator=g, dtype=F64))
    if name == "mass":
        return x * (1 + torch.rand(k, *x.shape, generator=g, dtype=F64))
    if name == "inertia":
        return x * (1 + torch.rand(k, *x.shape[:-2], 1, 1, generator=g, dtype=F64))
    return x + 0.05 * torch.randn(k, *x.shape, generator=g, dtype=F64)


@pytest.mark.parametrize("name", ["R_off", "p_off", "mass", "com", "inertia"])
def test_each_parameter_batched_alone(name):
    """One parameter with a batch dim of 3 robots, the others unbatched: every result equals
    the three single-robot results (each parameter's batch alone sets the batch)."""
    import torchcmtm as tc
    model = rb.torch_model("solo12")
    g = torch.Generator().manual_seed(14)
    values = _perturbed(model, name, 3, g)
    batched = model.replace(**{name: values})
    assert batched.param_batch == (3,)
    q, qd, qdd = rb.random_state(model, seed=15)
    w = torch.randn(model.nv, generator=g, dtype=F64)
    funcs = {"fk": lambda m: forward_kinematics(m, q, qd, qdd).vd,
             "id": lambda m: inverse_dynamics(m, q, qd, qdd).tau,
             "id_ad": lambda m: tc.inverse_dynamics_ad(m, q, qd, qdd),
             "jac": lambda m: torch.cat(tc.torque_jacobian(m, q, qd, qdd), -1),
             "vjp": lambda m: torch.cat(tc.torque_vjp(m, q, qd, qdd, w), -1),
             "motion": lambda m: torch.cat(tc.link_motion_jacobian(m, q, qd, qdd), -1),
             "force": lambda m: torch.cat(tc.link_force_jacobian(m, q, qd, qdd), -1),
             "wrench": lambda m: torch.cat(tc.joint_wrench_jacobian(m, q, qd, qdd), -1),
             "M": lambda m: tc.mass_matrix(m, q),
             "fd": lambda m: tc.forward_dynamics(m, q, qd, w),
             "fd_der": lambda m: torch.cat(tc.forward_dynamics_derivatives(m, q, qd, w)[1:], -1),
             "Y": lambda m: tc.joint_torque_regressor(m, q, qd, qdd),
             "h": lambda m: tc.centroidal_momentum(m, q, qd, qdd).h}
    for key, f in funcs.items():
        got = f(batched)
        assert got.shape[0] == 3, key
        for k in range(3):
            close(got[k], f(model.replace(**{name: values[k]})), 1e-12)


def test_replace_refuses_parameter_batches_that_do_not_broadcast():
    model = rb.torch_model("ur5")
    batched = model.replace(mass=model.mass.expand(3, -1).clone())
    with pytest.raises(ValueError, match="batch shapes do not broadcast.*mass.*com"):
        batched.replace(com=model.com.expand(2, -1, -1).clone())


def test_replace_unknown_parameter():
    with pytest.raises(KeyError, match="masses"):
        rb.torch_model("ur5").replace(masses=torch.ones(6, dtype=F64))


def test_index_lookups():
    model = rb.torch_model("panda")
    assert model.joint_index("panda_joint3") == 2
    assert model.link_index("panda_link3") == 2
    assert model.link_index("panda_joint3") == 2
    assert list(model.joint_dofs("panda_joint3")) == [2]
    solo = rb.torch_model("solo12")
    assert list(solo.joint_dofs("root_joint")) == list(range(6))
    assert list(solo.joint_dofs(1)) == [6]
    with pytest.raises(KeyError, match="'no_such_joint'"):
        model.joint_index("no_such_joint")
    with pytest.raises(KeyError, match="'no_such_link'"):
        model.link_index("no_such_link")


def test_index_tables_of_a_branched_tree():
    model, _ = _mixed_model(floating=False)
    # parents (depth-first renumbering of MIXED): check ancestor and DoF tables directly
    L = model.n_links
    for j in range(L):
        anc, k = set(), j
        while k >= 0:
            anc.add(k)
            k = model.parents[k]
        assert {k for k in range(L) if model.ancestors[j, k]} == anc
    for r in range(model.nv):
        for c in range(model.nv):
            lr, lc = int(model.dof_link[r]), int(model.dof_link[c])
            assert bool(model.anc_dof[r, c]) == bool(model.ancestors[lr, lc])
            assert bool(model.desc_dof[r, c]) == (bool(model.ancestors[lc, lr]) and lr != lc)
    assert model.K_full.shape == (6 * L, model.nv)


def test_per_dof_takes_each_dofs_link_and_link_sums_add_them():
    tree, _ = _mixed_model(floating=True)
    chain = rb.torch_model("ur5")
    g = torch.Generator().manual_seed(3)
    for model in (tree, chain):
        x = torch.randn(2, model.n_links, 5, dtype=torch.float64, generator=g)
        got = model.per_dof(x, -2)
        assert got.shape == (2, model.nv, 5)
        for r in range(model.nv):
            assert torch.equal(got[:, r], x[:, int(model.dof_link[r])])
        # small integers: the sums are exact in any order of summation
        y = torch.randint(-8, 9, (2, model.nv, 5), generator=g).to(torch.float64)
        sums = model.link_sums(y, -2)                 # the adjoint: sums over each link's DoFs
        assert sums.shape == x.shape
        for j in range(model.n_links):
            assert torch.equal(sums[:, j], y[:, model.dof_link == j].sum(1))
    assert tree.nv > tree.n_links
    x = torch.randn(chain.n_links, 3, dtype=torch.float64)
    assert chain.per_dof(x, -2) is x                  # one DoF per link: no copy
    assert chain.link_sums(x, -2) is x


# --- builder errors ---------------------------------------------------------------------------


def _builder():
    b = ModelBuilder()
    b.add_root("base")
    b.add_joint("j1", "base", "l1", "revolute", axis=(0, 0, 1), mass=1.0)
    return b


BUILDER_ERRORS = {
    "unknown_parent": (lambda b: b.add_joint("j2", "nope", "l2", "revolute"), KeyError, "nope"),
    "duplicate_child": (lambda b: b.add_joint("j2", "base", "l1", "revolute"), ValueError,
                        "'l1' already exists"),
    "duplicate_joint": (lambda b: b.add_joint("j1", "l1", "l2", "revolute"), ValueError,
                        "'j1' is used twice"),
    "bad_type": (lambda b: b.add_joint("j2", "l1", "l2", "planar"), ValueError, "planar"),
    "zero_axis": (lambda b: b.add_joint("j2", "l1", "l2", "prismatic", axis=(0, 0, 0)),
                  ValueError, "axis"),
    "nan_axis": (lambda b: b.add_joint("j2", "l1", "l2", "revolute", axis=(math.nan, 0, 1)),
                 ValueError, "axis"),
    "negative_mass": (lambda b: b.add_joint("j2", "l1", "l2", "revolute", mass=-1.0),
                      ValueError, "negative mass"),
    "free_not_root": (lambda b: b.add_joint("j2", "l1", "l2", "free"), ValueError,
                      "root joint"),
    "root_twice": (lambda b: b.add_root("other"), ValueError, "already declared"),
    "bad_offset_shape": (lambda b: b.add_joint("j2", "l1", "l2", "revolute", p=(1, 2)),
                         ValueError, "shape"),
    "frame_unknown_link": (lambda b: b.add_frame("f", "nope"), KeyError, "nope"),
    "frame_twice": (lambda b: (b.add_frame("f", "l1"), b.add_frame("f", "l1")), ValueError,
                    "'f' is used twice"),
}


@pytest.mark.parametrize("case", list(BUILDER_ERRORS))
def test_builder_errors(case):
    fn, exc, match = BUILDER_ERRORS[case]
    with pytest.raises(exc, match=match):
        fn(_builder())


def _j2(**kw):
    """``add_joint("j2", "l1", "l2", "revolute", **kw)`` on a builder."""
    return lambda b: b.add_joint("j2", "l1", "l2", kw.pop("type", "revolute"), **kw)


EYE = torch.eye(3, dtype=F64)
# (call, exception, pattern): the pattern names the argument and what was expected
BUILDER_ARGUMENT_ERRORS = {
    "nan_mass": (_j2(mass=math.nan), ValueError, "'j2': mass must be a finite number, got nan"),
    "inf_com": (_j2(com=(math.inf, 0, 0)), ValueError, r"'j2': com must be finite, got \[inf"),
    "nan_p": (_j2(p=(0, 0, math.nan)), ValueError, r"'j2': p must be finite"),
    "nan_R": (_j2(R=EYE * math.nan), ValueError, r"'j2': R must be finite"),
    "zero_R": (_j2(R=torch.zeros(3, 3)), ValueError, r"'j2': R must be a rotation matrix"),
    "scaled_R": (_j2(R=2 * EYE), ValueError, r"'j2': R must be a rotation matrix"),
    "reflection_R": (_j2(R=torch.diag(torch.tensor([1.0, 1.0, -1.0]))), ValueError,
                     r"'j2': R must be a rotation matrix .*det -1"),
    "R_shape": (_j2(R=torch.eye(2)), ValueError, r"'j2': R must have shape \(3, 3\), got \(2, 2\)"),
    "negative_inertia": (_j2(inertia=-EYE), ValueError,
                         "'j2': inertia is not physically consistent: inertia matrix must be "
                         "positive semi-definite"),
    "triangle_inertia": (_j2(inertia=torch.diag(torch.tensor([1.0, 1.0, 2.5]))), ValueError,
                         "'j2': inertia is not physically consistent: .*triangle inequality"),
    "asymmetric_inertia": (_j2(inertia=EYE + torch.triu(torch.ones(3, 3), 1) * 0.1),
                           ValueError, "'j2': inertia must be a symmetric matrix"),
    "nan_inertia": (_j2(inertia=EYE * math.nan), ValueError, "'j2': inertia must be finite"),
    "inertia_shape": (_j2(inertia=(1, 1, 1)), ValueError,
                      r"'j2': inertia must have shape \(3, 3\), got \(3,\)"),
    "com_shape": (_j2(com=(0, 0)), ValueError, r"'j2': com must have shape \(3,\), got \(2,\)"),
    "axis_str": (_j2(axis="z"), TypeError, "'j2': axis must be 3 numbers .*got 'z'"),
    "axis_shape": (_j2(axis=(0, 1)), ValueError, r"'j2': axis must have shape \(3,\)"),
    "com_complex": (_j2(com=torch.tensor([1j, 0, 0])), TypeError, "'j2': com must be 3 numbers"),
    "p_mixed": (_j2(p=(0, "a", 0)), TypeError, "'j2': p must be 3 numbers"),
    "lower_above_upper": (_j2(lower=1.0, upper=0.5), ValueError,
                          "'j2': lower = 1.0 is greater than upper = 0.5"),
    "nan_upper": (_j2(upper=math.nan), ValueError, "'j2': upper must be a number, got nan"),
    "lower_str": (_j2(lower="a"), TypeError, "'j2': lower must be a real number or None, got 'a'"),
    "lower_tensor": (_j2(lower=torch.zeros(2)), TypeError, "'j2': lower must be a real number"),
    "negative_velocity_limit": (_j2(velocity_limit=-1.0), ValueError,
                                "'j2': velocity_limit must be >= 0"),
    "nan_velocity_limit": (_j2(velocity_limit=math.nan), ValueError,
                           "'j2': velocity_limit must be >= 0"),
    "negative_effort_limit": (_j2(effort_limit=-2), ValueError, "'j2': effort_limit must be >= 0"),
    "mass_str": (_j2(mass="1"), TypeError, "'j2': mass must be a real number, got '1'"),
    "mass_bool": (_j2(mass=True), TypeError, "'j2': mass must be a real number, got True"),
    "mass_vector": (_j2(mass=torch.ones(2)), TypeError, "'j2': mass must be a real number"),
    "name_not_str": (lambda b: b.add_joint(5, "l1", "l2", "revolute"), TypeError,
                     "add_joint: name must be a str, got int"),
    "parent_not_str": (lambda b: b.add_joint("j2", 1, "l2", "revolute"), TypeError,
                       "'j2': parent must be a str, got int"),
    "child_not_str": (lambda b: b.add_joint("j2", "l1", None, "revolute"), TypeError,
                      "'j2': child must be a str, got NoneType"),
    "type_not_str": (lambda b: b.add_joint("j2", "l1", "l2", ["revolute"]), TypeError,
                     "'j2': type must be a str, got list"),
    "frame_bad_R": (lambda b: b.add_frame("f", "l1", R=2 * EYE), ValueError,
                    "add_frame 'f': R must be a rotation matrix"),
    "frame_nan_p": (lambda b: b.add_frame("f", "l1", p=(math.nan, 0, 0)), ValueError,
                    "add_frame 'f': p must be finite"),
    "frame_name_not_str": (lambda b: b.add_frame(1, "l1"), TypeError,
                           "add_frame: name must be a str, got int"),
    "root_nan_mass": (lambda b: ModelBuilder().add_root("base", floating=True, mass=math.nan),
                      ValueError, "add_root 'base': mass must be a finite number"),
    "root_bad_inertia": (lambda b: ModelBuilder().add_root("base", inertia=-EYE), ValueError,
                         "add_root 'base': inertia is not physically consistent"),
    "root_floating_not_bool": (lambda b: ModelBuilder().add_root("base", floating="no"),
                               TypeError, "add_root: floating must be a bool, got 'no'"),
    "root_link_not_str": (lambda b: ModelBuilder().add_root(None), TypeError,
                          "add_root: link must be a str, got NoneType"),
    "builder_name": (lambda b: ModelBuilder(name=5), TypeError,
                     "ModelBuilder: name must be a str, got int"),
    "builder_check_inertia": (lambda b: ModelBuilder(check_inertia="yes"), TypeError,
                              "ModelBuilder: check_inertia must be a bool"),
}


@pytest.mark.parametrize("case", list(BUILDER_ARGUMENT_ERRORS))
def test_builder_argument_errors(case):
    fn, exc, match = BUILDER_ARGUMENT_ERRORS[case]
    with pytest.raises(exc, match=match):
        fn(_builder())


def test_builder_refusal_leaves_the_builder_unchanged():
    """A refused joint (even the first, which would declare the root) changes nothing."""
    b = ModelBuilder()
    with pytest.raises(ValueError, match="mass"):
        b.add_joint("j1", "base", "l1", "revolute", mass=math.nan)
    b.add_root("world_link")                                   # the root is still free
    b.add_joint("j1", "world_link", "l1", "revolute", mass=1.0)
    with pytest.raises(ValueError, match="R must be a rotation"):
        b.add_joint("j2", "l1", "l2", "revolute", R=2 * EYE)
    with pytest.raises(ValueError, match="inertia"):
        b.add_joint("j2", "l1", "l2", "fixed", inertia=-EYE)
    b.add_joint("j2", "l1", "l2", "revolute", mass=1.0)
    model = b.build()
    assert model.joint_names == ("j1", "j2") and model.link_names == ("l1", "l2")
    f = ModelBuilder()
    with pytest.raises(ValueError, match="mass"):
        f.add_root("base", floating=True, mass=-1.0)
    f.add_root("base", floating=True, mass=1.0)
    assert f.build().joint_names == ("root_joint",)


def test_builder_accepts_numpy_and_tensor_values_and_can_skip_the_inertia_check():
    R = rb._random_rotation(np.random.default_rng(0))
    b = ModelBuilder()
    b.add_root("base")
    b.add_joint("j1", "base", "l1", "revolute", axis=np.array([0, 0, 2]), R=R,
                p=torch.tensor([0.1, 0.0, 0.0]), mass=np.float64(2.0),
                com=np.array([0.0, 0.1, 0.0], dtype=np.float32),
                inertia=torch.diag(torch.tensor([0.02, 0.03, 0.04])),
                lower=torch.tensor(-1.0), upper=np.float32(1.0), velocity_limit=3,
                effort_limit=0)
    b.add_joint("j2", "l1", "l2", "spherical", axis=None, mass=torch.tensor(1.5, dtype=F64))
    model = b.build()
    close(model.R_off[0], R, 1e-15)
    assert float(model.mass[0]) == 2.0 and float(model.mass[1]) == 1.5
    assert model.q_lower[0] == -1.0 and model.q_upper[0] == 1.0 and model.v_limit[0] == 3.0
    assert model.tau_limit[0] == 0.0                 # kept, as Pinocchio keeps it; None: inf
    rod = torch.diag(torch.tensor([1.0, 1.0, 2.5], dtype=F64))     # violates the triangle law
    loose = ModelBuilder(check_inertia=False)
    loose.add_joint("j1", "base", "l1", "revolute", mass=1.0, inertia=rod)
    close(loose.build().inertia[0], rod, 0)


def test_from_urdf_check_inertia_false_still_loads_inconsistent_inertias():
    bad = "".join(['<robot name="r">', _link("base", 1.0), _link("l1", 1.0, inertia=(1, 0, 0, 1,
                                                                                     0, 5)),
                   _joint("j1", "revolute", "base", "l1", "0 0 0", "0 0 0", "0 0 1", True),
                   "</robot>"])
    with pytest.raises(URDFError, match="triangle"):
        Model.from_urdf(bad)
    with pytest.warns(UserWarning, match="check_inertia=False"):
        model = Model.from_urdf(bad, check_inertia=False)
    close(model.inertia[0], torch.diag(torch.tensor([1.0, 1.0, 5.0], dtype=F64)), 1e-15)


# --- argument checks of the Model methods and loaders ----------------------------------------


@pytest.mark.parametrize("case", ["wide", "narrow", "scalar", "list", "long"])
@pytest.mark.parametrize("direction", ["to", "from"])
def test_pinocchio_configuration_width_is_checked(direction, case):
    model = rb.torch_model("solo12")                           # nq 18 here, 19 in Pinocchio
    name, n = ("q", 18) if direction == "to" else ("q_pin", 19)
    fn = model.q_to_pinocchio if direction == "to" else model.q_from_pinocchio
    x = {"wide": torch.zeros(3, n + 1, dtype=F64), "narrow": torch.zeros(3, n - 1, dtype=F64),
         "scalar": torch.tensor(0.0, dtype=F64), "list": [0.0] * n,
         "long": torch.zeros(3, n, dtype=torch.long)}[case]
    exc = TypeError if case in ("list", "long") else ValueError
    pattern = (rf"{name} must be a floating-point tensor of shape \(\*, {n}\)" if exc is TypeError
               else rf"{name} must have shape \(\*, {n}\), got {re.escape(str(tuple(x.shape)))}")
    with pytest.raises(exc, match=pattern):
        fn(x)


def test_pinocchio_configuration_width_of_a_fixed_base_arm():
    model = rb.torch_model("ur5")
    with pytest.raises(ValueError, match=r"q must have shape \(\*, 6\), got \(3, 7\)"):
        model.q_to_pinocchio(torch.zeros(3, 7, dtype=F64))
    assert model.q_to_pinocchio(torch.zeros(3, 6, dtype=torch.float32)).shape == (3, 6)
    assert model.q_from_pinocchio(torch.zeros(6, dtype=F64)).shape == (6,)


@pytest.mark.parametrize("kwargs, exc, pattern", [
    (dict(dtype="float32"), TypeError, "dtype must be a floating point torch.dtype .*'float32'"),
    (dict(dtype=torch.complex128), TypeError, "dtype must be a floating point torch.dtype"),
    (dict(dtype=torch.int64), TypeError, "dtype must be a floating point torch.dtype"),
    (dict(dtype=float), TypeError, "dtype must be a floating point torch.dtype"),
    (dict(device="gpu0"), ValueError, "device 'gpu0' is not a valid device"),
    (dict(device=1.5), TypeError, "device must be a torch.device, a device string or a device "
                                  "index, got float"),
    (dict(device=True), TypeError, "device must be a torch.device"),
], ids=["str_dtype", "complex_dtype", "int_dtype", "python_type", "bad_device", "float_device",
        "bool_device"])
def test_model_to_argument_errors(kwargs, exc, pattern):
    with pytest.raises(exc, match=pattern):
        rb.torch_model("ur5").to(**kwargs)


def test_model_to_accepts_device_strings_and_objects():
    model = rb.torch_model("ur5")
    for m in (model.to(device="cpu"), model.to(torch.float32, torch.device("cpu")),
              model.to(dtype=torch.float32, device="cpu")):
        assert m.device == torch.device("cpu")
    assert model.to(torch.float32, "cpu").dtype == torch.float32


def test_model_constructor_checks_its_tensors():
    """The Model constructor took R_off (3, 3) of a 6-link arm as a parameter batch of 3 (the
    torques came back (3, 2)) and other shapes into raw torch errors."""
    m = rb.torch_model("ur5")
    args = dict(axis=m.axis, R_off=m.R_off, p_off=m.p_off, mass=m.mass, com=m.com,
                inertia=m.inertia)

    def build(**change):
        return Model(m.joint_names, m.link_names, m.parents, m.joint_types,
                     **{**args, **change})

    tc.inverse_dynamics(build(R_off=m.R_off.expand(2, -1, -1, -1)), torch.zeros(2, 6,
                                                                             dtype=F64))
    for change, exc, pattern in (
            (dict(R_off=torch.eye(3, dtype=F64)), ValueError,
             r"R_off must have shape \(\*Bm, L, 3, 3\) = \(\*Bm, 6, 3, 3\), got \(3, 3\)"),
            (dict(mass=m.mass[:5]), ValueError, r"mass must have shape \(\*Bm, L\) = \(\*Bm, 6\)"),
            (dict(com=m.com.float()), TypeError, "com must have axis' dtype torch.float64"),
            (dict(inertia=[[0.0]]), TypeError, "inertia must be a floating tensor, got list"),
            (dict(p_off=m.p_off.long()), TypeError, "p_off must be a floating tensor, got a "
                                                    "torch.int64 tensor")):
        with pytest.raises(exc, match=pattern):
            build(**change)


def test_model_constructor_checks_axis_limits_and_armature():
    m = rb.torch_model("ur5")

    def build(**change):
        kw = {**dict(axis=m.axis, R_off=m.R_off, p_off=m.p_off, mass=m.mass, com=m.com,
                     inertia=m.inertia), **change}
        return Model(m.joint_names, m.link_names, m.parents, m.joint_types, **kw)

    with pytest.raises(ValueError, match=r"axis must have shape \(L, 3\) = \(6, 3\)"):
        build(axis=m.axis.expand(2, -1, -1))
    with pytest.raises(TypeError, match="armature must have axis' dtype torch.float64"):
        build(armature=torch.ones(6))
    with pytest.raises(TypeError, match="q_lower must have axis' dtype .* device cpu, got "
                                        "torch.float64 on meta"):
        build(q_lower=torch.zeros(6, dtype=F64, device="meta"))
    assert m.to("meta", None).device.type == "meta" and m.to(None, torch.float32).dtype == \
        torch.float32


def test_frames_are_checked_where_they_are_used():
    """A frame put into model.frames by hand is checked when a function reads it (a link out
    of range gave a bare IndexError, a list p an error inside torch.stack)."""
    m = copy.copy(rb.torch_model("ur5"))
    m.frames = dict(m.frames)
    kin = tc.forward_kinematics(m, torch.zeros(6, dtype=F64))
    R, p = torch.eye(3, dtype=F64), torch.zeros(3, dtype=F64)
    for frame, exc, pattern in (
            (tc.Frame("x", 9, R, p), ValueError, r"link must be a link index in \[-1, 6\)"),
            (tc.Frame("x", True, R, p), ValueError, "link must be a link index"),
            (tc.Frame("y", 2, R, p), ValueError, "is named 'y': a frame's key must be its name"),
            (tc.Frame("x", 2, R, [0.0, 0.0, 0.0]), ValueError,
             r"p must be a tensor of shape \(3,\), got list"),
            (tc.Frame("x", 2, R.float(), p), TypeError, "R must have the model's dtype"),
            ((2, R, p), TypeError, "must be a torchcmtm.Frame, got tuple")):
        m.frames["x"] = frame
        with pytest.raises(exc, match=re.escape("model.frames['x']") + ".*" + pattern):
            tc.frame_motion(m, kin, ["tool0", "x"])
        with pytest.raises(exc, match=pattern):
            tc.ModelModule(m)                           # raw errors inside torch.stack before
        with pytest.raises(exc, match=pattern):
            m.to(torch.float32)
    m.frames["x"] = tc.Frame("x", 2, R, p)
    close(tc.frame_motion(m, kin, "x").p[0], kin.p[2], 0)
    assert tc.ModelModule(m).model().frames["x"].link == 2


def test_model_to_takes_a_device_or_dtype_positionally_as_tensor_to():
    """model.to("cpu") read the device as a dtype and was refused."""
    model = rb.torch_model("ur5")
    for m in (model.to("meta"), model.to(torch.device("meta")), model.to("meta", torch.float32),
              model.to(torch.float32, "meta"), model.to(torch.float32, device="meta")):
        assert m.device == torch.device("meta") and m.mass.device.type == "meta"
    assert model.to("meta", torch.float32).dtype == torch.float32
    for args, kwargs in (((torch.float32, torch.float64), {}), (("cpu", "meta"), {}),
                         (("cpu",), dict(device="meta")),
                         ((torch.float32,), dict(dtype=torch.float64))):
        with pytest.raises(TypeError, match="one dtype and one device at most"):
            model.to(*args, **kwargs)


@pytest.mark.parametrize("source", [None, 123, ["a.urdf"]], ids=["none", "int", "list"])
def test_from_urdf_source_type(source):
    with pytest.raises(TypeError, match="source must be a URDF file path .*or a URDF XML "
                                        f"document .*, got {type(source).__name__}"):
        Model.from_urdf(source)


def test_from_urdf_flag_types():
    with pytest.raises(TypeError, match="floating_base must be a bool, got 'yes'"):
        Model.from_urdf(MERGE_URDF, floating_base="yes")
    with pytest.raises(TypeError, match="check_inertia must be a bool, got 0"):
        Model.from_urdf(MERGE_URDF, check_inertia=0)


@pytest.mark.parametrize("pin_model", [None, "ur5", pin.Data], ids=["none", "str", "type"])
def test_from_pinocchio_argument_type(pin_model):
    with pytest.raises(TypeError, match="pin_model must be a pinocchio.Model, got"):
        Model.from_pinocchio(pin_model)


def test_builder_without_moving_joint():
    b = ModelBuilder()
    b.add_root("base")
    b.add_joint("f", "base", "l1", "fixed")
    with pytest.raises(ValueError, match="no moving joint"):
        b.build()


def test_model_constructor_checks_parent_order():
    model = rb.torch_model("ur5")
    with pytest.raises(ValueError, match="parents"):
        Model(model.joint_names, model.link_names, (1, 0, 1, 2, 3, 4), model.joint_types,
              model.axis, model.R_off, model.p_off, model.mass, model.com, model.inertia)


def test_model_constructor_gives_each_missing_limit_its_own_tensor():
    """One +inf tensor served q_upper, v_limit and tau_limit: writing one changed all three."""
    ur5 = rb.torch_model("ur5")
    model = Model(ur5.joint_names, ur5.link_names, ur5.parents, ur5.joint_types, ur5.axis,
                  ur5.R_off, ur5.p_off, ur5.mass, ur5.com, ur5.inertia)
    limits = (model.q_lower, model.q_upper, model.v_limit, model.tau_limit)
    assert len({t.data_ptr() for t in limits}) == 4
    model.tau_limit.fill_(50.0)
    assert torch.isinf(model.q_upper).all() and torch.isinf(model.v_limit).all()
    assert (model.q_lower == -math.inf).all()
    with pytest.raises(ValueError, match="continuous has 2 entries for 6 links"):
        Model(ur5.joint_names, ur5.link_names, ur5.parents, ur5.joint_types, ur5.axis,
              ur5.R_off, ur5.p_off, ur5.mass, ur5.com, ur5.inertia, continuous=[True, False])


def test_builder_names_and_ignored_arguments():
    """A new link may not take a frame's name (the frame was silently replaced), fixed joint
    names count as joint names, an unused axis is still checked, and a continuous joint
    is unbounded whatever lower/upper say (as the URDF loader makes it)."""
    b = ModelBuilder()
    b.add_root("base")
    b.add_joint("j1", "base", "l1", "revolute")
    b.add_frame("tip", "l1", p=(1.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="link name 'tip' is already the name of a frame"):
        b.add_joint("j2", "l1", "tip", "revolute")
    b.add_joint("f1", "l1", "l1_fixed", "fixed")
    with pytest.raises(ValueError, match="joint name 'f1' is used twice"):
        b.add_joint("f1", "l1", "other", "revolute")
    with pytest.raises(ValueError, match="joint name 'f1' is used twice"):
        b.add_joint("f1", "l1", "other", "fixed")
    with pytest.raises(TypeError, match="add_joint 's1': axis must be 3 numbers"):
        b.add_joint("s1", "l1", "ls", "spherical", axis="garbage")
    with pytest.raises(ValueError, match="add_joint 's1': axis must be finite"):
        b.add_joint("s1", "l1", "ls", "spherical", axis=(math.nan,) * 3)
    b.add_joint("s1", "l1", "ls", "spherical", axis=None)
    b.add_joint("c1", "ls", "lc", "continuous", lower=-1.0, upper=1.0)
    model = b.build()
    assert model.frames["tip"].link == 0 and float(model.frames["tip"].p[0]) == 1.0
    c = model.v_start[model.joint_index("c1")]
    assert model.q_lower[c] == -math.inf and model.q_upper[c] == math.inf


def test_frames_compare_by_identity_and_replace_copies_the_frame_table():
    model = rb.torch_model("ur5")
    f = next(iter(model.frames.values()))
    twin = model_module.Frame(f.name, f.link, f.R.clone(), f.p.clone())
    assert f == f and f != twin                        # raised: tensors have no truth value
    new = model.replace(mass=model.mass * 2)
    assert new.frames == model.frames and new.frames is not model.frames


def test_structure_tables_do_not_depend_on_the_default_device(monkeypatch):
    """The first build of a CPU model's tables under a meta default device failed (the K
    tables were made on the default device, then copied)."""
    model = rb.torch_model("ur5")
    monkeypatch.setattr(model_module, "_STRUCTURES", SharedCache(8))   # nothing cached
    with torch.device("meta"):
        fresh = model.rebuilt()
    assert fresh.K_dof.device.type == "cpu"
    assert torch.equal(fresh.K_full, model.K_full)


def test_from_pinocchio_unsupported_joint():
    pm = pin.Model()
    pm.addJoint(0, pin.JointModelPlanar(), pin.SE3.Identity(), "planar_joint")
    with pytest.raises(ValueError, match="planar_joint.*not supported"):
        Model.from_pinocchio(pm)


def test_builder_model_is_self_consistent():
    """Builder output: link names, types, limits and frames as declared."""
    b = ModelBuilder(name="arm")
    b.add_root("base")
    b.add_joint("j1", "base", "l1", "revolute", axis=(0, 0, 2), lower=-1.0, upper=1.5,
                velocity_limit=3.0, effort_limit=7.0)
    b.add_joint("j2", "l1", "l2", "spherical", p=(0.1, 0, 0))
    b.add_frame("tip", "l2", p=(0.2, 0, 0))
    model = b.build()
    assert model.name == "arm"
    assert model.link_names == ("l1", "l2") and model.joint_names == ("j1", "j2")
    assert model.joint_types == (JointType.REVOLUTE, JointType.SPHERICAL)
    close(model.axis[0], [0, 0, 1], 0)
    assert model.q_lower[0] == -1.0 and model.q_upper[0] == 1.5
    assert model.v_limit[0] == 3.0 and model.tau_limit[0] == 7.0
    assert torch.isinf(model.q_lower[1:]).all() and torch.isinf(model.q_upper[1:]).all()
    assert model.frames["tip"].link == 1
    close(model.frames["tip"].p, [0.2, 0, 0], 0)
    assert model.frames["base"].link == -1


# --- shared structure tables -------------------------------------------------------------------


def _with_axis(model: Model, axis: torch.Tensor) -> Model:
    """``model`` with other joint axes, through the public constructor."""
    return Model(model.joint_names, model.link_names, model.parents, model.joint_types, axis,
                 model.R_off, model.p_off, model.mass, model.com, model.inertia, model.frames,
                 continuous=model.continuous, name=model.name)


def test_joint_screws_per_joint_type():
    """``K_dof`` (eq. 35) of each DoF by joint type, and ``K_full = diag(K_i)``."""
    model, _ = _mixed_model()
    L, nv = model.n_links, model.nv
    z3, eye3 = torch.zeros(3, dtype=F64), torch.eye(3, dtype=F64)
    K_full = model.K_full.view(L, 6, nv)
    for i, (t, s, n) in enumerate(zip(model.joint_types, model.v_start, model.link_nv)):
        a = model.axis[i]
        ref = {JointType.REVOLUTE: torch.cat((z3, a))[None],
               JointType.PRISMATIC: torch.cat((a, z3))[None],
               JointType.SPHERICAL: torch.cat((torch.zeros(3, 3, dtype=F64), eye3), 1),
               JointType.FREE: torch.eye(6, dtype=F64)}[t]
        assert torch.equal(model.K_dof[s:s + n], ref), t
        assert torch.equal(K_full[i, :, s:s + n], ref.T)
        assert not K_full[i, :, :s].any() and not K_full[i, :, s + n:].any()
    assert {JointType.REVOLUTE, JointType.PRISMATIC, JointType.SPHERICAL,
            JointType.FREE} == set(model.joint_types)


def test_models_of_one_structure_share_their_index_tables():
    """A rebuilt model (as a layer makes in every forward) reuses the structure's index
    tables; the joint screws follow each model's own axes, and another dtype or structure
    has tables of its own."""
    model, pm = _mixed_model()
    again = model.rebuilt()
    assert again.ancestors is model.ancestors and again.level_links is model.level_links
    assert again.type_dofs is model.type_dofs and again.desc_cols is model.desc_cols
    flipped = _with_axis(model, -model.axis)
    assert flipped.ancestors is model.ancestors
    revolute = [i for i, t in enumerate(model.joint_types) if t == JointType.REVOLUTE]
    s = model.v_start[revolute[0]]
    assert torch.equal(flipped.K_dof[s], -model.K_dof[s]) and model.K_dof[s].any()
    m32 = model.to(torch.float32)
    assert m32.desc_cols.dtype == torch.float32 and m32.ancestors is not model.ancestors
    chain = rb.torch_model("ur5")
    assert chain.ancestors.shape == (6, 6) and chain.ancestors is not model.ancestors
    # a model sharing the tables computes what Pinocchio does
    q, qd, qdd = rb.random_state(again, seed=21)
    close(inverse_dynamics(again, q, qd, qdd).tau, rb.pin_rnea(pm, again, q, qd, qdd)[0], 1e-12)


def test_index_tables_first_made_in_inference_mode_serve_autograd(monkeypatch):
    """Tables first cached during a call under ``torch.inference_mode()`` are not inference
    tensors: a later model of the structure, made outside it, works with autograd."""
    model, _ = _mixed_model()
    q, qd, qdd = rb.random_state(model, seed=22)
    q = q.requires_grad_(True)
    (expected,) = torch.autograd.grad(inverse_dynamics(model, q, qd, qdd).tau.sum(), q)
    monkeypatch.setattr(model_module, "_STRUCTURES", SharedCache(256))
    with torch.inference_mode():
        model.rebuilt()
    later = model.rebuilt()
    assert not later.level_links[1].is_inference() and not later.ancestors.is_inference()
    (got,) = torch.autograd.grad(inverse_dynamics(later, q, qd, qdd).tau.sum(), q)
    assert torch.equal(got, expected)


def test_structure_table_cache_is_bounded(monkeypatch):
    monkeypatch.setattr(model_module, "_STRUCTURES", SharedCache(2))
    models = [rb.torch_model(name).rebuilt() for name in ("ur5", "panda", "solo12")]
    assert len(model_module._STRUCTURES) == 2
    keys = [key for key, _ in model_module._STRUCTURES.items()]
    assert [k[0] for k in keys] == [m.parents for m in models[1:]]


LIMITS = ("q_lower", "q_upper", "v_limit", "tau_limit")


@pytest.mark.parametrize("name", list(rb.ROBOT_FILES))
def test_both_loaders_give_the_same_limits(name):
    """from_urdf (the library's parser) and from_pinocchio (Pinocchio's parser, read at its
    idx_q / idx_v, which differ past a free root) agree on every DoF's limits."""
    floating = rb.ROBOT_FILES[name][1]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        ours = Model.from_urdf(rb.urdf_path(name), floating_base=floating)
    theirs = rb.torch_model(name)
    for key in LIMITS:
        assert getattr(ours, key).shape == (ours.nv,)
        assert torch.equal(getattr(ours, key), getattr(theirs, key)), key
    assert torch.isfinite(ours.v_limit).sum() >= 6 and torch.isfinite(ours.q_upper).sum() >= 6


_UNIT = '<inertia ixx="0.1" ixy="0" ixz="0" iyy="0.1" iyz="0" izz="0.1"/>'
LIMITS_URDF = f"""<robot name="lim">
 <link name="base"><inertial><mass value="1"/>{_UNIT}</inertial></link>
 <link name="l1"><inertial><mass value="1"/>{_UNIT}</inertial></link>
 <link name="l2"><inertial><mass value="1"/>{_UNIT}</inertial></link>
 <link name="l3"><inertial><origin xyz="0.1 0 0"/><mass value="1"/>{_UNIT}</inertial></link>
 <joint name="a" type="continuous"><parent link="base"/><child link="l1"/><axis xyz="0 0 1"/>
  <limit effort="11" velocity="2.5"/></joint>
 <joint name="b" type="revolute"><parent link="l1"/><child link="l2"/><origin xyz="0.3 0 0"/>
  <axis xyz="0 1 0"/><limit lower="-1.2" upper="0.7" effort="7" velocity="3"/></joint>
 <joint name="c" type="prismatic"><parent link="l2"/><child link="l3"/><origin xyz="0 0 0.2"/>
  <axis xyz="1 0 0"/><limit lower="-0.1" upper="0.4" effort="40" velocity="0.5"/></joint>
</robot>"""


def test_limits_of_a_small_urdf():
    """Both loaders give the limits written in the file (distinct values, so that a swap
    shows; the continuous joint is unbounded in position and shifts Pinocchio's idx_q)."""
    inf = math.inf
    want = ([-inf, -1.2, -0.1], [inf, 0.7, 0.4], [2.5, 3.0, 0.5], [11.0, 7.0, 40.0])
    for model in (Model.from_urdf(LIMITS_URDF),
                  Model.from_pinocchio(pin.buildModelFromXML(LIMITS_URDF))):
        for key, ref in zip(LIMITS, want):
            assert getattr(model, key).tolist() == ref, key


def test_model_to_converts_every_limit():
    model = Model.from_urdf(LIMITS_URDF)
    m32 = model.to(torch.float32)
    for name in LIMITS:
        t = getattr(m32, name)
        assert t.dtype == torch.float32, name
        assert torch.equal(t, getattr(model, name).float()), name


def test_model_constructor_checks_the_limit_shapes():
    """A limit tensor of the wrong length (e.g. read at the wrong index) is refused."""
    model = Model.from_urdf(LIMITS_URDF)
    args = (model.joint_names, model.link_names, model.parents, model.joint_types, model.axis,
            model.R_off, model.p_off, model.mass, model.com, model.inertia)
    with pytest.raises(ValueError, match=r"Model: v_limit must be a tensor of shape \(nv,\) "
                                         r"= \(3,\), got \(2,\)"):
        Model(*args, v_limit=model.v_limit[:2])
    with pytest.raises(ValueError, match=r"q_lower must be a tensor .* got list"):
        Model(*args, q_lower=[0.0, 0.0, 0.0])


def test_model_module_keeps_continuous_joints():
    """The Model a layer rebuilds keeps the continuous flags: its Pinocchio configuration has
    Pinocchio's width (cos, sin of the continuous joint) and gives Pinocchio's poses."""
    from torchcmtm.layers import ModelModule

    model = Model.from_urdf(LIMITS_URDF)
    pm = pin.buildModelFromXML(LIMITS_URDF)
    rebuilt = ModelModule(model).model()
    assert rebuilt.continuous == model.continuous == (True, False, False)
    q = torch.tensor([2.5, -0.4, 0.2], dtype=torch.float64)
    qp = rebuilt.q_to_pinocchio(q)
    assert qp.shape == (pm.nq,) == (4,)
    data = pm.createData()
    pin.forwardKinematics(pm, data, qp.numpy())
    kin = forward_kinematics(rebuilt, q)
    for i in range(1, pm.njoints):
        np.testing.assert_allclose(kin.R[i - 1].numpy(), data.oMi[i].rotation, atol=1e-14)
        np.testing.assert_allclose(kin.p[i - 1].numpy(), data.oMi[i].translation, atol=1e-14)
