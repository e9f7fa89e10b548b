//! Rotation helpers shared by every crate that turns a sample's quaternion into math: the
//! conventions of the bus (`world_from_body` as `[w, x, y, z]`) and ZYX Euler angles (roll φ
//! about x, pitch θ about y, yaw ψ about z; world_from_body = Rz(ψ)·Ry(θ)·Rx(φ)). Pure
//! functions, no allocation; the simulator, the estimator and the tools use the same ones.
//!
//! ```
//! use quadstate_frames::{from_wxyz, pitch_of, world_from_body_euler, wxyz};
//! let q = world_from_body_euler(0.0, 0.2, 0.0);
//! assert!((pitch_of(&from_wxyz(wxyz(&q))) - 0.2).abs() < 1e-12);
//! ```

use nalgebra::{Matrix3, UnitQuaternion, Vector3};

/// world_from_body from roll, pitch, yaw (rad).
pub fn world_from_body_euler(roll: f64, pitch: f64, yaw: f64) -> UnitQuaternion<f64> {
    UnitQuaternion::from_euler_angles(roll, pitch, yaw)
}

/// Body-frame angular rate from Euler angles and their rates (ZYX convention).
pub fn body_rate_from_euler_rates(euler: Vector3<f64>, rates: Vector3<f64>) -> Vector3<f64> {
    let (phi, theta) = (euler.x, euler.y);
    let (sp, cp) = phi.sin_cos();
    let (st, ct) = theta.sin_cos();
    let m = Matrix3::new(1.0, 0.0, -st, 0.0, cp, sp * ct, 0.0, -sp, cp * ct);
    m * rates
}

/// Quaternion as `[w, x, y, z]`.
pub fn wxyz(q: &UnitQuaternion<f64>) -> [f64; 4] {
    [q.w, q.i, q.j, q.k]
}

/// Quaternion from `[w, x, y, z]`, normalised.
pub fn from_wxyz(q: [f64; 4]) -> UnitQuaternion<f64> {
    UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(q[0], q[1], q[2], q[3]))
}

/// Pitch (rad) of a world_from_body rotation, ZYX convention.
pub fn pitch_of(q: &UnitQuaternion<f64>) -> f64 {
    q.euler_angles().1
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn body_rate_of_a_pure_pitch_rate_is_about_body_y() {
        let w =
            body_rate_from_euler_rates(Vector3::new(0.0, 0.3, 0.0), Vector3::new(0.0, 2.0, 0.0));
        assert!((w - Vector3::new(0.0, 2.0, 0.0)).norm() < 1e-12);
    }

    #[test]
    fn body_rate_matches_the_derivative_of_the_rotation() {
        let e0 = Vector3::new(0.1, -0.2, 0.3);
        let rates = Vector3::new(0.5, -1.0, 2.0);
        let h = 1e-6;
        let q0 = world_from_body_euler(e0.x, e0.y, e0.z);
        let e1 = e0 + rates * h;
        let q1 = world_from_body_euler(e1.x, e1.y, e1.z);
        // Body rate from q0^-1 q1 ≈ exp(ω h).
        let dq = q0.inverse() * q1;
        let numeric = dq.scaled_axis() / h;
        let analytic = body_rate_from_euler_rates(e0 + rates * h / 2.0, rates);
        assert!(
            (numeric - analytic).norm() < 1e-5,
            "{numeric} vs {analytic}"
        );
    }

    #[test]
    fn positive_pitch_lowers_the_nose() {
        let q = world_from_body_euler(0.0, 0.2, 0.0);
        let nose = q * Vector3::x();
        assert!(nose.z < 0.0);
        assert!((pitch_of(&q) - 0.2).abs() < 1e-12);
    }
}
