//! Real-time plumbing shared by every quadstate process.
//!
//! Contract:
//! - Time is CLOCK_MONOTONIC nanoseconds everywhere, read through the [`Clock`] trait so tests
//!   and replay can drive it ([`ManualClock`]).
//! - Periodic loops sleep to absolute deadlines ([`Periodic`], `clock_nanosleep` with
//!   `TIMER_ABSTIME`); a late cycle is counted, never "caught up" in a burst.
//! - [`setup_realtime`] applies, in this order: memory locking (`mlockall`), stack prefault,
//!   pinning to one core, `SCHED_FIFO`. Each step that the system refuses is reported in the
//!   returned [`RtReport`]; whether that is fatal is the caller's decision (config).
//! - [`DeadlineMonitor`] records into preallocated HdrHistograms: recording never allocates.
//! - [`exit_code`] is the one table of exit codes of every binary.
//! - A helper thread (watchdog, reporting) calls [`become_helper`] first: it leaves the
//!   real-time policy and core it inherited (systemd applies a unit's `CPUAffinity=` and
//!   `CPUSchedulingPolicy=` to the whole process before exec), so a spinning SCHED_FIFO loop
//!   can never starve it.
//! - A consumer sweeps the namespace's dead nodes once its input falls silent, on a
//!   [`sweeper::SilenceSweeper`] thread, never in its loop.
//! - Every role's main loop is a [`task::RoleLoop`]: watchdog, stall hook, the role's cycle,
//!   the cycle count and health, until shutdown or the cycle's error (its exit).
//!
//! # Example
//!
//! A loop on absolute deadlines, driven by a manual clock, and the staleness of an input:
//!
//! ```
//! use quadstate_rt::task::InputWatch;
//! use quadstate_rt::{ManualClock, Periodic};
//!
//! let clock = ManualClock::new(0);
//! let mut periodic = Periodic::new(0, 1_000_000);
//! assert_eq!(periodic.wait(&clock), 1_000_000); // the cycle's nominal time
//! // (The sleeps are real `clock_nanosleep`s to these instants of CLOCK_MONOTONIC, long past.)
//! // Held off until 6.5 ms, past the deadlines of 2, 3, 4 and 5 ms: the schedule moves on
//! // from now, the four skipped cycles are counted.
//! clock.set(6_500_000);
//! let t = periodic.wait(&clock);
//! assert_eq!((t, periodic.late_cycles()), (6_000_000, 4));
//!
//! let mut imu = InputWatch::new(3_000_000);
//! assert!(imu.is_stale(0), "nothing came yet");
//! imu.seen(6_000_000);
//! assert!(!imu.is_stale(9_000_000) && imu.is_stale(9_000_001));
//! ```

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;

pub mod fault;
pub mod health;
pub mod monitor;
pub mod phase;
pub mod sweeper;
pub mod systemd;
pub mod task;

pub use monitor::{DeadlineMonitor, Percentiles};

/// Exit codes, the same in every binary.
pub mod exit_code {
    /// Clean stop (SIGTERM/SIGINT or end of run).
    pub const OK: i32 = 0;
    /// Bad configuration or arguments.
    pub const CONFIG: i32 = 2;
    /// The bus could not be set up.
    pub const BUS: i32 = 3;
    /// The hardware did not answer.
    pub const HARDWARE: i32 = 4;
    /// The deadline contract was broken beyond its configured tolerance.
    pub const DEADLINE: i32 = 70;
}

/// Why a process stopped: its exit code and a message for its log.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{message}")]
pub struct ExitError {
    pub code: i32,
    pub message: String,
}

impl ExitError {
    pub fn config(message: impl Into<String>) -> Self {
        Self {
            code: exit_code::CONFIG,
            message: message.into(),
        }
    }
    pub fn bus(message: impl core::fmt::Display) -> Self {
        Self {
            code: exit_code::BUS,
            message: message.to_string(),
        }
    }
    pub fn hardware(message: impl core::fmt::Display) -> Self {
        Self {
            code: exit_code::HARDWARE,
            message: message.to_string(),
        }
    }
    pub fn deadline(message: impl Into<String>) -> Self {
        Self {
            code: exit_code::DEADLINE,
            message: message.into(),
        }
    }
}

