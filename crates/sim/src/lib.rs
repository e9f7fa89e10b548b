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
//! - [`leg_sensor_model`]: the leg encoders and length sensors (noise, resolution, offset,
//!   differenced rates); contact is detected from them by the gait controller.
//! - [`mocap_model`]: the motion-capture system — markers on the body, seen in the camera
//!   frame (a camera-to-world calibration), 0.5 mm noise, occlusions, dropped frames, latency.
//! - Every random process takes a seed: the same configuration and seed give the same output
//!   to the bit.
//! - Units SI, frames as in `quadstate-messages` (world z up, body x forward).
//!
//! # Example
//!
//! Let the robot stand for a second, then read the modelled IMU from the plant's truth:
//!
//! ```
//! use nalgebra::Vector3;
//! use quadstate_sim::imu_model::{ImuModel, ImuModelParams};
//! use quadstate_sim::{Plant, PlantParams};
//!
//! let seed = 3;
//! let mut plant = Plant::standing(PlantParams::default(), seed);
//! for _ in 0..1000 {
//!     plant.advance(0.001); // no leg input: the legs just carry the body
//! }
//! let truth = plant.truth();
//! assert_eq!(truth.contact, [true, true]);
//! assert!(!truth.fallen);
//! assert!(truth.vel_world_mps.x.abs() < 1e-6, "standing still");
//!
//! // The accelerometer measures the specific force (a − g) in the body frame.
//! let gravity = Vector3::new(0.0, 0.0, -9.80665);
//! let specific_force = truth.world_from_body.inverse() * (truth.acc_world_mps2 - gravity);
//! let mut imu = ImuModel::new(ImuModelParams::default(), seed);
//! let reading = imu.read(&truth.gyro_body_radps, &specific_force, 1000.0);
//! assert!(!reading.saturated);
//! assert!((reading.accel_mps2.z - 9.80665).abs() < 0.2, "about 1 g up: {}", reading.accel_mps2);
//!
//! // The same seed gives the same reading to the bit.
//! let mut again = ImuModel::new(ImuModelParams::default(), seed);
//! assert_eq!(again.read(&truth.gyro_body_radps, &specific_force, 1000.0), reading);
//! ```

pub mod imu_model;
pub mod leg_sensor_model;
pub mod mocap_model;
pub mod plant;
pub mod rotation;

pub use plant::{LegInput, Plant, PlantParams};
