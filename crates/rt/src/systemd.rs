//! The systemd notify protocol, off the real-time loop.
//!
//! Contract:
//! - Without `NOTIFY_SOCKET` (not started by systemd) every call is a no-op.
//! - [`SystemdLink::ready`] sends `READY=1` (with a `STATUS=`); a process calls it once its
//!   ports are open and its real-time setup (memory locked, loop pinned) is done.
//! - The watchdog (`WATCHDOG_USEC` set, and `WATCHDOG_PID` unset or ours) is fed by a thread
//!   named `watchdog`, every quarter period, and only while the loop's cycle counter advances:
//!   the loop calls [`SystemdLink::tick`] (one relaxed atomic add, no syscall); a stalled loop
//!   stops the `WATCHDOG=1` messages and systemd restarts the unit. The thread first leaves
//!   the real-time policy and core the process was started with ([`crate::become_helper`]):
//!   a unit that runs the whole process at SCHED_FIFO on the loop's core would otherwise
//!   give it the priority of a loop that never yields, and it would never run.
//! - [`SystemdLink::stopping`] sends `STOPPING=1` (on SIGTERM/SIGINT, before the ports close).
//! - Notification errors are counted, never fatal: a missing manager must not stop the robot.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

use sd_notify::NotifyState;

use crate::HelperReport;

#[derive(Debug)]
pub struct SystemdLink {
    enabled: bool,
    cycles: Arc<AtomicU64>,
    ready: Arc<AtomicBool>,
    stop: Arc<AtomicBool>,
    send_errors: Arc<AtomicU64>,
    thread: Option<std::thread::JoinHandle<()>>,
}

/// The watchdog period systemd asks for, if it asks this process.
pub fn watchdog_period() -> Option<Duration> {
    let usec: u64 = std::env::var("WATCHDOG_USEC").ok()?.parse().ok()?;
    match std::env::var("WATCHDOG_PID") {
        Ok(pid) if pid.parse::<u32>().ok() != Some(std::process::id()) => None,
        _ => (usec > 0).then(|| Duration::from_micros(usec)),
    }
}

fn send(states: &[NotifyState], errors: &AtomicU64) {
    if sd_notify::notify(false, states).is_err() {
        errors.fetch_add(1, Ordering::Relaxed);
    }
}

impl SystemdLink {
    /// Reads the environment and, with a watchdog asked for, starts the `watchdog` thread
    /// (it feeds nothing before [`SystemdLink::ready`]) at normal priority on any core.
    pub fn from_env() -> Self {
        Self::from_env_avoiding(None)
    }

    /// As [`SystemdLink::from_env`], the `watchdog` thread kept off `realtime_core`.
    pub fn from_env_avoiding(realtime_core: Option<usize>) -> Self {
        let enabled = std::env::var_os("NOTIFY_SOCKET").is_some();
        let cycles = Arc::new(AtomicU64::new(0));
        let ready = Arc::new(AtomicBool::new(false));
        let stop = Arc::new(AtomicBool::new(false));
        let send_errors = Arc::new(AtomicU64::new(0));
        let thread = match (enabled, watchdog_period()) {
            (true, Some(period)) => {
                let (c, r, s, e) = (
                    Arc::clone(&cycles),
                    Arc::clone(&ready),
                    Arc::clone(&stop),
                    Arc::clone(&send_errors),
                );
                let (left_tx, left_rx) = std::sync::mpsc::channel();
                let t = std::thread::Builder::new()
                    .name("watchdog".into())
                    .spawn(move || {
                        // Before anything else, and before the caller goes on (it waits for
                        // this): the loop may spin at the inherited priority on the inherited
                        // core from its next instruction. A refusal is the caller's to report.
                        let _ = left_tx.send(crate::become_helper(realtime_core));
                        let mut last = c.load(Ordering::Relaxed);
                        while !s.load(Ordering::Relaxed) {
                            std::thread::sleep(period / 4);
                            let now = c.load(Ordering::Relaxed);
                            if r.load(Ordering::Relaxed) && now != last {
                                send(&[NotifyState::Watchdog], &e);
                            }
                            last = now;
                        }
                    })
                    .ok();
                if t.is_some() {
                    match left_rx.recv() {
                        Ok(HelperReport {
                            normal_policy: Ok(()),
                            cores: Ok(_),
                        }) => {}
                        Ok(r) => eprintln!(
                            "quadstate: warning: the watchdog thread kept the loop's settings ({r:?}): a spinning real-time loop can starve it"
                        ),
                        Err(_) => {}
                    }
                }
                t
            }
            _ => None,
        };
        Self {
            enabled,
            cycles,
            ready,
            stop,
            send_errors,
            thread,
        }
    }

