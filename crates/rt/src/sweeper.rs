//! The consumer's half of the fault contract: once an input falls silent, sweep the
//! namespace's dead nodes, off the real-time loop.
//!
//! Contract:
//! - [`SilenceSweeper::spawn`] starts a named helper thread ([`crate::become_helper`]: normal
//!   policy, off the avoided core). The loop only stores the time it last saw its input
//!   ([`SilenceSweeper::seen`], one relaxed atomic store: no syscall, no lock).
//! - After `silence_ns` without the input the thread sweeps (`quadstate_bus::sweep_dead_nodes`,
//!   which opens no node), and again every `every_ns` while the silence lasts. A killed
//!   publisher's node is so removed within `silence_ns`, a 5 ms poll and the sweep's own
//!   time (≈10–20 ms for an estimator's nodes here) of its death: its port and history do
//!   not linger, and its slot is free again (its successor does not need it: it takes the
//!   topic's spare slot, `quadstate_bus::Bus::publisher`).
//! - [`SilenceSweeper::swept`] is the count of nodes removed, for the role's health.
//! - Dropping it stops and joins the thread.
//! - [`SweepAfterStart`] is every process's own sweep, once, `delay` after its start, on a
//!   helper thread: the dead nodes no consumer swept (a killed subscriber's, a writer
//!   nobody listens to for silence). iceoryx2 would do it at every node's creation, on the
//!   restart's critical path; here it waits until the process is up.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

use quadstate_bus::Namespace;

/// How often the thread looks at the silence.
const POLL: Duration = Duration::from_millis(5);

#[derive(Default)]
struct Shared {
    last_seen_ns: AtomicU64,
    swept: AtomicU64,
    stop: AtomicBool,
}

