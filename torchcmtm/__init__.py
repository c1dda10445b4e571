"""torchcmtm: batched kinematics, inverse dynamics and their analytical Jacobians (CMTM)."""

from ._batching import compile_options
from ._checks import check_finite
from .centroidal import (
    Centroidal,
    CentroidalDerivatives,
    center_of_mass,
    centroidal_derivatives,
    centroidal_momentum,
    centroidal_momentum_matrix,
    com_jacobian,
)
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
    torque_vjp,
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
from .regressor import (
    inertia_from_parameters,
    inertial_parameters,
    joint_torque_regressor,
    joint_wrench_regressor,
)
from .simulation import (
    ForwardDynamics,
    ForwardDynamicsDerivatives,
    Rollout,
    forward_dynamics,
    forward_dynamics_ad,
    forward_dynamics_derivatives,
    integrate,
    mass_matrix,
    rollout,
)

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
    "torque_vjp",
    "composite_blocks",
    "coordinate_jet",
    "velocity_from_qdot",
    "check_finite",
    "compile_options",
    "ModelModule",
    "InverseDynamics",
    "InverseDynamicsFunction",
    "inverse_dynamics_ad",
    "ForwardKinematics",
    "TorqueJacobian",
    "forward_dynamics",
    "forward_dynamics_derivatives",
    "ForwardDynamicsDerivatives",
    "forward_dynamics_ad",
    "ForwardDynamics",
    "integrate",
    "rollout",
    "Rollout",
    "mass_matrix",
    "inertial_parameters",
    "inertia_from_parameters",
    "joint_torque_regressor",
    "joint_wrench_regressor",
    "center_of_mass",
    "com_jacobian",
    "centroidal_momentum",
    "centroidal_momentum_matrix",
    "centroidal_derivatives",
    "Centroidal",
    "CentroidalDerivatives",
]
