//! `quadstate up`: launch, supervise and score the process set.

use std::collections::VecDeque;
use std::os::unix::process::CommandExt;
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::time::Duration;

use hdrhistogram::Histogram;
use quadstate_bus::{topics, Bus, Namespace};
use quadstate_messages::{estimate_flags, health_flags, Health, Role, SimTruth};
use quadstate_rt::monitor::{new_histogram, Percentiles};
use quadstate_rt::{exit_code, monotonic_now_ns, Shutdown};

#[derive(clap::Args, Debug, Clone)]
pub struct UpArgs {
    /// Configuration file.
    #[arg(long, default_value = "config/sim.toml")]
    pub config: PathBuf,
    /// Stop after this many seconds (default: run until Ctrl-C / SIGTERM).
    #[arg(long)]
    pub duration: Option<f64>,
    /// Write the summary as JSON to this file.
    #[arg(long)]
    pub summary: Option<PathBuf>,
    /// Restart a child that died or hung (instead of stopping the set and exiting 1).
    #[arg(long)]
    pub restart: bool,
    /// A child whose `health/<role>` has been silent this long is hung, ms.
    #[arg(long, default_value_t = 1000.0)]
    pub hang_after_ms: f64,
    /// Record every topic to MCAP files in this directory (`quadstate-record`, started
    /// before the others so the recording holds every sample the estimator takes).
    #[arg(long)]
    pub record: Option<PathBuf>,
    /// Run the live view too (`quadstate-view`: a Foxglove WebSocket server on `view.listen`).
    #[arg(long)]
    pub view: bool,
    /// Run the Zenoh bridge too (`[bridge]` of the config): the `quadstate-bridge` binary
    /// beside this one (`cargo build --release -p quadstate-proc-bridge`).
    #[arg(long)]
    pub bridge: bool,
    /// Run a named scenario of `quadstate sim --scenario` live: its configuration over the
    /// file's (a scenario without motion capture runs no receiver), for its own length
    /// unless `--duration` says otherwise. `four-strides-fall` and `bench-10min` are offline
    /// only.
    #[arg(long)]
    pub scenario: Option<String>,
}

impl Default for UpArgs {
    fn default() -> Self {
        Self {
            config: PathBuf::from("config/sim.toml"),
            duration: None,
            summary: None,
            restart: false,
            hang_after_ms: 1000.0,
            record: None,
            view: false,
            bridge: false,
            scenario: None,
        }
    }
}

/// A child that has not reported its health this long after its start is hung, ns (the
/// units' TimeoutStartSec).
const START_TIMEOUT_NS: u64 = 15_000_000_000;
/// `--restart` waits this long before starting a child again (the units' RestartSec), ns.
const RESTART_DELAY_NS: u64 = 200_000_000;
/// … and gives up (the run fails) after this many restarts of one role within
/// RESTART_WINDOW_NS (the units' StartLimitBurst in StartLimitIntervalSec).
const RESTART_BURST: usize = 20;
const RESTART_WINDOW_NS: u64 = 30_000_000_000;

struct Proc {
    role: Role,
    child: Child,
    exit: Option<std::process::ExitStatus>,
    /// When it was (re)started and when its health last arrived, ns.
    started_ns: u64,
    last_health_ns: Option<u64>,
    restarts: u64,
    hangs: u64,
    /// When it died or was killed for a hang and is to be started again (`--restart`).
    restart_at_ns: Option<u64>,
    /// Start times of its recent restarts.
    recent_restarts: VecDeque<u64>,
}

/// Running sums of squared errors.
#[derive(Default, Clone, Copy)]
struct Rms {
    sum_sq: f64,
    n: u64,
}

impl Rms {
    fn add(&mut self, e: f64) {
        self.sum_sq += e * e;
        self.n += 1;
    }
    fn value(&self) -> f64 {
        if self.n == 0 {
            f64::NAN
        } else {
            (self.sum_sq / self.n as f64).sqrt()
        }
    }
}

/// Pitch error (rad) of an estimate against the truth: the component about body y of the
/// rotation from the true to the estimated attitude (no Euler-angle wrap at ±90°).
fn pitch_error_rad(estimate: [f64; 4], truth: [f64; 4]) -> f64 {
    use quadstate_sim::rotation::from_wxyz;
    (from_wxyz(truth).inverse() * from_wxyz(estimate))
        .scaled_axis()
        .y
}

/// The bridge's own binary, `quadstate-bridge` beside this executable (a link back to this
/// multi-call binary, from an older install, is not it).
pub fn bridge_exe() -> Result<std::path::PathBuf, String> {
    let me = std::env::current_exe().map_err(|e| format!("finding this executable: {e}"))?;
    let exe = me.with_file_name("quadstate-bridge");
    let hint = "build it with `cargo build --release -p quadstate-proc-bridge` (on the robot, \
                then `quadstate install` again)";
    match (std::fs::canonicalize(&exe), std::fs::canonicalize(&me)) {
        (Ok(b), Ok(m)) if b != m && b.is_file() => Ok(exe),
        (Ok(_), Ok(_)) => Err(format!(
            "{} is this binary, not the Zenoh bridge's own: {hint}",
            exe.display()
        )),
        _ => Err(format!(
            "the Zenoh bridge is its own binary, and {} is not there: {hint}",
            exe.display()
        )),
    }
}

