//! The tests that run a process set and talk to it over the bus, in one binary. Each module
//! was a test binary of its own, and each instantiated the bus's generic ports for itself:
//! 17–33 s of compile apiece in a cold build, about 200 s of CI's CPU for nine (docs/decisions.md,
//! "CI's length"). Cargo ran those binaries one after another; [`common::file_gate`] keeps
//! that, so a module's tests never overlap another module's.
//!
//! Run one module: `cargo test --release --test sets -- faults::`.

#[path = "../common/mod.rs"]
mod common;

mod bridge;
mod deadline_contract;
mod e2e_up;
mod faults;
mod python;
mod record;
mod robot_set;
mod scenario_up;
mod units_in_operation;
mod view;
