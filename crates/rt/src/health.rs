//! `health/<role>` publishing at a fixed rate and on every change of flags.

use quadstate_bus::{topics, Bus, PortError, Pub};
use quadstate_messages::{Health, Role};

/// Publishes a process's [`Health`] at `period_ns` and whenever its flags change.
pub struct HealthReporter {
    publisher: Pub<Health>,
    role: Role,
    period_ns: u64,
    next_ns: u64,
    last_flags: u32,
}

impl HealthReporter {
    pub fn new(bus: &Bus, role: Role, period_ns: u64) -> Result<Self, PortError> {
        Ok(Self {
            publisher: bus.publisher(topics::health(role))?,
            role,
            period_ns,
            next_ns: 0,
            last_flags: u32::MAX,
        })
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
        self.publisher.publish(health, now_ns).map(|_| ())
    }
}
