//! End to end with the real processes: `quadstate up` in a namespace of its own, and a probe
//! in this process that busy-polls `imu`, `estimate` and `command`.
//!
//! Three figures per run, all CLOCK_MONOTONIC differences across processes:
//! - `stamp_to_received`: estimate received by the probe − the IMU sample's `stamp_ns` (its
//!   time of validity; with the sim source that includes the simulator's timer wake-up and
//!   the sim → IMU-reader event hop, i.e. the sensor's acquisition path);
//! - `reader_to_received`: estimate received − the IMU reader's `sent_ns` of that sample (the
//!   part the bus and the estimator own: hop, wake-up, compute, hop, and the probe's own
//!   wake-up on its shared core);
//! - `reader_to_published`: the estimate's `sent_ns` − the reader's `sent_ns` (the same
//!   without the last hop and the probe);
//! - `age_at_use`: the gait controller's `command.sent_ns − estimate_sent_ns` (how long the
//!   estimate waited for the controller: its age when used);
//! - `stamp_to_command`: `command.sent_ns − estimate_stamp_ns` (the state's age from the IMU
//!   sample's time of validity to the command that acts on it).
//!
//! The probe runs pinned to `probe_core` and yields between empty polls (the other processes
//! share that core). Recording starts `warmup` after the first valid estimate. The probe's
//! ports and node are gone before `up` is stopped (SIGTERM), and the namespace's files are
//! removed afterwards.

use core::time::Duration;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use hdrhistogram::Histogram;
use quadstate_bus::{topics, Bus, Namespace};
use quadstate_messages::estimate_flags;
use quadstate_rt::monitor::new_histogram;
use quadstate_rt::monotonic_now_ns;

#[derive(Debug, Clone)]
pub struct E2eConfig {
    /// The `quadstate` executable (it runs `up` and the roles).
    pub exe: PathBuf,
    /// The process-set configuration to start from (namespace and wait mode are replaced).
    pub base_config: PathBuf,
    /// Where the run's config, `up` log and summary go.
    pub work_dir: PathBuf,
    pub namespace: String,
    /// `estimator.wait`: "spin", "event" or "phase".
    pub wait: &'static str,
    /// Spin a CPU hog pinned to this core during the run.
    pub hog_core: Option<usize>,
    pub probe_core: usize,
    pub warmup: Duration,
    pub measure: Duration,
    /// More arguments of `up` (`--record DIR`, `--bridge`: the optional roles).
    pub up_args: Vec<std::ffi::OsString>,
    /// Keys of the run's config replaced after the namespace and wait mode: (table, key,
    /// value), e.g. `("mocap", "source", "udp")`.
    pub overrides: Vec<(String, String, toml::Value)>,
}

#[derive(Debug)]
pub struct E2eResult {
    pub stamp_to_received_ns: Histogram<u64>,
    pub reader_to_received_ns: Histogram<u64>,
    /// The estimator's `sent_ns` − the IMU reader's `sent_ns`: hop + wake-up + compute,
    /// without the probe's own wake-up.
    pub reader_to_published_ns: Histogram<u64>,
    pub age_at_use_ns: Histogram<u64>,
    pub stamp_to_command_ns: Histogram<u64>,
    /// Estimates seen while recording, and how many were valid.
    pub estimates_seen: u64,
    /// `up`'s summary JSON (rates, its own latency figures, misses), when it wrote one.
    pub up_summary: Option<serde_json::Value>,
}

#[derive(Debug, thiserror::Error)]
pub enum E2eError {
    #[error("e2e config {path}: {detail}")]
    Config { path: PathBuf, detail: String },
    #[error("starting `{exe} up`: {detail}")]
    Spawn { exe: PathBuf, detail: String },
    #[error("e2e probe: {0}")]
    Probe(String),
    #[error("no valid estimate within {0:?} of starting the process set (see {1})")]
    NoEstimate(Duration, PathBuf),
    #[error("`quadstate up` ended with {status} (see {log})")]
    UpFailed { status: String, log: PathBuf },
}

/// The config file of a run: `base_config` with the namespace, the wait mode and the
/// overrides replaced.
pub fn config_path(c: &E2eConfig) -> PathBuf {
    c.work_dir.join(format!("{}.toml", c.namespace))
}

