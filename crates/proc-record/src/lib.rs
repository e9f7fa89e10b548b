//! `quadstate-record`: one more subscriber on every topic of the namespace, writing them to
//! MCAP files (`quadstate-recording`).
//!
//! Contract:
//! - **Never in the way.** It only subscribes: a publisher never waits for it (the bus's
//!   overflow rule). Its receiving thread (the main one, normal priority, off the
//!   estimator's core) takes samples and hands them to the writer thread through a bounded
//!   queue (`record.queue_samples`); a full queue drops the sample and counts it.
//! - **Bounded memory**: the queue, one chunk in memory and the file buffer.
//! - **Losses counted**, per topic and in `health/record`: sequence gaps (`lost_in_gaps`),
//!   queue drops, samples not written because the file could not be (`unwritten`); each
//!   file ends with them in its `quadstate.losses` metadata, and the recorder's own health
//!   is recorded with the rest, so a killed file has them to the last flush.
//! - **I/O failures** (a full disk, a directory that cannot be made) set `IO_FAULT` and
//!   count `io_errors`; the writer tries a new file every second and the process runs on.
//! - A chunk is written every `record.flush_ms` (a SIGKILL loses at most that), files rotate
//!   by `record.rotate_mb` and `record.rotate_s`, and a clean stop closes the last file with
//!   its summary.

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{sync_channel, Receiver, RecvTimeoutError, SyncSender, TrySendError};
use std::sync::{Mutex, PoisonError};
use std::time::Duration;

use quadstate_bus::Bus;
use quadstate_config::{Config, RecordCompression};
use quadstate_messages::{health_flags, Health, RecordCounters, Role, RoleCounters};
use quadstate_recording::tap::{SeqGaps, Tap};
use quadstate_recording::{Captured, Compression, Losses, RecordingOptions, RecordingWriter};
use quadstate_rt::health::HealthReporter;
use quadstate_rt::systemd::SystemdLink;
use quadstate_rt::task::{RoleLoop, Turn};
use quadstate_rt::{monotonic_now_ns, ExitError, Shutdown};

/// The subscribers are drained every this long, in a batch: taking each sample as it comes
/// would have every publisher reclaim a returned sample from this process on each of its
/// sends (a cache line from the other core, in the estimator's path); a 64-sample buffer at
/// 1 kHz holds 64 ms, ns.
pub const DRAIN_PERIOD_NS: u64 = 10_000_000;
/// After an I/O error the writer waits this long before it tries a new file, ns.
const RETRY_AFTER_NS: u64 = 1_000_000_000;

/// What the writer thread reports to the loop's health record.
#[derive(Debug, Default)]
struct WriterState {
    written: AtomicU64,
    unwritten: AtomicU64,
    io_errors: AtomicU64,
    files: AtomicU64,
    io_fault: AtomicBool,
}

/// The receiving side's per-topic state.
#[derive(Debug, Default)]
struct Receiving {
    gaps: SeqGaps,
    lost_in_gaps: u64,
    queue_drops: u64,
    received: u64,
    writer_gone: bool,
}

impl Receiving {
    /// Every queued sample of every topic to the writer's queue, counted.
    fn take(&mut self, tap: &Tap, tx: &SyncSender<Captured>, losses: &Mutex<Losses>) -> usize {
        self.take_with(tap, tx, losses, Tap::take_all)
    }

    /// As [`Receiving::take`], of what `taking` takes from the tap ([`Tap::take_all`] or
    /// [`Tap::take_inputs`]).
    fn take_with(
        &mut self,
        tap: &Tap,
        tx: &SyncSender<Captured>,
        losses: &Mutex<Losses>,
        taking: fn(&Tap, &mut dyn FnMut(quadstate_recording::Payload, u64)) -> usize,
    ) -> usize {
        let mut table = losses.lock().unwrap_or_else(PoisonError::into_inner);
        let mut each = |payload: quadstate_recording::Payload, rx_ns: u64| {
            let topic = payload.topic();
            let seq = payload.header().seq;
            let t = table.topic(topic);
            t.received += 1;
            let lost = self.gaps.lost_before(topic, seq);
            t.lost_in_gaps += lost;
            self.lost_in_gaps += lost;
            match tx.try_send(Captured { rx_ns, payload }) {
                Ok(()) => {}
                Err(TrySendError::Full(_)) => {
                    t.queue_drops += 1;
                    self.queue_drops += 1;
                }
                // The writer thread ended (it panicked): nothing is written any more.
                Err(TrySendError::Disconnected(_)) => {
                    t.unwritten += 1;
                    self.writer_gone = true;
                }
            }
            self.received += 1;
        };
        taking(tap, &mut each)
    }
}

