"""The physical plant: MuJoCo rigid bodies, cables, drives, and the ground truth.

:class:`Plant` owns one MuJoCo model of the as-built arm (``drivers.sim.asbuilt``) and steps
it. Per physics step (``cables``, ``motors`` hold the physics and its reasoning)::

    mj_step2            integrate t -> t + dt with the forces computed at t
    mj_step1            positions, tendon lengths and Jacobians, velocities at t + dt
    plant_step          drives advance to t + dt; cable tensions, capstan friction, E_fir and
                        E_sec, generalised forces for the next step, table servo, sensor history

so between calls the data always describes the current time: ``truth()`` needs no extra
computation and a sensor with no delay reads the present. The whole step loop runs compiled:
numba calls ``mj_step1``/``mj_step2`` of the very library the Python bindings loaded (through
ctypes, on the ``_address`` of the model and data); if that is unavailable it falls back to a
Python loop around the same compiled kernel.
"""

from __future__ import annotations

import ctypes
import glob
import math
import os
import threading
from dataclasses import dataclass

import mujoco
import numpy as np
from numba import njit

from model.params import CABLE_JOINT, N_CABLES, N_JOINTS, N_LINKS

from drivers.sim import cables, motors
from drivers.sim.asbuilt import AsBuilt, build_asbuilt
from drivers.sim.config import SimConfig

#: Steps of sensor history kept (the largest sensor delay must fit).
HISTORY = 256

# Indices into the float parameter vector ``par``.
_P_DT, _P_MU, _P_SLIP, _P_BETA, _P_KP, _P_LAG, _P_VMAX, _P_FMAX, _P_LO, _P_HI = range(10)
_P_TVMAX, _P_TK, _P_TC, _P_TFMAX, _P_GAMMA0 = range(10, 15)
_N_PAR = 15
# Indices into the small state vector ``misc``.
_M_ON, _M_TRAMP, _M_TTARGET, _M_INIT, _M_ADVANCE = range(5)
# Rows of the motor state (4, 18).
_X, _V, _SET, _STALL = range(4)
# Positions of two of plant_step's arguments that the step loop also needs.
_ARG_CABLE_TID, _ARG_DAMP = 12, 28
#: Bend below which E_fir is smoothed (rad): a straight joint gives the cable no side to hug.
GAMMA0 = 0.01


@njit(cache=True, nogil=True)
def plant_step(qpos, qvel, ten_length, ten_velocity, ten_J, site_xpos, xmat, qfrc,
               rowadr, rownnz, colind, seg_tid, cable_tid, d_site, p_site, link_body,
               base_run, runs, ell0, ea, play_d, play_p, k_ax, par,
               motor, sigma, u_prev, axial, damp, misc,
               bend, s_eff, th_d, th_p, cos_sum, dcorr, factors, t_el, t_m, t_seg, path, denom, free,
               hist_q, hist_t, counter):
    """Everything between ``mj_step1`` and the next ``mj_step2`` (see the module docstring)."""
    dt = par[_P_DT]
    on = misc[_M_ON] > 0.5
    if misc[_M_ADVANCE] > 0.5:
        motors.motor_update(motor[_X], motor[_V], motor[_SET], motor[_STALL], t_m, on, dt, par[_P_KP],
                            par[_P_LAG], par[_P_VMAX], par[_P_FMAX], par[_P_LO], par[_P_HI])
    for k in range(qfrc.shape[0]):
        qfrc[k] = 0.0
    ramp = misc[_M_TRAMP:_M_TRAMP + 1]
    if misc[_M_ADVANCE] > 0.5:
        qfrc[0] = motors.table_force(qpos[0], qvel[0], misc[_M_TRAMP], misc[_M_TTARGET], on, dt,
                                     par[_P_TVMAX], par[_P_TK], par[_P_TC], par[_P_TFMAX], ramp)
    else:
        qfrc[0] = motors.table_force(qpos[0], qvel[0], misc[_M_TRAMP], misc[_M_TTARGET], False, dt,
                                     par[_P_TVMAX], par[_P_TK], par[_P_TC], par[_P_TFMAX], ramp)
    cables.bend_terms(qpos, par[_P_GAMMA0], bend)
    cables.gap_geometry(ten_length, site_xpos, xmat, seg_tid, d_site, p_site, link_body, bend, play_d, play_p,
                        axial[1], s_eff, th_d, th_p, cos_sum, dcorr)
    for j in range(free.shape[0]):
        free[j] = ell0[j] + motor[_X, j]
    cables.cable_tensions(s_eff, th_d, th_p, sigma, par[_P_MU], base_run, runs, free, ea, factors, t_el,
                          path, denom)
    for j in range(t_m.shape[0]):
        if t_el[j] > 0.0:
            tot = t_el[j] + damp[j] * (ten_velocity[cable_tid[j]] - motor[_V, j])
            t_m[j] = tot if tot > 0.0 else 0.0
        else:
            t_m[j] = 0.0
    cables.apply_cable_forces(ten_J, rowadr, rownnz, colind, seg_tid, cable_tid, t_el, factors, bend, dcorr,
                              damp, motor[_V], qfrc, t_seg)
    beta = par[_P_BETA]
    for j in range(damp.shape[0]):
        damp[j] = beta * ea[j] / denom[j] if t_el[j] > 0.0 else 0.0
    cables.axial_forces(t_seg, cos_sum, k_ax, axial[0], axial[1])
    cables.dahl_update(s_eff, runs, factors, t_el, ea, par[_P_SLIP], sigma, u_prev, misc[_M_INIT] > 0.5)
    misc[_M_INIT] = 0.0
    idx = counter[0] % hist_q.shape[0]
    for k in range(hist_q.shape[1]):
        hist_q[idx, k] = qpos[1 + k]
    for j in range(hist_t.shape[1]):
        hist_t[idx, j] = t_m[j]
    counter[0] += 1