/// A source of CLOCK_MONOTONIC time in nanoseconds.
pub trait Clock {
    fn now_ns(&self) -> u64;
}

/// The host's CLOCK_MONOTONIC.
#[derive(Debug, Clone, Copy, Default)]
pub struct MonotonicClock;

/// CLOCK_MONOTONIC now, ns.
pub fn monotonic_now_ns() -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: ts is a valid out-pointer; CLOCK_MONOTONIC always exists on Linux.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

impl Clock for MonotonicClock {
    fn now_ns(&self) -> u64 {
        monotonic_now_ns()
    }
}

/// A clock the test moves by hand.
#[derive(Debug, Default)]
pub struct ManualClock(std::cell::Cell<u64>);

impl ManualClock {
    pub fn new(start_ns: u64) -> Self {
        Self(std::cell::Cell::new(start_ns))
    }
    pub fn set(&self, t_ns: u64) {
        self.0.set(t_ns)
    }
    pub fn advance(&self, dt_ns: u64) {
        self.0.set(self.0.get() + dt_ns)
    }
}

impl Clock for ManualClock {
    fn now_ns(&self) -> u64 {
        self.0.get()
    }
}

/// Sleeps until CLOCK_MONOTONIC reaches `deadline_ns` (absolute; immune to wake-up drift).
pub fn sleep_until_ns(deadline_ns: u64) {
    let ts = libc::timespec {
        tv_sec: (deadline_ns / 1_000_000_000) as libc::time_t,
        tv_nsec: (deadline_ns % 1_000_000_000) as libc::c_long,
    };
    loop {
        // SAFETY: ts is valid; a null remainder is allowed with TIMER_ABSTIME.
        let rc = unsafe {
            libc::clock_nanosleep(
                libc::CLOCK_MONOTONIC,
                libc::TIMER_ABSTIME,
                &ts,
                std::ptr::null_mut(),
            )
        };
        if rc != libc::EINTR {
            return;
        }
    }
}

/// A periodic schedule on absolute deadlines.
#[derive(Debug)]
pub struct Periodic {
    period_ns: u64,
    next_ns: u64,
    late_cycles: u64,
}

impl Periodic {
    pub fn new(start_ns: u64, period_ns: u64) -> Self {
        Self {
            period_ns,
            next_ns: start_ns + period_ns,
            late_cycles: 0,
        }
    }

    /// The deadline the next [`Periodic::wait`] sleeps to.
    pub fn next_deadline_ns(&self) -> u64 {
        self.next_ns
    }

    /// Sleeps to the next deadline and returns it (the nominal time of this cycle). If the
    /// loop fell more than a period behind, the schedule restarts from now and the skipped
    /// cycles are counted as late, so the loop never runs a burst to catch up.
    pub fn wait(&mut self, clock: &impl Clock) -> u64 {
        let now = clock.now_ns();
        if now > self.next_ns + self.period_ns {
            let behind = (now - self.next_ns) / self.period_ns;
            self.late_cycles += behind;
            self.next_ns += behind * self.period_ns;
        }
        sleep_until_ns(self.next_ns);
        let this = self.next_ns;
        self.next_ns += self.period_ns;
        this
    }

    pub fn late_cycles(&self) -> u64 {
        self.late_cycles
    }

    /// Moves the next deadline (the schedule goes on from there, one period at a time): for a
    /// loop that locks its phase to a device's own sample clock.
    pub fn set_next_deadline_ns(&mut self, next_ns: u64) {
        self.next_ns = next_ns;
    }
}

/// SIGINT / SIGTERM as a flag the main loop polls, with the signal that set it.
#[derive(Debug, Clone)]
pub struct Shutdown(Arc<AtomicUsize>);

/// What [`Shutdown::request`] stores: a stop asked for in the process, no signal.
const REQUESTED_IN_PROCESS: usize = usize::MAX;

impl Shutdown {
    /// Registers the handlers. Fails only if the OS refuses a signal handler.
    pub fn install() -> std::io::Result<Self> {
        let flag = Arc::new(AtomicUsize::new(0));
        for sig in [signal_hook::consts::SIGTERM, signal_hook::consts::SIGINT] {
            signal_hook::flag::register_usize(sig, Arc::clone(&flag), sig as usize)?;
        }
        Ok(Self(flag))
    }

