//! Recorded data and how it is scored.
//!
//! Contract:
//! - [`broad`]: reads a BROAD trial (CSV, gzip or plain) into memory; every malformed input
//!   (missing columns, non-numeric fields, time going backwards, an empty or truncated file)
//!   is a [`broad::ReadError`] naming the file, the line and the problem.
//! - [`broad::score`]: the benchmark's own metric (inclination, heading, total RMSE over the
//!   movement samples with a valid reference).

pub mod align;
pub mod allan;
pub mod analysis;
pub mod broad;
pub mod butter;
pub mod logs;
pub mod markers;
pub mod report;
pub mod sync;