def _find_libmujoco():
    """ctypes handles of mj_step1/mj_step2 in the library the bindings use, or None."""
    try:
        here = os.path.dirname(mujoco.__file__)
        paths = sorted(glob.glob(os.path.join(here, "libmujoco.so*")) + glob.glob(os.path.join(here, "libmujoco*.dylib")))
        if not paths:
            return None
        lib = ctypes.CDLL(paths[0])
        s1, s2 = lib.mj_step1, lib.mj_step2
        for f in (s1, s2):
            f.argtypes = [ctypes.c_void_p, ctypes.c_void_p]
            f.restype = None
        return s1, s2
    except (OSError, AttributeError):
        return None


_LOOP = None
_LOOP_LOCK = threading.Lock()


def _compiled_loop():
    """The compiled step loop (built once per process; it embeds the library's addresses)."""
    global _LOOP
    with _LOOP_LOCK:
        if _LOOP is None:
            handles = _find_libmujoco()
            if handles is None:
                _LOOP = False
            else:
                step1, step2 = handles

                @njit(nogil=True)
                def loop(m_addr, d_addr, n, ten_damping, *args):
                    cable_tid = args[_ARG_CABLE_TID]
                    damp = args[_ARG_DAMP]
                    for _ in range(n):
                        step2(m_addr, d_addr)
                        for j in range(cable_tid.shape[0]):
                            ten_damping[cable_tid[j]] = damp[j]
                        step1(m_addr, d_addr)
                        plant_step(*args)
                _LOOP = loop
        return _LOOP


@dataclass(frozen=True)
class TruthFrame:
    """The plant's true state at ``time`` (s), separate from what the sensors report.

    angles            (6, 2)  rad, [alpha_i, beta_i]
    joint_rates       (6, 2)  rad/s
    tensions          (18,)   N, motor side (where the force transducers sit)
    segment_tensions  (6, 18) N, in the gap of joint i (0 where cable j does not run)
    stretch           (18,)   m, path length minus free length (negative: slack)
    free_lengths      (18,)   m, unstretched cable between motor and anchor
    path_lengths      (18,)   m, as-built path motor -> anchor, E_fir and E_sec included
    motor_positions   (18,)   m, L_s (positive = paid out)
    motor_velocities  (18,)   m/s
    table_position    m;  table_velocity m/s
    friction_state    (6, 18) Dahl state of the pass of cable j through Link_k, [-1, 1]
                              (+1: sliding towards the motor), 0 where it does not pass
    axial_compression (6,)    m, shortening of each joint-to-disc distance (E_sec)
    """

    time: float
    angles: np.ndarray
    joint_rates: np.ndarray
    tensions: np.ndarray
    segment_tensions: np.ndarray
    stretch: np.ndarray
    free_lengths: np.ndarray
    path_lengths: np.ndarray
    motor_positions: np.ndarray
    motor_velocities: np.ndarray
    table_position: float
    table_velocity: float
    friction_state: np.ndarray
    axial_compression: np.ndarray

    @property
    def slack(self) -> np.ndarray:
        """(18,) bool: cables with no tension."""
        return self.tensions <= 0.0


