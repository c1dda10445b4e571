"""Kinetic and potential energy against Pinocchio, against the mass matrix, the gravity
torques and the power of the inverse dynamics' torques; batching, gradients, checks."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest
import robots as rb
import torch

from torchcmtm import (
    integrate,
    inverse_dynamics,
    kinetic_energy,
    mass_matrix,
    potential_energy,
)

F64 = torch.float64
G = (0.3, -0.2, -9.7)


def close(a, b, tol: float) -> None:
    err = rb.rel_err(a, b)
    assert err <= tol, f"relative error {err:.3e} > {tol:.1e}"


def pin_energies(pm, model, q, qd, gravity):
    """Pinocchio's computeKineticEnergy / computePotentialEnergy, gravity set on a copy."""
    pm = pin.Model(pm)
    pm.gravity.linear = np.asarray(gravity, dtype=np.float64)
    data = pm.createData()
    qp, vp = rb.pin_config(model, q), rb.np64(qd)
    return pin.computeKineticEnergy(pm, data, qp, vp), pin.computePotentialEnergy(pm, data, qp)


def models():
    for name in rb.ROBOT_FILES:
        yield name, rb.torch_model(name), rb.cached_pin_model(name)
    for name in rb.TREES:
        _, pm, model = rb.tree(name, seed=3)
        yield name, model, pm


@pytest.mark.filterwarnings("ignore:URDF links without <inertial>", "ignore:mimic joints")
def test_energies_match_pinocchio():
    for name, model, pm in models():
        for seed in range(3):
            q, qd, _ = rb.random_state(model, seed)
            for g in ((0.0, 0.0, -9.81), G):
                T, U = pin_energies(pm, model, q, qd, g)
                close(kinetic_energy(model, q, qd), T, 1e-13)
                close(potential_energy(model, q, gravity=g), U, 1e-13)
        assert potential_energy(model, q).item() == pytest.approx(
            pin_energies(pm, model, q, qd, (0.0, 0.0, -9.81))[1], rel=1e-13, abs=1e-13), name


def test_kinetic_energy_is_the_mass_matrix_quadratic_form():
    for name in ("solo12", "talos_reduced"):
        model = rb.torch_model(name)
        q, qd, _ = rb.random_state(model, 4, batch=(3,))
        H = mass_matrix(model, q)
        close(kinetic_energy(model, q, qd), 0.5 * (qd[..., None, :] @ H @ qd[..., None])[..., 0, 0],
              1e-13)


def test_potential_gradient_in_tangent_coordinates_is_the_gravity_torque():
    """dU/dtheta along q (+) v at v = 0 (free root and spherical joints included) equals
    the torques of zero velocity and acceleration."""
    for model in (rb.torch_model("solo12"), rb.tree("floating_branched", seed=5)[2]):
        q = rb.random_state(model, 6)[0]
        dU = torch.func.jacrev(lambda v, q=q, model=model: potential_energy(
            model, integrate(model, q, v), gravity=G))(torch.zeros(model.nv, dtype=F64))
        close(dU, inverse_dynamics(model, q, gravity=G).tau, 1e-12)


def test_power_of_the_torques_is_the_rate_of_energy():
    """d/dt (T + U) along q + t qd + t^2/2 qdd, qd + t qdd equals qd . tau (fixed bases)."""
    for name in ("panda", "ur5"):
        model = rb.torch_model(name)
        q, qd, qdd = rb.random_state(model, 7)

        def energy(t, model=model, q=q, qd=qd, qdd=qdd):
            qt, vt = q + t * qd + 0.5 * t**2 * qdd, qd + t * qdd
            return kinetic_energy(model, qt, vt) + potential_energy(model, qt, gravity=G)

        rate = torch.func.jacfwd(energy)(torch.zeros((), dtype=F64))
        tau = inverse_dynamics(model, q, qd, qdd, gravity=G).tau
        close(rate, qd @ tau, 1e-12)


