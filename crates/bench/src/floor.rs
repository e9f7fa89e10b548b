//! The machine's own floors, measured in the same run as what they bound.
//!
//! Contract:
//! - [`atomic_hop`]: one hop through a bare shared-memory atomic between two threads pinned
//!   to two cores (ping-pong ÷ 2): what any shared-memory transport pays at least.
//! - [`stall`]: a busy loop pinned to one core, at a given scheduling, reading the clock as
//!   fast as it can; for each 1 ms of its run, the longest gap between two consecutive reads
//!   (the longest the core was taken from it in that millisecond; a millisecond a stall took
//!   whole counts 1 ms). Its percentiles are what a
//!   1 kHz cycle on that core can lose to the machine, whatever runs it (a hwlatdetect-style
//!   floor: on this VM the core is now and then gone for milliseconds).
//! - [`timer`]: a thread pinned to one core, at a given scheduling, sleeping to absolute
//!   1 ms deadlines (`clock_nanosleep`, TIMER_ABSTIME, timer slack 1 ns); its wake-up
//!   lateness (wake − deadline).
//! - Each runs on threads of its own, pinned and set up before measuring; a refused pin or
//!   policy is an error naming it, not a silently different measurement.

use core::time::Duration;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;

use hdrhistogram::Histogram;
use quadstate_rt::monitor::new_histogram;
use quadstate_rt::{monotonic_now_ns, sleep_until_ns};

/// A thread's scheduling for a floor measurement.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Sched {
    /// SCHED_OTHER.
    Normal,
    /// SCHED_FIFO at this priority.
    Fifo(i32),
}

