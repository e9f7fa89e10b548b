//! Frame alignment.
//!
//! Contract:
//! - [`rotation_from_pairs`]: the rotation R minimising Σ |(bᵢ − b̄) − R (aᵢ − ā)|² (Wahba's
//!   problem on centred vectors, solved by SVD with the determinant fixed to +1): with aᵢ the
//!   gyro's angular velocity and bᵢ the reference's (body frame) at the same instants, R is
//!   `body_from_imu`, unaffected by a constant gyro bias.
//! - [`camera_from_line`]: from reference markers laid along a line that is the world's x
//!   axis (the thesis's treadmill LEDs), the smallest rotation that maps the line's direction
//!   in the camera frame onto +x: `world_from_camera`, up to the roll about the line, which a
//!   line cannot give (the planar case the thesis used: one angle).
//! - [`camera_from_static`]: from a static pose, gravity's direction in the camera frame
//!   (the accelerometer mean rotated by `camera_from_body`) mapped onto +z: the tilt of
//!   `world_from_camera`, up to the heading, which gravity cannot give.

use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector3};

pub fn rotation_from_pairs(a: &[Vector3<f64>], b: &[Vector3<f64>]) -> Option<UnitQuaternion<f64>> {
    if a.len() != b.len() || a.len() < 3 {
        return None;
    }
    // Centred: a constant difference (the gyro's bias, b = R a − R·bias) drops out.
    let ma = a.iter().sum::<Vector3<f64>>() / a.len() as f64;
    let mb = b.iter().sum::<Vector3<f64>>() / b.len() as f64;
    let mut m = Matrix3::zeros();
    for (ai, bi) in a.iter().zip(b) {
        m += (bi - mb) * (ai - ma).transpose();
    }
    let svd = m.svd(true, true);
    let (u, vt) = (svd.u?, svd.v_t?);
    let d = (u * vt).determinant().signum();
    let r = u * Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, d)) * vt;
    Some(UnitQuaternion::from_rotation_matrix(
        &Rotation3::from_matrix_unchecked(r),
    ))
}

/// Principal direction of points (the line they lie along), pointing to +x of the camera.
fn principal_direction(points: &[Vector3<f64>]) -> Option<Vector3<f64>> {
    if points.len() < 2 {
        return None;
    }
    let mean = points.iter().sum::<Vector3<f64>>() / points.len() as f64;
    let mut c = Matrix3::zeros();
    for p in points {
        let d = p - mean;
        c += d * d.transpose();
    }
    let eig = c.symmetric_eigen();
    let (i, _) = eig
        .eigenvalues
        .iter()
        .enumerate()
        .max_by(|a, b| a.1.total_cmp(b.1))?;
    let d: Vector3<f64> = eig.eigenvectors.column(i).into();
    Some(if d.x < 0.0 { -d } else { d })
}

pub fn camera_from_line(points_camera_m: &[Vector3<f64>]) -> Option<UnitQuaternion<f64>> {
    let d = principal_direction(points_camera_m)?;
    UnitQuaternion::rotation_between(&d, &Vector3::x())
}

pub fn camera_from_static(gravity_up_camera: &Vector3<f64>) -> Option<UnitQuaternion<f64>> {
    UnitQuaternion::rotation_between(gravity_up_camera, &Vector3::z())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_misalignment_is_recovered_from_angular_velocities() {
        let truth = UnitQuaternion::from_axis_angle(
            &nalgebra::Unit::new_normalize(Vector3::new(0.3, -0.8, 0.5)),
            3f64.to_radians(),
        );
        let a: Vec<Vector3<f64>> = (0..2000)
            .map(|k| {
                let t = k as f64 * 0.01;
                Vector3::new(
                    (1.1 * t).sin(),
                    (0.7 * t).cos() * 0.5,
                    (2.3 * t).sin() * 0.8,
                )
            })
            .collect();
        let b: Vec<Vector3<f64>> = a.iter().map(|v| truth * v).collect();
        let r = rotation_from_pairs(&a, &b).unwrap();
        assert!(r.angle_to(&truth).to_degrees() < 1e-9);
    }

    #[test]
    fn a_tilted_camera_is_found_from_a_line_of_markers_and_from_gravity() {
        let world_from_camera = UnitQuaternion::from_euler_angles(0.0, 0.053, 0.0);
        let pts: Vec<Vector3<f64>> = (0..8)
            .map(|k| world_from_camera.inverse() * Vector3::new(0.2 * k as f64, 0.0, 0.0))
            .collect();
        let r = camera_from_line(&pts).unwrap();
        assert!(
            (r.euler_angles().1 - 0.053).abs() < 1e-9,
            "{:?}",
            r.euler_angles()
        );
        let up_camera = world_from_camera.inverse() * Vector3::z();
        let s = camera_from_static(&up_camera).unwrap();
        assert!((s.euler_angles().1 - 0.053).abs() < 1e-9);
    }
}
