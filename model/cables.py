"""The cables' elastic properties: free lengths, axial stiffness EA/l, the pretension stretch.

Per cable, shape (18,), C1 first; SI units (m, N, N/m).
"""

from __future__ import annotations

import numpy as np

from model.params import RobotParams


def cable_free_lengths(params: RobotParams) -> np.ndarray:
    """Nominal free length of each cable from the motor to its anchor, straight arm, (18,), m."""
    from model.export import cable_length_offsets
    from model.kinematics import cable_zero_lengths

    return params.cable_base_length + cable_length_offsets(params) + cable_zero_lengths(params)


def cable_stiffnesses(params: RobotParams) -> np.ndarray:
    """Axial stiffness EA/l (18,) N/m of each cable over its free length (the straight arm); EA
    as built when the robot is calibrated."""
    return params.axial_stiffness_array() / cable_free_lengths(params)


def preload(tensions: np.ndarray, params: RobotParams, free_lengths: np.ndarray | None = None) -> np.ndarray:
    """Elastic stretch (18,) m of each cable under ``tensions`` (18,) N: T l / EA."""
    lengths = cable_free_lengths(params) if free_lengths is None else free_lengths
    return np.asarray(tensions) * lengths / params.axial_stiffness_array()