/// Writes the run's config: `base_config` with the namespace and wait mode replaced.
fn write_config(c: &E2eConfig) -> Result<PathBuf, E2eError> {
    let err = |detail: String| E2eError::Config {
        path: c.base_config.clone(),
        detail,
    };
    let text = std::fs::read_to_string(&c.base_config).map_err(|e| err(e.to_string()))?;
    let mut doc: toml::Table = text
        .parse()
        .map_err(|e: toml::de::Error| err(e.to_string()))?;
    let table = |doc: &mut toml::Table, key: &str| -> Result<toml::Table, E2eError> {
        match doc.get(key) {
            Some(toml::Value::Table(t)) => Ok(t.clone()),
            None => Ok(toml::Table::new()),
            Some(_) => Err(err(format!("[{key}] is not a table"))),
        }
    };
    let mut bus = table(&mut doc, "bus")?;
    bus.insert("namespace".into(), toml::Value::String(c.namespace.clone()));
    // The bench's probe looks in the default root: the set must too (robot.toml's
    // /run/quadstate is the units' directory, not the bench's).
    bus.insert(
        "root_dir".into(),
        toml::Value::String(quadstate_bus::DEFAULT_ROOT_DIR.into()),
    );
    doc.insert("bus".into(), toml::Value::Table(bus));
    let mut est = table(&mut doc, "estimator")?;
    est.insert("wait".into(), toml::Value::String(c.wait.into()));
    doc.insert("estimator".into(), toml::Value::Table(est));
    for (t, key, value) in &c.overrides {
        let mut section = table(&mut doc, t)?;
        section.insert(key.clone(), value.clone());
        doc.insert(t.clone(), toml::Value::Table(section));
    }
    let path = config_path(c);
    std::fs::write(&path, doc.to_string()).map_err(|e| E2eError::Config {
        path: path.clone(),
        detail: e.to_string(),
    })?;
    Ok(path)
}

fn spin_hog(core: usize, stop: Arc<AtomicBool>) -> Option<std::thread::JoinHandle<()>> {
    std::thread::Builder::new()
        .name("bench-hog".into())
        .spawn(move || {
            if let Some(id) = core_affinity::get_core_ids()
                .unwrap_or_default()
                .into_iter()
                .find(|c| c.id == core)
            {
                core_affinity::set_for_current(id);
            }
            let mut x = 0u64;
            while !stop.load(Ordering::Relaxed) {
                x = core::hint::black_box(x.wrapping_mul(6364136223846793005).wrapping_add(1));
            }
        })
        .ok()
}

