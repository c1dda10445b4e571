"""Warm calls neither convert Python data to tensors nor read tensor data on the host.

On a GPU, ``torch.tensor(list, device="cuda")`` is a host-to-device copy that synchronises,
and ``item``/``tolist``/``bool`` of a tensor wait for the device: either, once per call,
serialises the host with the GPU.  This CPU-side check records them, and ``Tensor.to`` calls
that name a device (copies between devices where the tensor lives elsewhere), in the second
call of each public function and layer, after caches are warm (a
:class:`~torch.overrides.TorchFunctionMode` sees factory functions and tensor methods).
Synchronisations inside an operator (e.g. the error check of ``torch.linalg.solve``, which the
library does not call) are not seen here; on a GPU, ``torch.cuda.set_sync_debug_mode`` sees
them too.

The probe also records factory functions (``zeros``, ``eye``, ``arange``, ...) called without
a device, which would make CPU tensors next to a GPU model.

The same calls also run, cold and warm, on a model on the ``meta`` device (tensors without
data).  There a read of tensor data raises, and so does a CPU tensor combined elementwise,
concatenated, stacked or index-added with the model's tensors.  Meta kernels do not check the
devices of every operator (matrix products, ``gather`` and ``index_select`` with a CPU
operand pass), so a second probe records every torch call whose tensor arguments lie on more
than one device, as a CUDA kernel would refuse them (a CPU scalar tensor included, which CUDA
accepts in elementwise operations only).

Torch runs an autograd Function's ``backward``, and its ``forward`` under a ``torch.func``
transform, without the caller's function modes; :func:`probing` enters the probe there too,
so the layers' analytical backward passes are checked like the rest.
"""

from __future__ import annotations

import contextlib
import sys
import traceback
from collections import Counter

import pytest
import torch
from robots import build_torch, random_spec, tensors_in
from torch.overrides import TorchFunctionMode
from torch.utils._pytree import tree_leaves

import torchcmtm as tc
from torchcmtm.layers import InverseDynamicsFunction
from torchcmtm.simulation import ForwardDynamicsFunction

F64 = torch.float64
# host reads of tensor data, conversions of Python data to tensors, and copies between devices
# (``to`` with a device, ``cuda``)
WATCHED = {"item", "tolist", "__bool__", "__int__", "__float__", "__index__", "numpy", "cpu",
           "nonzero", "tensor", "as_tensor", "cuda"}
# factory functions, which make CPU tensors unless given a device
FACTORIES = {"zeros", "ones", "eye", "arange", "full", "empty", "empty_strided", "linspace",
             "rand", "randn", "randint", "scalar_tensor"}


def _moves(name: str, args, kwargs) -> bool:
    """Whether a ``Tensor.to`` call names a device."""
    return name == "to" and ("device" in kwargs or any(
        isinstance(a, (torch.device, str)) for a in args[1:]))


def _caller() -> str:
    """The library line (file:line) that made the current torch call, or "test"."""
    lib = [f for f in traceback.extract_stack()[:-2] if "torchcmtm" in f.filename]
    return f"{lib[-1].filename.rsplit('/', 1)[-1]}:{lib[-1].lineno}" if lib else "test"


class _Probe(TorchFunctionMode):
    """Counts in ``calls`` what :meth:`record` returns for each torch call made within the
    context (None: nothing), and runs the call."""

    def __init__(self):
        super().__init__()
        self.calls: Counter = Counter()

    def record(self, func, args, kwargs):
        raise NotImplementedError

    def __torch_function__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        key = self.record(func, args, kwargs)
        if key is not None:
            self.calls[key] += 1
        return func(*args, **kwargs)


class HostTraffic(_Probe):
    """Records the watched calls made within the context, with the library line making them."""

    def record(self, func, args, kwargs):
        name = getattr(func, "__name__", "")
        if (name in WATCHED or _moves(name, args, kwargs)
                or (name in FACTORIES and "device" not in kwargs)):
            return name, _caller()
        return None


class DeviceMix(_Probe):
    """Records the torch calls whose tensor arguments (in lists too, as for ``cat``) lie on
    more than one device, by function, devices and library line."""

    def record(self, func, args, kwargs):
        devices = {x.device.type for x in tree_leaves((args, kwargs))
                   if isinstance(x, torch.Tensor)}
        if len(devices) > 1:
            return getattr(func, "__name__", str(func)), tuple(sorted(devices)), _caller()
        return None


# the library's autograd Functions, whose forward and backward torch may run without the
# caller's function modes
FUNCTIONS = (InverseDynamicsFunction, ForwardDynamicsFunction)


def _entering(mode: TorchFunctionMode, method):
    """``method`` run inside ``mode`` when no function mode is active (torch removed it)."""
    def run(*args):
        if torch._C._len_torch_function_stack():
            return method(*args)
        with mode:
            return method(*args)
    return staticmethod(run)


