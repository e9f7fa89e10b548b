//! The gait controller's control law (pure: no I/O, no clock). The `quadstate-gait` process
//! (crate `quadstate-proc-gait`) runs it at 1 kHz on the bus.
//!
//! # Example
//!
//! One control cycle per tick: the robot stands while the estimator aligns, then launches
//! into the bound; without a valid estimate the controller falls back to its safe posture.
//!
//! ```
//! use quadstate_gait::{BodyFeedback, Controller, GaitParams, LegReading, Mode};
//!
//! let params = GaitParams::default();
//! let mut gait = Controller::new(params, 0.33); // leg free length, m
//! // Both leg pairs on the ground, slightly compressed; the estimate says level at 0.31 m.
//! let legs = [LegReading { contact: true, length_m: 0.31, ..LegReading::default() }; 2];
//! let estimate = BodyFeedback { height_m: 0.31, ..BodyFeedback::default() };
//!
//! let out = gait.step(0.0, Some(&estimate), &legs);
//! assert_eq!(gait.mode(), Mode::Stand);
//! assert!(out.iter().all(|leg| leg.rest_length_offset_m == 0.0), "no thrust while standing");
//!
//! // After `stand_time_s` both pairs push off.
//! let out = gait.step(params.stand_time_s, Some(&estimate), &legs);
//! assert_eq!(gait.mode(), Mode::Launch);
//! assert!(out.iter().all(|leg| leg.rest_length_offset_m > 0.0));
//!
//! // The estimate goes stale: safe posture, legs at their rest length.
//! let out = gait.step(params.stand_time_s + 0.001, None, &legs);
//! assert_eq!(gait.mode(), Mode::Safe);
//! assert!(out.iter().all(|leg| leg.rest_length_offset_m == 0.0));
//! ```
pub mod contact;
pub mod controller;
pub use contact::{ContactDetector, ContactParams, ContactSource};
pub use controller::{
    BodyFeedback, Controller, GaitParams, GaitPattern, LegOutput, LegReading, Mode,
};
