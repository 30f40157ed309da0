"""One robot evaluation of a set of gains: the closed-loop protocol a tuning trial runs, in lockstep.

:func:`evaluate` is what a Ray task runs: a fresh simulated robot (:class:`Robot`: preset, seed,
payload), the dual loop with the gains, and the :class:`Protocol` on it in one go. It starts
straight and tensioned, moves through steady-state cases in the style of Tables 2-5 (each: a
synchronised move, then ``settle_window`` seconds at rest), then follows the tip-following motion
of Figures 11-13. It returns a :class:`RobotResult`: the worst true-angle steady-state error
(deg), the longest settling time (s, into a band of :data:`SETTLE_BAND_DEG` around where the
angles end), the continuous motion's ISE of the true and of the sensed angles (deg^2 s, eqs 35-36), the smallest
and largest true cable tensions (N). It is *infeasible* when the supervisor stops the robot
(a slack cable: the slack check is on, as on the live robot; an overload above T_max), or when a
case still swings at the end of its window (an unstable loop).

Degrees are the edge unit of the results (as the paper's tables); everything inside is SI.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field

import numpy as np

from backend.experiments import runner
from backend.experiments.protocols import steady_cases
from model.gains import ControlGains
from model.params import Payload, RobotParams

#: deg: a case has settled once every true angle stays this close to where it ends (Table 5's 0.02)
SETTLE_BAND_DEG = 0.02
#: deg: a case whose true angles still swing by more than this over its last second is unstable
UNSTABLE_SWING_DEG = 0.1
#: m, Link_6's frame: where a tool's centre of mass sits (10 mm beyond the tip, as the
#: ``prototype-load`` preset's)
TOOL_COM = (0.1092, 0.0, 0.0)
#: kg m^2 per kg: a tool's principal moments per kilogram (the preset's 0.1 kg tool, scaled)
TOOL_INERTIA_PER_KG = (1.0e-4, 2.0e-4, 2.0e-4)


@dataclass(frozen=True)
class Robot:
    """One simulated robot: a simulator preset and seed (its as-built errors and sensors), and
    a tool of ``payload_kg`` at its tip that the controller's model declares when ``declared``."""

    preset: str = "prototype"
    seed: int = 0
    payload_kg: float = 0.0
    declared: bool = True

    @property
    def label(self) -> str:
        load = "" if self.payload_kg <= 0 else f" +{self.payload_kg:g} kg" + ("" if self.declared else " (undeclared)")
        return f"{self.preset}#{self.seed}{load}"

    def payload(self) -> Payload | None:
        if self.payload_kg <= 0:
            return None
        i = [self.payload_kg * v for v in TOOL_INERTIA_PER_KG]
        return Payload(mass=self.payload_kg, com=TOOL_COM,
                       inertia=((i[0], 0.0, 0.0), (0.0, i[1], 0.0), (0.0, 0.0, i[2])))

    def params(self) -> RobotParams:
        """The controller's model: nominal, with the payload when declared."""
        payload = self.payload() if self.declared else None
        return RobotParams() if payload is None else RobotParams(payload=payload)

    def sim_updates(self) -> dict:
        """The simulator's ``[load]`` for the payload (none without one)."""
        if self.payload_kg <= 0:
            return {}
        return {"load": {"tip_mass": self.payload_kg, "tip_com": TOOL_COM,
                         "tip_inertia": tuple(self.payload_kg * v for v in TOOL_INERTIA_PER_KG)}}


@dataclass(frozen=True)
class Protocol:
    """What a trial runs on each robot. ``cases``: steady-state cases as ``"protocol:N"`` (N from
    1, a row of Tables 2-5); ``settle_window`` s at rest after each move, the last ``average`` s
    of which give the steady angles; ``continuous``: follow the tip-following motion after the
    cases, cut after ``continuous_s`` s of it when given. ``from_straight``: each case starts
    from the straight arm (as the paper's, and :mod:`backend.experiments.runner`'s), not from the
    case before."""

    cases: tuple[str, ...] = ("single-joint:3", "multi-pitch:2", "multi-yaw:2", "composite:3")
    settle_window: float = 3.0
    average: float = 0.5
    continuous: bool = True
    continuous_s: float | None = None
    from_straight: bool = True

    def __post_init__(self):
        for c in self.cases:
            self.case(c)
        if not 0 < self.average < self.settle_window:
            raise ValueError(f"protocol: average ({self.average} s) must be within the settle window "
                             f"({self.settle_window} s)")
        if not self.cases and not self.continuous:
            raise ValueError("protocol: give at least one case or the continuous motion")

    @staticmethod
    def case(spec: str):
        """The :class:`~backend.experiments.protocols.SteadyCase` of ``"protocol:N"``."""
        name, _, index = spec.partition(":")
        cases = steady_cases(name)         # ValueError naming the protocols if unknown
        try:
            k = int(index)
        except ValueError:
            raise ValueError(f"protocol case {spec!r}: write it as protocol:N, N from 1 to {len(cases)}") from None
        if not 1 <= k <= len(cases):
            raise ValueError(f"protocol case {spec!r}: {name} has cases 1 to {len(cases)}")
        return cases[k - 1]