@contextlib.contextmanager
def probing(mode: TorchFunctionMode):
    """Enters ``mode``, and re-enters it inside the library's Functions' forward and backward
    (see the module doc); the methods are restored on exit."""
    with pytest.MonkeyPatch.context() as patch:
        for cls in FUNCTIONS:
            for name in ("forward", "backward"):
                patch.setattr(cls, name, _entering(mode, getattr(cls, name)))
        with mode:
            yield mode


MODEL = build_torch(random_spec(["free", "revolute", "spherical", "prismatic", "revolute",
                                 "revolute"], [-1, 0, 1, 0, 3, 3], seed=3))
B = 3


def _cases(m):
    """The calls checked, on the device of the model ``m``."""
    g = torch.Generator().manual_seed(4)
    q, qd, qdd, tau = (0.3 * torch.randn(B, m.nv, generator=g, dtype=F64).to(m.device)
                       for _ in range(4))
    frames = list(m.frames)[:2]
    wrench = 0.1 * torch.randn(m.n_links, 6, generator=g, dtype=F64).to(m.device)
    qg = q.clone().requires_grad_(True)

    def backward(out):
        return torch.autograd.grad((out[0] if isinstance(out, tuple) else out).sum(), qg)

    layer_id = tc.InverseDynamics(m)
    layer_idq = tc.InverseDynamics(m, coords="q", return_wrenches=True)
    learnable = tc.InverseDynamics(tc.ModelModule(m, learnable=("mass", "com")))
    layer_J, layer_Jq = tc.TorqueJacobian(m), tc.TorqueJacobian(m, coords="q", rows=[1])
    layer_fk, layer_fd = tc.ForwardKinematics(m, frames), tc.ForwardDynamics(m)
    return {
        "inverse_dynamics": lambda: tc.inverse_dynamics(m, q, qd, qdd),
        "frame_motion": lambda: tc.frame_motion(m, tc.forward_kinematics(m, q, qd, qdd),
                                                frames),
        "classical_acceleration": lambda: tc.classical_acceleration(*tc.frame_motion(
            m, tc.forward_kinematics(m, q, qd, qdd), frames)[2:]),
        "coriolis_matrix": lambda: tc.coriolis_matrix(m, q, qd),
        "energies": lambda: (tc.kinetic_energy(m, q, qd), tc.potential_energy(m, q),
                             tc.potential_energy(m, q, gravity=None)),
        "torque_jacobian": lambda: tc.torque_jacobian(m, q, qd, qdd),
        "torque_jacobian_q_rows": lambda: tc.torque_jacobian(m, q, qd, qdd, coords="q",
                                                             rows=[m.joint_names[0], 2]),
        "joint_wrench_jacobian": lambda: tc.joint_wrench_jacobian(m, q, qd, qdd),
        "link_motion_jacobian": lambda: tc.link_motion_jacobian(m, q, qd, qdd, links=[1, 4]),
        "frame_jacobian": lambda: (tc.frame_jacobian(m, frames, q, "world"),
                                   tc.frame_jacobian(m, frames, q, "local", coords="q")),
        "frame_motion_jacobian": lambda: tc.frame_motion_jacobian(m, frames, q, qd, qdd),
        "classical_acceleration_jacobian": lambda: tc.classical_acceleration_jacobian(
            m, frames, q, qd, qdd, coords="q", gravity=(0.0, 0.0, -9.81)),
        "link_force_jacobian": lambda: tc.link_force_jacobian(m, q, qd, qdd),
        "torque_vjp": lambda: tc.torque_vjp(m, q, qd, qdd, tau),
        "coordinate_jet": lambda: tc.coordinate_jet(m, q, qd, qdd),
        "forward_dynamics_derivatives_q": lambda: tc.forward_dynamics_derivatives(
            m, q, qd, tau, coords="q"),
        "integrate_difference": lambda: tc.difference(m, q, tc.integrate(m, qd, qdd)),
        "rollout": lambda: tc.rollout(m, q, qd, tau[:, None].expand(B, 3, m.nv), 0.01),
        "rollout_callables": lambda: tc.rollout(
            m, q, qd, lambda k, q, qd: -q - qd, 0.01, n_steps=3,
            f_ext=lambda k, q, qd: wrench * qd[..., :1, None]),
        "centroidal_derivatives": lambda: tc.centroidal_derivatives(m, q, qd, qdd),
        "com_jacobian": lambda: tc.com_jacobian(m, q),
        "joint_wrench_regressor": lambda: tc.joint_wrench_regressor(m, q, qd, qdd),
        "InverseDynamics_backward": lambda: backward(layer_id(qg, qd, qdd)),
        "InverseDynamics_q_wrenches_backward": lambda: backward(layer_idq(qg, qd, qdd)),
        "InverseDynamics_learnable_backward": lambda: torch.autograd.grad(
            learnable(qg, qd, qdd).sum(), [qg, *learnable.parameters()]),
        "InverseDynamics_values": lambda: layer_id(q, qd, qdd),
        "TorqueJacobian": lambda: (layer_J(q, qd, qdd), layer_Jq(q, qd, qdd)),
        "ForwardKinematics": lambda: layer_fk(q),
        "ForwardDynamics_backward": lambda: backward(layer_fd(qg, qd, tau)),
        "InverseDynamics_vmap_jacrev": lambda: torch.func.vmap(torch.func.jacrev(layer_id))(
            q, qd, qdd),
        "ForwardDynamics_vmap_grad": lambda: torch.func.vmap(torch.func.grad(
            lambda x, a, b: layer_fd(x, a, b).sum()))(q, qd, tau),
    }


