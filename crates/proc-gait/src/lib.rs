//! `quadstate-gait`: the gait controller process.
//!
//! Contract:
//! - With `gait.cycle = "estimate"` (the default) a cycle runs on each fresh `estimate`: the
//!   loop sleeps on an absolute timer phase-locked to the estimate stream
//!   (`quadstate_rt::phase`) until `gait.wake_guard_us` before the next one is due, then polls
//!   for it, so the state it acts on is microseconds old (the gait's rate is the estimator's:
//!   the IMU's, 819.2 Hz on the robot). When none comes within 1.5 estimate periods, the
//!   controller's own `gait.rate_hz` timer runs its cycles (counted in `health/gait`
//!   `overruns`), so its safe behaviour is on time when estimates stop. `"timer"`: the
//!   `gait.rate_hz` timer alone (absolute deadlines), taking the newest estimate.
//! - Each cycle takes the leg sensors (sim: the joint readings of `sim/truth` through the
//!   leg sensor model, with contact detected from them as `gait.contact` says: [`legs`]), runs the bounding law of `quadstate-gait`, and publishes `command` (with the
//!   estimate's stamp and send time) and `legs`. With `gait.legs_source = "none"` (no leg
//!   hardware interface) it only holds the safe behaviour.
//! - An estimate older than `gait.estimate_stale_ms`, flagged IMU-stale or not flagged valid
//!   sends the controller to its safe behaviour, reported in `health/gait` (`SAFE_MODE`).
//! - After 10 ms without an estimate a helper thread sweeps the namespace's dead nodes (every
//!   100 ms while the silence lasts; counted in `health/gait` `dead_nodes_swept`), so a killed
//!   estimator is cleaned up before its restart, which then opens its ports at once.
//!
//! # Example
//!
//! What the controller takes from an estimate:
//!
//! ```
//! use quadstate_messages::StateEstimate;
//! use quadstate_proc_gait::feedback_from;
//!
//! // Pitched by 0.1 rad about +y, at 0.4 m/s forward, 0.33 m high.
//! let half = 0.05f64;
//! let e = StateEstimate {
//!     world_from_body: [half.cos(), 0.0, half.sin(), 0.0],
//!     vel_world_mps: [0.4, 0.0, 0.0],
//!     pos_world_m: [0.0, 0.0, 0.33],
//!     ..Default::default()
//! };
//! let fb = feedback_from(&e);
//! assert!((fb.pitch_rad - 0.1).abs() < 1e-12);
//! assert_eq!((fb.vel_x_mps, fb.height_m), (0.4, 0.33));
//! ```

pub mod legs;

use nalgebra::UnitQuaternion;
use quadstate_bus::{topics, Bus};
use quadstate_config::Config;
use quadstate_config::GaitCycle;
use quadstate_gait::{BodyFeedback, Controller, Mode};
use quadstate_messages::{
    health_flags, GaitCounters, Header, LegCommand, LegState, Role, RoleCounters, SimTruth,
    StateEstimate,
};
use quadstate_rt::health::HealthReporter;
use quadstate_rt::phase::PhaseLock;
use quadstate_rt::sweeper::SilenceSweeper;
use quadstate_rt::systemd::SystemdLink;
use quadstate_rt::task::{InputWatch, RoleLoop, Turn};
use quadstate_rt::{sleep_until_ns, Clock, ExitError, MonotonicClock, Periodic, Shutdown};

pub fn feedback_from(e: &StateEstimate) -> BodyFeedback {
    let q = UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
        e.world_from_body[0],
        e.world_from_body[1],
        e.world_from_body[2],
        e.world_from_body[3],
    ));
    BodyFeedback {
        pitch_rad: q.euler_angles().1,
        pitch_rate_radps: e.gyro_body_radps[1],
        vel_x_mps: e.vel_world_mps[0],
        height_m: e.pos_world_m[2],
        vel_z_mps: e.vel_world_mps[2],
    }
}

/// Whether the controller may act on an estimate: valid, not a frozen state (IMU stale),
/// every value finite. Anything else sends it to its safe behaviour.
pub fn usable_estimate(e: &StateEstimate) -> bool {
    e.is_valid() && e.flags & quadstate_messages::estimate_flags::IMU_STALE == 0 && e.is_finite()
}

/// Once an estimate is later than its guard, the loop polls in sleeps of this long, ns.
const POLL_SLEEP_NS: u64 = 50_000;
/// Estimate silence after which the namespace's dead nodes are swept, ns.
const SWEEP_AFTER_SILENCE_NS: u64 = 10_000_000;
/// At most one sweep per this long while the silence lasts, ns.
const SWEEP_EVERY_NS: u64 = 100_000_000;

