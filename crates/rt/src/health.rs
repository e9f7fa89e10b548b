//! `health/<role>` publishing at a fixed rate and on every change of flags.

use quadstate_bus::{topics, Bus, PortError, Pub};
use quadstate_messages::{Health, Role};

/// When a report is due: every `period_ns` and whenever the flags change. For a loop that
/// hands its reports to another thread to publish (no port, no syscall).
#[derive(Debug, Clone, Copy)]
pub struct HealthSchedule {
    period_ns: u64,
    next_ns: u64,
    last_flags: u32,
}

impl HealthSchedule {
    pub fn new(period_ns: u64) -> Self {
        Self {
            period_ns,
            next_ns: 0,
            last_flags: u32::MAX,
        }
    }

    /// True when a report is due at `now_ns` for a process whose flags are now `flags`.
    pub fn due(&self, now_ns: u64, flags: u32) -> bool {
        now_ns >= self.next_ns || flags != self.last_flags
    }

    /// A report with `flags` went out at `now_ns`.
    pub fn sent(&mut self, now_ns: u64, flags: u32) {
        self.last_flags = flags;
        self.next_ns = now_ns + self.period_ns;
    }
}

/// Publishes a process's [`Health`] at `period_ns` and whenever its flags change.
pub struct HealthReporter {
    publisher: Pub<Health>,
    role: Role,
    period_ns: u64,
    next_ns: u64,
    last_flags: u32,
    last: Option<Health>,
}

impl HealthReporter {
    pub fn new(bus: &Bus, role: Role, period_ns: u64) -> Result<Self, PortError> {
        Ok(Self {
            publisher: bus.publisher(topics::health(role))?,
            role,
            period_ns,
            next_ns: 0,
            last_flags: u32::MAX,
            last: None,
        })
    }

    /// The last record published.
    pub fn last(&self) -> Option<&Health> {
        self.last.as_ref()
    }

    /// True when a report is due at `now_ns` for a process whose flags are now `flags`.
    pub fn due(&self, now_ns: u64, flags: u32) -> bool {
        now_ns >= self.next_ns || flags != self.last_flags
    }

    /// Publishes `health` (role, stamp filled in here). Errors are counted by the caller.
    pub fn publish(
        &mut self,
        mut health: Health,
        now_ns: u64,
    ) -> Result<(), quadstate_bus::SendError> {
        health.role = self.role as u8;
        health.header.stamp_ns = now_ns;
        self.last_flags = health.flags;
        self.next_ns = now_ns + self.period_ns;
        self.last = Some(health);
        self.publisher.publish(health, now_ns).map(|_| ())
    }
}