CASES = _cases(MODEL)


@pytest.mark.parametrize("name", list(CASES))
def test_warm_calls_make_no_host_transfers(name):
    call = CASES[name]
    call()                                                    # fills the caches
    with probing(HostTraffic()) as traffic:
        call()
    assert not traffic.calls, dict(traffic.calls)


META_CASES = _cases(MODEL.to(device="meta"))


@pytest.mark.parametrize("name", list(CASES))
def test_cold_and_warm_calls_run_on_a_model_off_the_cpu(name):
    expected = [(x.shape, x.dtype) for x in tensors_in(CASES[name]())]
    for _ in range(2):                        # the first call fills that device's caches
        with probing(DeviceMix()) as mix:
            out = tensors_in(META_CASES[name]())
        assert not mix.calls, dict(mix.calls)
        assert [(x.shape, x.dtype) for x in out] == expected
        assert {x.device.type for x in out} == {"meta"}


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_warm_cuda_calls_do_not_synchronise():
    """On a GPU: CUDA's own synchronisation check, which also sees syncs inside operators."""
    failed = {}
    for name, call in _cases(MODEL.to(device="cuda")).items():
        call()
        torch.cuda.synchronize()
        torch.cuda.set_sync_debug_mode("error")
        try:
            call()
        except RuntimeError as e:
            failed[name] = str(e).splitlines()[0]
        finally:
            torch.cuda.set_sync_debug_mode("default")
    assert not failed, failed


def test_the_probe_sees_conversions_and_host_reads():
    traffic = HostTraffic()
    with traffic:
        x = torch.tensor([1.0, 2.0])
        torch.as_tensor((1.0,))
        x.sum().item()
        x.tolist()
        bool(x[0])
        x.to("cpu")
        x.to(torch.float32)
        torch.zeros(3, dtype=torch.float64)
        torch.eye(3, device=x.device)
    assert {name for name, _ in traffic.calls} == {"tensor", "as_tensor", "item", "tolist",
                                                    "__bool__", "to", "zeros"}


def test_the_device_probe_sees_a_cpu_operand_of_any_operator():
    a = torch.empty(3, 3, device="meta")
    with DeviceMix() as mix:
        a @ torch.ones(3, 3)
        a.index_select(0, torch.tensor([0]))
        a[torch.tensor([1])]
        a + torch.tensor(1.0)
        a @ a
    assert {name for name, _, _ in mix.calls} == {"matmul", "index_select", "__getitem__",
                                                  "add"}


class _Functions(_Probe):
    """Counts the torch calls made inside each library function, by qualified name."""

    def record(self, func, args, kwargs):
        frame, names = sys._getframe(1), set()
        while frame is not None:
            if "torchcmtm" in frame.f_code.co_filename:
                names.add(frame.f_code.co_qualname)
            frame = frame.f_back
        self.calls.update(names)
        return None


@pytest.mark.parametrize("name, function", [
    ("InverseDynamics_backward", "InverseDynamicsFunction"),
    ("ForwardDynamics_backward", "ForwardDynamicsFunction"),
    ("InverseDynamics_vmap_jacrev", "InverseDynamicsFunction")])
def test_the_probes_reach_into_the_functions(name, function):
    methods = {(cls, m): cls.__dict__[m] for cls in FUNCTIONS for m in ("forward", "backward")}
    with _Functions() as plain:
        CASES[name]()
    with probing(_Functions()) as probed:
        CASES[name]()
    assert plain.calls[f"{function}.backward"] == 0 < probed.calls[f"{function}.backward"]
    if "vmap" in name:                        # the transform hides the Function's forward
        assert plain.calls[f"{function}.forward"] == 0 < probed.calls[f"{function}.forward"]
    else:
        assert probed.calls[f"{function}.forward"] == plain.calls[f"{function}.forward"] > 0
    assert all(cls.__dict__[m] is f for (cls, m), f in methods.items())      # restored