    /// A flag no signal sets (tests, in-process runs).
    pub fn manual() -> Self {
        Self(Arc::new(AtomicUsize::new(0)))
    }

    pub fn requested(&self) -> bool {
        self.0.load(Ordering::Relaxed) != 0
    }

    /// The signal that asked for the stop (`None`: none yet, or [`Shutdown::request`]).
    pub fn signal(&self) -> Option<i32> {
        match self.0.load(Ordering::Relaxed) {
            0 | REQUESTED_IN_PROCESS => None,
            s => i32::try_from(s).ok(),
        }
    }

    pub fn request(&self) {
        let _ = self.0.compare_exchange(
            0,
            REQUESTED_IN_PROCESS,
            Ordering::Relaxed,
            Ordering::Relaxed,
        );
    }
}

/// Number of CPUs this process may run on.
pub fn available_cores() -> Vec<usize> {
    core_affinity::get_core_ids()
        .unwrap_or_default()
        .into_iter()
        .map(|c| c.id)
        .collect()
}

/// Cores the machine has online (not only those this process may run on now), from
/// `/sys/devices/system/cpu/online` ("0-3,6"); the count from sysconf where that is missing.
pub fn online_cores() -> Vec<usize> {
    if let Ok(text) = std::fs::read_to_string("/sys/devices/system/cpu/online") {
        let cores = parse_cpu_list(text.trim());
        if !cores.is_empty() {
            return cores;
        }
    }
    // SAFETY: plain sysconf.
    let n = unsafe { libc::sysconf(libc::_SC_NPROCESSORS_ONLN) };
    (0..n.max(1) as usize).collect()
}

/// A kernel CPU list ("0", "0-3,6") as core ids; malformed parts are skipped.
pub fn parse_cpu_list(list: &str) -> Vec<usize> {
    let mut out = Vec::new();
    for part in list.split(',').map(str::trim).filter(|p| !p.is_empty()) {
        match part.split_once('-') {
            Some((a, b)) => {
                if let (Ok(a), Ok(b)) = (a.parse::<usize>(), b.parse::<usize>()) {
                    out.extend(a..=b);
                }
            }
            None => {
                if let Ok(c) = part.parse() {
                    out.push(c);
                }
            }
        }
    }
    out
}

/// What [`become_helper`] achieved.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct HelperReport {
    /// The default scheduler (SCHED_OTHER) set on the calling thread.
    pub normal_policy: Result<(), String>,
    /// The cores the thread now runs on.
    pub cores: Result<Vec<usize>, String>,
}

/// SCHED_OTHER for the calling thread.
fn set_normal_policy() -> Result<(), String> {
    let param = libc::sched_param { sched_priority: 0 };
    // SAFETY: param is valid; 0 = the calling thread.
    let rc = unsafe { libc::sched_setscheduler(0, libc::SCHED_OTHER, &param) };
    if rc == 0 {
        Ok(())
    } else {
        Err(std::io::Error::last_os_error().to_string())
    }
}

/// Makes the calling thread a normal-priority helper: SCHED_OTHER, on every online core but
/// `avoid` (all online cores when `avoid` is the only one). Only this thread changes.
pub fn become_helper(avoid: Option<usize>) -> HelperReport {
    let normal_policy = set_normal_policy();
    let online = online_cores();
    let mut keep: Vec<usize> = online
        .iter()
        .copied()
        .filter(|c| Some(*c) != avoid)
        .collect();
    if keep.is_empty() {
        keep = online;
    }
    // SAFETY: a zeroed cpu_set_t is the empty set; ids are below the online count.
    let rc = unsafe {
        let mut set: libc::cpu_set_t = core::mem::zeroed();
        for c in &keep {
            libc::CPU_SET(*c, &mut set);
        }
        libc::sched_setaffinity(0, core::mem::size_of::<libc::cpu_set_t>(), &set)
    };
    let cores = if rc == 0 {
        Ok(keep)
    } else {
        Err(std::io::Error::last_os_error().to_string())
    };
    HelperReport {
        normal_policy,
        cores,
    }
}

