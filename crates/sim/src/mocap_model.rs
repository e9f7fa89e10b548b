//! The motion-capture model: body markers seen in the camera frame, with noise, occlusions,
//! dropped frames and latency. Seeded.

use nalgebra::{UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use serde::Deserialize;

/// Camera-system parameters (config section `[sim.mocap]`).
#[derive(Debug, Clone, PartialEq, Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct MocapModelParams {
    /// 1σ per coordinate, m.
    pub marker_noise_m: f64,
    /// Probability that one marker is not seen in a frame.
    pub occlusion_probability: f64,
    /// Probability that a whole frame is lost.
    pub frame_drop_probability: f64,
    /// Capture-to-delivery latency, s.
    pub latency_s: f64,
}

impl Default for MocapModelParams {
    fn default() -> Self {
        Self {
            marker_noise_m: 0.0005,
            occlusion_probability: 0.02,
            frame_drop_probability: 0.0,
            latency_s: 0.004,
        }
    }
}

/// One camera frame: markers in the camera frame (`None` = occluded).
#[derive(Debug, Clone, PartialEq)]
pub struct MarkerFrame {
    pub markers_camera_m: Vec<Option<Vector3<f64>>>,
}

#[derive(Debug, Clone)]
pub struct MocapModel {
    p: MocapModelParams,
    rng: ChaCha8Rng,
    noise: Normal<f64>,
}

impl MocapModel {
    pub fn new(p: MocapModelParams, seed: u64) -> Self {
        let noise = Normal::new(0.0, p.marker_noise_m.max(0.0)).unwrap_or_else(|_| {
            // sigma is clamped non-negative above, so this branch is never taken.
            Normal::new(0.0, 0.0).unwrap_or_else(|_| unreachable_normal())
        });
        Self {
            p,
            rng: ChaCha8Rng::seed_from_u64(seed ^ 0x5eed_0f_ca),
            noise,
        }
    }

    /// One frame of `markers_body_m` for a body at (`world_from_body`, `pos_world_m`), seen
    /// through `camera_from_world` (rotation, then the camera origin in the world).
    /// `None` when the frame is dropped.
    pub fn frame(
        &mut self,
        world_from_body: &UnitQuaternion<f64>,
        pos_world_m: &Vector3<f64>,
        markers_body_m: &[Vector3<f64>],
        world_from_camera: &UnitQuaternion<f64>,
        camera_origin_world_m: &Vector3<f64>,
    ) -> Option<MarkerFrame> {
        if self.rng.gen::<f64>() < self.p.frame_drop_probability {
            return None;
        }
        let camera_from_world = world_from_camera.inverse();
        let markers_camera_m = markers_body_m
            .iter()
            .map(|m| {
                let noise = Vector3::new(
                    self.noise.sample(&mut self.rng),
                    self.noise.sample(&mut self.rng),
                    self.noise.sample(&mut self.rng),
                );
                let visible = self.rng.gen::<f64>() >= self.p.occlusion_probability;
                let world = world_from_body * m + pos_world_m;
                visible.then(|| camera_from_world * (world - camera_origin_world_m) + noise)
            })
            .collect();
        Some(MarkerFrame { markers_camera_m })
    }

    pub fn latency_s(&self) -> f64 {
        self.p.latency_s
    }
}

fn unreachable_normal() -> Normal<f64> {
    #[allow(clippy::unwrap_used)]
    Normal::new(0.0, 1.0).unwrap()
}
