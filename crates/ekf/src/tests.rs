//! Tests of the whole filter.

use crate::testing::*;
use quadstate_sim::{Plant, PlantParams};

#[test]
fn the_filter_tracks_the_simulated_plant_from_a_perfect_imu_and_mocap() {
    let mut plant = Plant::in_flight(PlantParams::default(), 2, 0.40, 0.3, 0.0, 0.5);
    let t0 = plant.truth();
    let x0 = NominalState {
        world_from_body: t0.world_from_body,
        pos_world_m: t0.pos_world_m,
        vel_world_mps: t0.vel_world_mps,
        gyro_bias_radps: Vector3::zeros(),
        accel_bias_mps2: Vector3::zeros(),
    };
    let mut f = Eskf::new(FilterParams::default(), x0, &sigma0());
    let four_marker_fit =
        Mat6::from_diagonal(&SVector::<f64, 6>::new(4e-6, 4e-6, 4e-6, 9e-8, 9e-8, 9e-8));
    let mut worst_pitch: f64 = 0.0;
    for k in 0..3000 {
        let before = plant.truth();
        plant.advance(0.001);
        let t = plant.truth();
        // Specific force and rate at the midpoint (the sample represents the interval).
        let g_mid = (before.gyro_body_radps + t.gyro_body_radps) * 0.5;
        let q_mid = before.world_from_body.slerp(&t.world_from_body, 0.5);
        let a_mid = (before.acc_world_mps2 + t.acc_world_mps2) * 0.5;
        let f_body = q_mid.inverse() * (a_mid + Vector3::new(0.0, 0.0, GRAVITY_MPS2));
        f.predict(&g_mid, &f_body, 0.001);
        if k % 2 == 0 {
            // Declared as a four-marker fit with 0.5 mm marker noise would (the sample's
            // covariance): the midpoint samples do not represent a touchdown's interval
            // exactly, and a 0.05 mm claim would gate its 0.15 mm.
            let _ = f.update_mocap_pose(&t.pos_world_m, &t.world_from_body, &four_marker_fit);
        }
        let err = (f.x.world_from_body.inverse() * t.world_from_body).angle();
        worst_pitch = worst_pitch.max(err);
    }
    assert!(
        worst_pitch.to_degrees() < 0.1,
        "worst attitude error {}°",
        worst_pitch.to_degrees()
    );
    assert_eq!(f.rejected, 0);
}

#[test]
fn a_legged_filter_without_its_feet_gives_the_base_filters_results_to_the_bit() {
    use crate::state::idx::LEGGED_DIM;
    let x0 = some_state();
    let mut sigma = VecN::<LEGGED_DIM>::from_element(1.0);
    sigma.fixed_rows_mut::<15>(0).copy_from(&sigma0());
    let mut base: Eskf = Eskf::new(FilterParams::default(), x0, &sigma0());
    let mut legged = Eskf::<LEGGED_DIM>::new(FilterParams::default(), x0, &sigma).without_feet();
    assert_eq!(legged.dim(), 15);
    let leg = StanceLeg {
        hip_body_m: Vector3::new(-0.27, 0.0, 0.0),
        angle_body_rad: 0.1,
        angle_rate_body_radps: 0.3,
        length_m: 0.31,
        length_rate_mps: -0.2,
    };
    let mut rnd = uniform(5);
    for k in 0..400 {
        let gyro = Vector3::new(rnd(), rnd(), rnd()) * 0.5;
        let accel = Vector3::new(rnd(), rnd(), 9.8 + rnd());
        base.predict(&gyro, &accel, 0.001);
        legged.predict(&gyro, &accel, 0.001);
        assert_eq!(base.update_gravity(&accel), legged.update_gravity(&accel));
        assert_eq!(base.update_stance_leg(&leg), legged.update_stance_leg(&leg));
        if k % 2 == 0 {
            let p = x0.pos_world_m + Vector3::new(rnd(), rnd(), rnd()) * 0.002;
            assert_eq!(
                base.update_mocap(&p, &x0.world_from_body),
                legged.update_mocap(&p, &x0.world_from_body)
            );
        }
        // The feet are not used: their updates change nothing.
        assert_eq!(
            legged.update_stance_foot(0, &leg),
            Err(UpdateError::NotApplicable)
        );
    }
    assert_eq!(base.x, legged.x);
    assert_eq!(base.p, legged.base_cov());
    // The feet's rows stayed as they started: uncorrelated, their initial variance.
    for i in 15..LEGGED_DIM {
        for j in 0..LEGGED_DIM {
            let expected = if i == j { 1.0 } else { 0.0 };
            assert_eq!(legged.p[(i, j)], expected, "({i}, {j})");
        }
    }
}
