"""Benchmark of the model's per-tick functions, each beside Pinocchio's rnea in the same run.

Run: ``.venv/bin/python -m benchmarks.bench_model`` (needs the ``test`` extra for Pinocchio).
Prints median and p99 per call; the ratio column divides by pin.rnea's median on the same
12-joint chain, which makes figures comparable across machines.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from benchmarks._timing import per_call, row
from model import dynamics, kinematics
from model.export import to_urdf
from model.params import RobotParams


def main() -> None:
    params = RobotParams()
    rng = np.random.default_rng(0)
    lim = params.joint_limit_array() * 0.9
    q = rng.uniform(lim[..., 0], lim[..., 1])
    qd = rng.uniform(-1, 1, (6, 2))
    qdd = rng.uniform(-3, 3, (6, 2))
    c = kinematics.cable_lengths(q, params)
    batch = rng.uniform(lim[..., 0], lim[..., 1], size=(10_000, 6, 2))

    model = pin.buildModelFromXML(to_urdf(params))
    data = model.createData()
    qv, qdv, qddv = q.ravel(), qd.ravel(), qdd.ravel()
    rnea = per_call(lambda: pin.rnea(model, data, qv, qdv, qddv), repeat=5000)

    print(f"model benchmark: 12-joint chain, {len(rnea)} calls each unless noted")
    print(row("pin.rnea (reference)", rnea))
    print(row("cable_lengths (one configuration)", per_call(lambda: kinematics.cable_lengths(q, params)), rnea))
    print(row("cable_jacobian (one configuration)", per_call(lambda: kinematics.cable_jacobian(q, params)), rnea))
    print(row("angles_from_cable_lengths (one configuration)",
              per_call(lambda: kinematics.angles_from_cable_lengths(c, params)), rnea, target_us=100))
    print(row("inverse_dynamics (one configuration)",
              per_call(lambda: dynamics.inverse_dynamics(q, qd, qdd, params)), rnea, target_us=100))
    big = per_call(lambda: kinematics.cable_lengths(batch, params), repeat=50, warmup=3)
    print(row("cable_lengths (10,000-pose batch)", big, rnea, target_us=20_000))
    # a calibrated robot: per-disc and per-hole geometry, hole play, EA and zeros per cable
    built = as_built(params)
    c_built = kinematics.cable_lengths(q, built)
    print("as built (per-hole geometry, hole play, per-cable EA and zeros), what a tick calls:")
    print(row("cable_path_lengths (with E_fir)", per_call(lambda: kinematics.cable_path_lengths(q, built)), rnea))
    print(row("angles_from_cable_lengths (one configuration)",
              per_call(lambda: kinematics.angles_from_cable_lengths(c_built, built)), rnea, target_us=100))
    print(row("inverse_dynamics (one configuration)",
              per_call(lambda: dynamics.inverse_dynamics(q, qd, qdd, built)), rnea, target_us=100))


def as_built(params: RobotParams) -> RobotParams:
    """``params`` with seeded as-built errors of the prototype's sizes in every calibrated part."""
    from model.params import CableCalibration, DiscGeometry

    rng = np.random.default_rng(3)
    d, r = params.disc_offset, params.hole_circle_radius
    geometry = DiscGeometry(offsets=(d + rng.normal(0, 1e-4, (6, 2))).tolist(),
                            radii=(r + rng.normal(0, 4.5e-4, (6, 2))).tolist(),
                            clockings=rng.normal(0, 0.01, (6, 2)).tolist(),
                            plays=np.full((6, 2), 2.5e-4).tolist(),
                            hole_radius_errors=rng.normal(0, 2e-4, (6, 2, 18)).tolist(),
                            hole_angle_errors=rng.normal(0, 0.01, (6, 2, 18)).tolist())
    cables = CableCalibration(axial_stiffness=(params.cable_axial_stiffness * (1 + rng.normal(0, 0.03, 18))).tolist(),
                              zero_offsets=rng.normal(0, 2.5e-5, 18).tolist())
    return params.model_copy(update={"disc_geometry": geometry, "cable_calibration": cables})


if __name__ == "__main__":
    main()
