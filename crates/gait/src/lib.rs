//! The gait controller's control law (pure: no I/O, no clock). The `quadstate-gait` process
//! (crate `quadstate-proc-gait`) runs it at 1 kHz on the bus.
pub mod controller;
pub use controller::{BodyFeedback, Controller, GaitParams, LegOutput, LegReading, Mode};
