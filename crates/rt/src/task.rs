//! The process loop as a shape: every role's main loop is the same turn — feed the
//! watchdog, take a configured stall, run the role's cycle (it waits for its own tick, takes
//! its inputs, writes its outputs and fills its part of the health record), count it if it
//! was a cycle ([`Turn::Cycle`]) and not a wait ([`Turn::Idle`]), report health when due —
//! until shutdown is asked for or a cycle fails.
//!
//! Contract:
//! - [`RoleLoop::run`] says READY to systemd once, before the first turn, and STOPPING
//!   after the last; `WATCHDOG=1` goes out (at most every half watchdog period) at the start
//!   of every turn, so a loop that stops turning stops feeding it.
//! - A cycle's error ends the loop and is the process's exit ([`ExitError`]); nothing else
//!   does but shutdown.
//! - The health record is the role's: the loop fills only `cycles` (turns that were
//!   cycles); it is published through the role's [`HealthSink`] when the record is due
//!   (every report period and on every change of flags). A sink that fails is not the loop's
//!   business: health is best effort, the role's outputs are not.
//! - Any error path still says STOPPING before the process exits.
//! - [`InputWatch`] is the staleness rule for an input that is not stamped by its own
//!   sender's clock (the gait's estimate, the simulated IMU's truth): stale when nothing came
//!   for longer than its limit (or nothing came yet).

use quadstate_messages::{Health, Role};

use crate::fault::StallHook;
use crate::health::HealthReporter;
use crate::systemd::SystemdLink;
use crate::{Clock, ExitError, MonotonicClock, Shutdown};

/// Where a role's health records go when due.
pub trait HealthSink {
    /// Hands over `health` if a report is due now (`now_ns` reads the clock; a sink that
    /// reports by itself never calls it, so its loop reads no clock for health); true when
    /// it went out.
    fn offer(&mut self, health: Health, now_ns: impl FnOnce() -> u64) -> bool;
}

impl HealthSink for HealthReporter {
    fn offer(&mut self, health: Health, now_ns: impl FnOnce() -> u64) -> bool {
        let now_ns = now_ns();
        self.due(now_ns, health.flags) && self.publish(health, now_ns).is_ok()
    }
}

/// The sink of a role that reports its health from inside its cycle (the estimator hands
/// its record to its helper thread together with the filter's aiding status).
#[derive(Debug, Clone, Copy, Default)]
pub struct ReportsItself;

impl HealthSink for ReportsItself {
    fn offer(&mut self, _health: Health, _now_ns: impl FnOnce() -> u64) -> bool {
        false
    }
}

/// What one turn of a role's loop was.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Turn {
    /// A cycle of the role (counted in `Health::cycles`).
    Cycle,
    /// A wait for input that did not come (not counted).
    Idle,
}

/// One role's main loop.
pub struct RoleLoop<'a, S: HealthSink> {
    shutdown: &'a Shutdown,
    link: &'a SystemdLink,
    stall: StallHook,
    sink: S,
    health: Health,
}

impl<'a, S: HealthSink> RoleLoop<'a, S> {
    pub fn new(
        role: Role,
        shutdown: &'a Shutdown,
        link: &'a SystemdLink,
        stall: StallHook,
        sink: S,
    ) -> Self {
        Self {
            shutdown,
            link,
            stall,
            sink,
            health: Health::of(role),
        }
    }

    /// Runs turns of `cycle` until shutdown or a cycle's error (see the module's contract);
    /// `ready` is the READY status text.
    pub fn run(
        mut self,
        ready: &str,
        mut cycle: impl FnMut(&mut Health) -> Result<Turn, ExitError>,
    ) -> Result<(), ExitError> {
        let clock = MonotonicClock;
        self.link.ready(ready);
        let result = loop {
            if self.shutdown.requested() {
                break Ok(());
            }
            self.link.tick();
            self.stall.poll();
            match cycle(&mut self.health) {
                Ok(Turn::Cycle) => self.health.cycles += 1,
                Ok(Turn::Idle) => {}
                Err(e) => break Err(e),
            }
            self.sink.offer(self.health, || clock.now_ns());
        };
        self.link.stopping();
        result
    }
}

/// Staleness of one input: stale when nothing came for longer than `limit_ns`, or nothing
/// came yet.
#[derive(Debug, Clone, Copy)]
pub struct InputWatch {
    limit_ns: u64,
    last_ns: Option<u64>,
}

impl InputWatch {
    pub fn new(limit_ns: u64) -> Self {
        Self {
            limit_ns,
            last_ns: None,
        }
    }

    /// The input arrived at `now_ns`.
    pub fn seen(&mut self, now_ns: u64) {
        self.last_ns = Some(now_ns);
    }

    /// Whether the input is stale at `now_ns`.
    pub fn is_stale(&self, now_ns: u64) -> bool {
        self.last_ns
            .is_none_or(|t| now_ns.saturating_sub(t) > self.limit_ns)
    }

    /// When it last arrived, ns.
    pub fn last_ns(&self) -> Option<u64> {
        self.last_ns
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_input_is_stale_before_it_first_comes_and_once_silent_beyond_its_limit() {
        let mut w = InputWatch::new(10);
        assert!(w.is_stale(0));
        w.seen(100);
        assert!(!w.is_stale(110));
        assert!(w.is_stale(111));
        assert_eq!(w.last_ns(), Some(100));
    }

    /// A sink that records what it was offered.
    #[derive(Default)]
    struct Recorder(std::vec::Vec<Health>);

    impl HealthSink for &mut Recorder {
        fn offer(&mut self, health: Health, _now_ns: impl FnOnce() -> u64) -> bool {
            self.0.push(health);
            true
        }
    }

    #[test]
    fn the_loop_runs_each_turn_counts_it_and_stops_on_shutdown_or_a_cycles_error() {
        let shutdown = Shutdown::manual();
        // Not from the environment: the systemd test sets NOTIFY_SOCKET for the whole
        // process, and a link made from it here would feed that test's watchdog.
        let link = SystemdLink::inactive();
        let mut rec = Recorder::default();
        let mut turns = 0u64;
        let r = RoleLoop::new(Role::Gait, &shutdown, &link, StallHook::off(), &mut rec).run(
            "test",
            |h| {
                turns += 1;
                h.published = turns;
                if turns == 3 {
                    shutdown.request();
                }
                // The second turn waited: not a cycle.
                Ok(if turns == 2 { Turn::Idle } else { Turn::Cycle })
            },
        );
        assert!(r.is_ok());
        assert_eq!(turns, 3);
        let cycles: std::vec::Vec<_> = rec.0.iter().map(|h| (h.cycles, h.published)).collect();
        assert_eq!(cycles, [(1, 1), (1, 2), (2, 3)]);
        assert!(rec.0.iter().all(|h| h.role == Role::Gait as u8));

        let shutdown = Shutdown::manual();
        let mut rec = Recorder::default();
        let r = RoleLoop::new(Role::Imu, &shutdown, &link, StallHook::off(), &mut rec)
            .run("test", |_| Err(ExitError::hardware("the bus stuck")));
        assert!(matches!(r, Err(e) if e.message.contains("the bus stuck")));
        assert!(rec.0.is_empty(), "a failed cycle is not counted");
    }
}
