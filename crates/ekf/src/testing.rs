//! Shared helpers of the unit tests: states, seeded inputs, finite-difference Jacobians.

pub(crate) use crate::state::idx::{ACCEL_BIAS, ATT, GYRO_BIAS, POS, VEL};
pub(crate) use crate::*;
pub(crate) use nalgebra::{SMatrix, SVector, UnitQuaternion, Vector3};

pub(crate) fn at_rest() -> NominalState {
    NominalState {
        world_from_body: UnitQuaternion::identity(),
        pos_world_m: Vector3::new(0.0, 0.0, 0.32),
        vel_world_mps: Vector3::zeros(),
        gyro_bias_radps: Vector3::zeros(),
        accel_bias_mps2: Vector3::zeros(),
    }
}

/// The filter's defaults with the gyro scale stage on (prior 1 % per axis).
pub(crate) fn with_gyro_scale_stage() -> FilterParams {
    FilterParams {
        gyro_scale_sigma: 0.01,
        ..FilterParams::default()
    }
}

/// `steps` predictions of 1 ms turning about all three axes (up to 2 rad/s), nearly level:
/// what builds the scale stage's sensitivity.
pub(crate) fn turn<const N: usize>(f: &mut Eskf<N>, steps: usize) {
    for _ in 0..steps {
        f.predict(
            &Vector3::new(0.4, 2.0, -0.8),
            &Vector3::new(0.3, 0.2, GRAVITY_MPS2),
            0.001,
        );
    }
}

/// A stance leg of the back pair as its encoders see it, moving.
pub(crate) fn moving_leg() -> StanceLeg {
    StanceLeg {
        hip_body_m: Vector3::new(-0.27, 0.0, 0.0),
        angle_body_rad: 0.3,
        angle_rate_body_radps: -1.0,
        length_m: 0.31,
        length_rate_mps: 0.2,
    }
}

/// A seeded stream of uniform values in [−1, 1) (a 64-bit LCG): the tests' random inputs.
pub(crate) fn uniform(mut seed: u64) -> impl FnMut() -> f64 {
    move || {
        seed = seed
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((seed >> 11) as f64 / (1u64 << 53) as f64) * 2.0 - 1.0
    }
}

pub(crate) fn sigma0() -> Vec15 {
    let mut s = Vec15::zeros();
    for i in 0..3 {
        s[ATT + i] = 0.02;
        s[POS + i] = 0.01;
        s[VEL + i] = 0.05;
        s[GYRO_BIAS + i] = 0.005;
        s[ACCEL_BIAS + i] = 0.05;
    }
    s
}

/// Error-state perturbation of a nominal state (the same convention as `inject`).
pub(crate) fn perturbed(x: &NominalState, dx: &Vec15) -> NominalState {
    let mut f = Eskf::new(FilterParams::default(), *x, &sigma0());
    f.inject(dx);
    f.x
}

pub(crate) fn numeric_jacobian<const M: usize>(
    x: &NominalState,
    h: impl Fn(&NominalState) -> SVector<f64, M>,
) -> SMatrix<f64, M, 15> {
    let mut j = SMatrix::<f64, M, 15>::zeros();
    let eps = 1e-6;
    for k in 0..15 {
        let mut dx = Vec15::zeros();
        dx[k] = eps;
        let plus = h(&perturbed(x, &dx));
        dx[k] = -eps;
        let minus = h(&perturbed(x, &dx));
        j.set_column(k, &((plus - minus) / (2.0 * eps)));
    }
    j
}

pub(crate) fn some_state() -> NominalState {
    NominalState {
        world_from_body: UnitQuaternion::from_euler_angles(0.05, -0.2, 0.3),
        pos_world_m: Vector3::new(0.3, 0.01, 0.31),
        vel_world_mps: Vector3::new(0.5, 0.0, -0.2),
        gyro_bias_radps: Vector3::new(0.01, -0.02, 0.005),
        accel_bias_mps2: Vector3::new(0.05, 0.02, -0.03),
    }
}