fn options(config: &Config, dir: std::path::PathBuf) -> RecordingOptions {
    let r = &config.record;
    let mut about = BTreeMap::new();
    about.insert("namespace".to_string(), config.bus.namespace.clone());
    about.insert("version".to_string(), env!("CARGO_PKG_VERSION").to_string());
    about.insert(
        "config".to_string(),
        toml::to_string(config).unwrap_or_default(),
    );
    let wall_ns = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as i128);
    about.insert(
        "realtime_minus_monotonic_ns".to_string(),
        (wall_ns - i128::from(monotonic_now_ns())).to_string(),
    );
    about.insert(
        "times".to_string(),
        "log_time: received by the recorder, publish_time: the sample's sent_ns; CLOCK_MONOTONIC ns".to_string(),
    );
    RecordingOptions {
        dir,
        file_prefix: config.bus.namespace.clone(),
        rotate_bytes: (r.rotate_mb * 1e6) as u64,
        rotate_ns: (r.rotate_s * 1e9) as u64,
        flush_ns: (r.flush_ms * 1e6) as u64,
        compression: match r.compression {
            RecordCompression::Zstd => Compression::Zstd,
            RecordCompression::None => Compression::None,
        },
        ros_views: r.ros_views,
        metadata: vec![("quadstate".to_string(), about)],
        single_file: None,
    }
}

/// After an I/O error the writer waits this long before it tries a new file, doubling on
/// each failure in a row up to [`RETRY_MAX_NS`], ns.
const RETRY_MAX_NS: u64 = 30_000_000_000;

/// The writer thread: samples from the queue to files until the queue's sender is gone.
fn write_loop(
    mut writer: RecordingWriter,
    rx: Receiver<Captured>,
    state: &WriterState,
    losses: &Mutex<Losses>,
) {
    let mut retry_at_ns = 0u64;
    let mut backoff_ns = RETRY_AFTER_NS;
    let mut faulted = false;
    // Samples not taken while waiting to retry (the writer's own losses are its `lost`).
    let mut skipped = 0u64;
    let snapshot = || {
        losses
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .clone()
    };
    let count_unwritten = |topic: &'static str| {
        losses
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .topic(topic)
            .unwritten += 1;
    };
    let on_error =
        |e: quadstate_recording::WriteError, now: u64, faulted: &mut bool, backoff_ns: &mut u64| {
            state.io_errors.fetch_add(1, Ordering::Relaxed);
            state.io_fault.store(true, Ordering::Relaxed);
            if !*faulted {
                eprintln!("quadstate-record: {e}; retrying, at most every 30 s");
                *faulted = true;
            }
            let at = now + *backoff_ns;
            *backoff_ns = (*backoff_ns * 2).min(RETRY_MAX_NS);
            at
        };
    loop {
        let got = rx.recv_timeout(Duration::from_millis(50));
        let now = monotonic_now_ns();
        match got {
            Ok(c) => {
                if now < retry_at_ns {
                    skipped += 1;
                    count_unwritten(c.payload.topic());
                } else if let Err(e) = writer.write(&c, now) {
                    count_unwritten(c.payload.topic());
                    retry_at_ns = on_error(e, now, &mut faulted, &mut backoff_ns);
                }
            }
            Err(RecvTimeoutError::Timeout) => {}
            Err(RecvTimeoutError::Disconnected) => break,
        }
        let before = writer.committed();
        match writer.tick(now, &snapshot) {
            Err(e) => retry_at_ns = on_error(e, now, &mut faulted, &mut backoff_ns),
            // Cleared only once a chunk is on disk again (a file opens and takes samples in
            // memory even on a full disk).
            Ok(()) if faulted && writer.committed() > before => {
                faulted = false;
                backoff_ns = RETRY_AFTER_NS;
                state.io_fault.store(false, Ordering::Relaxed);
                eprintln!("quadstate-record: writing again");
            }
            Ok(()) => {}
        }
        state.written.store(writer.committed(), Ordering::Relaxed);
        state
            .unwritten
            .store(writer.lost() + skipped, Ordering::Relaxed);
        state.files.store(writer.files(), Ordering::Relaxed);
    }
    match writer.close(&snapshot()) {
        Ok(Some(path)) => eprintln!("quadstate-record: closed {}", path.display()),
        Ok(None) => {}
        Err(e) => eprintln!("quadstate-record: closing the last file failed: {e}"),
    }
}

