//! `quadstate-sim`: the simulated robot. Integrates the plant under the latest `command` at
//! `sim.rate_hz` on absolute deadlines, publishes `sim/truth` stamped with the cycle's nominal
//! time, notifies `sim/truth/event`, and reports `health/sim`. A non-finite command is
//! rejected (counted; the previous command stays).
//!
//! # Example
//!
//! The truth sample of a standing plant:
//!
//! ```
//! use quadstate_proc_sim::truth_sample;
//! use quadstate_sim::{Plant, PlantParams};
//!
//! let mut plant = Plant::standing(PlantParams::default(), 1);
//! plant.advance(0.5);
//! let t = truth_sample(&plant, 42);
//! assert_eq!(t.header.stamp_ns, 42);
//! assert_eq!((t.contact, t.fallen), ([1, 1], 0));
//! assert!(t.pos_world_m[2] > 0.2, "standing: {:?}", t.pos_world_m);
//! ```

use quadstate_bus::{topics, Bus};
use quadstate_config::Config;
use quadstate_messages::{
    health_flags, LegCommand, RejectReason, Rejections, Role, RoleCounters, SimCounters, SimTruth,
};
use quadstate_rt::health::HealthReporter;
use quadstate_rt::systemd::SystemdLink;
use quadstate_rt::task::{InputWatch, RoleLoop, Turn};
use quadstate_rt::{Clock, ExitError, MonotonicClock, Periodic, Shutdown};
use quadstate_sim::rotation::wxyz;
use quadstate_sim::{LegInput, Plant};

/// The simulated actuators' side of the command contract: the last finite command holds for
/// `timeout_ns` after it arrived; after that, and before any came, the legs are in their safe
/// state (zero hip torque, flight angle 0, no thrust: `LegInput::default()`). Each lapse of
/// commands into the safe state is counted once.
#[derive(Debug, Clone)]
pub struct CommandHold {
    watch: InputWatch,
    last: [LegInput; 2],
    safe: bool,
    /// Lapses into the safe state since start (after a command had come).
    pub timeouts: u64,
}

impl CommandHold {
    pub fn new(timeout_ns: u64) -> Self {
        Self {
            watch: InputWatch::new(timeout_ns),
            last: [LegInput::default(); 2],
            safe: true,
            timeouts: 0,
        }
    }

    /// A command arrived at `now_ns`.
    pub fn command(&mut self, input: [LegInput; 2], now_ns: u64) {
        self.last = input;
        self.watch.seen(now_ns);
        self.safe = false;
    }

    /// What the actuators apply at `now_ns`.
    pub fn input_at(&mut self, now_ns: u64) -> [LegInput; 2] {
        if self.watch.is_stale(now_ns) {
            if !self.safe && self.watch.last_ns().is_some() {
                self.timeouts += 1;
            }
            self.safe = true;
            return [LegInput::default(); 2];
        }
        self.last
    }
}

fn finite_command(c: &LegCommand) -> bool {
    c.hip_torque_nm
        .iter()
        .chain(&c.angle_target_body_rad)
        .chain(&c.rest_length_offset_m)
        .all(|v| v.is_finite())
}

pub fn truth_sample(plant: &Plant, stamp_ns: u64) -> SimTruth {
    let t = plant.truth();
    let v = |x: &nalgebra::Vector3<f64>| [x.x, x.y, x.z];
    SimTruth {
        header: quadstate_messages::Header {
            stamp_ns,
            ..Default::default()
        },
        world_from_body: wxyz(&t.world_from_body),
        pos_world_m: v(&t.pos_world_m),
        vel_world_mps: v(&t.vel_world_mps),
        acc_world_mps2: v(&t.acc_world_mps2),
        gyro_body_radps: v(&t.gyro_body_radps),
        pitch_rad: t.pitch_rad,
        foot_world_m: t.foot_world_m,
        leg_angle_body_rad: t.leg_angle_body_rad,
        leg_angle_rate_body_radps: t.leg_angle_rate_body_radps,
        leg_length_m: t.leg_length_m,
        leg_length_rate_mps: t.leg_length_rate_mps,
        contact: t.contact.map(u8::from),
        fallen: u8::from(t.fallen),
        _pad: [0; 5],
    }
}