class PlantDiverged(RuntimeError):
    """The integration produced non-finite values."""


class Plant:
    """The simulated arm: build from a :class:`SimConfig`, then ``advance`` it.

    Not thread-safe by itself: :class:`drivers.sim.driver.SimDriver` serialises access.
    """

    def __init__(self, config: SimConfig, *, settle: bool = True):
        self.config = config
        self.asbuilt: AsBuilt = build_asbuilt(config)
        self.model = mujoco.MjModel.from_xml_string(self.asbuilt.mjcf(config))
        self.data = mujoco.MjData(self.model)
        self.dt = float(self.model.opt.timestep)
        self._layout()
        self._allocate()
        self.reset_state()
        if settle and config.physics.settle_time > 0.0:
            self._set_drives(True)
            self.advance(config.physics.settle_time)
            self._set_drives(False)

    # ------------------------------------------------------------------ construction
    def _layout(self) -> None:
        m = self.model
        name = lambda kind, n: mujoco.mj_name2id(m, kind, n)  # noqa: E731
        seg = np.full((N_JOINTS, N_CABLES), -1, dtype=np.int64)
        for i in range(1, N_JOINTS + 1):
            for j in range(N_CABLES):
                if CABLE_JOINT[j] >= i:
                    seg[i - 1, j] = name(mujoco.mjtObj.mjOBJ_TENDON, f"seg_{i}_{j + 1}")
        self.seg_tid = seg
        self.cable_tid = np.array([name(mujoco.mjtObj.mjOBJ_TENDON, f"cable_{j + 1}") for j in range(N_CABLES)],
                                  dtype=np.int64)
        self.d_site = np.array([[name(mujoco.mjtObj.mjOBJ_SITE, f"D_{i}_{j + 1}") for j in range(N_CABLES)]
                                for i in range(1, N_JOINTS + 1)], dtype=np.int64)
        self.p_site = np.array([[name(mujoco.mjtObj.mjOBJ_SITE, f"P_{i}_{j + 1}") for j in range(N_CABLES)]
                                for i in range(N_LINKS)], dtype=np.int64)
        self.link_body = np.array([name(mujoco.mjtObj.mjOBJ_BODY, f"link_{i}") for i in range(N_LINKS)],
                                  dtype=np.int64)
        if (seg[CABLE_JOINT[None, :] >= np.arange(1, 7)[:, None]] < 0).any() or (self.d_site < 0).any():
            raise RuntimeError("the as-built MJCF lacks the segment tendons or hole sites")
        ab = self.asbuilt
        # Runs inside the links (constant): P_kj -> D_(k+1)j in Link_k's frame.
        run = np.linalg.norm(ab.d_sites - ab.p_sites[:N_JOINTS], axis=-1)         # (6, 18), Link_0..Link_5
        present = np.arange(N_JOINTS)[:, None] < CABLE_JOINT[None, :]
        self.runs = np.where(present, run, 0.0)
        self.runs[0] = 0.0
        self.base_run = self.config.robot.cable_base_length + run[0]
        self.ea = np.ascontiguousarray(ab.axial_stiffness, dtype=float)
        self.play_d = np.ascontiguousarray(ab.radial_play_d)
        self.play_p = np.ascontiguousarray(ab.radial_play_p)
        self.k_ax = np.ascontiguousarray(ab.joint_axial_stiffness, dtype=float)
        cfg = self.config
        kp, tau = motors.position_loop_gains(cfg.motors.bandwidth, cfg.motors.damping_ratio)
        par = np.zeros(_N_PAR)
        par[_P_DT] = self.dt
        par[_P_MU] = cfg.cables.hole_friction
        par[_P_SLIP] = cfg.cables.friction_slip
        par[_P_BETA] = cfg.physics.cable_damping_time
        par[_P_KP] = kp
        par[_P_LAG] = 1.0 - math.exp(-self.dt / tau)
        par[_P_VMAX] = cfg.motors.max_speed
        par[_P_FMAX] = cfg.motors.max_force
        par[_P_LO], par[_P_HI] = cfg.motors.travel
        par[_P_TVMAX] = cfg.robot.table_max_speed
        par[_P_TK] = cfg.table.stiffness
        par[_P_TC] = cfg.table.damping
        par[_P_TFMAX] = cfg.table.max_force
        par[_P_GAMMA0] = GAMMA0
        self.par = par

    def _allocate(self) -> None:
        z = lambda *shape: np.zeros(shape)  # noqa: E731
        self.motor = z(4, N_CABLES)
        self.sigma = z(N_JOINTS, N_CABLES)
        self.u_prev = z(N_JOINTS, N_CABLES)
        self.axial = z(2, N_JOINTS)
        self.damp = z(N_CABLES)
        self.misc = z(5)
        self.bend = z(N_JOINTS, 3)
        self.s_eff, self.th_d, self.th_p = z(N_JOINTS, N_CABLES), z(N_JOINTS, N_CABLES), z(N_JOINTS, N_CABLES)
        self.cos_sum, self.dcorr, self.factors = z(N_JOINTS, N_CABLES), z(N_JOINTS, N_CABLES), z(N_JOINTS, N_CABLES)
        self.t_el, self.t_m, self.t_seg = z(N_CABLES), z(N_CABLES), z(N_JOINTS, N_CABLES)
        self.path, self.denom, self.free = z(N_CABLES), z(N_CABLES), z(N_CABLES)
        self.hist_q = z(HISTORY, 2 * N_JOINTS)
        self.hist_t = z(HISTORY, N_CABLES)
        self.counter = np.zeros(1, dtype=np.int64)
        self.ell0 = z(N_CABLES)                  # free lengths at L_s = 0, set by reset_state
        self.straight_path = z(N_CABLES)
        d = self.data
        # Everything the kernel takes, in its argument order; MuJoCo arrays are views into mjData.
        self._args = (d.qpos, d.qvel, d.ten_length, d.ten_velocity, d.ten_J, d.site_xpos, d.xmat, d.qfrc_applied,
                      self.model.ten_J_rowadr.astype(np.int64), self.model.ten_J_rownnz.astype(np.int64),
                      self.model.ten_J_colind.astype(np.int64), self.seg_tid, self.cable_tid, self.d_site,
                      self.p_site, self.link_body, self.base_run, self.runs, self.ell0, self.ea, self.play_d,
                      self.play_p, self.k_ax, self.par, self.motor, self.sigma, self.u_prev, self.axial,
                      self.damp, self.misc, self.bend, self.s_eff, self.th_d, self.th_p, self.cos_sum,
                      self.dcorr, self.factors, self.t_el, self.t_m, self.t_seg, self.path, self.denom,
                      self.free, self.hist_q, self.hist_t, self.counter)
        if self._args[_ARG_CABLE_TID] is not self.cable_tid or self._args[_ARG_DAMP] is not self.damp:
            raise RuntimeError("plant_step's argument order and _ARG_* disagree")

    def _prime(self, initialise_friction: bool) -> None:
        """Recompute the derived state at the current time without advancing it."""
        self.misc[_M_ADVANCE] = 0.0
        self.misc[_M_INIT] = 1.0 if initialise_friction else 0.0
        self.model.tendon_damping[self.cable_tid] = self.damp
        mujoco.mj_step1(self.model, self.data)
        plant_step(*self._args)
        self.misc[_M_ADVANCE] = 1.0

    def reset_state(self) -> None:
        """Back to the initial state: straight (or ``initial.angles``) arm at rest, motors at the
        preload of ``initial.pretension``, drives off, friction states zero."""
        cfg = self.config
        mujoco.mj_resetData(self.model, self.data)
        payload = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, "payload")
        self.data.xfrc_applied[payload, :3] = cfg.load.tip_force     # the external tip force, constant
        self.data.qpos[0] = cfg.table.initial_position
        self.data.qpos[1:] = np.asarray(cfg.initial.angles, dtype=float)
        for a in (self.motor, self.sigma, self.u_prev, self.axial, self.damp, self.hist_q, self.hist_t):
            a[...] = 0.0
        self.counter[0] = 0
        # Encoder zero: the free length at L_s = 0 is the as-built straight path (taut, no tension)
        # plus the calibration error. Evaluate the as-built path with the arm straight.
        saved = self.data.qpos.copy()
        self.data.qpos[1:] = 0.0
        mujoco.mj_kinematics(self.model, self.data)
        mujoco.mj_comPos(self.model, self.data)
        mujoco.mj_tendon(self.model, self.data)
        straight = self.config.robot.cable_base_length + self.data.ten_length[self.cable_tid]
        self.straight_path[:] = straight
        self.ell0[:] = straight + self.asbuilt.zero_offsets
        self.data.qpos[:] = saved
        nominal_ea = cfg.robot.cable_axial_stiffness
        preload = cfg.initial.pretension * straight / (nominal_ea + cfg.initial.pretension)
        lo, hi = cfg.motors.travel
        self.motor[_X] = np.clip(-preload, lo, hi)
        self.motor[_SET] = self.motor[_X]
        self.misc[:] = 0.0
        self.misc[_M_TRAMP] = self.misc[_M_TTARGET] = cfg.table.initial_position
        self._prime(initialise_friction=True)

    # ------------------------------------------------------------------ stepping
    @property
    def time(self) -> float:
        """Simulated time, s."""
        return float(self.data.time)

    @property
    def steps(self) -> int:
        """Physics steps taken since the last reset."""
        return int(self.counter[0]) - 1

    def step(self, n: int = 1) -> None:
        """Advance ``n`` physics steps."""
        if n <= 0:
            return
        loop = _compiled_loop()
        if loop:
            loop(self.model._address, self.data._address, int(n), self.model.tendon_damping, *self._args)
        else:
            m, d, td, tid = self.model, self.data, self.model.tendon_damping, self.cable_tid
            for _ in range(n):
                mujoco.mj_step2(m, d)
                td[tid] = self.damp
                mujoco.mj_step1(m, d)
                plant_step(*self._args)
        if not (np.isfinite(self.data.qpos).all() and np.isfinite(self.t_m).all()):
            raise PlantDiverged(f"the simulation diverged at t = {self.time:.4f} s")

    def advance(self, duration: float) -> int:
        """Advance by ``duration`` s of simulated time (rounded to whole steps); returns the steps."""
        if not (math.isfinite(duration) and duration >= 0.0):
            raise ValueError(f"duration must be a finite non-negative number of seconds; got {duration!r}")
        n = int(round(duration / self.dt))
        self.step(n)
        return n

    # ------------------------------------------------------------------ drives
    def _set_drives(self, on: bool) -> None:
        """Drives on (setpoints restart from the measured state) or off (brakes hold)."""
        if on:
            self.motor[_SET] = self.motor[_X]
            lo, hi = self.config.robot.table_travel
            self.misc[_M_TTARGET] = self.misc[_M_TRAMP] = min(max(float(self.data.qpos[0]), lo), hi)
        else:
            self.misc[_M_TTARGET] = self.misc[_M_TRAMP]
        self.misc[_M_ON] = 1.0 if on else 0.0

    def set_drives(self, on: bool) -> None:
        self._set_drives(bool(on))

    @property
    def drives_on(self) -> bool:
        return bool(self.misc[_M_ON] > 0.5)

    def set_motor_setpoints(self, displacements: np.ndarray) -> None:
        """Setpoints of the 18 cable drives, L_s in m (validated by the driver)."""
        self.motor[_SET] = displacements

    def set_table_target(self, position: float) -> None:
        self.misc[_M_TTARGET] = float(position)

    @property
    def motor_positions(self) -> np.ndarray:
        return self.motor[_X].copy()

    @property
    def motor_setpoints(self) -> np.ndarray:
        return self.motor[_SET].copy()

    @property
    def max_stall_time(self) -> float:
        return float(self.motor[_STALL].max())

    @property
    def stall_times(self) -> np.ndarray:
        """(18,) s each drive has been at its current limit."""
        return self.motor[_STALL].copy()

    @property
    def table_target(self) -> float:
        return float(self.misc[_M_TTARGET])

    # ------------------------------------------------------------------ truth
    def truth(self) -> TruthFrame:
        """The true state now (copies)."""
        d = self.data
        present = np.arange(N_JOINTS)[:, None] < CABLE_JOINT[None, :]
        return TruthFrame(
            time=float(d.time), angles=d.qpos[1:].reshape(N_JOINTS, 2).copy(),
            joint_rates=d.qvel[1:].reshape(N_JOINTS, 2).copy(), tensions=self.t_m.copy(),
            segment_tensions=self.t_seg.copy(), stretch=self.path - self.free, free_lengths=self.free.copy(),
            path_lengths=self.path.copy(), motor_positions=self.motor[_X].copy(),
            motor_velocities=self.motor[_V].copy(), table_position=float(d.qpos[0]),
            table_velocity=float(d.qvel[0]), friction_state=np.where(present, self.sigma, 0.0),
            axial_compression=self.axial[1].copy())

    def history(self, delay_steps: int) -> tuple[np.ndarray, np.ndarray]:
        """(angles (12,), motor-side tensions (18,)) sampled ``delay_steps`` steps ago (clamped to
        the oldest sample kept)."""
        latest = int(self.counter[0]) - 1
        k = max(0, latest - min(int(delay_steps), HISTORY - 1, latest))
        idx = k % HISTORY
        return self.hist_q[idx].copy(), self.hist_t[idx].copy()
