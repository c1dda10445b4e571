"""torchcmtm: batched kinematics, inverse dynamics and their analytical Jacobians (CMTM)."""

from ._checks import check_finite
from .dynamics import Dynamics, inverse_dynamics
from .jacobians import (
    CoordinateJet,
    Jacobian,
    composite_blocks,
    coordinate_jet,
    joint_wrench_jacobian,
    link_force_jacobian,
    link_motion_jacobian,
    torque_jacobian,
    velocity_from_qdot,
)
from .kinematics import FrameMotion, Kinematics, forward_kinematics, frame_motion
from .layers import (
    ForwardKinematics,
    InverseDynamics,
    InverseDynamicsFunction,
    ModelModule,
    TorqueJacobian,
    inverse_dynamics_ad,
)
from .model import Frame, JointType, Model, ModelBuilder

__all__ = [
    "Model",
    "ModelBuilder",
    "JointType",
    "Frame",
    "forward_kinematics",
    "frame_motion",
    "Kinematics",
    "FrameMotion",
    "inverse_dynamics",
    "Dynamics",
    "Jacobian",
    "CoordinateJet",
    "link_motion_jacobian",
    "link_force_jacobian",
    "joint_wrench_jacobian",
    "torque_jacobian",
    "composite_blocks",
    "coordinate_jet",
    "velocity_from_qdot",
    "check_finite",
    "ModelModule",
    "InverseDynamics",
    "InverseDynamicsFunction",
    "inverse_dynamics_ad",
    "ForwardKinematics",
    "TorqueJacobian",
]
