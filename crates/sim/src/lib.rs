//! The simulated robot.
//!
//! Contract:
//! - [`plant`]: the planar bounding quadruped of the thesis's parameter table as a hybrid
//!   plant (per leg pair: flight or stance; massless spring-damper legs with a hip torque and a
//!   rest-length (thrust) actuator; no-slip feet). Its sagittal motion (x, z, pitch) is
//!   dynamic; small lateral, roll and yaw disturbances are a seeded kinematic overlay with
//!   analytic derivatives, so the 3D truth (pose, velocity, acceleration, body rate) is
//!   exactly consistent and the 3D filter is exercised.
//! - [`imu_model`]: the ADIS16354 — white noise, bias with random-walk drift, scale error,
//!   mounting misalignment, saturation at the range, quantisation to 14-bit words, sample
//!   timing jitter.
//! - [`mocap_model`]: the motion-capture system — markers on the body, seen in the camera
//!   frame (a camera-to-world calibration), 0.5 mm noise, occlusions, dropped frames, latency.
//! - Every random process takes a seed: the same configuration and seed give the same output
//!   to the bit.
//! - Units SI, frames as in `quadstate-messages` (world z up, body x forward).

pub mod imu_model;
pub mod mocap_model;
pub mod plant;
pub mod rotation;

pub use plant::{LegInput, Plant, PlantParams};
