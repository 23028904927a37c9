"""Named estimator configurations (``estimator.variant``).  No JAX here, so
the scenario schema can list them without importing the numerics."""
from __future__ import annotations

import dataclasses


@dataclasses.dataclass(frozen=True)
class Variant:
    """A named estimator configuration (compile-time)."""
    horizontal: str = "flow"        # "oracle", "flow" (the seed's chain) or "ekf"
    compensation: str = "seed"      # "seed", "corrected", "gyro" or "none"
    flow_kf: bool = True            # the seed's Kalman filter on the raw flow
    lb_filter: bool = True          # the seed's Liang-Barsky filter (applied by the flow sensor)
    hold_source: str = "sonar"      # height that the altitude loop holds: "sonar", "baro", "ekf", or "none"
                                    # (a fixed hover throttle in the hold; estimators/pipeline.HEIGHT_SOURCES)
    scale_source: str = "sonar"     # height that scales flow to velocity: "sonar", "baro", "ekf" or "assumed"
                                    # (the altitude setpoint, nothing measured)
    divergence: str = "kept"        # "oracle": remove the divergence of vertical motion under tilt,
                                    # using the true vertical velocity (an ablation, not an estimator)
    flow_gate: bool = False         # an innovation gate on the flow KF (gains.flow.gate_chi2; not the seed's)
    reject_hold: bool = False       # a frame rejected inside the altitude gate keeps the last velocity (the seed: zero)


VARIANTS: dict[str, Variant] = {
    "oracle": Variant(horizontal="oracle"),
    # the seed's pipeline, and one ablation of each of its parts
    "paper": Variant(),
    "paper_no_lb": Variant(lb_filter=False),
    "paper_no_flow_kf": Variant(flow_kf=False),
    "paper_no_comp": Variant(compensation="none"),
    "paper_corrected": Variant(compensation="corrected"),
    "paper_gyro": Variant(compensation="gyro"),
    # the seed's pipeline with an innovation gate on its flow KF (issue 22; with flow.guard, a
    # guarded flow sensor beside it)
    "paper_guarded": Variant(flow_gate=True),
    # and dead-reckoning on the last velocity over the frames it rejects (the seed takes zero there)
    "paper_guarded_hold": Variant(flow_gate=True, reject_hold=True),
    # the seed's baseline row: no sonar, a barometer for the hold and the scale
    "flow_only": Variant(hold_source="baro", scale_source="baro"),
    # flow_only with one mechanism removed at a time
    "flow_only_sonar_scale": Variant(hold_source="baro", scale_source="sonar"),   # no scale error
    "flow_only_sonar_hold": Variant(hold_source="sonar", scale_source="baro"),    # no noisier altitude loop
    "flow_only_no_divergence": Variant(hold_source="baro", scale_source="baro", divergence="oracle"),
    # other readings of the seed's "no altitude hold" row (issue 22, docs/findings.md): the flow scaled
    # by the altitude setpoint taken as the height; no altitude loop in the hold at all (a fixed hover
    # throttle, the vehicle's thrust spread and battery sag acting on it: vehicle.thrust_spread,
    # vehicle.thrust_sag_per_s), the flow scaled by the barometer
    "flow_only_assumed_h": Variant(hold_source="baro", scale_source="assumed"),
    "flow_only_fixed_throttle": Variant(hold_source="none", scale_source="baro"),
    # joint EKF on IMU + flow + range (PX4 EKF2 / Crazyflie style)
    "ekf": Variant(horizontal="ekf", hold_source="ekf", scale_source="ekf"),
}
