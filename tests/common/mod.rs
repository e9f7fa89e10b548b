//! What the end-to-end and fault tests share: the serial lock (each test is a whole process
//! set on a 2-core machine), waiting for a child with a limit, the notify socket a test
//! plays systemd with, and a free loopback port.
#![allow(dead_code)]

use std::os::unix::net::UnixDatagram;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Output, Stdio};
use std::sync::{Condvar, Mutex, MutexGuard, OnceLock};
use std::time::{Duration, Instant};

static SERIAL: Mutex<()> = Mutex::new(());

/// One process-set test at a time within a test module.
pub fn serial() -> MutexGuard<'static, ()> {
    SERIAL.lock().unwrap_or_else(|e| e.into_inner())
}

/// The module of the tests now running in a binary that holds several former test files,
/// and how many of its tests run.
static FILE_GATE: Mutex<(Option<&'static str>, usize)> = Mutex::new((None, 0));
static FILE_GATE_FREED: Condvar = Condvar::new();

/// Held by a running test of the module it names; see [`file_gate`].
pub struct FileGuard(());

/// Waits until no test of another module runs, then counts this one in. Cargo runs test
/// binaries one at a time; `tests/sets` holds what were nine binaries, and with this gate
/// their tests still never overlap another file's (within a module they run side by side as
/// before, under the module's own serial lock where it has one).
pub fn file_gate(module: &'static str) -> FileGuard {
    let mut gate = FILE_GATE.lock().unwrap_or_else(|e| e.into_inner());
    while gate.0.is_some_and(|m| m != module) {
        gate = FILE_GATE_FREED
            .wait(gate)
            .unwrap_or_else(|e| e.into_inner());
    }
    *gate = (Some(module), gate.1 + 1);
    FileGuard(())
}

impl Drop for FileGuard {
    fn drop(&mut self) {
        let mut gate = FILE_GATE.lock().unwrap_or_else(|e| e.into_inner());
        gate.1 -= 1;
        if gate.1 == 0 {
            gate.0 = None;
            FILE_GATE_FREED.notify_all();
        }
    }
}

/// CLOCK_MONOTONIC, ns: the clock every stamp on the bus uses.
pub fn now_ns() -> u64 {
    quadstate_rt::monotonic_now_ns()
}

/// Waits for `child` to exit; kills it and panics after `limit`.
pub fn wait_with_timeout(child: &mut Child, limit: Duration) -> ExitStatus {
    let t0 = Instant::now();
    loop {
        if let Some(s) = child.try_wait().expect("try_wait") {
            return s;
        }
        if t0.elapsed() > limit {
            let _ = child.kill();
            let _ = child.wait();
            panic!("process {} did not exit within {limit:?}", child.id());
        }
        std::thread::sleep(Duration::from_millis(5));
    }
}

/// Sends `sig` to a child this test started and has not reaped.
pub fn signal(child: &Child, sig: i32) {
    // SAFETY: kill(2) on our own child's pid.
    unsafe { libc::kill(child.id() as i32, sig) };
}

/// SIGTERM, then the exit status (panics after 10 s).
pub fn term_and_wait(child: &mut Child) -> ExitStatus {
    signal(child, libc::SIGTERM);
    wait_with_timeout(child, Duration::from_secs(10))
}

/// A loopback UDP port that was free a moment ago (bound and released).
pub fn free_udp_port() -> u16 {
    std::net::UdpSocket::bind("127.0.0.1:0")
        .and_then(|s| s.local_addr())
        .map(|a| a.port())
        .expect("a free loopback port")
}

/// A loopback TCP port that was free a moment ago (bound and released).
pub fn free_tcp_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|s| s.local_addr())
        .map(|a| a.port())
        .expect("a free loopback port")
}

/// `quadstate up --duration S --config C` with its status lines discarded: the caller adds
/// its own flags and spawns it (or waits for its status).
pub fn up_command(config: &Path, duration_s: u32) -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_quadstate"));
    c.args(["up", "--duration", &duration_s.to_string(), "--config"])
        .arg(config)
        .stdout(Stdio::null());
    c
}