/// A helper thread that sweeps dead nodes while an input is silent.
pub struct SilenceSweeper {
    shared: Arc<Shared>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl SilenceSweeper {
    /// Starts the thread `name`; the input counts as seen now (`now_ns`).
    pub fn spawn(
        name: &str,
        namespace: Namespace,
        silence_ns: u64,
        every_ns: u64,
        avoid_core: Option<usize>,
        now_ns: u64,
    ) -> std::io::Result<Self> {
        let shared = Arc::new(Shared::default());
        shared.last_seen_ns.store(now_ns, Ordering::Relaxed);
        let s = Arc::clone(&shared);
        let thread = std::thread::Builder::new()
            .name(name.into())
            .spawn(move || {
                let _ = crate::become_helper(avoid_core);
                let mut last_sweep_ns: Option<u64> = None;
                while !s.stop.load(Ordering::Relaxed) {
                    std::thread::sleep(POLL);
                    let now = crate::monotonic_now_ns();
                    let silent = now.saturating_sub(s.last_seen_ns.load(Ordering::Relaxed));
                    let due = last_sweep_ns.is_none_or(|t| now.saturating_sub(t) >= every_ns);
                    if silent > silence_ns && due {
                        if let Ok(n) = quadstate_bus::sweep_dead_nodes(&namespace) {
                            s.swept.fetch_add(n, Ordering::Relaxed);
                        }
                        last_sweep_ns = Some(now);
                    }
                }
            })?;
        Ok(Self {
            shared,
            thread: Some(thread),
        })
    }

    /// The input arrived at `now_ns`.
    pub fn seen(&self, now_ns: u64) {
        self.shared.last_seen_ns.store(now_ns, Ordering::Relaxed);
    }

    /// Dead nodes removed so far.
    pub fn swept(&self) -> u64 {
        self.shared.swept.load(Ordering::Relaxed)
    }
}

impl Drop for SilenceSweeper {
    fn drop(&mut self) {
        self.shared.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// When a process sweeps the namespace's dead nodes after its start ([`SweepAfterStart`]):
/// its start is over by then (≈10–30 ms here), and systemd restarts nothing sooner.
pub const SWEEP_AFTER_START: Duration = Duration::from_millis(200);

#[derive(Default)]
struct OnceShared {
    swept: AtomicU64,
    done: AtomicBool,
    stop: AtomicBool,
}

/// A helper thread that sweeps the namespace's dead nodes once, a while after the process
/// started.
pub struct SweepAfterStart {
    shared: Arc<OnceShared>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl SweepAfterStart {
    /// Starts the thread `sweep-at-start`; it sweeps `delay` from now.
    pub fn spawn(
        namespace: Namespace,
        delay: Duration,
        avoid_core: Option<usize>,
    ) -> std::io::Result<Self> {
        let shared = Arc::new(OnceShared::default());
        let s = Arc::clone(&shared);
        let thread = std::thread::Builder::new()
            .name("sweep-at-start".into())
            .spawn(move || {
                let _ = crate::become_helper(avoid_core);
                let until = std::time::Instant::now() + delay;
                while std::time::Instant::now() < until {
                    if s.stop.load(Ordering::Relaxed) {
                        return;
                    }
                    std::thread::sleep(POLL.min(until - std::time::Instant::now()));
                }
                if let Ok(n) = quadstate_bus::sweep_dead_nodes(&namespace) {
                    s.swept.fetch_add(n, Ordering::Relaxed);
                }
                s.done.store(true, Ordering::Release);
            })?;
        Ok(Self {
            shared,
            thread: Some(thread),
        })
    }

    /// A process's own sweep, [`SWEEP_AFTER_START`] from now; a thread refused is said on
    /// stderr as `who`'s warning, and the process runs on without it (its consumers still
    /// sweep).
    pub fn for_process(namespace: Namespace, avoid_core: Option<usize>, who: &str) -> Option<Self> {
        match Self::spawn(namespace, SWEEP_AFTER_START, avoid_core) {
            Ok(s) => Some(s),
            Err(e) => {
                eprintln!("{who}: warning: no sweep after the start: {e}");
                None
            }
        }
    }

    /// Dead nodes it removed (0 until it swept).
    pub fn swept(&self) -> u64 {
        self.shared.swept.load(Ordering::Relaxed)
    }

    /// Whether its sweep is done.
    pub fn done(&self) -> bool {
        self.shared.done.load(Ordering::Acquire)
    }
}

impl Drop for SweepAfterStart {
    fn drop(&mut self) {
        self.shared.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use quadstate_bus::{remove_namespace_leftovers, topics, Bus};

    /// iceoryx2 lets one thread of a process sweep at a time (any namespace): the tests
    /// that count a sweep's removals take turns.
    static SWEEPS: std::sync::Mutex<()> = std::sync::Mutex::new(());

    fn namespace(tag: &str) -> Namespace {
        Namespace::new(&format!("sw-{tag}-{}", std::process::id())).unwrap()
    }

    /// A node whose process died: a child process opens a node with a publisher, then is
    /// SIGKILLed (a node of this process cannot die while the process lives).
    fn dead_node(ns: &Namespace) {
        let exe = std::env::current_exe().unwrap();
        let mut child = std::process::Command::new(exe)
            .args([
                "--exact",
                "sweeper::tests::child_opens_a_node_and_waits",
                "--nocapture",
                "--include-ignored",
            ])
            .env("QUADSTATE_SWEEPER_CHILD_NS", ns.as_str())
            .stdout(std::process::Stdio::piped())
            .spawn()
            .unwrap();
        let mut out = child.stdout.take().unwrap();
        let mut seen = Vec::new();
        let mut buf = [0u8; 256];
        while !String::from_utf8_lossy(&seen).contains("NODE OPEN") {
            let n = std::io::Read::read(&mut out, &mut buf).unwrap();
            assert!(n > 0, "the child ended before opening its node");
            seen.extend_from_slice(&buf[..n]);
        }
        child.kill().unwrap();
        child.wait().unwrap();
    }

    #[test]
    #[ignore = "run by the sweeper's tests as the process that dies"]
    fn child_opens_a_node_and_waits() {
        let Ok(name) = std::env::var("QUADSTATE_SWEEPER_CHILD_NS") else {
            return;
        };
        let ns = Namespace::new(&name).unwrap();
        let bus = Bus::open(&ns, "doomed").unwrap();
        let _publisher = bus.publisher(topics::ESTIMATE).unwrap();
        println!("NODE OPEN");
        std::thread::sleep(Duration::from_secs(30));
    }

    #[test]
    fn a_process_sweeps_the_dead_once_after_its_start_and_not_before() {
        let _turn = SWEEPS.lock().unwrap_or_else(|e| e.into_inner());
        let ns = namespace("at-start");
        dead_node(&ns);
        let t0 = std::time::Instant::now();
        let sweep = SweepAfterStart::spawn(ns.clone(), Duration::from_millis(60), None).unwrap();
        std::thread::sleep(Duration::from_millis(30));
        // Checked only while the machine kept us on time (30 ms of a 60 ms delay).
        if t0.elapsed() < Duration::from_millis(55) {
            assert!(!sweep.done());
            assert_eq!(quadstate_bus::count_nodes(&ns).unwrap(), (0, 1));
        }
        while !sweep.done() && t0.elapsed() < Duration::from_secs(3) {
            std::thread::sleep(Duration::from_millis(1));
        }
        assert!(sweep.done(), "no sweep 3 s after the start");
        assert!(
            t0.elapsed() >= Duration::from_millis(60),
            "{:?}",
            t0.elapsed()
        );
        assert_eq!(sweep.swept(), 1);
        assert_eq!(quadstate_bus::count_nodes(&ns).unwrap(), (0, 0));
        drop(sweep);
        remove_namespace_leftovers(&ns).unwrap();
    }

    #[test]
    fn a_silent_input_has_its_dead_publisher_swept_and_a_fed_one_does_not() {
        let _turn = SWEEPS.lock().unwrap_or_else(|e| e.into_inner());
        let ns = namespace("silent");
        dead_node(&ns);
        assert_eq!(quadstate_bus::count_nodes(&ns).unwrap(), (0, 1));
        let now = crate::monotonic_now_ns();
        // Fed every millisecond for 0.3 s: never silent for 200 ms (a margin for a loaded
        // machine's oversleeps), so nothing is swept.
        let fed = SilenceSweeper::spawn("test-fed", ns.clone(), 200_000_000, 0, None, now).unwrap();
        for _ in 0..300 {
            fed.seen(crate::monotonic_now_ns());
            std::thread::sleep(Duration::from_millis(1));
        }
        assert_eq!(fed.swept(), 0);
        assert_eq!(quadstate_bus::count_nodes(&ns).unwrap(), (0, 1));
        drop(fed);
        // Silent from now on: swept once the 20 ms have passed, not before.
        let t0 = std::time::Instant::now();
        let silent = SilenceSweeper::spawn(
            "test-silent",
            ns.clone(),
            20_000_000,
            0,
            None,
            crate::monotonic_now_ns(),
        )
        .unwrap();
        while silent.swept() == 0 && t0.elapsed() < Duration::from_secs(2) {
            std::thread::sleep(Duration::from_millis(1));
        }
        assert_eq!(silent.swept(), 1);
        assert!(
            t0.elapsed() >= Duration::from_millis(20),
            "swept after {:?} of silence",
            t0.elapsed()
        );
        assert_eq!(quadstate_bus::count_nodes(&ns).unwrap(), (0, 0));
        // The dead node's publisher slot is free again.
        let bus = Bus::open(&ns, "successor").unwrap();
        assert!(bus.publisher(topics::ESTIMATE).is_ok());
        drop(bus);
        drop(silent);
        remove_namespace_leftovers(&ns).unwrap();
    }
}