/// Makes the calling thread a normal-priority thread on `core` alone (SCHED_OTHER, pinned):
/// a real-time loop's thread while it sets up, before [`setup_realtime`]. A core that is not
/// online falls back to [`become_helper`]`(avoid)`.
pub fn become_normal_on(core: usize, avoid: Option<usize>) -> HelperReport {
    if !online_cores().contains(&core) {
        return become_helper(avoid);
    }
    let normal_policy = set_normal_policy();
    let cores = if core_affinity::set_for_current(core_affinity::CoreId { id: core }) {
        Ok(vec![core])
    } else {
        Err(format!("core {core} refused"))
    };
    HelperReport {
        normal_policy,
        cores,
    }
}

/// Restricts the calling thread (and the threads it starts later) to every available core
/// but `core`; returns the cores kept. With no other core it changes nothing and says so.
pub fn avoid_core(core: usize) -> Result<Vec<usize>, String> {
    let keep: Vec<usize> = available_cores()
        .into_iter()
        .filter(|c| *c != core)
        .collect();
    if keep.is_empty() {
        return Err(format!("core {core} is the only core: nothing to move to"));
    }
    // SAFETY: a zeroed cpu_set_t is the empty set; CPU_SET stays in bounds for ids below
    // CPU_SETSIZE, which `keep` (ids the kernel reported) respects.
    let rc = unsafe {
        let mut set: libc::cpu_set_t = core::mem::zeroed();
        for c in &keep {
            libc::CPU_SET(*c, &mut set);
        }
        libc::sched_setaffinity(0, core::mem::size_of::<libc::cpu_set_t>(), &set)
    };
    if rc == 0 {
        Ok(keep)
    } else {
        Err(std::io::Error::last_os_error().to_string())
    }
}

/// What to apply to the real-time thread.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RtRequest {
    /// Core to pin the calling thread to.
    pub core: Option<usize>,
    /// SCHED_FIFO priority (1..=99); `None` keeps the default scheduler.
    pub fifo_priority: Option<i32>,
    /// `mlockall(MCL_CURRENT | MCL_FUTURE)`.
    pub lock_memory: bool,
    /// Stack the loop may use, touched so its pages are resident before the loop starts
    /// ([`prefault_stack`]; each 4 KiB page is a fault of a few µs, so a restart pays for
    /// what it asks here: [`LOOP_STACK_BYTES`] unless the loop keeps more on its stack).
    pub stack_prefault_bytes: usize,
}

/// The stack a 1 kHz role's loop is given resident ([`RtRequest::stack_prefault_bytes`]):
/// their cycles keep a few KiB on it; the estimator, with its history on the stack, asks
/// for more.
pub const LOOP_STACK_BYTES: usize = 128 * 1024;

/// What [`setup_realtime`] achieved; each `Err` says why a step was refused.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RtReport {
    pub memory_locked: Result<bool, String>,
    pub pinned: Result<Option<usize>, String>,
    pub fifo: Result<Option<i32>, String>,
}

impl RtReport {
    /// Human-readable warnings for every refused step.
    pub fn warnings(&self) -> Vec<String> {
        let mut w = Vec::new();
        if let Err(e) = &self.memory_locked {
            w.push(format!("memory not locked: {e}"));
        }
        if let Err(e) = &self.pinned {
            w.push(format!("not pinned: {e}"));
        }
        if let Err(e) = &self.fifo {
            w.push(format!("SCHED_FIFO not set: {e}"));
        }
        w
    }
}

/// Touches `bytes` of stack so the pages are resident before the loop starts.
#[inline(never)]
pub fn prefault_stack(bytes: usize) {
    const CHUNK: usize = 16 * 1024;
    fn touch(depth: usize) {
        let mut buf = [0u8; CHUNK];
        // Keep the buffer alive through the recursion.
        std::hint::black_box(&mut buf);
        if depth > 0 {
            touch(depth - 1);
        }
    }
    touch(bytes / CHUNK);
}