pub fn run(config: &Config, shutdown: &Shutdown, link: &SystemdLink) -> Result<(), ExitError> {
    run_into(config, config.record.dir.clone(), shutdown, link)
}

/// [`run`] with the files going to `dir` (`quadstate up --record DIR`).
pub fn run_into(
    config: &Config,
    dir: std::path::PathBuf,
    shutdown: &Shutdown,
    link: &SystemdLink,
) -> Result<(), ExitError> {
    let ns = config
        .bus
        .namespace()
        .map_err(|e| ExitError::config(e.to_string()))?;
    let bus = Bus::for_role(&ns, Role::Record).map_err(ExitError::bus)?;
    let tap = Tap::open(&bus).map_err(ExitError::bus)?;
    let reporter = HealthReporter::new(&bus, Role::Record, (1e9 / config.health.rate_hz) as u64)
        .map_err(ExitError::bus)?;
    let queue = usize::try_from(config.record.queue_samples).unwrap_or(usize::MAX);
    let (tx, rx) = sync_channel::<Captured>(queue);
    let state = WriterState::default();
    let losses = Mutex::new(Losses::default());
    let start_unix_s = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs());
    let writer = RecordingWriter::new(options(config, dir), start_unix_s);
    // A test's stall of the loop (SIGUSR1 with fault_injection.stall_ms; off on the robot).
    let stall = config.fault_injection.hook()?;
    std::thread::scope(|scope| {
        let (state_ref, losses_ref) = (&state, &losses);
        let handle = std::thread::Builder::new()
            .name("rec-writer".into())
            .spawn_scoped(scope, move || write_loop(writer, rx, state_ref, losses_ref))
            .map_err(|e| ExitError::bus(format!("cannot start the writer thread: {e}")))?;
        let mut receiving = Receiving::default();
        let role_loop = RoleLoop::new(Role::Record, shutdown, link, stall, reporter);
        let mut drains = quadstate_rt::Periodic::new(monotonic_now_ns(), DRAIN_PERIOD_NS);
        let result = role_loop.run("record: subscribed, writing", |h: &mut Health| {
            let n = receiving.take(&tap, &tx, &losses);
            // The writer gone: fail and be restarted whole, rather than run on writing nothing.
            if receiving.writer_gone {
                return Err(ExitError::bus("the recorder's writer thread stopped"));
            }
            h.published = state.written.load(Ordering::Relaxed);
            h.flags = health_flags::RUNNING;
            if state.io_fault.load(Ordering::Relaxed) {
                h.flags |= health_flags::IO_FAULT;
            }
            h.set_counters(RoleCounters::Record(RecordCounters {
                lost_in_gaps: receiving.lost_in_gaps,
                queue_drops: receiving.queue_drops,
                unwritten: state.unwritten.load(Ordering::Relaxed),
                io_errors: state.io_errors.load(Ordering::Relaxed),
                files: state.files.load(Ordering::Relaxed),
            }));
            // On absolute deadlines; after a stall, no burst of drains.
            drains.wait(&quadstate_rt::MonotonicClock);
            Ok(if n == 0 { Turn::Idle } else { Turn::Cycle })
        });
        // The last drain took the IMU's queue before the estimates': the inputs once more,
        // so that every estimate written has its IMU sample written (the replay needs it).
        receiving.take_with(&tap, &tx, &losses, Tap::take_inputs);
        // The writer drains what is queued, closes the file and ends.
        drop(tx);
        let _ = handle.join();
        result
    })
}
