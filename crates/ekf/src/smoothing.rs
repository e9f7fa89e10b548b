//! The pieces of a Rauch–Tung–Striebel pass over the error-state filter, shared by the
//! offline smoother and the estimator's fixed-lag smoother: the transition Φ = I + F·dt the
//! filter propagates its covariance with, the error between two nominal states (attitude in
//! the first one's body frame) and its application, and one backward step.
//! Allocation-free, `no_std`.

use nalgebra::{Matrix3, SMatrix, UnitQuaternion, Vector3};

use crate::state::idx::{ACCEL_BIAS, ATT, GYRO_BIAS, POS, VEL};
use crate::state::{block3, Block};
use crate::{attitude_rate_matrix, skew, Mat15, NominalState, Vec15};

/// Φ of one prediction: bias-corrected rate `w` and specific force `a` (body), the attitude
/// `r` (world_from_body) they were applied at, the step `dt`.
pub fn transition(w: &Vector3<f64>, a: &Vector3<f64>, r: &Matrix3<f64>, dt: f64) -> Mat15 {
    let mut phi = Mat15::identity();
    let ws = attitude_rate_matrix(w, dt);
    let vth = -(r * skew(a));
    for i in 0..3 {
        for j in 0..3 {
            phi[(ATT + i, ATT + j)] -= ws[(i, j)] * dt; // θ ← θ
            phi[(VEL + i, ATT + j)] += vth[(i, j)] * dt; // v ← θ
            phi[(VEL + i, ACCEL_BIAS + j)] -= r[(i, j)] * dt; // v ← b_a
        }
        phi[(ATT + i, GYRO_BIAS + i)] -= dt; // θ ← b_g
        phi[(POS + i, VEL + i)] += dt; // p ← v
    }
    phi
}

/// Φ·M for the Φ of [`transition`] (extended by the identity to N ≥ 15 states: the feet do
/// not move) without forming Φ: only the rows θ, p and v change, each by the few blocks of F
/// that reach it. The same products as `transition(w, a, r, dt) * m` to rounding.
pub fn transition_times<const N: usize, const C: usize>(
    w: &Vector3<f64>,
    a: &Vector3<f64>,
    r: &Matrix3<f64>,
    dt: f64,
    m: &SMatrix<f64, N, C>,
) -> SMatrix<f64, N, C> {
    let ws = attitude_rate_matrix(w, dt) * dt;
    let vth = -(r * skew(a)) * dt;
    let vba = r * dt;
    let mut out = *m;
    for c in 0..C {
        let th = [m[(ATT, c)], m[(ATT + 1, c)], m[(ATT + 2, c)]];
        for i in 0..3 {
            let mut dth = -dt * m[(GYRO_BIAS + i, c)];
            let mut dv = 0.0;
            for j in 0..3 {
                dth -= ws[(i, j)] * th[j];
                dv += vth[(i, j)] * th[j] - vba[(i, j)] * m[(ACCEL_BIAS + j, c)];
            }
            out[(ATT + i, c)] += dth;
            out[(POS + i, c)] += dt * m[(VEL + i, c)];
            out[(VEL + i, c)] += dv;
        }
    }
    out
}

/// `b ⊟ a`: the error state that takes `a` to `b`.
pub fn error_between(b: &NominalState, a: &NominalState) -> Vec15 {
    let mut d = Vec15::zeros();
    let th = (a.world_from_body.inverse() * b.world_from_body).scaled_axis();
    for (start, v) in [
        (ATT, th),
        (POS, b.pos_world_m - a.pos_world_m),
        (VEL, b.vel_world_mps - a.vel_world_mps),
        (GYRO_BIAS, b.gyro_bias_radps - a.gyro_bias_radps),
        (ACCEL_BIAS, b.accel_bias_mps2 - a.accel_bias_mps2),
    ] {
        d.fixed_rows_mut::<3>(start).copy_from(&v);
    }
    d
}

/// `x ⊞ d`.
pub fn apply_error(x: &NominalState, d: &Vec15) -> NominalState {
    let v = |block: Block| block3(d, block);
    NominalState {
        world_from_body: x.world_from_body * UnitQuaternion::from_scaled_axis(v(Block::Att)),
        pos_world_m: x.pos_world_m + v(Block::Pos),
        vel_world_mps: x.vel_world_mps + v(Block::Vel),
        gyro_bias_radps: x.gyro_bias_radps + v(Block::GyroBias),
        accel_bias_mps2: x.accel_bias_mps2 + v(Block::AccelBias),
    }
}

/// One backward step: from the posterior at k (`x_post`, `p_post`), the prior at k + 1
/// (`x_prior`, `p_prior`, reached through `phi`) and the smoothed state at k + 1, the
/// smoothed state at k. `None` when the prior covariance is not positive definite.
pub fn backward_step(
    x_post: &NominalState,
    p_post: &Mat15,
    phi: &Mat15,
    x_prior: &NominalState,
    p_prior: &Mat15,
    x_smoothed_next: &NominalState,
) -> Option<NominalState> {
    // C = P⁺ Φᵀ (P⁻)⁻¹, i.e. Cᵀ = (P⁻)⁻¹ Φ P⁺ (both P symmetric).
    let c = p_prior.cholesky()?.solve(&(phi * p_post)).transpose();
    Some(apply_error(
        x_post,
        &(c * error_between(x_smoothed_next, x_prior)),
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_sparse_transition_product_equals_the_dense_one() {
        let w = Vector3::new(3.0, -1.5, 0.7);
        let a = Vector3::new(0.4, -2.0, 9.6);
        let r = UnitQuaternion::from_euler_angles(0.3, -0.2, 1.1)
            .to_rotation_matrix()
            .into_inner();
        let dt = 0.0035;
        let m = SMatrix::<f64, 15, 3>::from_fn(|i, j| ((i * 7 + j * 3) % 11) as f64 - 5.0);
        let dense = transition(&w, &a, &r, dt) * m;
        let sparse = transition_times(&w, &a, &r, dt, &m);
        assert!(
            (dense - sparse).amax() < 1e-12,
            "{}",
            (dense - sparse).amax()
        );
        // Beyond the base state the rows are left alone.
        let m19 = SMatrix::<f64, 19, 3>::from_fn(|i, j| (i + j) as f64);
        let s19 = transition_times(&w, &a, &r, dt, &m19);
        assert_eq!(s19.fixed_rows::<4>(15), m19.fixed_rows::<4>(15));
        let base = transition_times(&w, &a, &r, dt, &m19.fixed_rows::<15>(0).into_owned());
        assert_eq!(s19.fixed_rows::<15>(0), base);
    }
}