/// Applies the real-time setup to the calling thread, in the order of the design:
/// mlockall, stack prefault, pinning, SCHED_FIFO.
pub fn setup_realtime(req: &RtRequest) -> RtReport {
    let memory_locked = if req.lock_memory {
        // SAFETY: plain syscall.
        let rc = unsafe { libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) };
        if rc == 0 {
            Ok(true)
        } else {
            Err(std::io::Error::last_os_error().to_string())
        }
    } else {
        Ok(false)
    };
    prefault_stack(req.stack_prefault_bytes);
    let pinned = match req.core {
        None => Ok(None),
        // The machine's cores, not the inherited affinity: a process started from a launcher
        // kept off this core (or a unit pinned elsewhere) may still pin itself here.
        Some(core) if !online_cores().contains(&core) => Err(format!(
            "core {core} is not online on this machine ({:?})",
            online_cores()
        )),
        Some(core) => {
            if core_affinity::set_for_current(core_affinity::CoreId { id: core }) {
                Ok(Some(core))
            } else {
                Err(format!("core {core} refused"))
            }
        }
    };
    let fifo = match req.fifo_priority {
        None => Ok(None),
        Some(prio) => {
            let param = libc::sched_param {
                sched_priority: prio,
            };
            // SAFETY: param is valid; 0 = the calling thread.
            let rc = unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) };
            if rc == 0 {
                Ok(Some(prio))
            } else {
                Err(std::io::Error::last_os_error().to_string())
            }
        }
    };
    RtReport {
        memory_locked,
        pinned,
        fifo,
    }
}

/// Sets the calling thread's timer slack (how late the kernel may fire its timers to batch
/// wake-ups), ns; threads started later inherit it.
pub fn set_timer_slack_ns(ns: u64) -> Result<(), String> {
    // SAFETY: plain prctl.
    let rc = unsafe { libc::prctl(libc::PR_SET_TIMERSLACK, ns as libc::c_ulong, 0, 0, 0) };
    if rc == 0 {
        Ok(())
    } else {
        Err(std::io::Error::last_os_error().to_string())
    }
}

/// `kernel.sched_rt_runtime_us` and `kernel.sched_rt_period_us` (runtime −1: real-time
/// throttling off), when readable.
pub fn rt_throttling_us() -> Option<(i64, i64)> {
    let read = |f: &str| -> Option<i64> {
        std::fs::read_to_string(format!("/proc/sys/kernel/{f}"))
            .ok()?
            .trim()
            .parse()
            .ok()
    };
    Some((read("sched_rt_runtime_us")?, read("sched_rt_period_us")?))
}

