//! Motion-capture geometry.
//!
//! Contract:
//! - [`fit_rigid_body`]: least-squares rigid-body pose (rotation and translation) that maps
//!   the body's marker model onto the observed markers (Kabsch/Horn via SVD, with the
//!   reflection guard). Needs three or more non-collinear markers; occluded markers are
//!   `None`. Returns the RMS residual so outliers and marker swaps can be rejected, and the
//!   covariance of the pose's error for unit marker noise (the geometry of the markers
//!   used: with isotropic noise σ per coordinate the pose covariance is σ² times it).
//! - [`two_marker_pitch_yaw`]: the thesis's two-marker fallback.
//! - [`CameraCalibration`]: the camera-to-world transform (`world_from_camera`).
//! - No allocation for up to [`MAX_MARKERS`] markers.
//!
//! # Example
//!
//! Four markers on the body, one of them occluded: the fit recovers the pose the cameras saw.
//!
//! ```
//! use nalgebra::{UnitQuaternion, Vector3};
//! use quadstate_markers::{fit_rigid_body, FitError};
//!
//! // Marker positions in the body frame, m.
//! let model = [
//!     Vector3::new(0.30, 0.00, 0.05),
//!     Vector3::new(-0.30, 0.00, 0.05),
//!     Vector3::new(0.00, 0.10, 0.08),
//!     Vector3::new(0.05, -0.10, 0.15),
//! ];
//! // The body pitched nose-down by 0.15 rad and turned by 0.5 rad, 0.32 m up; marker 2 is
//! // hidden from the cameras.
//! let q = UnitQuaternion::from_euler_angles(0.0, 0.15, 0.5);
//! let t = Vector3::new(2.0, -0.5, 0.32);
//! let mut seen: Vec<Option<Vector3<f64>>> = model.iter().map(|m| Some(q * m + t)).collect();
//! seen[2] = None;
//!
//! let pose = fit_rigid_body(&model, &seen)?;
//! assert_eq!(pose.markers_used, 3);
//! assert!(pose.world_from_body.angle_to(&q) < 1e-9);
//! assert!((pose.pos_m - t).norm() < 1e-9);
//! assert!(pose.rms_residual_m < 1e-9);
//!
//! // With a second marker hidden there is no pose to fit.
//! seen[0] = None;
//! assert_eq!(fit_rigid_body(&model, &seen), Err(FitError::TooFewMarkers { seen: 2 }));
//! # Ok::<(), FitError>(())
//! ```

use nalgebra::{Matrix3, Matrix6, UnitQuaternion, Vector3};

pub const MAX_MARKERS: usize = 8;

/// A rigid-body pose.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pose {
    pub world_from_body: UnitQuaternion<f64>,
    /// Position of the body origin (the CoM), m.
    pub pos_m: Vector3<f64>,
    /// RMS distance between the fitted model and the observed markers, m.
    pub rms_residual_m: f64,
    pub markers_used: usize,
    /// Covariance of the fit's error per m² of marker noise (isotropic, per coordinate):
    /// rows and columns 0–2 the attitude error in the body frame (`q_true = q ⊗ exp(δθ)`),
    /// 3–5 the position in the target frame. The inverse of Σᵢ JᵢᵀJᵢ with
    /// Jᵢ = [−R[mᵢ]×, I], the linearised marker position.
    pub unit_covariance: Matrix6<f64>,
}

#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum FitError {
    #[error("{seen} marker(s) visible, at least 3 needed")]
    TooFewMarkers { seen: usize },
    #[error("the visible markers are (nearly) collinear")]
    Degenerate,
    #[error("marker {index} is not finite")]
    NotFinite { index: usize },
    #[error("{given} markers given, at most {MAX_MARKERS} supported")]
    TooMany { given: usize },
}

