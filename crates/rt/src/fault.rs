//! The fault-injection hook: a stall of a process's real-time loop on demand.
//!
//! Contract:
//! - Off unless the config asks for it (`fault_injection.stall_ms > 0`; 0 on the robot):
//!   then SIGUSR1 arms it, and the next `fault_injection.stall_cycles` turns of the loop
//!   each sleep `stall_ms` where the loop calls [`StallHook::poll`].
//! - [`StallHook::poll`] is one relaxed atomic load while nothing is armed (no syscall).
//! - It exists so tests can stall a loop without stopping the whole process (SIGSTOP would
//!   also stop the watchdog thread and prove nothing about what gates it).

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

#[derive(Debug)]
pub struct StallHook {
    armed: Option<Arc<AtomicBool>>,
    stall: Duration,
    cycles: u32,
    left: u32,
    stalls: u64,
}

impl StallHook {
    /// The hook off: [`StallHook::poll`] never stalls.
    pub fn off() -> Self {
        Self {
            armed: None,
            stall: Duration::ZERO,
            cycles: 0,
            left: 0,
            stalls: 0,
        }
    }

    /// With `stall_ms > 0`, registers SIGUSR1 as the trigger; else the hook is off.
    pub fn from_config(stall_ms: f64, stall_cycles: u32) -> std::io::Result<Self> {
        if stall_ms <= 0.0 || stall_cycles == 0 {
            return Ok(Self::off());
        }
        let flag = Arc::new(AtomicBool::new(false));
        signal_hook::flag::register(signal_hook::consts::SIGUSR1, Arc::clone(&flag))?;
        Ok(Self {
            armed: Some(flag),
            stall: Duration::from_secs_f64(stall_ms * 1e-3),
            cycles: stall_cycles,
            left: 0,
            stalls: 0,
        })
    }

    /// Stalls this turn of the loop if the hook is armed; returns whether it did.
    #[inline]
    pub fn poll(&mut self) -> bool {
        let Some(flag) = &self.armed else {
            return false;
        };
        // One atomic read while unarmed; a swap, so a signal between read and reset is kept.
        if flag.load(Ordering::Relaxed) && flag.swap(false, Ordering::Relaxed) {
            self.left = self.cycles;
        }
        if self.left == 0 {
            return false;
        }
        self.left -= 1;
        self.stalls += 1;
        std::thread::sleep(self.stall);
        true
    }

    /// Stalled turns since start.
    pub fn stalls(&self) -> u64 {
        self.stalls
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_off_hook_never_stalls() {
        let mut h = StallHook::off();
        assert!(!h.poll());
        let mut h = StallHook::from_config(0.0, 5).unwrap();
        assert!(!h.poll());
    }

    #[test]
    fn an_armed_hook_stalls_exactly_its_cycles_then_runs_free() {
        let mut h = StallHook::from_config(1.0, 3).unwrap();
        assert!(!h.poll(), "stalled before the signal");
        // SAFETY: raise(3) delivers SIGUSR1 to this thread; the hook's handler only sets a flag.
        unsafe { libc::raise(libc::SIGUSR1) };
        let t0 = std::time::Instant::now();
        let stalled: Vec<bool> = (0..5).map(|_| h.poll()).collect();
        assert_eq!(stalled, [true, true, true, false, false]);
        assert!(t0.elapsed() >= Duration::from_millis(3));
        assert_eq!(h.stalls(), 3);
    }
}