pub fn run(config: &Config, shutdown: &Shutdown, link: &SystemdLink) -> Result<(), ExitError> {
    let ns = config
        .bus
        .namespace()
        .map_err(|e| ExitError::config(e.to_string()))?;
    let bus = Bus::for_role(&ns, Role::Gait).map_err(ExitError::bus)?;
    let est_sub = bus.subscriber(topics::ESTIMATE).map_err(ExitError::bus)?;
    let truth_sub = bus.subscriber(topics::SIM_TRUTH).map_err(ExitError::bus)?;
    let mut cmd_pub = bus.publisher(topics::COMMAND).map_err(ExitError::bus)?;
    let mut legs_pub = bus.publisher(topics::LEGS).map_err(ExitError::bus)?;
    let health = HealthReporter::new(&bus, Role::Gait, (1e9 / config.health.rate_hz) as u64)
        .map_err(ExitError::bus)?;
    let clock = MonotonicClock;
    let sweeper = SilenceSweeper::spawn(
        "gait-sweeper",
        ns.clone(),
        SWEEP_AFTER_SILENCE_NS,
        SWEEP_EVERY_NS,
        config
            .estimator
            .exclusive_core
            .then_some(config.estimator.core),
        clock.now_ns(),
    )
    .map_err(|e| ExitError::bus(format!("cannot start the sweeper thread: {e}")))?;
    let mut params = config.gait.controller;
    if config.scenario.name == "rest" {
        params.stand_time_s = f64::INFINITY;
    }
    let mut controller = Controller::new(params, config.sim.plant.leg_free_length_m);
    let mut leg_interface = legs::LegInterface::new(config);
    let period_ns = (1e9 / config.gait.rate_hz) as u64;
    let start_ns = clock.now_ns();
    let mut periodic = Periodic::new(start_ns, period_ns);
    // One estimate per IMU sample: the stream's nominal period is the IMU's.
    let estimate_period_ns = (1e9 / config.imu.rate_hz) as u64;
    let guard_ns = (config.gait.wake_guard_us * 1e3) as u64;
    let mut lock = PhaseLock::new(estimate_period_ns, guard_ns);
    // With estimates flowing, a cycle waits for the next one up to 1.5 of its periods; once
    // none came, the controller's own period paces its (safe) cycles until one does.
    let expect_within_ns = estimate_period_ns * 3 / 2;
    let mut last_cycle_ns = start_ns;
    let mut fed = false;
    let mut timer_cycles = 0u64;
    let stale_ns = (config.gait.estimate_stale_ms * 1e6) as u64;
    let mut latest: Option<StateEstimate> = None;
    // The latest estimate's age, by its stamp (its time of validity).
    let mut estimate_age = InputWatch::new(stale_ns);
    let mut truth: Option<SimTruth> = None;
    let mut safe_entries = 0u64;
    let mut was_safe = false;
    let stall = config.fault_injection.hook()?;
    let role_loop = RoleLoop::new(Role::Gait, shutdown, link, stall, health);
    role_loop.run("gait: ports open, loop starting", |h| {
        let t_ns = match config.gait.cycle {
            GaitCycle::Timer => {
                let t = periodic.wait(&clock);
                if let Ok((Some(e), _)) = est_sub.latest() {
                    latest = Some(e);
                    estimate_age.seen(e.header.stamp_ns);
                    sweeper.seen(t);
                }
                t
            }
            GaitCycle::Estimate => {
                let deadline = last_cycle_ns + if fed { expect_within_ns } else { period_ns };
                // Sleep on the timer until shortly before the next estimate is due (never
                // past the fallback deadline), poll for it busily up to a guard after it is
                // due, then in short sleeps: a late estimate must not have this loop take the
                // core from the processes that produce it (the IMU reader, the simulator).
                let wake = lock.wake_at_ns().map_or(deadline, |w| w.min(deadline));
                let spin_until = lock
                    .next_expected_ns()
                    .map_or(deadline, |t| (t + guard_ns).min(deadline));
                if wake > clock.now_ns() {
                    sleep_until_ns(wake);
                }
                loop {
                    if let Ok((Some(e), _)) = est_sub.latest() {
                        lock.sample(e.header.sent_ns);
                        latest = Some(e);
                        estimate_age.seen(e.header.stamp_ns);
                        fed = true;
                        let now = clock.now_ns();
                        sweeper.seen(now);
                        break now;
                    }
                    let now = clock.now_ns();
                    if now >= deadline {
                        // No estimate in time: the timer's cycle (its safe behaviour is due).
                        fed = false;
                        timer_cycles += 1;
                        break now;
                    }
                    if now < spin_until {
                        core::hint::spin_loop();
                    } else {
                        sleep_until_ns((now + POLL_SLEEP_NS).min(deadline));
                    }
                }
            }
        };
        last_cycle_ns = t_ns;
        h.dead_nodes_swept = sweeper.swept();
        if let Ok((Some(t), _)) = truth_sub.latest() {
            truth = Some(t);
        }
        let Some(t) = truth else {
            if config.gait.legs_source == quadstate_config::LegsSource::None {
                // No leg hardware interface: hold the safe behaviour (zero torque, legs at
                // rest length under the hips) and say so; no `legs`.
                let cmd = LegCommand {
                    header: Header {
                        stamp_ns: t_ns,
                        ..Default::default()
                    },
                    estimate_stamp_ns: 0,
                    estimate_sent_ns: 0,
                    safe_mode: 1,
                    ..Default::default()
                };
                let _ = cmd_pub.publish_now(cmd, || clock.now_ns());
                h.flags = health_flags::RUNNING | health_flags::SAFE_MODE;
                return Ok(Turn::Cycle);
            }
            // The leg encoders (the simulator's joints) not seen yet: nothing to drive.
            h.flags = health_flags::RUNNING | health_flags::INPUT_STALE;
            return Ok(Turn::Idle);
        };
        let legs = leg_interface.read(&t);
        let now = clock.now_ns();
        // An estimate the estimator flags IMU-stale is a frozen state, not a measurement:
        // the controller goes safe as soon as it sees one, as it does on an old or invalid one.
        let fresh = !estimate_age.is_stale(now);
        let usable = latest.filter(|e| fresh && usable_estimate(e));
        let fb = usable.as_ref().map(feedback_from);
        let t_s = (t_ns - start_ns) as f64 * 1e-9;
        let out = controller.step(t_s, fb.as_ref(), &legs);
        leg_interface.commanded(&out);
        let safe = controller.mode() == Mode::Safe;
        if safe && !was_safe {
            safe_entries += 1;
        }
        was_safe = safe;
        let header = Header {
            stamp_ns: t_ns,
            ..Default::default()
        };
        let cmd = LegCommand {
            header,
            estimate_stamp_ns: usable.map_or(0, |e| e.header.stamp_ns),
            estimate_sent_ns: usable.map_or(0, |e| e.header.sent_ns),
            hip_torque_nm: out.map(|o| o.hip_torque_nm),
            angle_target_body_rad: out.map(|o| o.angle_target_body_rad),
            rest_length_offset_m: out.map(|o| o.rest_length_offset_m),
            safe_mode: u8::from(safe),
            _pad: [0; 7],
        };
        let _ = cmd_pub.publish_now(cmd, || clock.now_ns());
        let state = LegState {
            header,
            angle_body_rad: legs.map(|l| l.angle_body_rad),
            length_m: legs.map(|l| l.length_m),
            length_rate_mps: legs.map(|l| l.length_rate_mps),
            angle_rate_body_radps: legs.map(|l| l.angle_rate_body_radps),
            hip_torque_nm: out.map(|o| o.hip_torque_nm),
            contact: legs.map(|l| u8::from(l.contact)),
            _pad: [0; 6],
        };
        if legs_pub.publish_now(state, || clock.now_ns()).is_ok() {
            h.published += 1;
        }
        // Timer mode: late timer cycles; estimate mode: cycles the timer ran for lack of one.
        h.overruns = periodic.late_cycles() + timer_cycles;
        h.flags = health_flags::RUNNING | if safe { health_flags::SAFE_MODE } else { 0 };
        h.set_counters(RoleCounters::Gait(GaitCounters {
            strides: controller.strides,
            safe_entries,
            falls: controller.falls,
        }));
        Ok(Turn::Cycle)
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use quadstate_messages::estimate_flags;

    #[test]
    fn the_controller_acts_only_on_a_valid_fresh_finite_estimate() {
        let good = StateEstimate {
            world_from_body: [1.0, 0.0, 0.0, 0.0],
            pos_world_m: [0.0, 0.0, 0.33],
            flags: estimate_flags::VALID,
            ..Default::default()
        };
        assert!(usable_estimate(&good));
        let mut nan = good;
        nan.pos_world_m[2] = f64::NAN;
        assert!(!usable_estimate(&nan), "a NaN height would reach the legs");
        let zero_q = StateEstimate {
            world_from_body: [0.0; 4],
            ..good
        };
        assert!(!usable_estimate(&zero_q));
        let stale = StateEstimate {
            flags: estimate_flags::VALID | estimate_flags::IMU_STALE,
            ..good
        };
        assert!(!usable_estimate(&stale));
        let invalid = StateEstimate { flags: 0, ..good };
        assert!(!usable_estimate(&invalid));
    }
}