/// Least-squares pose mapping `model_body` (marker positions in the body frame) onto
/// `observed` (the same markers in the target frame; `None` = occluded).
pub fn fit_rigid_body(
    model_body: &[Vector3<f64>],
    observed: &[Option<Vector3<f64>>],
) -> Result<Pose, FitError> {
    if model_body.len() > MAX_MARKERS || observed.len() > MAX_MARKERS {
        return Err(FitError::TooMany {
            given: model_body.len().max(observed.len()),
        });
    }
    let mut n = 0usize;
    let mut cm = Vector3::zeros();
    let mut co = Vector3::zeros();
    for (i, (m, o)) in model_body.iter().zip(observed).enumerate() {
        if let Some(o) = o {
            if !o.iter().all(|v| v.is_finite()) {
                return Err(FitError::NotFinite { index: i });
            }
            cm += m;
            co += o;
            n += 1;
        }
    }
    if n < 3 {
        return Err(FitError::TooFewMarkers { seen: n });
    }
    cm /= n as f64;
    co /= n as f64;
    let mut h = Matrix3::zeros();
    for (m, o) in model_body.iter().zip(observed) {
        if let Some(o) = o {
            h += (m - cm) * (o - co).transpose();
        }
    }
    let svd = h.svd(true, true);
    let (Some(u), Some(v_t)) = (svd.u, svd.v_t) else {
        return Err(FitError::Degenerate);
    };
    let mut s = svd.singular_values;
    s.as_mut_slice().sort_by(|a, b| b.total_cmp(a));
    if s[1] < 1e-9 * s[0].max(1e-30) || s[0] < 1e-12 {
        return Err(FitError::Degenerate);
    }
    let v = v_t.transpose();
    let d = (v * u.transpose()).determinant().signum();
    let correction = Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, d));
    let rot = v * correction * u.transpose();
    let q = UnitQuaternion::from_matrix(&rot);
    let pos = co - q * cm;
    let mut sq = 0.0;
    for (m, o) in model_body.iter().zip(observed) {
        if let Some(o) = o {
            sq += (q * m + pos - o).norm_squared();
        }
    }
    let unit_covariance =
        unit_covariance(model_body, observed, &rot).ok_or(FitError::Degenerate)?;
    Ok(Pose {
        world_from_body: q,
        pos_m: pos,
        rms_residual_m: (sq / n as f64).sqrt(),
        markers_used: n,
        unit_covariance,
    })
}

/// (Σᵢ JᵢᵀJᵢ)⁻¹ over the observed markers, Jᵢ = [−R[mᵢ]×, I] (see [`Pose::unit_covariance`]).
fn unit_covariance(
    model_body: &[Vector3<f64>],
    observed: &[Option<Vector3<f64>>],
    target_from_body: &Matrix3<f64>,
) -> Option<Matrix6<f64>> {
    let mut info = Matrix6::zeros();
    for (m, o) in model_body.iter().zip(observed) {
        if o.is_some() {
            let mx = m.cross_matrix();
            let a = mx.transpose() * mx;
            // Jᵀ J = [[mₓᵀmₓ, −mₓᵀRᵀ], [−R mₓ, I]] (RᵀR = I).
            let b = -mx.transpose() * target_from_body.transpose();
            let mut aa = info.fixed_view_mut::<3, 3>(0, 0);
            aa += a;
            let mut ab = info.fixed_view_mut::<3, 3>(0, 3);
            ab += b;
            let mut ba = info.fixed_view_mut::<3, 3>(3, 0);
            ba += b.transpose();
            let mut bb = info.fixed_view_mut::<3, 3>(3, 3);
            bb += Matrix3::identity();
        }
    }
    let cov = info.cholesky()?.inverse();
    // Exactly symmetric for the consumers' Cholesky factorisations.
    Some((cov + cov.transpose()) * 0.5)
}

/// The thesis's two-marker estimate: pitch and yaw (rad) of the line from marker B to
/// marker A (A ahead of B along body x), world z up.
pub fn two_marker_pitch_yaw(a: &Vector3<f64>, b: &Vector3<f64>) -> (f64, f64) {
    let d = a - b;
    // Positive pitch lowers the nose (rotation about +y).
    let pitch = (-d.z).atan2((d.x * d.x + d.y * d.y).sqrt());
    let yaw = d.y.atan2(d.x);
    (pitch, yaw)
}

/// Camera-to-world calibration.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CameraCalibration {
    pub world_from_camera: UnitQuaternion<f64>,
    /// Camera-frame origin in the world frame, m.
    pub camera_origin_world_m: Vector3<f64>,
}

