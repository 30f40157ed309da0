"""Control laws of section 5: open-loop, single-loop (pose) and dual-loop (force + pose).

Pure computation, no I/O: a :class:`CableController` turns, once per control period, the
desired cable quantities and the measured ones into 18 motor displacements L_s (m, positive
= cable paid out). Everything is per cable, shape (18,):

- L_T: cable theory lengths, ``C_s(A_D) - C_s(0)`` (the desired pseudo lengths relative to
  the cable zero lengths), D_F: the same from the measured angles A_F (section 5.2).
- T_T: the driving tensions from the inverse dynamics at the desired state, T_F: the
  measured tensions (force transducers).
- The pretension preload: each cable is hauled in by the elastic stretch its tension
  T_T causes over its free length (E_thi of section 5.1), ``T_T * free_length / EA``.

Open loop: ``L_s = L_T - preload``. Single loop: the pose loop of eq 30 alone. Dual loop:
eq 29 on T_F - T_T and eq 30 on L_T - D_F, summed (eq 31), through the weighted PID of
eqs 32-33, ``L_s = L_T - preload + E`` (eq 34).

Eqs 32-33 read ``E = K_PA e_s + K_DA (e_s - e_s') + K_IA S_E'`` and ``S_E = E + rho S_E'``:
S_E obeys ``S_E = K_PA e_s + K_DA de_s + (K_IA + rho) S_E'``, so it integrates when
``K_IA + rho = 1`` and leaks otherwise. Table 1 (``paper`` preset) has K_IA + rho <= 0.31:
a strongly leaky accumulator whose steady correction is bounded by about
``K_PA |e|max / (1 - K_IA - rho)``, i.e. a few hundredths of a millimetre with the 0.02 mm
clamps, too little to remove the open-loop errors of tenths of a degree (a tenth of a
millimetre of cable). The ``tuned`` preset keeps the equations and sets K_IA = 1 - rho, which
makes them the integral action that section 5.2's iteration ``L_R <- L_R + L_T - D_F``
describes, with gains chosen for the simulated robot (docs/control.md has the reasoning).

The gains, their bounds and presets are :mod:`model.gains`; the cables' elastic properties
:mod:`model.cables`.
"""

from __future__ import annotations

from enum import Enum

import numpy as np

from model.cables import cable_free_lengths, preload
from model.gains import TUNED_GAINS, ControlGains
from model.params import JOINT_CABLES, N_CABLES, RobotParams


class ControlMode(str, Enum):
    OPEN = "open"
    SINGLE = "single"
    DUAL = "dual"


def open_loop_command(theory_lengths: np.ndarray, desired_tensions: np.ndarray, params: RobotParams,
                      free_lengths: np.ndarray | None = None) -> np.ndarray:
    """Open-loop motor displacements: L_s = L_T - T_T l / EA - z, all (18,), m; ``z`` the cables'
    encoder-zero errors (zero unless the robot is calibrated)."""
    return np.asarray(theory_lengths) - preload(desired_tensions, params, free_lengths) - params.zero_offset_array()


