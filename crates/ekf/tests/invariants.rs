//! Invariants of the filter over random inputs (proptest): after any sequence of predictions
//! and updates the covariance is symmetric positive definite and the attitude a unit
//! quaternion, also over long sequences of bad updates (measurements far more precise than
//! the state, dense and near-degenerate Jacobians, useless ones, variances driven to the
//! ceiling); an update whose measurement equals the
//! prediction leaves the state unchanged and never increases any variance.

use nalgebra::{Matrix2, SMatrix, Vector2};
use nalgebra::{Matrix3, UnitQuaternion, Vector3};
use proptest::prelude::*;
use quadstate_ekf::{Eskf, FilterParams, Mat6, NominalState, StanceLeg, UpdateError, Vec15};

fn filter(roll: f64, pitch: f64, yaw: f64) -> Eskf {
    let x = NominalState {
        world_from_body: UnitQuaternion::from_euler_angles(roll, pitch, yaw),
        pos_world_m: Vector3::new(0.1, -0.2, 0.33),
        vel_world_mps: Vector3::new(0.3, 0.0, 0.05),
        gyro_bias_radps: Vector3::new(0.001, -0.002, 0.0005),
        accel_bias_mps2: Vector3::zeros(),
    };
    let mut sigma = Vec15::repeat(0.01);
    for i in 3..6 {
        sigma[i] = 0.005;
    }
    Eskf::new(FilterParams::default(), x, &sigma)
}

fn spd(f: &Eskf) -> Result<(), String> {
    let p = f.p;
    let asym = (p - p.transpose()).abs().max();
    if asym > 1e-12 * p.abs().max().max(1e-12) {
        return Err(format!("asymmetric by {asym}"));
    }
    if p.cholesky().is_none() {
        return Err("not positive definite".into());
    }
    Ok(())
}

#[derive(Debug, Clone)]
enum Step {
    Predict {
        gyro: [f64; 3],
        accel: [f64; 3],
        dt: f64,
        saturated: bool,
    },
    Mocap {
        dp: [f64; 3],
        dq: [f64; 3],
        /// The sample's covariance is A Aᵀ (any positive semi-definite 6×6).
        cov_factor: [f64; 36],
    },
    Gravity {
        accel: [f64; 3],
    },
    Leg {
        angle: f64,
        length: f64,
        rate: f64,
    },
}

fn step() -> impl Strategy<Value = Step> {
    let v = |r: f64| prop::array::uniform3(-r..r);
    prop_oneof![
        4 => (v(6.0), v(30.0), 0.0002f64..0.02, any::<bool>())
            .prop_map(|(gyro, accel, dt, saturated)| Step::Predict { gyro, accel, dt, saturated }),
        1 => (v(0.5), v(0.5), prop::array::uniform::<_, 36>(-3e-3f64..3e-3))
            .prop_map(|(dp, dq, cov_factor)| Step::Mocap { dp, dq, cov_factor }),
        1 => v(20.0).prop_map(|accel| Step::Gravity { accel }),
        1 => (-0.6f64..0.6, 0.2f64..0.34, -3.0f64..3.0)
            .prop_map(|(angle, length, rate)| Step::Leg { angle, length, rate }),
    ]
}

/// An update that a well-behaved filter never sees, or an ordinary step between them.
#[derive(Debug, Clone)]
enum BadStep {
    /// A rough prediction: large rates and forces, steps up to 50 ms.
    Predict {
        gyro: [f64; 3],
        accel: [f64; 3],
        dt: f64,
    },
    /// Three state elements measured with a noise variance of `10^log_var` (down to 1e-18,
    /// far below the variance floor; up to 1e10, a measurement that says nothing).
    Block {
        start: usize,
        r: [f64; 3],
        log_var: f64,
    },
    /// Two measurements with a dense Jacobian whose rows may be nearly parallel.
    Dense {
        h: [f64; 30],
        parallel: f64,
        r: [f64; 2],
        log_var: f64,
    },
    /// A variance driven far above the ceiling by a clipped accelerometer for a long step.
    Saturated { accel: [f64; 3] },
}