/// The socket a test listens on as systemd would (`NOTIFY_SOCKET`).
pub struct NotifySocket {
    sock: UnixDatagram,
}

impl NotifySocket {
    pub fn bind(path: &Path) -> Self {
        let _ = std::fs::remove_file(path);
        let sock = UnixDatagram::bind(path).expect("bind the notify socket");
        sock.set_read_timeout(Some(Duration::from_millis(5)))
            .expect("read timeout");
        Self { sock }
    }

    /// Every message that arrives within `for_ms`, with its arrival time.
    pub fn recv_for(&self, for_ms: u64) -> Vec<(Instant, String)> {
        let mut out = Vec::new();
        let mut buf = [0u8; 1024];
        let t0 = Instant::now();
        while t0.elapsed() < Duration::from_millis(for_ms) {
            if let Ok(n) = self.sock.recv(&mut buf) {
                out.push((
                    Instant::now(),
                    String::from_utf8_lossy(&buf[..n]).to_string(),
                ));
            }
        }
        out
    }

    /// Messages without waiting.
    pub fn drain(&self) -> Vec<(Instant, String)> {
        let mut out = Vec::new();
        let mut buf = [0u8; 1024];
        self.sock.set_nonblocking(true).expect("nonblocking");
        while let Ok(n) = self.sock.recv(&mut buf) {
            out.push((
                Instant::now(),
                String::from_utf8_lossy(&buf[..n]).to_string(),
            ));
        }
        self.sock.set_nonblocking(false).expect("blocking");
        out
    }
}