fn spawn(role: Role, args: &UpArgs) -> std::io::Result<Child> {
    let exe = if role == Role::Bridge {
        bridge_exe().map_err(std::io::Error::other)?
    } else {
        std::env::current_exe()?
    };
    // SAFETY: getpid is async-signal-safe; called before the fork.
    let parent = unsafe { libc::getpid() };
    let mut cmd = Command::new(exe);
    cmd.arg0(format!("quadstate-{}", role.name()))
        .arg("--config")
        .arg(&args.config)
        .stdin(Stdio::null());
    if let (Role::Record, Some(dir)) = (role, &args.record) {
        cmd.arg("--out").arg(dir);
    }
    // SAFETY: only async-signal-safe calls between fork and exec.
    unsafe {
        cmd.pre_exec(move || {
            // The child dies with `up`, however `up` dies: SIGKILL, which a hung child cannot
            // ignore (the next `up` removes what it leaves in the namespace).
            if libc::prctl(
                libc::PR_SET_PDEATHSIG,
                libc::SIGKILL as libc::c_ulong,
                0,
                0,
                0,
            ) != 0
            {
                return Err(std::io::Error::last_os_error());
            }
            // `up` died before the prctl took effect: nobody is left to signal us.
            if libc::getppid() != parent {
                return Err(std::io::Error::other(
                    "quadstate up died while starting this role",
                ));
            }
            Ok(())
        });
    }
    cmd.spawn()
}

/// The scheduling of a child's main thread as the kernel reports it: "fifo 60", "other".
fn scheduling_of(pid: u32) -> String {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).unwrap_or_default();
    let after = stat.rsplit_once(')').map_or("", |(_, r)| r);
    let fields: Vec<&str> = after.split_whitespace().collect();
    // Fields 40 and 41 of stat(5): rt_priority, policy (indices after the name).
    let prio = fields.get(37).and_then(|v| v.parse::<i32>().ok());
    let policy = fields.get(38).and_then(|v| v.parse::<i32>().ok());
    let cpus = std::fs::read_to_string(format!("/proc/{pid}/status"))
        .unwrap_or_default()
        .lines()
        .find_map(|l| {
            l.strip_prefix("Cpus_allowed_list:")
                .map(|v| v.trim().to_string())
        })
        .unwrap_or_default();
    match (policy, prio) {
        (Some(libc::SCHED_FIFO), Some(p)) => format!("fifo {p}, cores {cpus}"),
        (Some(libc::SCHED_RR), Some(p)) => format!("rr {p}, cores {cpus}"),
        (Some(_), _) => format!("other, cores {cpus}"),
        _ => "unknown".into(),
    }
}

fn signal(child: &Child, sig: i32) {
    // SAFETY: plain kill(2) on our own child's pid.
    unsafe { libc::kill(child.id() as libc::pid_t, sig) };
}

fn json_percentiles_us(p: &Percentiles) -> serde_json::Value {
    serde_json::json!({
        "p50": p.p50 as f64 / 1e3, "p99": p.p99 as f64 / 1e3,
        "p999": p.p999 as f64 / 1e3, "max": p.max as f64 / 1e3, "count": p.count,
    })
}

pub fn run(args: &UpArgs) -> i32 {
    quadstate_bus::quiet_iceoryx2_logs();
    let config = match quadstate_config::Config::load(&args.config) {
        Ok(c) => c,
        Err(e) => {
            eprintln!("quadstate up: {e}");
            return exit_code::CONFIG;
        }
    };
    if let Some(name) = &args.scenario {
        return match scenario_config(name, &config) {
            Ok((config, duration_s)) => run_scenario(args, &config, duration_s),
            Err(problem) => {
                eprintln!("quadstate up: --scenario {name:?}: {problem}");
                exit_code::CONFIG
            }
        };
    }
    if let Some(d) = args.duration {
        if !(d.is_finite() && d > 0.0) {
            eprintln!("quadstate up: --duration must be a positive number of seconds, got {d}");
            return exit_code::CONFIG;
        }
    }
    if args.bridge {
        if let Err(e) = bridge_exe() {
            eprintln!("quadstate up: --bridge: {e}");
            return exit_code::CONFIG;
        }
    }
    let Ok(ns) = config.bus.namespace() else {
        eprintln!("quadstate up: invalid namespace");
        return exit_code::CONFIG;
    };
    // The supervisor is no real-time process: off the estimator's core, like every helper
    // (its children start from this affinity and set their own).
    if config.estimator.exclusive_core {
        let _ = quadstate_rt::avoid_core(config.estimator.core);
    }
    let shutdown = match Shutdown::install() {
        Ok(s) => s,
        Err(e) => {
            eprintln!("quadstate up: cannot install signal handlers: {e}");
            return exit_code::BUS;
        }
    };
    // A namespace where a role's node is alive belongs to another running set. Other nodes
    // (a Python client, a test's subscriber) may be there before the set, and stay.
    let role_nodes: Vec<String> = quadstate_bus::alive_nodes(&ns)
        .unwrap_or_default()
        .into_iter()
        .filter(|n| {
            n.strip_prefix("quadstate-")
                .and_then(Role::from_name)
                .is_some()
        })
        .collect();
    if !role_nodes.is_empty() {
        eprintln!(
            "quadstate up: namespace {:?} already has live role nodes ({}); is another set running?",
            ns.as_str(),
            role_nodes.join(", ")
        );
        return exit_code::BUS;
    }
    let _ = quadstate_bus::remove_namespace_leftovers(&ns);
    supervise(args, &config, &ns, &shutdown)
}