pub fn run(config: &Config, shutdown: &Shutdown, link: &SystemdLink) -> Result<(), ExitError> {
    let ns = config
        .bus
        .namespace()
        .map_err(|e| ExitError::config(e.to_string()))?;
    let bus = Bus::for_role(&ns, Role::Sim).map_err(ExitError::bus)?;
    let mut truth_pub = bus.publisher(topics::SIM_TRUTH).map_err(ExitError::bus)?;
    let notify = bus
        .notifier(topics::SIM_TRUTH_EVENT)
        .map_err(ExitError::bus)?;
    let command_sub = bus.subscriber(topics::COMMAND).map_err(ExitError::bus)?;
    let health = HealthReporter::new(&bus, Role::Sim, (1e9 / config.health.rate_hz) as u64)
        .map_err(ExitError::bus)?;
    let clock = MonotonicClock;
    let mut plant = Plant::standing(config.sim.plant, config.scenario.seed);
    let period_ns = (1e9 / config.sim.rate_hz).round() as u64;
    let start_ns = clock.now_ns();
    let mut periodic = Periodic::new(start_ns, period_ns);
    let mut last_ns = start_ns;
    let mut rejections = Rejections::default();
    let mut actuators = CommandHold::new((config.sim.command_timeout_ms * 1e6) as u64);
    let stall = config.fault_injection.hook()?;
    let role_loop = RoleLoop::new(Role::Sim, shutdown, link, stall, health);
    role_loop.run("sim: ports open, loop starting", |h| {
        let t_ns = periodic.wait(&clock);
        // After a stall the plant catches up over the whole interval (capped), so the truth's
        // motion always matches its stamps; the sensors then see a gap, as they would.
        let dt_s = ((t_ns - last_ns) as f64 * 1e-9).min(0.1);
        last_ns = t_ns;
        loop {
            match command_sub.receive() {
                Ok(Some(c)) if finite_command(&c) => actuators.command(
                    [0, 1].map(|i| LegInput {
                        hip_torque_nm: c.hip_torque_nm[i],
                        angle_target_body_rad: c.angle_target_body_rad[i],
                        rest_length_offset_m: c.rest_length_offset_m[i],
                    }),
                    clock.now_ns(),
                ),
                Ok(Some(_)) => rejections.count(RejectReason::NonFinite),
                Err(_) => {
                    rejections.count(RejectReason::Malformed);
                    break;
                }
                Ok(None) => break,
            }
        }
        plant.set_input(actuators.input_at(clock.now_ns()));
        plant.advance(dt_s);
        let sample = truth_sample(&plant, t_ns);
        if truth_pub.publish_now(sample, || clock.now_ns()).is_ok() {
            h.published += 1;
        }
        notify.notify();
        h.flags = health_flags::RUNNING;
        h.overruns = periodic.late_cycles();
        h.set_counters(RoleCounters::Sim(SimCounters {
            command_timeouts: actuators.timeouts,
        }));
        rejections.fill(h);
        Ok(Turn::Cycle)
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_actuators_hold_a_command_for_the_timeout_then_go_safe_once_per_lapse() {
        let mut a = CommandHold::new(10_000_000);
        let safe = [LegInput::default(); 2];
        assert_eq!(a.input_at(0), safe, "no command yet: safe");
        let thrust = [LegInput {
            hip_torque_nm: 3.0,
            angle_target_body_rad: 0.1,
            rest_length_offset_m: 0.02,
        }; 2];
        a.command(thrust, 1_000_000);
        assert_eq!(
            a.input_at(11_000_000),
            thrust,
            "held for exactly the timeout"
        );
        assert_eq!(a.input_at(11_000_001), safe, "then safe");
        assert_eq!(a.input_at(50_000_000), safe);
        assert_eq!(a.timeouts, 1, "one lapse, counted once");
        a.command(thrust, 60_000_000);
        assert_eq!(a.input_at(61_000_000), thrust);
        assert_eq!(a.input_at(80_000_000), safe);
        assert_eq!(a.timeouts, 2);
    }
}