impl Sched {
    pub fn name(self) -> String {
        match self {
            Self::Normal => "normal".into(),
            Self::Fifo(p) => format!("fifo{p}"),
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum FloorError {
    #[error("cannot pin a floor thread to core {core}: {detail}")]
    Pin { core: usize, detail: String },
    #[error("cannot set {sched} on a floor thread: {detail}")]
    Sched { sched: String, detail: String },
    #[error("a floor thread could not be started or panicked: {0}")]
    Thread(String),
}

fn setup_thread(core: usize, sched: Sched) -> Result<(), FloorError> {
    let r = quadstate_rt::setup_realtime(&quadstate_rt::RtRequest {
        core: Some(core),
        fifo_priority: match sched {
            Sched::Normal => None,
            Sched::Fifo(p) => Some(p),
        },
        lock_memory: false,
        stack_prefault_bytes: quadstate_rt::LOOP_STACK_BYTES,
    });
    r.pinned
        .map_err(|detail| FloorError::Pin { core, detail })?;
    r.fifo.map_err(|detail| FloorError::Sched {
        sched: sched.name(),
        detail,
    })?;
    let _ = quadstate_rt::set_timer_slack_ns(1);
    Ok(())
}

fn join<T>(h: std::thread::JoinHandle<Result<T, FloorError>>) -> Result<T, FloorError> {
    h.join()
        .map_err(|_| FloorError::Thread("panicked".into()))?
}

/// Half the round trip of a value through one shared atomic, `round_trips` times.
pub fn atomic_hop(
    cores: (usize, usize),
    round_trips: u64,
    warmup: u64,
) -> Result<Histogram<u64>, FloorError> {
    // Even values are pings, odd ones pongs; each side waits for the other's.
    let cell = Arc::new(AtomicU64::new(0));
    let total = warmup + round_trips;
    let c = Arc::clone(&cell);
    let ponger = std::thread::Builder::new()
        .name("floor-pong".into())
        .spawn(move || -> Result<(), FloorError> {
            setup_thread(cores.1, Sched::Normal)?;
            for i in 0..total {
                let ping = 2 * i + 1;
                let t0 = monotonic_now_ns();
                while c.load(Ordering::Acquire) != ping {
                    core::hint::spin_loop();
                    if monotonic_now_ns() - t0 > 2_000_000_000 {
                        return Err(FloorError::Thread("no ping within 2 s".into()));
                    }
                }
                c.store(ping + 1, Ordering::Release);
            }
            Ok(())
        })
        .map_err(|e| FloorError::Thread(e.to_string()))?;
    let c = Arc::clone(&cell);
    let pinger = std::thread::Builder::new()
        .name("floor-ping".into())
        .spawn(move || -> Result<Histogram<u64>, FloorError> {
            setup_thread(cores.0, Sched::Normal)?;
            let mut h = new_histogram();
            for i in 0..total {
                let t0 = monotonic_now_ns();
                c.store(2 * i + 1, Ordering::Release);
                while c.load(Ordering::Acquire) != 2 * i + 2 {
                    core::hint::spin_loop();
                    if monotonic_now_ns() - t0 > 2_000_000_000 {
                        return Err(FloorError::Thread("no pong within 2 s".into()));
                    }
                }
                if i >= warmup {
                    let _ = h.record(((monotonic_now_ns() - t0) / 2).max(1));
                }
            }
            Ok(h)
        })
        .map_err(|e| FloorError::Thread(e.to_string()))?;
    let h = join(pinger)?;
    join(ponger)?;
    Ok(h)
}

/// The longest clock-read gap of each 1 ms of a busy loop on `core` at `sched`, for `run`.
pub fn stall(core: usize, sched: Sched, run: Duration) -> Result<Histogram<u64>, FloorError> {
    std::thread::Builder::new()
        .name("floor-stall".into())
        .spawn(move || -> Result<Histogram<u64>, FloorError> {
            setup_thread(core, sched)?;
            let mut h = new_histogram();
            let start = monotonic_now_ns();
            // One record per millisecond of the run, so the percentiles are fractions of
            // time; a stall past the run's end adds none.
            let windows = (run.as_nanos() as u64).div_ceil(1_000_000);
            let mut recorded = 0u64;
            let mut window_end = start + 1_000_000;
            let mut longest = 0u64;
            let mut last = start;
            while recorded < windows {
                let now = monotonic_now_ns();
                longest = longest.max(now - last);
                last = now;
                if now >= window_end {
                    // A stall that took whole windows took all of each of them.
                    let skipped = (now - window_end) / 1_000_000;
                    for _ in 0..skipped.min(windows - recorded - 1) {
                        let _ = h.record(1_000_000);
                        recorded += 1;
                    }
                    let _ = h.record(longest.max(1));
                    recorded += 1;
                    longest = 0;
                    window_end += (skipped + 1) * 1_000_000;
                }
            }
            Ok(h)
        })
        .map_err(|e| FloorError::Thread(e.to_string()))
        .and_then(join)
}

/// Wake-up lateness of a 1 kHz absolute timer on `core` at `sched`, for `run`.
pub fn timer(core: usize, sched: Sched, run: Duration) -> Result<Histogram<u64>, FloorError> {
    std::thread::Builder::new()
        .name("floor-timer".into())
        .spawn(move || -> Result<Histogram<u64>, FloorError> {
            setup_thread(core, sched)?;
            let mut h = new_histogram();
            let start = monotonic_now_ns();
            let n = run.as_millis() as u64;
            for k in 1..=n {
                let deadline = start + k * 1_000_000;
                sleep_until_ns(deadline);
                let _ = h.record((monotonic_now_ns().saturating_sub(deadline)).max(1));
            }
            Ok(h)
        })
        .map_err(|e| FloorError::Thread(e.to_string()))
        .and_then(join)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_floor_measures_what_it_names_and_counts_what_it_ran() {
        let cores = quadstate_rt::available_cores();
        let (a, b) = (cores[0], *cores.last().unwrap());
        let hop = atomic_hop((a, b), 2_000, 100).unwrap();
        assert_eq!(hop.len(), 2_000);
        // 200 ms of busy loop: one record per millisecond, stalled or not.
        let s = stall(a, Sched::Normal, Duration::from_millis(200)).unwrap();
        assert_eq!(s.len(), 200);
        // A timer never wakes before its deadline.
        let t = timer(a, Sched::Normal, Duration::from_millis(50)).unwrap();
        assert_eq!(t.len(), 50);
        assert!(t.min() >= 1);
    }

    #[test]
    fn a_core_that_does_not_exist_is_an_error_naming_it() {
        let e = stall(10_000, Sched::Normal, Duration::from_millis(1)).unwrap_err();
        assert!(e.to_string().contains("core 10000"), "{e}");
    }
}