impl CameraCalibration {
    pub fn to_world(&self, p_camera: &Vector3<f64>) -> Vector3<f64> {
        self.world_from_camera * p_camera + self.camera_origin_world_m
    }

    pub fn to_camera(&self, p_world: &Vector3<f64>) -> Vector3<f64> {
        self.world_from_camera.inverse() * (p_world - self.camera_origin_world_m)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_distr::{Distribution, Normal};

    fn model() -> [Vector3<f64>; 4] {
        [
            Vector3::new(0.25, 0.05, 0.05),
            Vector3::new(-0.25, 0.05, 0.05),
            Vector3::new(0.0, -0.08, 0.06),
            Vector3::new(0.1, 0.0, 0.12),
        ]
    }

    #[test]
    fn a_known_pose_is_recovered_to_1e9_from_noise_free_markers() {
        let q = UnitQuaternion::from_euler_angles(0.1, -0.3, 1.2);
        let t = Vector3::new(1.0, -2.0, 0.35);
        let obs: Vec<_> = model().iter().map(|m| Some(q * m + t)).collect();
        let pose = fit_rigid_body(&model(), &obs).unwrap();
        assert!(pose.world_from_body.angle_to(&q) < 1e-9);
        assert!((pose.pos_m - t).norm() < 1e-9);
        assert!(pose.rms_residual_m < 1e-9);
    }

    #[test]
    fn an_occluded_marker_is_tolerated_and_two_are_refused() {
        let q = UnitQuaternion::from_euler_angles(0.0, 0.2, 0.0);
        let t = Vector3::new(0.0, 0.0, 0.3);
        let mut obs: Vec<_> = model().iter().map(|m| Some(q * m + t)).collect();
        obs[2] = None;
        let pose = fit_rigid_body(&model(), &obs).unwrap();
        assert_eq!(pose.markers_used, 3);
        assert!(pose.world_from_body.angle_to(&q) < 1e-9);
        obs[0] = None;
        assert_eq!(
            fit_rigid_body(&model(), &obs),
            Err(FitError::TooFewMarkers { seen: 2 })
        );
    }

    #[test]
    fn noisy_markers_give_a_pose_within_the_noise() {
        let sigma = 0.0005;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(4);
        let noise = Normal::new(0.0, sigma).unwrap();
        let q = UnitQuaternion::from_euler_angles(0.02, 0.1, -0.05);
        let t = Vector3::new(0.5, 0.0, 0.32);
        let trials = 2000;
        let (mut sq_pos, mut sq_att) = (0.0, 0.0);
        for _ in 0..trials {
            let obs: Vec<_> = model()
                .iter()
                .map(|m| Some(q * m + t + Vector3::from_fn(|_, _| noise.sample(&mut rng))))
                .collect();
            let pose = fit_rigid_body(&model(), &obs).unwrap();
            sq_pos += (pose.pos_m - t).norm_squared();
            sq_att += pose
                .world_from_body
                .scaled_axis()
                .metric_distance(&q.scaled_axis())
                .powi(2);
        }
        let rms_pos = (sq_pos / trials as f64).sqrt();
        let rms_att = (sq_att / trials as f64).sqrt();
        // What the noise allows: the centroid error σ·√(3/n) (plus the lever of the attitude
        // error, which is small here), and per axis σ/√(Σ|r⊥|²) for the attitude.
        let m = model();
        let c = m.iter().sum::<Vector3<f64>>() / m.len() as f64;
        let mut att_var = 0.0;
        for axis in [Vector3::x(), Vector3::y(), Vector3::z()] {
            let inertia: f64 = m.iter().map(|r| (r - c).cross(&axis).norm_squared()).sum();
            att_var += sigma * sigma / inertia;
        }
        let allowed_att = att_var.sqrt();
        let allowed_pos = sigma * (3.0 / m.len() as f64).sqrt() + allowed_att * c.norm();
        assert!(
            rms_att < 1.3 * allowed_att,
            "rms attitude {rms_att} vs {allowed_att}"
        );
        assert!(
            rms_pos < 1.3 * allowed_pos,
            "rms position {rms_pos} vs {allowed_pos}"
        );
    }

    /// The fit's error, 6-dof: attitude in the body frame (q_true = q ⊗ exp(δθ)), position.
    fn fit_error(pose: &Pose, q: &UnitQuaternion<f64>, t: &Vector3<f64>) -> nalgebra::Vector6<f64> {
        let d = (pose.world_from_body.inverse() * q).scaled_axis();
        let p = t - pose.pos_m;
        nalgebra::Vector6::new(d.x, d.y, d.z, p.x, p.y, p.z)
    }

    #[test]
    fn the_fit_error_has_the_covariance_the_fit_reports() {
        let sigma = 0.0005;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        let noise = Normal::new(0.0, sigma).unwrap();
        let q = UnitQuaternion::from_euler_angles(0.3, -0.2, 2.0);
        let t = Vector3::new(0.5, -0.3, 0.32);
        for occluded in [None, Some(2)] {
            let trials = 4000;
            let mut nees = 0.0;
            let mut second_moment = Matrix6::zeros();
            let mut reported = Matrix6::zeros();
            for _ in 0..trials {
                let obs: Vec<_> = model()
                    .iter()
                    .enumerate()
                    .map(|(i, m)| {
                        (Some(i) != occluded)
                            .then(|| q * m + t + Vector3::from_fn(|_, _| noise.sample(&mut rng)))
                    })
                    .collect();
                let pose = fit_rigid_body(&model(), &obs).unwrap();
                let cov = pose.unit_covariance * (sigma * sigma);
                let e = fit_error(&pose, &q, &t);
                nees += (e.transpose() * cov.try_inverse().unwrap() * e)[(0, 0)];
                second_moment += e * e.transpose();
                reported = cov;
            }
            // χ²(6) has variance 12: the mean of 4000 is within ±0.17 of 6 at 3σ.
            let mean = nees / trials as f64;
            assert!((mean - 6.0).abs() < 0.17, "{occluded:?}: mean NEES {mean}");
            let measured = second_moment / trials as f64;
            for i in 0..6 {
                let ratio = measured[(i, i)] / reported[(i, i)];
                assert!(
                    (0.9..1.1).contains(&ratio),
                    "{occluded:?}: variance {i}: {ratio}"
                );
            }
        }
    }

    #[test]
    fn an_occluded_marker_makes_the_reported_covariance_larger() {
        let q = UnitQuaternion::from_euler_angles(0.0, 0.1, 0.0);
        let t = Vector3::new(0.0, 0.0, 0.3);
        let mut obs: Vec<_> = model().iter().map(|m| Some(q * m + t)).collect();
        let all = fit_rigid_body(&model(), &obs).unwrap().unit_covariance;
        obs[3] = None;
        let three = fit_rigid_body(&model(), &obs).unwrap().unit_covariance;
        for i in 0..6 {
            assert!(
                three[(i, i)] > all[(i, i)],
                "element {i}: {} vs {}",
                three[(i, i)],
                all[(i, i)]
            );
        }
    }

    #[test]
    fn collinear_markers_are_refused() {
        let m = [
            Vector3::new(0.0, 0.0, 0.0),
            Vector3::new(0.1, 0.0, 0.0),
            Vector3::new(0.2, 0.0, 0.0),
        ];
        let obs: Vec<_> = m.iter().map(|p| Some(*p)).collect();
        assert_eq!(fit_rigid_body(&m, &obs), Err(FitError::Degenerate));
    }

    #[test]
    fn the_two_marker_fallback_reads_pitch_and_yaw() {
        let q = UnitQuaternion::from_euler_angles(0.0, 0.2, 0.3);
        let a = q * Vector3::new(0.25, 0.0, 0.0);
        let b = q * Vector3::new(-0.25, 0.0, 0.0);
        let (pitch, yaw) = two_marker_pitch_yaw(&a, &b);
        assert!((pitch - 0.2).abs() < 1e-12 && (yaw - 0.3).abs() < 1e-12);
    }

    #[test]
    fn the_calibration_round_trips() {
        let c = CameraCalibration {
            world_from_camera: UnitQuaternion::from_euler_angles(0.0, 0.053, 0.0),
            camera_origin_world_m: Vector3::new(1.0, 2.0, 0.0),
        };
        let p = Vector3::new(0.3, -0.2, 0.5);
        assert!((c.to_world(&c.to_camera(&p)) - p).norm() < 1e-12);
    }
}