@dataclass
class RobotResult:
    """What one robot made of one set of gains (degrees at this edge, labelled)."""

    robot: str
    feasible: bool
    reason: str = ""                   # why it is infeasible
    steady_error_deg: float = np.nan   # worst |true - reference| over the cases' steady angles
    settling_s: float = np.nan         # longest settling time over the cases
    ise_deg2s: float = np.nan          # continuous motion, true angles, summed over the 12
    ise_sensed_deg2s: float = np.nan   # the same of the sensed angles: the part the gains control
    min_tension_n: float = np.nan      # smallest true tension, any cable, any time once tensioned
    max_tension_n: float = np.nan
    per_case: dict = field(default_factory=dict)    # case -> {error_deg, settling_s}
    sim_s: float = 0.0                 # simulated seconds
    wall_s: float = 0.0

    def as_json(self) -> dict:
        return {k: (None if isinstance(v, float) and not np.isfinite(v) else v) for k, v in asdict(self).items()}

    @classmethod
    def from_json(cls, data: dict) -> "RobotResult":
        return cls(**{k: (np.nan if v is None else v) for k, v in data.items()})


def evaluate(gains: ControlGains | dict, robot: Robot, protocol: Protocol = Protocol()) -> RobotResult:
    """Run ``protocol`` on ``robot`` in dual loop with ``gains``; never raises on the robot's
    behaviour (a stop is an infeasible result, with its reason)."""
    gains = gains if isinstance(gains, ControlGains) else ControlGains(**gains)
    started = time.monotonic()
    params = robot.params()
    settings = runner.ExperimentSettings(preset=robot.preset, seed=robot.seed, gains=gains, slack_trip=True,
                                         robot=params, sim_updates=robot.sim_updates())
    driver, loop = runner.make_loop("dual", settings, params)
    low, high = [np.inf], [0.0]
    result = RobotResult(robot.label, True)

    def note(truth):
        low[0], high[0] = min(low[0], float(truth.tensions.min())), max(high[0], float(truth.tensions.max()))

    def track(_snap):
        note(driver.truth())

    try:
        runner.check_running(loop.run_for(settings.start_settle))   # tensioning up: not yet scored
        runner.move_and_wait(loop, np.zeros((6, 2)), on_tick=track)
        errors, settles = [], []
        for spec in protocol.cases:
            case = protocol.case(spec)
            if protocol.from_straight and spec != protocol.cases[0]:
                runner.move_and_wait(loop, np.zeros((6, 2)), on_tick=track)
                runner.check_running(loop.run_for(0.5, on_tick=track))
            runner.move_and_wait(loop, np.radians(case.reference_deg), on_tick=track)
            times, err = [], []

            def watch(snap, case=case):
                truth = driver.truth()
                times.append(snap.time)
                err.append(np.degrees(truth.angles) - case.reference_deg)
                note(truth)

            runner.check_running(loop.run_for(protocol.settle_window, on_tick=watch))
            t, e = np.asarray(times), np.asarray(err).reshape(len(times), -1)
            settle, end = runner.settling_time(t, e, SETTLE_BAND_DEG, average=protocol.average)
            last = e[t >= t[-1] - 1.0]
            swing = float((last.max(axis=0) - last.min(axis=0)).max())
            if swing > UNSTABLE_SWING_DEG:
                result.feasible = False
                result.reason = (f"unstable: at {spec} the true angles still swing by {swing:.3f} deg over the "
                                 f"last second (more than {UNSTABLE_SWING_DEG} deg)")
                return result
            errors.append(float(np.abs(end).max()))
            settles.append(settle)
            result.per_case[spec] = {"error_deg": errors[-1], "settling_s": settle}
        if errors:
            result.steady_error_deg, result.settling_s = max(errors), max(settles)
        if protocol.continuous:
            result.ise_deg2s, result.ise_sensed_deg2s = _continuous(loop, driver, params, protocol, note)
        return result
    except runner.ExperimentAborted as exc:
        result.feasible, result.reason = False, f"stopped: {exc}"
        return result
    finally:
        result.sim_s = float(driver.time)
        result.min_tension_n, result.max_tension_n = low[0], high[0]
        result.wall_s = time.monotonic() - started
        loop.stop()
        driver.close()


def _continuous(loop, driver, params: RobotParams, protocol: Protocol, note) -> tuple[float, float]:
    """Follow the tip-following motion; the ISE (deg^2 s, all 12 summed) of the true angles and
    of the sensed ones."""
    times, angles, table = runner.continuous_trajectory(params)
    if protocol.continuous_s is not None:
        keep = times <= protocol.continuous_s
        times, angles, table = times[keep], angles[keep], table[keep]
    run = runner.follow_trajectory(loop, driver, times, angles, table, on_truth=note)
    runner.check_running(run.last)
    d = np.degrees(run.desired)
    return (float(runner.integral_square_error(run.times, d, np.degrees(run.true)).sum()),
            float(runner.integral_square_error(run.times, d, np.degrees(run.measured)).sum()))
