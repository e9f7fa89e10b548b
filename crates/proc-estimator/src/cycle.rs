//! One filter cycle: the prediction with an IMU sample, then its updates (gravity
//! direction, stance legs, and at rest zero velocity on no leg and zero rate), and the
//! corrections still pending from the last cycle.

use super::*;
use quadstate_config::StanceModel;

/// The prediction of one IMU sample.
pub(crate) fn predict(f: &mut Filter, imu: &ImuSample, dt_s: f64) {
    let gyro = Vector3::from(imu.gyro_radps);
    let accel = Vector3::from(imu.accel_mps2);
    let saturated = imu.flags & quadstate_messages::imu_flags::SATURATED != 0;
    // The state's time from here on: the cycle's updates are stamped with it.
    f.set_time_ns(imu.header.stamp_ns);
    f.predict_with(&gyro, &accel, dt_s, saturated);
}

/// The per-cycle updates of one IMU sample: gravity direction, stance legs, zero velocity
/// when the body is `at_rest` with no leg in stance, and zero rate when it is `at_rest`.
pub(crate) fn correct(
    f: &mut Filter,
    cfg: &quadstate_config::EstimatorSection,
    imu: &ImuSample,
    legs: Option<&LegState>,
    at_rest: bool,
) {
    let accel = Vector3::from(imu.accel_mps2);
    let saturated = imu.flags & quadstate_messages::imu_flags::SATURATED != 0;
    // Each update's outcome, fused or refused and why, is in the filter's record for its
    // source (published on `estimator/aiding`); the cycle goes on either way.
    if !saturated {
        let _ = f.update_gravity(&accel);
    }
    if let Some(l) = legs {
        update_legs(f, cfg, l);
    }
    // Nothing else holds the velocity of a body on no leg (one that fell and lies still):
    // unheld, one impact's velocity error would carry it off at metres a second.
    let on_a_leg = legs.is_some_and(|l| l.contact.iter().any(|&c| c != 0));
    if at_rest && !on_a_leg && cfg.rest_velocity_sigma_mps > 0.0 {
        let sigma = cfg.rest_velocity_sigma_mps / f64::from(cfg.updates_every_cycles.max(1)).sqrt();
        let _ = f.update_velocity(&Vector3::zeros(), sigma);
    }
    // A body at rest does not turn, on a leg or not: the gyro reads its bias (one sample's
    // rate, so σ is not divided by √updates_every_cycles: the cycles skipped are not read).
    if at_rest && cfg.rest_zero_rate_sigma_radps > 0.0 {
        let _ = f.update_zero_rate(
            &Vector3::from(imu.gyro_radps),
            cfg.rest_zero_rate_sigma_radps,
        );
    }
}

/// Leg pair `i` (0 rear, 1 front) of a leg sample as the filter's models take it.
pub(crate) fn stance_leg(
    cfg: &quadstate_config::EstimatorSection,
    l: &LegState,
    i: usize,
) -> StanceLeg {
    let d = cfg.hip_separation_m / 2.0;
    StanceLeg {
        hip_body_m: Vector3::new(if i == 0 { -d } else { d }, 0.0, 0.0),
        angle_body_rad: l.angle_body_rad[i],
        angle_rate_body_radps: l.angle_rate_body_radps[i],
        length_m: l.length_m[i],
        length_rate_mps: l.length_rate_mps[i],
    }
}

/// The stance legs' updates of one cycle, as `estimator.filter.stance_model` says.
pub fn update_legs(f: &mut Filter, cfg: &quadstate_config::EstimatorSection, l: &LegState) {
    for i in 0..2 {
        let leg = stance_leg(cfg, l, i);
        let stance = l.contact[i] != 0;
        match cfg.filter.stance_model {
            StanceModel::FootVelocity => {
                if stance {
                    let _ = f.update_stance_leg(&leg);
                }
            }
            StanceModel::FootPosition => {
                if stance {
                    let _ = f.update_stance_foot(i, &leg);
                } else {
                    f.release_foot(i);
                }
            }
        }
    }
}

/// Prediction and the per-cycle updates of one IMU sample (the updates when `updates`).
pub(crate) fn cycle(
    f: &mut Filter,
    cfg: &quadstate_config::EstimatorSection,
    imu: &ImuSample,
    dt_s: f64,
    legs: Option<&LegState>,
    updates: bool,
    at_rest: bool,
) {
    predict(f, imu, dt_s);
    if updates {
        correct(f, cfg, imu, legs, at_rest);
    }
}

/// The corrections of the last predicted cycle, still to be applied.
#[derive(Clone, Copy)]
pub(crate) struct PendingCorrection {
    pub(crate) stamp_ns: u64,
    pub(crate) dt_s: f64,
    pub(crate) imu: ImuSample,
    pub(crate) legs: Option<LegState>,
    pub(crate) updates: bool,
}
