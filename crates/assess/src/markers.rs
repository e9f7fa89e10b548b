//! The reference from a motion-capture marker export: per frame, the markers through the
//! camera-to-world calibration, then the least-squares rigid-body fit of the marker model
//! (`quadstate-markers`); when the fit is refused (fewer than three markers seen, or a
//! residual above the limit) and the fallback pair of markers is visible, the thesis's
//! two-marker pitch and yaw (roll taken as zero), counted apart.

use nalgebra::{UnitQuaternion, Vector3};
use quadstate_markers::{fit_rigid_body, two_marker_pitch_yaw, CameraCalibration};
use quadstate_mocap_wire::text_export::Frame;

use crate::analysis::Record;

#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct MarkerStats {
    pub frames: usize,
    pub fitted: usize,
    pub two_marker: usize,
    pub lost: usize,
    /// Median RMS residual of the fitted frames, m.
    pub median_fit_rms_m: f64,
}

/// Fills `record`'s reference from the export's frames (the camera clock: `time_s`).
pub fn reference_from_markers(
    record: &mut Record,
    frames: &[Frame],
    model_body: &[Vector3<f64>],
    calibration: &CameraCalibration,
    max_fit_rms_m: f64,
    fallback: Option<(usize, usize)>,
) -> MarkerStats {
    let mut st = MarkerStats {
        frames: frames.len(),
        ..MarkerStats::default()
    };
    let mut residuals = Vec::new();
    record.ref_t_s.clear();
    record.ref_q.clear();
    record.ref_pos_m.clear();
    for f in frames {
        let world: Vec<Option<Vector3<f64>>> = f
            .markers_camera_m
            .iter()
            .map(|m| m.map(|p| calibration.to_world(&Vector3::from(p))))
            .collect();
        let fit = fit_rigid_body(model_body, &world)
            .ok()
            .filter(|p| p.rms_residual_m <= max_fit_rms_m);
        let (q, p) = match (fit, fallback) {
            (Some(pose), _) => {
                st.fitted += 1;
                residuals.push(pose.rms_residual_m);
                (Some(pose.world_from_body), Some(pose.pos_m))
            }
            (None, Some((a, b))) => match (
                world.get(a).copied().flatten(),
                world.get(b).copied().flatten(),
            ) {
                (Some(pa), Some(pb)) => {
                    st.two_marker += 1;
                    let (pitch, yaw) = two_marker_pitch_yaw(&pa, &pb);
                    (
                        Some(UnitQuaternion::from_euler_angles(0.0, pitch, yaw)),
                        Some(0.5 * (pa + pb)),
                    )
                }
                _ => {
                    st.lost += 1;
                    (None, None)
                }
            },
            (None, None) => {
                st.lost += 1;
                (None, None)
            }
        };
        record.ref_t_s.push(f.time_s);
        record.ref_q.push(q);
        record.ref_pos_m.push(p);
    }
    residuals.sort_by(|a, b| a.total_cmp(b));
    st.median_fit_rms_m = residuals
        .get(residuals.len() / 2)
        .copied()
        .unwrap_or(f64::NAN);
    st
}