fn bad_step() -> impl Strategy<Value = BadStep> {
    let v = |r: f64| prop::array::uniform3(-r..r);
    let start = prop::sample::select(vec![0usize, 3, 6, 9, 12]);
    prop_oneof![
        6 => (v(20.0), v(80.0), 0.0001f64..0.05)
            .prop_map(|(gyro, accel, dt)| BadStep::Predict { gyro, accel, dt }),
        2 => (start.clone(), v(1.0), -18.0f64..10.0)
            .prop_map(|(start, r, log_var)| BadStep::Block { start, r, log_var }),
        2 => (prop::array::uniform::<_, 30>(-2.0f64..2.0), 0.0f64..1.0, prop::array::uniform2(-1.0f64..1.0), -16.0f64..4.0)
            .prop_map(|(h, parallel, r, log_var)| BadStep::Dense { h, parallel, r, log_var }),
        1 => v(1e3).prop_map(|accel| BadStep::Saturated { accel }),
    ]
}

/// Symmetric to rounding and positive semi-definite to rounding: its smallest eigenvalue no
/// further below zero than 64 ε of its largest entry (what the eigenvalues themselves can
/// be computed to), after every step, the predictions too, which nothing checks inside the
/// filter.
fn symmetric_psd(f: &Eskf) -> Result<(), String> {
    let p = f.p;
    if !p.iter().all(|v| v.is_finite()) {
        return Err("not finite".into());
    }
    let scale = p.abs().max();
    let asym = (p - p.transpose()).abs().max();
    if asym > 1e-12 * scale {
        return Err(format!("asymmetric by {asym}"));
    }
    let smallest = p.symmetric_eigenvalues().min();
    if smallest < -64.0 * f64::EPSILON * scale {
        return Err(format!(
            "smallest eigenvalue {smallest:e}, largest entry {scale:e}"
        ));
    }
    Ok(())
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 48, ..ProptestConfig::default() })]

    #[test]
    fn long_sequences_of_bad_updates_keep_the_covariance_symmetric_positive_semi_definite(
        start in prop::array::uniform3(-1.0f64..1.0),
        steps in prop::collection::vec(bad_step(), 500..2000),
    ) {
        let mut f = filter(start[0], start[1], start[2]);
        // Updates fused and updates refused as `Singular` (the filter's own check that P stays
        // definite): the check must not be what passes the test by refusing everything.
        let (mut fused, mut refused) = (0u32, 0u32);
        let mut count = |r: Result<f64, UpdateError>| match r {
            Ok(_) => fused += 1,
            Err(UpdateError::Singular) => refused += 1,
            Err(_) => {}
        };
        for (n, s) in steps.into_iter().enumerate() {
            match s.clone() {
                BadStep::Predict { gyro, accel, dt } => {
                    f.predict(&Vector3::from(gyro), &Vector3::from(accel), dt)
                }
                BadStep::Block { start, r, log_var } => {
                    let rn = Matrix3::identity() * 10f64.powf(log_var);
                    count(f.update_block3(start, &Vector3::from(r), &rn, f64::INFINITY));
                }
                BadStep::Dense { h, parallel, r, log_var } => {
                    let mut h = SMatrix::<f64, 2, 15>::from_row_slice(&h);
                    // The second row towards the first: at 1, a degenerate pair.
                    let first = h.row(0).into_owned();
                    let second = h.row(1) * (1.0 - parallel) + first * parallel;
                    h.set_row(1, &second);
                    let rn = Matrix2::identity() * 10f64.powf(log_var);
                    count(f.update(&Vector2::from(r), &h, &rn, f64::INFINITY));
                }
                BadStep::Saturated { accel } => {
                    f.predict_with(&Vector3::zeros(), &Vector3::from(accel), 0.5, true)
                }
            }
            let psd = symmetric_psd(&f);
            prop_assert!(psd.is_ok(), "step {} ({:?}): {:?}", n, s, psd);
            let q = f.x.world_from_body.quaternion().norm();
            prop_assert!((q - 1.0).abs() < 1e-12, "quaternion norm {}", q);
        }
        eprintln!("bad updates: {fused} fused, {refused} refused as singular");
        prop_assert!(fused >= 4 * refused, "{} fused, {} refused", fused, refused);
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 200, ..ProptestConfig::default() })]

    #[test]
    fn any_sequence_keeps_the_covariance_spd_and_the_quaternion_unit(
        start in prop::array::uniform3(-1.0f64..1.0),
        steps in prop::collection::vec(step(), 1..200),
    ) {
        let mut f = filter(start[0], start[1], start[2]);
        for s in steps {
            match s {
                Step::Predict { gyro, accel, dt, saturated } => {
                    f.predict_with(&Vector3::from(gyro), &Vector3::from(accel), dt, saturated)
                }
                Step::Mocap { dp, dq, cov_factor } => {
                    let p = f.x.pos_world_m + Vector3::from(dp);
                    let q = f.x.world_from_body * UnitQuaternion::from_scaled_axis(Vector3::from(dq));
                    let a = Mat6::from_row_slice(&cov_factor);
                    let _ = f.update_mocap_pose(&p, &q, &(a * a.transpose()));
                }
                Step::Gravity { accel } => { let _ = f.update_gravity(&Vector3::from(accel)); }
                Step::Leg { angle, length, rate } => {
                    let _ = f.update_stance_leg(&StanceLeg {
                        hip_body_m: Vector3::new(0.27, 0.0, 0.0),
                        angle_body_rad: angle,
                        angle_rate_body_radps: rate,
                        length_m: length,
                        length_rate_mps: 0.0,
                    });
                }
            }
            prop_assert!(spd(&f).is_ok(), "{:?}", spd(&f));
            let n = f.x.world_from_body.quaternion().norm();
            prop_assert!((n - 1.0).abs() < 1e-12, "quaternion norm {}", n);
            prop_assert!(f.x.pos_world_m.iter().all(|v| v.is_finite()));
        }
    }

    #[test]
    fn a_measurement_equal_to_the_prediction_changes_no_state_and_no_variance_grows(
        start in prop::array::uniform3(-1.0f64..1.0),
        predicts in prop::collection::vec((prop::array::uniform3(-3.0f64..3.0), prop::array::uniform3(-15.0f64..15.0)), 0..50),
        cov_factor in prop::array::uniform::<_, 36>(-3e-3f64..3e-3),
    ) {
        let mut f = filter(start[0], start[1], start[2]);
        for (g, a) in predicts {
            f.predict(&Vector3::from(g), &Vector3::from(a), 0.001);
        }
        let before = f.clone();
        let p = f.x.pos_world_m;
        let q = f.x.world_from_body;
        let a = Mat6::from_row_slice(&cov_factor);
        let (att, pos) = f.update_mocap_pose(&p, &q, &(a * a.transpose()));
        prop_assert!(att.is_ok() && pos.is_ok(), "{:?} {:?}", att, pos);
        prop_assert!((f.x.pos_world_m - before.x.pos_world_m).norm() < 1e-12);
        prop_assert!(f.x.world_from_body.angle_to(&before.x.world_from_body) < 1e-12);
        prop_assert!((f.x.vel_world_mps - before.x.vel_world_mps).norm() < 1e-12);
        prop_assert!((f.x.gyro_bias_radps - before.x.gyro_bias_radps).norm() < 1e-12);
        for i in 0..15 {
            prop_assert!(f.p[(i, i)] <= before.p[(i, i)] * (1.0 + 1e-9) + 1e-18, "variance {} grew", i);
        }
    }
}
