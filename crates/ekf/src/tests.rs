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