class CableController:
    """The per-cable controller of Figure 9, for one of the three modes.

    Call :meth:`update` once per control period with (18,) arrays; it returns L_s (18,) m.
    :meth:`reset_from` restarts the internal state from the current motor command (bumpless
    start or mode switch: the next command continues from ``motor_command`` without a jump).
    """

    def __init__(self, params: RobotParams, gains: ControlGains = TUNED_GAINS,
                 mode: ControlMode = ControlMode.DUAL):
        self.params = params
        self.free_lengths = cable_free_lengths(params)
        self.mode = ControlMode(mode)
        self.set_gains(gains)
        self._correction = np.zeros(N_CABLES)     # E of eq 32
        self._sum = np.zeros(N_CABLES)            # S_E of eq 33
        self._prev_force_error = None             # Delta T' of eq 29
        self._prev_pose_error = None              # Delta L' of eq 30
        self._prev_es = np.zeros(N_CABLES)        # e_s' of eq 32
        self.last_e1 = np.zeros(N_CABLES)
        self.last_e2 = np.zeros(N_CABLES)

    # ------------------------------------------------------------------ configuration
    def set_gains(self, gains: ControlGains) -> None:
        self.gains = gains
        self._g = gains.arrays()

    @property
    def correction(self) -> np.ndarray:
        """The integrated correction E (18,), m (a copy)."""
        return self._correction.copy()

    def set_mode(self, mode: ControlMode, motor_command: np.ndarray, theory_lengths: np.ndarray,
                 desired_tensions: np.ndarray) -> None:
        """Switch mode without a jump of the motor command."""
        self.mode = ControlMode(mode)
        self.reset_from(motor_command, theory_lengths, desired_tensions)

    def reset_from(self, motor_command: np.ndarray, theory_lengths: np.ndarray,
                   desired_tensions: np.ndarray) -> None:
        """Restart the integrators so that the current ``motor_command`` (18,) m is reproduced."""
        feedforward = self._feedforward(theory_lengths, desired_tensions)
        e0 = np.asarray(motor_command, dtype=float) - feedforward
        self._correction = e0.copy()
        k_ia = self._g["k_ia"]
        # E = K_IA S_E' at the first tick (e_s = 0): S_E' = E / K_IA (0 where K_IA = 0).
        self._sum = np.divide(e0, k_ia, out=np.zeros(N_CABLES), where=k_ia > 0)
        self._prev_force_error = None
        self._prev_pose_error = None
        self._prev_es = np.zeros(N_CABLES)
        self.last_e1 = np.zeros(N_CABLES)
        self.last_e2 = np.zeros(N_CABLES)

    def hold_correction(self, correction: np.ndarray) -> None:
        """Open loop only: set the held correction E (18,) m, e.g. to ramp it out at start-up."""
        if self.mode is not ControlMode.OPEN:
            raise ValueError("a held correction applies to open-loop mode only")
        self._correction = np.asarray(correction, dtype=float).copy()

    def _feedforward(self, theory_lengths, desired_tensions) -> np.ndarray:
        if self.gains.preload:
            return open_loop_command(theory_lengths, desired_tensions, self.params, self.free_lengths)
        return np.asarray(theory_lengths, dtype=float).copy()

    # ------------------------------------------------------------------ the law
    def update(self, theory_lengths: np.ndarray, measured_distances: np.ndarray,
               desired_tensions: np.ndarray, measured_tensions: np.ndarray) -> np.ndarray:
        """One control period: L_T, D_F (m), T_T, T_F (N), all (18,) -> L_s (18,) m."""
        feedforward = self._feedforward(theory_lengths, desired_tensions)
        if self.mode is ControlMode.OPEN:
            return feedforward + self._correction    # the correction held at a switch to open loop
        g = self._g
        pose_error = np.asarray(theory_lengths) - np.asarray(measured_distances)     # Delta L
        prev = pose_error if self._prev_pose_error is None else self._prev_pose_error
        e2 = np.clip(g["k_pp"] * pose_error + g["k_dp"] * (pose_error - prev), -g["e2_clamp"], g["e2_clamp"])
        self._prev_pose_error = pose_error
        if self.mode is ControlMode.DUAL:
            force_error = np.asarray(measured_tensions) - np.asarray(desired_tensions)  # Delta T
            if self.gains.force_error == "joint_common":
                common = force_error[JOINT_CABLES].mean(axis=1)          # (6,), one per joint
                force_error = np.empty(N_CABLES)
                force_error[JOINT_CABLES] = common[:, None]
            prev_f = force_error if self._prev_force_error is None else self._prev_force_error
            e1 = np.clip(g["k_pf"] * force_error + g["k_df"] * (force_error - prev_f),
                         -g["e1_clamp"], g["e1_clamp"])
            self._prev_force_error = force_error
        else:
            e1 = np.zeros(N_CABLES)
        e_s = e1 + e2                                                                  # eq 31
        correction = g["k_pa"] * e_s + g["k_da"] * (e_s - self._prev_es) + g["k_ia"] * self._sum   # eq 32
        self._sum = correction + g["rho"] * self._sum                                  # eq 33
        self._prev_es = e_s
        self._correction = correction
        self.last_e1, self.last_e2 = e1, e2
        return feedforward + correction                                                # eq 34