/// Sets the calling process's name as `ps`/`pgrep` show it (`comm`, 15 bytes max).
pub fn set_process_name(name: &str) {
    let mut buf = [0u8; 16];
    let n = name.len().min(15);
    buf[..n].copy_from_slice(&name.as_bytes()[..n]);
    // SAFETY: buf is NUL-terminated and lives for the call.
    unsafe { libc::prctl(libc::PR_SET_NAME, buf.as_ptr() as libc::c_ulong, 0, 0, 0) };
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_thread_that_avoids_a_core_runs_on_every_other_core_only() {
        let cores = available_cores();
        let handle = std::thread::spawn(move || {
            let r = avoid_core(cores[0]);
            (r, available_cores())
        });
        let (r, now) = handle.join().unwrap();
        let cores = available_cores();
        if cores.len() > 1 {
            assert_eq!(r.unwrap(), cores[1..].to_vec());
            assert_eq!(now, cores[1..].to_vec());
        } else {
            assert!(r.is_err());
        }
    }

    // The schedule's arithmetic on a manual clock: its deadlines are long past on the real
    // clock, so the sleeps return at once and nothing depends on how busy the machine is.
    #[test]
    fn a_periodic_schedule_advances_by_exactly_one_period_per_cycle() {
        let clock = ManualClock::new(1_000);
        let mut p = Periodic::new(1_000, 1_000_000);
        let a = p.wait(&clock);
        clock.set(a + 200_000);
        let b = p.wait(&clock);
        assert_eq!(a, 1_000 + 1_000_000);
        assert_eq!(b - a, 1_000_000);
        assert_eq!(p.late_cycles(), 0);
    }

    #[test]
    fn a_periodic_schedule_that_fell_behind_counts_late_cycles_instead_of_bursting() {
        let clock = ManualClock::new(0);
        let mut p = Periodic::new(0, 1_000_000);
        clock.set(10_500_000); // 10.5 ms later: deadlines 1 … 10 ms were missed
        let t = p.wait(&clock);
        assert_eq!(p.late_cycles(), 9, "late {}", p.late_cycles());
        assert_eq!(t, 10_000_000);
        clock.set(t + 100_000);
        let t2 = p.wait(&clock);
        assert_eq!(t2 - t, 1_000_000);
    }

    #[test]
    fn sleeping_to_an_absolute_deadline_does_not_return_early() {
        let clock = MonotonicClock;
        let deadline = clock.now_ns() + 2_000_000;
        sleep_until_ns(deadline);
        assert!(clock.now_ns() >= deadline);
    }

    #[test]
    fn the_manual_clock_moves_only_when_told() {
        let c = ManualClock::new(5);
        assert_eq!(c.now_ns(), 5);
        c.advance(10);
        assert_eq!(c.now_ns(), 15);
    }

    #[test]
    fn a_helper_thread_leaves_the_core_and_policy_it_inherited() {
        let cores = available_cores();
        let avoid = cores.first().copied();
        let r = std::thread::spawn(move || {
            // SAFETY: plain syscall on the calling thread.
            let fifo = unsafe {
                libc::sched_setscheduler(
                    0,
                    libc::SCHED_FIFO,
                    &libc::sched_param { sched_priority: 1 },
                )
            } == 0;
            let report = become_helper(avoid);
            // SAFETY: as above.
            let policy = unsafe { libc::sched_getscheduler(0) };
            (report, available_cores(), fifo, policy)
        })
        .join()
        .unwrap();
        let (report, now, _was_fifo, policy) = r;
        assert_eq!(report.normal_policy, Ok(()));
        if online_cores().len() > 1 {
            assert!(!now.contains(&avoid.unwrap()), "{now:?}");
            assert_eq!(report.cores.unwrap(), now);
        }
        assert_eq!(policy, libc::SCHED_OTHER);
    }

    #[test]
    fn a_loop_thread_setting_up_runs_at_normal_policy_on_its_core_alone() {
        let core = *online_cores().last().unwrap();
        let r = std::thread::spawn(move || {
            // SAFETY: plain syscall on the calling thread.
            unsafe {
                libc::sched_setscheduler(
                    0,
                    libc::SCHED_FIFO,
                    &libc::sched_param { sched_priority: 1 },
                )
            };
            let report = become_normal_on(core, None);
            // SAFETY: as above.
            let policy = unsafe { libc::sched_getscheduler(0) };
            (report, available_cores(), policy)
        })
        .join()
        .unwrap();
        let (report, now, policy) = r;
        assert_eq!(report.normal_policy, Ok(()));
        assert_eq!(report.cores, Ok(vec![core]));
        assert_eq!(now, vec![core]);
        assert_eq!(policy, libc::SCHED_OTHER);
        // A core that is not online: the helper's set-up instead, never a refusal.
        let avoid = (online_cores().len() > 1).then_some(core);
        let (report, now) =
            std::thread::spawn(move || (become_normal_on(10_000, avoid), available_cores()))
                .join()
                .unwrap();
        assert_eq!(report.cores, Ok(now.clone()));
        if let Some(c) = avoid {
            assert!(!now.contains(&c), "{now:?}");
        }
    }

    #[test]
    fn a_kernel_cpu_list_gives_every_core_it_names() {
        assert_eq!(parse_cpu_list("0"), vec![0]);
        assert_eq!(parse_cpu_list("0-3,6"), vec![0, 1, 2, 3, 6]);
        assert_eq!(parse_cpu_list("1,x,3-2"), vec![1]);
    }

    #[test]
    fn realtime_setup_reports_a_core_that_does_not_exist_as_refused() {
        let r = setup_realtime(&RtRequest {
            core: Some(10_000),
            fifo_priority: None,
            lock_memory: false,
            stack_prefault_bytes: LOOP_STACK_BYTES,
        });
        assert!(r.pinned.is_err());
        assert_eq!(r.warnings().len(), 1);
    }
}