/// The configuration of the live scenario `name` over `base`, and its length.
fn scenario_config(
    name: &str,
    base: &quadstate_config::Config,
) -> Result<(quadstate_config::Config, f64), String> {
    use quadstate_scenario::Scenario;
    let Some(scenario) = Scenario::from_name(name) else {
        let known: Vec<&str> = Scenario::ALL.iter().map(|s| s.name()).collect();
        return Err(format!("no such scenario; known: {known:?}"));
    };
    match scenario {
        Scenario::FourStridesFall => return Err("offline only (its controller stops by itself): run `quadstate sim --scenario four-strides-fall`".into()),
        Scenario::Bench10Min => return Err("offline only (the live plant cannot be held still): run `quadstate sim --scenario bench-10min`".into()),
        _ => {}
    }
    let mut config = scenario.configure(base);
    // The scenario's robot is the simulated one: every source from it.
    config.imu.source = quadstate_config::ImuSource::Sim;
    config.gait.legs_source = quadstate_config::LegsSource::Sim;
    config.mocap.source = if scenario.has_mocap() {
        quadstate_config::MocapSource::Sim
    } else {
        // Nothing publishes `mocap`: the estimator runs on the IMU and the legs.
        quadstate_config::MocapSource::External
    };
    Ok((config, scenario.duration_s()))
}

/// `up --scenario`: the set on the scenario's configuration, written beside the namespace's
/// other files for the children to load, and removed afterwards.
fn run_scenario(args: &UpArgs, config: &quadstate_config::Config, duration_s: f64) -> i32 {
    let text = match toml::to_string(config) {
        Ok(t) => t,
        Err(e) => {
            eprintln!("quadstate up: cannot write the scenario's configuration: {e}");
            return exit_code::CONFIG;
        }
    };
    let path = std::env::temp_dir().join(format!(
        "quadstate-up-{}-{}.toml",
        config.bus.namespace,
        std::process::id()
    ));
    if let Err(e) = std::fs::write(&path, text) {
        eprintln!("quadstate up: cannot write {}: {e}", path.display());
        return exit_code::CONFIG;
    }
    let scenario_args = UpArgs {
        config: path.clone(),
        duration: args.duration.or(Some(duration_s)),
        scenario: None,
        summary: args.summary.clone(),
        record: args.record.clone(),
        ..*args
    };
    let code = run(&scenario_args);
    let _ = std::fs::remove_file(&path);
    code
}

fn supervise(
    args: &UpArgs,
    config: &quadstate_config::Config,
    ns: &Namespace,
    shutdown: &Shutdown,
) -> i32 {
    let mut procs: Vec<Proc> = Vec::new();
    // The simulated robot runs only when some input comes from it.
    let needs_sim = config.imu.source == quadstate_config::ImuSource::Sim
        || config.mocap.source == quadstate_config::MocapSource::Sim
        || config.gait.legs_source == quadstate_config::LegsSource::Sim;
    // The recorder first, so that it has subscribed before any sample it should hold is sent.
    let recorder_first = args.record.is_some().then_some(Role::Record);
    for role in recorder_first
        .into_iter()
        .chain([
            Role::Sim,
            Role::Imu,
            Role::Mocap,
            Role::Estimator,
            Role::Gait,
        ])
        .chain(args.view.then_some(Role::View))
        .chain(args.bridge.then_some(Role::Bridge))
    {
        if role == Role::Sim && !needs_sim {
            continue;
        }
        // Another program publishes `mocap`: there is no receiver to run.
        if role == Role::Mocap && config.mocap.source == quadstate_config::MocapSource::External {
            continue;
        }
        match spawn(role, args) {
            Ok(child) => procs.push(Proc {
                role,
                child,
                exit: None,
                started_ns: monotonic_now_ns(),
                last_health_ns: None,
                restarts: 0,
                hangs: 0,
                restart_at_ns: None,
                recent_restarts: VecDeque::new(),
            }),
            Err(e) => {
                eprintln!("quadstate up: cannot start quadstate-{}: {e}", role.name());
                stop_all(&mut procs);
                return exit_code::BUS;
            }
        }
        if role == Role::Record {
            if let Err(e) = wait_for_health(ns, Role::Record, &mut procs, shutdown) {
                eprintln!("quadstate up: {e}");
                stop_all(&mut procs);
                return exit_code::BUS;
            }
        }
    }
    let mut failed = false;
    let summary = match observe(args, config, ns, shutdown, &mut procs, &mut failed) {
        Ok(s) => s,
        Err(e) => {
            eprintln!("quadstate up: {e}");
            failed = true;
            serde_json::json!({})
        }
    };
    let alive_at_end = procs
        .iter_mut()
        .map(|p| p.exit.is_none() && matches!(p.child.try_wait(), Ok(None)))
        .filter(|alive| *alive)
        .count();
    stop_all(&mut procs);
    let leftover_processes = procs
        .iter_mut()
        .map(|p| matches!(p.child.try_wait(), Ok(None)))
        .filter(|alive| *alive)
        .count();
    // Once every node is gone, remove what iceoryx2 leaves behind in /dev/shm.
    let mut removed = 0;
    for _ in 0..50 {
        match quadstate_bus::remove_namespace_leftovers(ns) {
            Ok(n) => {
                removed = n;
                break;
            }
            Err(_) => std::thread::sleep(Duration::from_millis(20)),
        }
    }
    let leftover_shm = quadstate_bus::shm_files(ns).len();
    let mut summary = summary;
    if let Some(obj) = summary.as_object_mut() {
        obj.insert("processes_alive_at_end".into(), alive_at_end.into());
        obj.insert("processes".into(), procs.len().into());
        obj.insert("leftover_processes".into(), leftover_processes.into());
        obj.insert("leftover_shm_files".into(), leftover_shm.into());
        obj.insert("shm_files_removed_at_exit".into(), removed.into());
        let exits: serde_json::Map<String, serde_json::Value> = procs
            .iter()
            .map(|p| {
                (
                    p.role.name().to_string(),
                    p.exit
                        .map_or("running".to_string(), |s| s.to_string())
                        .into(),
                )
            })
            .collect();
        obj.insert("exit_status".into(), exits.into());
    }
    print_summary(&summary);
    if let Some(path) = &args.summary {
        let text = serde_json::to_string_pretty(&summary).unwrap_or_default();
        if let Err(e) = std::fs::write(path, text) {
            eprintln!("quadstate up: cannot write {}: {e}", path.display());
            failed = true;
        }
    }
    if failed {
        1
    } else {
        exit_code::OK
    }
}

