//! The pieces of a Rauch–Tung–Striebel pass over the error-state filter, shared by the
//! offline smoother and the estimator's fixed-lag smoother: the transition Φ = I + F·dt the
//! filter propagates its covariance with, the error between two nominal states (attitude in
//! the first one's body frame) and its application, and one backward step.
//! Allocation-free, `no_std`.

use nalgebra::{Matrix3, UnitQuaternion, Vector3};

use crate::{skew, Mat15, NominalState, Vec15};

/// Φ of one prediction: bias-corrected rate `w` and specific force `a` (body), the attitude
/// `r` (world_from_body) they were applied at, the step `dt`.
pub fn transition(w: &Vector3<f64>, a: &Vector3<f64>, r: &Matrix3<f64>, dt: f64) -> Mat15 {
    let mut phi = Mat15::identity();
    let ws = skew(w);
    let vth = -(r * skew(a));
    for i in 0..3 {
        for j in 0..3 {
            phi[(i, j)] -= ws[(i, j)] * dt; // θ ← θ
            phi[(6 + i, j)] += vth[(i, j)] * dt; // v ← θ
            phi[(6 + i, 12 + j)] -= r[(i, j)] * dt; // v ← b_a
        }
        phi[(i, 9 + i)] -= dt; // θ ← b_g
        phi[(3 + i, 6 + i)] += dt; // p ← v
    }
    phi
}

/// `b ⊟ a`: the error state that takes `a` to `b`.
pub fn error_between(b: &NominalState, a: &NominalState) -> Vec15 {
    let mut d = Vec15::zeros();
    let th = (a.world_from_body.inverse() * b.world_from_body).scaled_axis();
    let parts = [
        th,
        b.pos_world_m - a.pos_world_m,
        b.vel_world_mps - a.vel_world_mps,
        b.gyro_bias_radps - a.gyro_bias_radps,
        b.accel_bias_mps2 - a.accel_bias_mps2,
    ];
    for (k, v) in parts.iter().enumerate() {
        for i in 0..3 {
            d[3 * k + i] = v[i];
        }
    }
    d
}

/// `x ⊞ d`.
pub fn apply_error(x: &NominalState, d: &Vec15) -> NominalState {
    let v = |k: usize| Vector3::new(d[3 * k], d[3 * k + 1], d[3 * k + 2]);
    NominalState {
        world_from_body: x.world_from_body * UnitQuaternion::from_scaled_axis(v(0)),
        pos_world_m: x.pos_world_m + v(1),
        vel_world_mps: x.vel_world_mps + v(2),
        gyro_bias_radps: x.gyro_bias_radps + v(3),
        accel_bias_mps2: x.accel_bias_mps2 + v(4),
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