def test_batches_broadcast_and_equal_looping():
    model = rb.torch_model("solo12")
    q, qd, _ = rb.random_state(model, 8, batch=(4, 1))
    qd = qd.expand(4, 3, -1) * torch.arange(1.0, 4.0, dtype=F64)[:, None]
    g = torch.tensor([[0.0, 0.0, -9.81], list(G), [1.0, 0.0, 0.0]], dtype=F64)
    T, U = kinetic_energy(model, q, qd), potential_energy(model, q, gravity=g)
    assert T.shape == (4, 3) and U.shape == (4, 3)
    for i in range(4):
        for j in range(3):
            close(T[i, j], kinetic_energy(model, q[i, 0], qd[i, j]), 1e-15)
            close(U[i, j], potential_energy(model, q[i, 0], gravity=g[j]), 1e-15)
    assert torch.equal(potential_energy(model, q, gravity=None), torch.zeros(4, 1, dtype=F64))


def test_parameter_batches_and_gradients():
    """A batch of models' parameters gives a batch of energies; autograd reaches the masses
    and the state."""
    model = rb.torch_model("ur5")
    mass = model.mass * torch.tensor([[1.0], [2.0]], dtype=F64)
    two = model.replace(mass=mass)
    q, qd, _ = rb.random_state(model, 9)
    T, U = kinetic_energy(two, q, qd), potential_energy(two, q)
    assert T.shape == U.shape == (2,)
    close(U[1], 2 * U[0], 1e-14)
    m = model.mass.clone().requires_grad_(True)
    qg, qdg = q.clone().requires_grad_(True), qd.clone().requires_grad_(True)
    (kinetic_energy(model.replace(mass=m), qg, qdg)
     + potential_energy(model.replace(mass=m), qg)).backward()
    close(qdg.grad, mass_matrix(model, q) @ qd, 1e-13)
    close(qg.grad, inverse_dynamics(model, q, gravity=(0.0, 0.0, -9.81)).tau
          + torch.func.grad(lambda x: kinetic_energy(model, x, qd))(q), 1e-12)
    assert m.grad is not None and torch.isfinite(m.grad).all()


def test_float32_and_no_mutation():
    model = rb.torch_model("talos_reduced")
    q, qd, _ = rb.random_state(model, 10)
    copies = (q.clone(), qd.clone())
    T64, U64 = kinetic_energy(model, q, qd), potential_energy(model, q)
    assert torch.equal(q, copies[0]) and torch.equal(qd, copies[1])
    m32 = model.to(torch.float32)
    T32, U32 = kinetic_energy(m32, q.float(), qd.float()), potential_energy(m32, q.float())
    assert T32.dtype == U32.dtype == torch.float32
    close(T32, T64, 1e-5)
    close(U32, U64, 1e-5)


@pytest.mark.parametrize("call, exc, match", [
    (lambda m: kinetic_energy(m, torch.zeros(5, dtype=F64), torch.zeros(6, dtype=F64)),
     ValueError, r"\bq must"),
    (lambda m: kinetic_energy(m, torch.zeros(6, dtype=F64), torch.zeros(7, dtype=F64)),
     ValueError, r"\bqd must"),
    (lambda m: kinetic_energy(m, torch.zeros(6, dtype=F64), None), TypeError, r"\bqd\b"),
    (lambda m: potential_energy(m, torch.zeros(6, dtype=torch.int64)), TypeError,
     r"\bq has dtype"),
    (lambda m: potential_energy(m, torch.zeros(6, dtype=F64), gravity=(0.0, -9.81)),
     ValueError, "gravity"),
    (lambda m: potential_energy(m, torch.zeros(2, 6, dtype=F64),
                                gravity=torch.zeros(3, 3, dtype=F64)), ValueError, "gravity"),
])
def test_bad_inputs_raise(call, exc, match):
    with pytest.raises(exc, match=match):
        call(rb.torch_model("ur5"))