/// Waits until `role` (the last started) reports its health: its ports are open.
fn wait_for_health(
    ns: &Namespace,
    role: Role,
    procs: &mut [Proc],
    shutdown: &Shutdown,
) -> Result<(), String> {
    let bus = Bus::open(ns, "quadstate-up-start").map_err(|e| e.to_string())?;
    let sub = bus
        .subscriber(topics::health(role))
        .map_err(|e| e.to_string())?;
    let deadline = monotonic_now_ns() + START_TIMEOUT_NS;
    loop {
        if let Ok(Some(_)) = sub.receive() {
            return Ok(());
        }
        if let Some(p) = procs.iter_mut().find(|p| p.role == role) {
            if let Ok(Some(status)) = p.child.try_wait() {
                p.exit = Some(status);
                return Err(format!(
                    "quadstate-{} ended at start: {status}",
                    role.name()
                ));
            }
        }
        if shutdown.requested() {
            return Err("stopped while starting".into());
        }
        if monotonic_now_ns() > deadline {
            return Err(format!(
                "quadstate-{} did not report its health within {} s",
                role.name(),
                START_TIMEOUT_NS / 1_000_000_000
            ));
        }
        std::thread::sleep(Duration::from_millis(5));
    }
}

fn stop_all(procs: &mut [Proc]) {
    for p in procs.iter_mut() {
        // Not one already reaped (its pid may be another process's by now).
        if p.exit.is_none() && matches!(p.child.try_wait(), Ok(None)) {
            signal(&p.child, libc::SIGTERM);
        }
    }
    let deadline = monotonic_now_ns() + 3_000_000_000;
    while monotonic_now_ns() < deadline
        && procs
            .iter_mut()
            .any(|p| matches!(p.child.try_wait(), Ok(None)))
    {
        std::thread::sleep(Duration::from_millis(10));
    }
    for p in procs.iter_mut() {
        if matches!(p.child.try_wait(), Ok(None)) {
            eprintln!(
                "quadstate up: quadstate-{} ignored SIGTERM; killing it",
                p.role.name()
            );
            let _ = p.child.kill();
        }
        if let Ok(status) = p.child.wait() {
            p.exit.get_or_insert(status);
        }
    }
}

/// A float to `digits` decimals, or "–" when the run did not measure it.
fn num(v: &serde_json::Value, digits: usize) -> String {
    match v.as_f64() {
        Some(x) if x.is_finite() => format!("{x:.digits$}"),
        _ => "–".to_string(),
    }
}

/// The human summary: figures to the digits that mean something, with their units, and how
/// the run ended. (`--summary FILE` has every figure at full precision.)
fn print_summary(s: &serde_json::Value) {
    println!("\n── quadstate up: summary ──────────────────────────────");
    let g = |k: &str| s.get(k).cloned().unwrap_or(serde_json::Value::Null);
    let row = |label: &str, value: String| println!("{label:<34} {value}");
    let pct = |k: &str| {
        let v = g(k);
        format!(
            "p50 {}  p99 {}  p99.9 {}  max {} µs",
            num(&v["p50"], 1),
            num(&v["p99"], 1),
            num(&v["p999"], 1),
            num(&v["max"], 1)
        )
    };
    row(
        "ended",
        g("ended")["detail"].as_str().unwrap_or("–").to_string(),
    );
    row("run", format!("{} s", num(&g("duration_s"), 1)));
    let missed = g("estimates_missed_by_monitor").as_u64().unwrap_or(0);
    row(
        "estimates",
        format!(
            "{} /s{}",
            num(&g("estimates_per_s"), 1),
            if missed > 0 {
                format!(" ({missed} not seen by this monitor, counted by their sequence numbers)")
            } else {
                String::new()
            }
        ),
    );
    row("end-to-end latency", pct("e2e_latency_us"));
    row("estimate age at use", pct("estimate_age_at_use_us"));
    row(
        "reader send → estimator send",
        pct("reader_to_published_us"),
    );
    let floor = g("timer_floor_us");
    row(
        "timer floor, 1 kHz wake-up",
        format!(
            "p50 {}  p99 {}  max {} µs, {} wake-ups over 1 ms late",
            num(&floor["p50"], 1),
            num(&floor["p99"], 1),
            num(&floor["max"], 1),
            floor["over_1ms"].as_u64().unwrap_or(0)
        ),
    );
    row(
        "deadline misses, budget overruns",
        format!("{}, {}", g("deadline_misses"), g("compute_budget_overruns")),
    );
    row(
        "inputs the estimator refused",
        g("rejected_inputs").to_string(),
    );
    row(
        "pitch RMSE",
        format!(
            "{}° estimator, {}° gyro integration",
            num(&g("pitch_rmse_deg"), 4),
            num(&g("baseline_pitch_rmse_deg"), 3)
        ),
    );
    row(
        "CoM height RMSE",
        format!("{} mm estimator", num(&g("height_rmse_mm"), 3)),
    );
    row(
        "gait",
        format!(
            "{} strides, {} safe entries, {} falls",
            g("strides"),
            g("gait_safe_entries"),
            g("falls")
        ),
    );
    let restarts: u64 = g("restarts")
        .as_object()
        .map_or(0, |m| m.values().filter_map(|v| v.as_u64()).sum());
    let hangs: u64 = g("hangs")
        .as_object()
        .map_or(0, |m| m.values().filter_map(|v| v.as_u64()).sum());
    row("restarts, hangs", format!("{restarts}, {hangs}"));
    let rec = g("record");
    if rec.is_object() {
        row(
            "recorder",
            format!(
                "{} samples written in {} files; lost {} in gaps, {} dropped, {} unwritten{}",
                rec["written"],
                rec["files"],
                rec["lost_in_gaps"],
                rec["queue_drops"],
                rec["unwritten"],
                if rec["io_fault"] == true {
                    ", I/O FAULT"
                } else {
                    ""
                }
            ),
        );
    }
    row(
        "processes running at the end",
        format!(
            "{} of {} (then stopped); {} left over, {} /dev/shm files left over",
            g("processes_alive_at_end"),
            g("processes"),
            g("leftover_processes"),
            g("leftover_shm_files")
        ),
    );
}

