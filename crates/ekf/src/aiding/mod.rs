//! The aiding sources, one file each: its measurement model, Jacobian, update and tests.
//! Every update records its outcome in the filter's status record for its source
//! ([`crate::status`]) and returns it.

pub mod feet;
pub mod gravity;
pub mod legs;
pub mod magnetic_disturbance;
pub mod magnetometer;
pub mod mocap;
pub mod zero_velocity;