fn stop_up(child: &mut Child) -> Option<std::process::ExitStatus> {
    // SIGTERM: `up` stops the set and removes the namespace's files.
    if let Ok(pid) = i32::try_from(child.id()) {
        // SAFETY: kill(2) on the pid of a child we started and have not reaped.
        unsafe {
            libc::kill(pid, libc::SIGTERM);
        }
    }
    let deadline = monotonic_now_ns() + 15_000_000_000;
    while monotonic_now_ns() < deadline {
        if let Ok(Some(status)) = child.try_wait() {
            return Some(status);
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    let _ = child.kill();
    child.wait().ok()
}

struct Probe {
    stamp_to_received: Histogram<u64>,
    reader_to_received: Histogram<u64>,
    reader_to_published: Histogram<u64>,
    age_at_use: Histogram<u64>,
    stamp_to_command: Histogram<u64>,
    seen: u64,
}

fn probe(ns: &Namespace, c: &E2eConfig, log: &Path) -> Result<Probe, E2eError> {
    let perr = |e: &dyn core::fmt::Display| E2eError::Probe(e.to_string());
    if let Some(id) = core_affinity::get_core_ids()
        .unwrap_or_default()
        .into_iter()
        .find(|id| id.id == c.probe_core)
    {
        core_affinity::set_for_current(id);
    }
    // `up` refuses a namespace that already has live nodes: join once the set is there.
    let start = monotonic_now_ns();
    let give_up = Duration::from_secs(20);
    loop {
        let (alive, _) = quadstate_bus::count_nodes(ns).map_err(|e| perr(&e))?;
        if alive >= 5 {
            break;
        }
        if monotonic_now_ns() - start > give_up.as_nanos() as u64 {
            return Err(E2eError::NoEstimate(give_up, log.to_path_buf()));
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    let bus = Bus::open(ns, "quadstate-bench-probe").map_err(|e| perr(&e))?;
    let imu = bus.subscriber(topics::IMU).map_err(|e| perr(&e))?;
    let est = bus.subscriber(topics::ESTIMATE).map_err(|e| perr(&e))?;
    let cmd = bus.subscriber(topics::COMMAND).map_err(|e| perr(&e))?;
    const RING: usize = 4096;
    let mut imu_sent = vec![(0u64, 0u64); RING];
    let mut out = Probe {
        stamp_to_received: new_histogram(),
        reader_to_received: new_histogram(),
        reader_to_published: new_histogram(),
        age_at_use: new_histogram(),
        stamp_to_command: new_histogram(),
        seen: 0,
    };
    let start = monotonic_now_ns();
    let mut record_from: Option<u64> = None;
    let mut record_until = u64::MAX;
    loop {
        let mut idle = true;
        // IMU samples first, so an estimate's sample is in the ring when it arrives.
        while let Ok(Some(s)) = imu.receive() {
            idle = false;
            imu_sent[(s.header.seq as usize) % RING] = (s.header.seq, s.header.sent_ns);
        }
        while let Ok(Some(e)) = est.receive() {
            let now = monotonic_now_ns();
            idle = false;
            if e.flags & estimate_flags::VALID == 0 {
                continue;
            }
            let from = *record_from.get_or_insert_with(|| {
                let from = now + c.warmup.as_nanos() as u64;
                record_until = from + c.measure.as_nanos() as u64;
                from
            });
            if now < from || e.flags & estimate_flags::IMU_STALE != 0 {
                continue;
            }
            out.seen += 1;
            let _ = out
                .stamp_to_received
                .record(now.saturating_sub(e.header.stamp_ns).max(1));
            // The reader's send time of that sample (it may have landed after the last drain).
            let slot = (e.imu_seq as usize) % RING;
            if imu_sent[slot].0 != e.imu_seq {
                while let Ok(Some(s)) = imu.receive() {
                    imu_sent[(s.header.seq as usize) % RING] = (s.header.seq, s.header.sent_ns);
                }
            }
            let (seq, sent) = imu_sent[slot];
            if seq == e.imu_seq && sent > 0 {
                let _ = out
                    .reader_to_received
                    .record(now.saturating_sub(sent).max(1));
                let _ = out
                    .reader_to_published
                    .record(e.header.sent_ns.saturating_sub(sent).max(1));
            }
        }
        while let Ok(Some(k)) = cmd.receive() {
            idle = false;
            if record_from.is_some_and(|f| k.header.sent_ns >= f) && k.estimate_sent_ns > 0 {
                let _ = out
                    .age_at_use
                    .record(k.header.sent_ns.saturating_sub(k.estimate_sent_ns).max(1));
                let _ = out
                    .stamp_to_command
                    .record(k.header.sent_ns.saturating_sub(k.estimate_stamp_ns).max(1));
            }
        }
        let now = monotonic_now_ns();
        if now >= record_until {
            return Ok(out);
        }
        if record_from.is_none() && now - start > give_up.as_nanos() as u64 {
            return Err(E2eError::NoEstimate(give_up, log.to_path_buf()));
        }
        if idle {
            std::thread::yield_now();
        }
    }
}

/// Starts the set, measures, stops it.
pub fn run(c: &E2eConfig) -> Result<E2eResult, E2eError> {
    let ns = Namespace::new(&c.namespace).map_err(|e| E2eError::Config {
        path: c.base_config.clone(),
        detail: e.to_string(),
    })?;
    let config_path = write_config(c)?;
    let log = c.work_dir.join(format!("{}.log", c.namespace));
    let summary = c.work_dir.join(format!("{}-up-summary.json", c.namespace));
    let spawn_err = |detail: String| E2eError::Spawn {
        exe: c.exe.clone(),
        detail,
    };
    let log_file = std::fs::File::create(&log).map_err(|e| spawn_err(e.to_string()))?;
    let log_err = log_file.try_clone().map_err(|e| spawn_err(e.to_string()))?;
    let mut child = Command::new(&c.exe)
        .arg("up")
        .arg("--config")
        .arg(&config_path)
        .arg("--summary")
        .arg(&summary)
        .args(&c.up_args)
        .stdin(Stdio::null())
        .stdout(log_file)
        .stderr(log_err)
        .spawn()
        .map_err(|e| spawn_err(e.to_string()))?;
    let stop = Arc::new(AtomicBool::new(false));
    let hog = c
        .hog_core
        .and_then(|core| spin_hog(core, Arc::clone(&stop)));
    let probe_ns = ns.clone();
    let probe_cfg = c.clone();
    let probe_log = log.clone();
    let probed = std::thread::Builder::new()
        .name("bench-probe".into())
        .spawn(move || probe(&probe_ns, &probe_cfg, &probe_log))
        .map_err(|e| spawn_err(e.to_string()))
        .and_then(|h| {
            h.join()
                .map_err(|_| E2eError::Probe("the probe thread panicked".into()))
        });
    stop.store(true, Ordering::Relaxed);
    if let Some(h) = hog {
        let _ = h.join();
    }
    let status = stop_up(&mut child);
    let _ = quadstate_bus::remove_namespace_leftovers(&ns);
    let p = probed??;
    if !status.is_some_and(|s| s.success()) {
        return Err(E2eError::UpFailed {
            status: format!("{status:?}"),
            log,
        });
    }
    let up_summary = std::fs::read_to_string(&summary)
        .ok()
        .and_then(|t| serde_json::from_str(&t).ok());
    Ok(E2eResult {
        stamp_to_received_ns: p.stamp_to_received,
        reader_to_received_ns: p.reader_to_received,
        reader_to_published_ns: p.reader_to_published,
        age_at_use_ns: p.age_at_use,
        stamp_to_command_ns: p.stamp_to_command,
        estimates_seen: p.seen,
        up_summary,
    })
}