fn observe(
    args: &UpArgs,
    config: &quadstate_config::Config,
    ns: &Namespace,
    shutdown: &Shutdown,
    procs: &mut [Proc],
    failed: &mut bool,
) -> Result<serde_json::Value, String> {
    let bus = Bus::open(ns, "quadstate-up").map_err(|e| e.to_string())?;
    let est_sub = bus
        .subscriber(topics::ESTIMATE)
        .map_err(|e| e.to_string())?;
    let truth_sub = bus
        .subscriber(topics::SIM_TRUTH)
        .map_err(|e| e.to_string())?;
    let imu_sub = bus.subscriber(topics::IMU).map_err(|e| e.to_string())?;
    let mocap_sub = bus.subscriber(topics::MOCAP).map_err(|e| e.to_string())?;
    let legs_sub = bus.subscriber(topics::LEGS).map_err(|e| e.to_string())?;
    let cmd_sub = bus.subscriber(topics::COMMAND).map_err(|e| e.to_string())?;
    let health_subs: Vec<_> = Role::ALL
        .iter()
        .map(|r| {
            bus.subscriber(topics::health(*r))
                .map_err(|e| e.to_string())
        })
        .collect::<Result<_, _>>()?;
    let start = monotonic_now_ns();
    // The machine's timer floor beside the set, in the same run: a 1 kHz absolute timer
    // thread of this process (off the estimator's core, like `up`), its wake-up lateness.
    let floor_stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let floor = {
        let stop = std::sync::Arc::clone(&floor_stop);
        std::thread::Builder::new()
            .name("timer-floor".into())
            .spawn(move || {
                let _ = quadstate_rt::set_timer_slack_ns(1);
                let mut h: Histogram<u64> = quadstate_rt::monitor::new_latency_histogram();
                let mut deadline = monotonic_now_ns() + 1_000_000;
                while !stop.load(std::sync::atomic::Ordering::Relaxed) {
                    quadstate_rt::sleep_until_ns(deadline);
                    let now = monotonic_now_ns();
                    h.saturating_record(now.saturating_sub(deadline).max(1));
                    deadline += 1_000_000;
                    // Never a burst after a stall: the lateness of the stall is recorded once.
                    if deadline < now {
                        deadline = now + 1_000_000;
                    }
                }
                h
            })
            .ok()
    };
    let end = args.duration.map(|d| start + (d * 1e9) as u64);
    let mut e2e: Histogram<u64> = new_histogram();
    let mut e2e_window: Histogram<u64> = new_histogram();
    // The gait's command sent_ns − the estimate's sent_ns; the reader's send → the estimator's.
    let mut age_at_use: Histogram<u64> = new_histogram();
    let mut age_window: Histogram<u64> = new_histogram();
    let mut reader_to_published: Histogram<u64> = new_histogram();
    const IMU_SENT_SLOTS: u64 = 256;
    let mut imu_sent = [(0u64, 0u64); IMU_SENT_SLOTS as usize];
    let mut truth: VecDeque<SimTruth> = VecDeque::with_capacity(512);
    let (mut pitch, mut height, mut base_pitch) = (Rms::default(), Rms::default(), Rms::default());
    let (mut w_pitch, mut w_height) = (Rms::default(), Rms::default());
    let mut baseline: Option<(nalgebra::UnitQuaternion<f64>, u64)> = None;
    let mut counts = [0u64; 6];
    let mut window_counts = [0u64; 6];
    let mut estimates_valid = 0u64;
    let mut stale_estimates = 0u64;
    let mut falls = 0u64;
    let mut last_estimate: Option<quadstate_messages::StateEstimate> = None;
    let mut last_mocap: Option<quadstate_messages::MocapSample> = None;
    let mut last_health: [Option<Health>; Role::ALL.len()] = [None; Role::ALL.len()];
    let mut next_status = start + 1_000_000_000;
    let mut first_valid_ns: Option<u64> = None;
    // When the first estimate arrived: the rate is measured from there, not from the spawn,
    // so a slow start-up on a busy machine does not read as a slow estimator.
    let mut first_estimate_at_ns: Option<u64> = None;
    // Estimates this monitor did not see (its buffer overflowed while it was descheduled),
    // from the gaps in their sequence numbers: counted in the rate, reported apart.
    let mut last_estimate_seq: Option<u64> = None;
    let mut estimates_missed = 0u64;
    let mut pending_imu: VecDeque<quadstate_messages::ImuSample> = VecDeque::new();
    // What each child's loop runs at, read once it has set itself up.
    let mut scheduling: Option<serde_json::Map<String, serde_json::Value>> = None;
    // Why the run ends, when a child's fate ends it: (kind, what happened).
    let mut ended: Option<(&'static str, String)> = None;
    // Optional roles (recorder, view) that died or hung, left down.
    let mut optional_down: Vec<&'static str> = Vec::new();
    loop {
        std::thread::sleep(Duration::from_millis(5));
        let now = monotonic_now_ns();
        while let Ok(Some(t)) = truth_sub.receive() {
            counts[0] += 1;
            if t.fallen != 0 && truth.back().is_some_and(|p| p.fallen == 0) {
                falls += 1;
            }
            if truth.len() == 512 {
                truth.pop_front();
            }
            truth.push_back(t);
        }
        let find_truth = |stamp: u64, truth: &VecDeque<SimTruth>| {
            truth
                .iter()
                .rev()
                .find(|t| t.header.stamp_ns.abs_diff(stamp) < 600_000)
                .copied()
        };
        while let Ok(Some(s)) = imu_sub.receive() {
            counts[1] += 1;
            imu_sent[(s.header.seq % IMU_SENT_SLOTS) as usize] = (s.header.seq, s.header.sent_ns);
            pending_imu.push_back(s);
        }
        // Plain gyro integration from the truth attitude at the moment the estimator is valid.
        while let Some(s) = pending_imu.front().copied() {
            let Some(t0) = first_valid_ns else {
                pending_imu.pop_front();
                continue;
            };
            if s.header.stamp_ns < t0 {
                pending_imu.pop_front();
                continue;
            }
            let Some(t) = find_truth(s.header.stamp_ns, &truth) else {
                break;
            };
            pending_imu.pop_front();
            match baseline.as_mut() {
                None => {
                    baseline = Some((
                        quadstate_sim::rotation::from_wxyz(t.world_from_body),
                        s.header.stamp_ns,
                    ))
                }
                Some((q, last)) => {
                    let dt = (s.header.stamp_ns - *last) as f64 * 1e-9;
                    *q *= nalgebra::UnitQuaternion::from_scaled_axis(
                        nalgebra::Vector3::from(s.gyro_radps) * dt,
                    );
                    *last = s.header.stamp_ns;
                    base_pitch
                        .add((quadstate_sim::rotation::pitch_of(q) - t.pitch_rad).to_degrees());
                }
            }
        }
        while let Ok(Some(m)) = mocap_sub.receive() {
            counts[2] += 1;
            last_mocap = Some(m);
        }
        while let Ok(Some(_)) = legs_sub.receive() {
            counts[3] += 1;
        }
        while let Ok(Some(k)) = cmd_sub.receive() {
            counts[4] += 1;
            if k.estimate_sent_ns > 0 {
                age_at_use
                    .saturating_record(k.header.sent_ns.saturating_sub(k.estimate_sent_ns).max(1));
                age_window
                    .saturating_record(k.header.sent_ns.saturating_sub(k.estimate_sent_ns).max(1));
            }
        }
        while let Ok(Some(e)) = est_sub.receive() {
            counts[5] += 1;
            if first_estimate_at_ns.is_none() {
                // This first batch arrived within the 5 ms poll before `now`: a bias of at
                // most 5 ms over the run.
                first_estimate_at_ns = Some(now);
            }
            if let Some(prev) = last_estimate_seq {
                // A restarted estimator starts its sequence again: no gap to count then.
                if e.header.seq > prev {
                    estimates_missed += e.header.seq - prev - 1;
                }
            }
            last_estimate_seq = Some(e.header.seq);
            last_estimate = Some(e);
            if e.flags & estimate_flags::IMU_STALE != 0 {
                // A re-publication while the IMU is silent, not a cycle: no latency to score.
                stale_estimates += 1;
                continue;
            }
            let (seq, sent) = imu_sent[(e.imu_seq % IMU_SENT_SLOTS) as usize];
            if seq == e.imu_seq && sent > 0 {
                reader_to_published.saturating_record(e.header.sent_ns.saturating_sub(sent).max(1));
            }
            let lat = e.header.sent_ns.saturating_sub(e.header.stamp_ns).max(1);
            e2e.saturating_record(lat);
            e2e_window.saturating_record(lat);
            if e.flags & estimate_flags::VALID == 0 {
                continue;
            }
            estimates_valid += 1;
            first_valid_ns.get_or_insert(e.header.stamp_ns);
            if let Some(t) = find_truth(e.header.stamp_ns, &truth) {
                let pe = pitch_error_rad(e.world_from_body, t.world_from_body).to_degrees();
                let he = (e.pos_world_m[2] - t.pos_world_m[2]) * 1e3;
                pitch.add(pe);
                height.add(he);
                w_pitch.add(pe);
                w_height.add(he);
            }
        }
        for (i, sub) in health_subs.iter().enumerate() {
            while let Ok(Some(h)) = sub.receive() {
                last_health[i] = Some(h);
                if let Some(p) = procs.iter_mut().find(|p| p.role as usize == i) {
                    p.last_health_ns = Some(now);
                }
            }
        }
        let hang_ns = (args.hang_after_ms * 1e6) as u64;
        for p in procs.iter_mut() {
            if p.exit.is_some() {
                continue;
            }
            // A restart that is due (after the delay, within the limit).
            if let Some(at) = p.restart_at_ns {
                if now < at {
                    continue;
                }
                p.restart_at_ns = None;
                while p
                    .recent_restarts
                    .front()
                    .is_some_and(|t| now.saturating_sub(*t) > RESTART_WINDOW_NS)
                {
                    p.recent_restarts.pop_front();
                }
                if p.recent_restarts.len() >= RESTART_BURST {
                    let detail = format!(
                        "quadstate-{} restarted {RESTART_BURST} times in {} s; giving up",
                        p.role.name(),
                        RESTART_WINDOW_NS / 1_000_000_000
                    );
                    eprintln!("quadstate up: {detail}");
                    ended.get_or_insert(("restart_limit", detail));
                    *failed = true;
                    continue;
                }
                match spawn(p.role, args) {
                    Ok(child) => {
                        p.child = child;
                        p.started_ns = monotonic_now_ns();
                        p.last_health_ns = None;
                        p.restarts += 1;
                        p.recent_restarts.push_back(now);
                    }
                    Err(e) => {
                        let detail = format!("cannot restart quadstate-{}: {e}", p.role.name());
                        eprintln!("quadstate up: {detail}");
                        ended.get_or_insert(("restart_failed", detail));
                        *failed = true;
                    }
                }
                continue;
            }
            let died = match p.child.try_wait() {
                Ok(Some(status)) => {
                    eprintln!(
                        "quadstate up: quadstate-{} died unexpectedly: {status}",
                        p.role.name()
                    );
                    Some(status)
                }
                _ => None,
            };
            // A live process whose health has been silent too long since its last report is
            // hung: its loop no longer runs. One that never reported gets the start-up time
            // a unit gets (TimeoutStartSec).
            let (silent_since, limit) = match p.last_health_ns {
                Some(t) => (t, hang_ns.max(1)),
                None => (p.started_ns, START_TIMEOUT_NS),
            };
            let hung = died.is_none() && now.saturating_sub(silent_since) > limit;
            if hung {
                p.hangs += 1;
                eprintln!(
                    "quadstate up: quadstate-{} hung: no health/{} for {:.0} ms{}",
                    p.role.name(),
                    p.role.name(),
                    now.saturating_sub(silent_since) as f64 / 1e6,
                    if args.restart { "; restarting it" } else { "" }
                );
            }
            if died.is_none() && !hung {
                continue;
            }
            let status = match died {
                Some(s) => Some(s),
                None => {
                    let _ = p.child.kill();
                    p.child.wait().ok()
                }
            };
            // The recorder and the live view serve people, not the robot: one that dies or
            // hangs is reported and left down (or restarted with --restart); the set runs on.
            let optional = matches!(p.role, Role::Record | Role::View | Role::Bridge);
            if optional && !args.restart {
                p.exit = status;
                eprintln!(
                    "quadstate up: quadstate-{} is down; the set runs on without it",
                    p.role.name()
                );
                optional_down.push(p.role.name());
                continue;
            }
            if !args.restart {
                // Reaped: its status is kept, so nothing signals its pid again.
                p.exit = status;
                let how = if hung { "hung" } else { "died" };
                let detail = format!(
                    "quadstate-{} {how} ({}); the set was stopped",
                    p.role.name(),
                    status.map_or("status unknown".to_string(), |s| s.to_string())
                );
                ended.get_or_insert(("child_died", detail));
                *failed = true;
                continue;
            }
            p.restart_at_ns = Some(now + RESTART_DELAY_NS);
        }
        if scheduling.is_none() && now >= start + 2_000_000_000 {
            let m: serde_json::Map<String, serde_json::Value> = procs
                .iter()
                .map(|p| {
                    (
                        p.role.name().to_string(),
                        scheduling_of(p.child.id()).into(),
                    )
                })
                .collect();
            println!(
                "scheduling in force: {}",
                m.iter()
                    .map(|(k, v)| format!("{k} {}", v.as_str().unwrap_or("")))
                    .collect::<Vec<_>>()
                    .join(" | ")
            );
            scheduling = Some(m);
        }
        if now >= next_status {
            next_status += 1_000_000_000;
            let rates: Vec<u64> = counts
                .iter()
                .zip(window_counts.iter())
                .map(|(c, w)| c - w)
                .collect();
            window_counts = counts;
            let w = Percentiles::of(&e2e_window);
            e2e_window.reset();
            let age = Percentiles::of(&age_window);
            age_window.reset();
            let misses = last_health[Role::Estimator as usize].map_or(0, |h| h.deadline_misses);
            let gait = last_health[Role::Gait as usize];
            let safe = gait.is_some_and(|h| h.flags & health_flags::SAFE_MODE != 0);
            println!(
                "t={:>5.1}s truth {:>4}/s imu {:>4}/s mocap {:>3}/s legs {:>4}/s cmd {:>4}/s est {:>4}/s | e2e p50 {:>6.1}µs p99 {:>6.1}µs | age at use p50 {:>5.1}µs | misses {} resets {} gated {} | pitch err {:.3}° height err {:.2}mm | gait {} strides {} safe×{}{}",
                (now - start) as f64 * 1e-9, rates[0], rates[1], rates[2], rates[3], rates[4], rates[5],
                w.p50 as f64 / 1e3, w.p99 as f64 / 1e3, age.p50 as f64 / 1e3, misses,
                last_health[Role::Estimator as usize].map_or(0, |h| h.estimator().resets),
                last_health[Role::Estimator as usize].map_or(0, |h| h.estimator().gate_rejections),
                w_pitch.value(), w_height.value(),
                if safe { "SAFE" } else { "ok" }, gait.map_or(0, |h| h.gait().strides), gait.map_or(0, |h| h.gait().safe_entries),
                if truth.back().is_some_and(|t| t.fallen != 0) { " FALLEN" } else { "" },
            );
            if std::env::var_os("QUADSTATE_UP_DEBUG").is_some() {
                if let (Some(t), Some(e)) = (truth.back(), last_estimate) {
                    eprintln!(
                        "  debug: truth z {:.3} pitch {:.1}° fallen {} | estimate z {:.3} flags {:#x} | mocap z {:.3}",
                        t.pos_world_m[2], t.pitch_rad.to_degrees(), t.fallen, e.pos_world_m[2], e.flags,
                        last_mocap.map_or(f64::NAN, |m| m.pos_world_m[2]),
                    );
                }
            }
            w_pitch = Rms::default();
            w_height = Rms::default();
        }
        if *failed || shutdown.requested() || end.is_some_and(|e| now >= e) {
            break;
        }
    }
    let ended = ended.unwrap_or_else(|| match shutdown.signal() {
        Some(libc::SIGINT) => ("signal", "stopped by SIGINT (Ctrl-C)".to_string()),
        Some(libc::SIGTERM) => ("signal", "stopped by SIGTERM".to_string()),
        Some(sig) => ("signal", format!("stopped by signal {sig}")),
        None if shutdown.requested() => ("signal", "stopped on request".to_string()),
        None => (
            "duration",
            format!("ran its --duration of {} s", args.duration.unwrap_or(0.0)),
        ),
    });
    let end_ns = monotonic_now_ns();
    let elapsed_s = (end_ns - start) as f64 * 1e-9;
    let est_health = last_health[Role::Estimator as usize];
    let gait = last_health[Role::Gait as usize];
    let valid_span_s = first_valid_ns.map_or(0.0, |t| {
        (monotonic_now_ns().saturating_sub(t)) as f64 * 1e-9
    });
    let _ = config;
    let timer_floor = {
        let h = floor.and_then(|t| {
            floor_stop.store(true, std::sync::atomic::Ordering::Relaxed);
            t.join().ok()
        });
        h.map_or(serde_json::Value::Null, |h| {
            let mut v = json_percentiles_us(&Percentiles::of(&h));
            if let Some(o) = v.as_object_mut() {
                o.insert(
                    "over_1ms".into(),
                    serde_json::json!(h.count_between(1_000_001, u64::MAX)),
                );
            }
            v
        })
    };
    Ok(serde_json::json!({
        "ended": { "reason": ended.0, "detail": ended.1 },
        "optional_roles_down": optional_down,
        "duration_s": elapsed_s,
        "estimates_per_s": first_estimate_at_ns.map_or(0.0, |t0| {
            let span_s = (end_ns.saturating_sub(t0)) as f64 * 1e-9;
            (counts[5] + estimates_missed - stale_estimates) as f64 / span_s.max(1e-3)
        }),
        "estimates_missed_by_monitor": estimates_missed,
        "imu_stale_estimates": stale_estimates,
        "valid_estimates_per_s": if valid_span_s > 0.0 { estimates_valid as f64 / valid_span_s } else { 0.0 },
        "topic_rates_per_s": {
            "sim_truth": counts[0] as f64 / elapsed_s, "imu": counts[1] as f64 / elapsed_s,
            "mocap": counts[2] as f64 / elapsed_s, "legs": counts[3] as f64 / elapsed_s,
            "command": counts[4] as f64 / elapsed_s, "estimate": counts[5] as f64 / elapsed_s,
        },
        "e2e_latency_us": json_percentiles_us(&Percentiles::of(&e2e)),
        "estimate_age_at_use_us": json_percentiles_us(&Percentiles::of(&age_at_use)),
        "reader_to_published_us": json_percentiles_us(&Percentiles::of(&reader_to_published)),
        "gait_cycle": config.gait.cycle,
        "scheduling_in_force": scheduling.unwrap_or_default(),
        "timer_floor_us": timer_floor,
        "hangs": procs.iter().map(|p| (p.role.name().to_string(), serde_json::json!(p.hangs))).collect::<serde_json::Map<_, _>>(),
        "restarts": procs.iter().map(|p| (p.role.name().to_string(), serde_json::json!(p.restarts))).collect::<serde_json::Map<_, _>>(),
        "deadline_misses": est_health.map_or(0, |h| h.deadline_misses),
        "compute_budget_overruns": est_health.map_or(0, |h| h.overruns),
        "rejected_inputs": est_health.map_or(0, |h| h.rejected_inputs),
        "pitch_rmse_deg": pitch.value(),
        "height_rmse_mm": height.value(),
        "baseline_pitch_rmse_deg": base_pitch.value(),
        "scored_samples": pitch.n,
        "strides": gait.map_or(0, |h| h.gait().strides),
        "gait_safe_entries": gait.map_or(0, |h| h.gait().safe_entries),
        "falls": falls,
        "estimator_wait": config.estimator.wait,
        "record": last_health[Role::Record as usize].map_or(serde_json::Value::Null, |h| {
            let c = h.record();
            serde_json::json!({
                "written": h.published, "files": c.files, "lost_in_gaps": c.lost_in_gaps,
                "queue_drops": c.queue_drops, "unwritten": c.unwritten, "io_errors": c.io_errors,
                "io_fault": h.flags & health_flags::IO_FAULT != 0,
            })
        }),
        "scenario": config.scenario.name,
        "gait_pattern": config.gait.controller.pattern,
    }))
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    fn shipped() -> quadstate_config::Config {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("config/sim.toml");
        quadstate_config::Config::load(&path).unwrap()
    }

    #[test]
    fn every_live_scenario_writes_a_configuration_the_children_load_back_unchanged() {
        let base = shipped();
        for scenario in quadstate_scenario::Scenario::ALL {
            let name = scenario.name();
            let Ok((config, _)) = scenario_config(name, &base) else {
                assert!(
                    matches!(
                        scenario,
                        quadstate_scenario::Scenario::FourStridesFall
                            | quadstate_scenario::Scenario::Bench10Min
                    ),
                    "{name} refused"
                );
                continue;
            };
            let text = toml::to_string(&config).unwrap();
            let back =
                quadstate_config::Config::parse(&text, std::path::Path::new("scenario.toml"))
                    .unwrap_or_else(|e| panic!("{name}: {e}"));
            assert_eq!(back, config, "{name}");
        }
        for offline in ["four-strides-fall", "bench-10min"] {
            let refused = scenario_config(offline, &base).unwrap_err();
            assert!(refused.starts_with("offline only"), "{offline}: {refused}");
        }
        let (pronk, _) = scenario_config("pronk-60s", &base).unwrap();
        assert_eq!(
            pronk.gait.controller.pattern,
            quadstate_gait::GaitPattern::Pronk
        );
        assert_eq!(
            base.gait.controller.pattern,
            quadstate_gait::GaitPattern::Bound
        );
    }
}