/// The machine's own floor beside a timing test: a thread sleeping to absolute 1 ms
/// deadlines records every wake-up more than 200 µs late (when, and how late), so a test can
/// tell a contract broken by the code from a window in which the machine itself stalled.
pub struct TimerFloor {
    stop: std::sync::Arc<std::sync::atomic::AtomicBool>,
    late: std::sync::Arc<Mutex<Vec<(u64, u64)>>>,
    wakeups: std::sync::Arc<std::sync::atomic::AtomicU64>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl TimerFloor {
    pub fn start() -> Self {
        use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
        use std::sync::Arc;
        let stop = Arc::new(AtomicBool::new(false));
        let late: Arc<Mutex<Vec<(u64, u64)>>> = Arc::default();
        let wakeups = Arc::new(AtomicU64::new(0));
        let (s, l, w) = (Arc::clone(&stop), Arc::clone(&late), Arc::clone(&wakeups));
        let thread = std::thread::Builder::new()
            .name("timer-floor".into())
            .spawn(move || {
                let _ = quadstate_rt::set_timer_slack_ns(1);
                let mut deadline = now_ns() + 1_000_000;
                while !s.load(Ordering::Relaxed) {
                    quadstate_rt::sleep_until_ns(deadline);
                    let now = now_ns();
                    let lateness = now.saturating_sub(deadline);
                    if lateness > 200_000 {
                        l.lock()
                            .unwrap_or_else(|e| e.into_inner())
                            .push((now, lateness));
                    }
                    w.fetch_add(1, Ordering::Relaxed);
                    // Never a burst after a stall: the next deadline from now.
                    deadline = (deadline + 1_000_000).max(now + 500_000);
                }
            })
            .ok();
        Self {
            stop,
            late,
            wakeups,
            thread,
        }
    }

    /// The longest lateness of a wake-up in [from, to] (ns; 0 when none was over 200 µs).
    pub fn worst_in(&self, from: u64, to: u64) -> u64 {
        self.late
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .iter()
            .filter(|(t, l)| *t >= from && t.saturating_sub(*l) <= to)
            .map(|(_, l)| *l)
            .max()
            .unwrap_or(0)
    }

    /// The total lateness of the wake-ups overlapping [from, to], clipped to it (ns): the
    /// time the machine kept a ready thread off the CPU in that window. A case made of many
    /// steps (a process starting: exec, linking, opening the bus) is delayed by the sum of
    /// such stalls, not only by the longest.
    pub fn stalled_in(&self, from: u64, to: u64) -> u64 {
        self.late
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .iter()
            .map(|(t, l)| {
                let start = t.saturating_sub(*l).max(from);
                (*t).min(to).saturating_sub(start)
            })
            .sum()
    }

    /// How many wake-ups in [from, to] were more than `min_ns` late.
    pub fn late_over_in(&self, from: u64, to: u64, min_ns: u64) -> usize {
        self.late
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .iter()
            .filter(|(t, l)| *t >= from && *t <= to && *l > min_ns)
            .count()
    }

    /// Wake-ups so far and how many were more than 1 ms late.
    pub fn summary(&self) -> (u64, usize) {
        let late = self.late.lock().unwrap_or_else(|e| e.into_inner());
        (
            self.wakeups.load(std::sync::atomic::Ordering::Relaxed),
            late.iter().filter(|(_, l)| *l > 1_000_000).count(),
        )
    }
}

impl Drop for TimerFloor {
    fn drop(&mut self) {
        self.stop.store(true, std::sync::atomic::Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// The timing contract of a repeated case: the median of the durations at most `target`,
/// and each at most 3× the target unless the machine itself kept a ready thread off the CPU
/// for at least the excess during that case (`floor`, the total of its stalls in the case).
/// Returns a report of the figures against the floor.
pub fn assert_timing(
    what: &str,
    cases: &[(u64, u64)],
    target_ms: f64,
    floor: &TimerFloor,
) -> serde_json::Value {
    assert!(!cases.is_empty(), "{what}: no case measured");
    let mut d: Vec<f64> = cases.iter().map(|(a, b)| (b - a) as f64 / 1e6).collect();
    let stalls: Vec<f64> = cases
        .iter()
        .map(|(a, b)| floor.worst_in(*a, *b) as f64 / 1e6)
        .collect();
    let stalled: Vec<f64> = cases
        .iter()
        .map(|(a, b)| floor.stalled_in(*a, *b) as f64 / 1e6)
        .collect();
    let all = d.clone();
    d.sort_by(|a, b| a.total_cmp(b));
    let median = d[d.len() / 2];
    let max = d[d.len() - 1];
    assert!(
        median <= target_ms,
        "{what}: median {median:.2} ms over the {target_ms} ms target (cases {all:?} ms, the machine's timer stalls in them {stalls:?} ms)"
    );
    for ((x, stall), total) in all.iter().zip(&stalls).zip(&stalled) {
        assert!(
            *x <= 3.0 * target_ms || *total >= *x - 3.0 * target_ms,
            "{what}: a case took {x:.2} ms, over 3× the {target_ms} ms target, and the machine's timer was held off the CPU only {total:.2} ms in it (longest stall {stall:.2} ms; cases {all:?} ms, held off {stalled:?} ms)"
        );
    }
    serde_json::json!({
        "target_ms": target_ms, "median_ms": median, "max_ms": max, "cases_ms": all,
        "timer_floor_worst_in_case_ms": stalls,
        "timer_floor_total_in_case_ms": stalled,
    })
}

/// `config/robot.toml` as shipped, with only what this machine lacks replaced (the SPI
/// device by its register-level model, the UDP address by loopback, the namespace) and the
/// stall hook set: `extra` replaces more. Every replacement must hit, so a change of the
/// shipped file cannot silently bypass a test.
pub fn robot_config(ns: &str, port: u16, stall_ms: f64, extra: &[(&str, String)]) -> String {
    let mut text = include_str!("../../config/robot.toml").to_string();
    let base = [
        ("namespace = \"robot\"", format!("namespace = \"{ns}\"")),
        // The tests' probes look in the default root (this machine has no tmpfiles.d run).
        (
            "root_dir = \"/run/quadstate\"",
            format!("root_dir = \"{}\"", quadstate_bus::DEFAULT_ROOT_DIR),
        ),
        (
            "spi_device = \"/dev/spidev0.0\"",
            "spi_device = \"simulated\"".to_string(),
        ),
        (
            "udp_bind = \"0.0.0.0:7801\"",
            format!("udp_bind = \"127.0.0.1:{port}\""),
        ),
        (
            "allowed_sources = [\"192.168.1.2\"]",
            "allowed_sources = [\"127.0.0.1\"]".to_string(),
        ),
        ("stall_ms = 0.0", format!("stall_ms = {stall_ms:?}")),
    ];
    for (from, to) in base
        .iter()
        .map(|(f, t)| (*f, t))
        .chain(extra.iter().map(|(f, t)| (*f, t)))
    {
        assert!(text.contains(from), "robot.toml no longer has {from:?}");
        text = text.replace(from, to);
    }
    text
}

fn ok_output(out: Output, what: &str) {
    assert!(
        out.status.success(),
        "{what}: {}\nstdout:\n{}\nstderr:\n{}",
        out.status,
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
}

/// A Python with the package's dependencies and extras (`iceoryx2`, `matplotlib`, `mypy`,
/// `mcap`, `mcap-ros2-support`): `$QUADSTATE_PYTHON` if set (`.ci/run` makes one), else a
/// virtual environment made once under the target directory with pip (PyPI must be
/// reachable then).
pub fn python() -> &'static Path {
    static PYTHON: OnceLock<PathBuf> = OnceLock::new();
    const IMPORTS: &str = "import iceoryx2, matplotlib, mypy, mcap, mcap_ros2, zenoh";
    const EXTRAS: &str = "[plot,dev,mcap,zenoh]";
    PYTHON.get_or_init(|| {
        let has_deps = |py: &Path| {
            Command::new(py)
                .args(["-c", IMPORTS])
                .stderr(Stdio::null())
                .status()
                .is_ok_and(|s| s.success())
        };
        let repo = Path::new(env!("CARGO_MANIFEST_DIR"));
        if let Some(py) = std::env::var_os("QUADSTATE_PYTHON") {
            let py = PathBuf::from(py);
            assert!(
                has_deps(&py),
                "QUADSTATE_PYTHON={} cannot `{IMPORTS}`: pip install './python{EXTRAS}' into it",
                py.display()
            );
            return py;
        }
        let venv = Path::new(env!("CARGO_TARGET_TMPDIR")).join("py-venv");
        let py = venv.join("bin/python");
        if !has_deps(&py) {
            ok_output(
                Command::new("python3")
                    .args(["-m", "venv"])
                    .arg(&venv)
                    .output()
                    .expect("python3 runs"),
                "python3 -m venv",
            );
            ok_output(
                Command::new(&py)
                    .args(["-m", "pip", "install", "--quiet"])
                    .arg(format!("{}{EXTRAS}", repo.join("python").display()))
                    .output()
                    .expect("pip runs"),
                "pip install ./python[plot,dev,mcap,zenoh] (needs PyPI)",
            );
        }
        py
    })
}

/// A directory of a test's own (emptied) and in it `config/sim.toml` as shipped with its
/// namespace set to `ns` and `extra` replaced: every replacement must hit, so a change of the
/// shipped file cannot silently bypass a test.
pub fn sim_config(ns: &str, extra: &[(&str, String)]) -> (PathBuf, PathBuf) {
    let dir = std::env::temp_dir().join(format!("qs-{ns}"));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("test dir");
    let mut text = include_str!("../../config/sim.toml").to_string();
    let namespace = ("namespace = \"sim\"", format!("namespace = \"{ns}\""));
    for (from, to) in
        std::iter::once((namespace.0, &namespace.1)).chain(extra.iter().map(|(f, t)| (*f, t)))
    {
        assert!(
            text.contains(from),
            "config/sim.toml no longer has {from:?}"
        );
        text = text.replace(from, to);
    }
    let config = dir.join("config.toml");
    std::fs::write(&config, text).expect("config");
    (dir, config)
}

/// `up` left nothing of namespace `ns` in /dev/shm: its summary says so and none is there
/// (the caller's client node dropped before `up` stopped).
pub fn assert_up_left_the_namespace_clean(
    summary: &serde_json::Value,
    ns: &quadstate_bus::Namespace,
) {
    assert_eq!(summary["leftover_shm_files"], 0, "{summary}");
    assert!(
        quadstate_bus::shm_files(ns).is_empty(),
        "{:?}",
        quadstate_bus::shm_files(ns)
    );
}