    /// A link to no service manager, whatever the environment says (in-process runs, and
    /// tests that must not talk to another test's `NOTIFY_SOCKET`).
    pub fn inactive() -> Self {
        Self {
            enabled: false,
            cycles: Arc::new(AtomicU64::new(0)),
            ready: Arc::new(AtomicBool::new(false)),
            stop: Arc::new(AtomicBool::new(false)),
            send_errors: Arc::new(AtomicU64::new(0)),
            thread: None,
        }
    }

    /// Whether a service manager listens.
    pub fn enabled(&self) -> bool {
        self.enabled
    }

    /// `READY=1`: ports open, real-time setup done.
    pub fn ready(&self, status: &str) {
        if self.enabled {
            send(
                &[NotifyState::Ready, NotifyState::Status(status)],
                &self.send_errors,
            );
        }
        self.ready.store(true, Ordering::Relaxed);
    }

    /// One turn of the loop (allocation-free, no syscall).
    #[inline]
    pub fn tick(&self) {
        self.cycles.fetch_add(1, Ordering::Relaxed);
    }

    /// `STOPPING=1`.
    pub fn stopping(&self) {
        if self.enabled {
            send(&[NotifyState::Stopping], &self.send_errors);
        }
    }

    pub fn send_errors(&self) -> u64 {
        self.send_errors.load(Ordering::Relaxed)
    }
}

impl Drop for SystemdLink {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::os::unix::net::UnixDatagram;

    /// The watchdog logic with a real socket: fed while the counter moves, silent when it
    /// stops. (The env is process-global: this is the only test that sets it.)
    #[test]
    fn the_watchdog_is_fed_only_while_the_loop_advances() {
        let dir = std::env::temp_dir().join(format!("qs-notify-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("notify.sock");
        let _ = std::fs::remove_file(&path);
        let sock = UnixDatagram::bind(&path).unwrap();
        sock.set_read_timeout(Some(Duration::from_millis(20)))
            .unwrap();
        std::env::set_var("NOTIFY_SOCKET", &path);
        std::env::set_var("WATCHDOG_USEC", "40000");
        std::env::remove_var("WATCHDOG_PID");
        let link = SystemdLink::from_env();
        let mut buf = [0u8; 256];
        let mut drain = |ms: u64| {
            let mut got = Vec::new();
            let t0 = std::time::Instant::now();
            while t0.elapsed() < Duration::from_millis(ms) {
                if let Ok(n) = sock.recv(&mut buf) {
                    got.push(String::from_utf8_lossy(&buf[..n]).to_string());
                }
            }
            got
        };
        // Before READY: no watchdog even though the loop runs.
        for _ in 0..10 {
            link.tick();
            std::thread::sleep(Duration::from_millis(5));
        }
        assert!(drain(1).iter().all(|m| !m.contains("WATCHDOG=1")));
        link.ready("test");
        let ready = drain(30);
        assert!(
            ready
                .iter()
                .any(|m| m.contains("READY=1") && m.contains("STATUS=test")),
            "{ready:?}"
        );
        // Running: fed.
        let stop = Arc::new(AtomicBool::new(false));
        let ticking = {
            let cycles = Arc::clone(&link.cycles);
            let stop = Arc::clone(&stop);
            std::thread::spawn(move || {
                while !stop.load(Ordering::Relaxed) {
                    cycles.fetch_add(1, Ordering::Relaxed);
                    std::thread::sleep(Duration::from_millis(1));
                }
            })
        };
        let running = drain(200);
        let fed = running.iter().filter(|m| m.contains("WATCHDOG=1")).count();
        assert!(fed >= 3, "{running:?}");
        // Stalled: no more.
        stop.store(true, Ordering::Relaxed);
        ticking.join().unwrap();
        let _ = drain(50);
        let stalled = drain(200);
        assert!(
            stalled.iter().all(|m| !m.contains("WATCHDOG=1")),
            "{stalled:?}"
        );
        link.stopping();
        assert!(drain(30).iter().any(|m| m.contains("STOPPING=1")));
        drop(link);
        std::env::remove_var("NOTIFY_SOCKET");
        std::env::remove_var("WATCHDOG_USEC");
        let _ = std::fs::remove_dir_all(&dir);
    }
}
