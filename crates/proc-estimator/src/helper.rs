//! The estimator's helper thread: everything that can wait, off the real-time loop.
//!
//! Contract:
//! - It runs at normal priority on every core but the estimator's
//!   (`quadstate_rt::become_helper`), on a node of its own (iceoryx2 ports stay on the thread
//!   that made them), and owns the `health/estimator`, `estimator/aiding` and
//!   `estimate/smoothed` publishers.
//! - The loop hands it, through single-producer single-consumer queues made before either
//!   thread runs (nothing allocated afterwards): each cycle's end-to-end and compute times,
//!   the health record when one is due, and the fixed-lag smoother's window when the smoother
//!   is due (in boxes that circulate between a free and a full queue, so a window moves as a
//!   pointer). It records the times into report-window histograms, publishes health with
//!   their percentiles, runs the smoother's RTS pass and publishes its result, and sweeps the
//!   namespace's dead nodes when the loop reports the IMU silent. With each health record
//!   it publishes the filter's aiding status (`estimator/aiding`).
//! - A queue that is full drops what the loop offered and counts it; the loop never waits.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::Duration;

use heapless::spsc::{Consumer, Producer, Queue};
use quadstate_bus::{topics, Bus, Namespace};
use quadstate_messages::{AidingStatus, Health, Role, StateEstimate};
use quadstate_rt::health::HealthReporter;
use quadstate_rt::monitor::LatencyWindows;
use quadstate_rt::ExitError;

use crate::{smooth_window, SmoothingWindow};

/// Cycle times in flight (≥ 4 s at 1 kHz: the helper polls every millisecond).
pub(crate) const TIMES: usize = 4096;
/// Health records in flight.
pub(crate) const HEALTHS: usize = 8;
/// Smoothing windows circulating (the loop fills one while the helper smooths the other).
pub(crate) const WINDOWS: usize = 4;

/// IMU silence after which the namespace's dead nodes are swept, ns. A reader restarted at
/// once takes its topic's spare publisher slot and needs no sweep ([`quadstate_bus::Bus::publisher`]);
/// sweeping then would only take the core it starts on (≈6 ms for a reader's node here).
/// So the sweep waits this long, or until the IMU is back ([`SWEEP_ONCE_BACK_AFTER_NS`]).
const SWEEP_AFTER_SILENCE_NS: u64 = 50_000_000;
/// An IMU silence at least this long (past the 1.5-period deadline) is swept once the
/// samples are back: its writer may have been killed and replaced, its port left behind.
const SWEEP_ONCE_BACK_AFTER_NS: u64 = 2_000_000;
/// At most one sweep on the IMU's return per this long, ns (a skipped one is made later).
const SWEEP_BACK_EVERY_NS: u64 = 20_000_000;
/// At most one sweep per this long, ns.
const SWEEP_EVERY_NS: u64 = 100_000_000;

/// What the loop hands over when health is due: the record and the aiding status.
#[derive(Debug, Clone, Copy)]
pub(crate) struct HealthReport {
    pub health: Health,
    pub aiding: AidingStatus,
}

/// The queues between the loop and the helper, made once at start.
pub(crate) struct Queues {
    pub times: Queue<(u64, u64), TIMES>,
    pub health: Queue<HealthReport, HEALTHS>,
    pub full: Queue<Box<SmoothingWindow>, WINDOWS>,
    pub free: Queue<Box<SmoothingWindow>, WINDOWS>,
}

impl Queues {
    pub fn new() -> Box<Self> {
        let mut q = Box::new(Self {
            times: Queue::new(),
            health: Queue::new(),
            full: Queue::new(),
            free: Queue::new(),
        });
        for _ in 0..2 {
            let _ = q.free.enqueue(Box::default());
        }
        q
    }
}

/// What the loop and the helper share besides the queues.
#[derive(Debug, Default)]
pub(crate) struct Shared {
    /// When the loop last received an IMU sample, ns.
    pub last_imu_rx_ns: AtomicU64,
    /// Set when the loop ends: the helper drains and stops.
    pub done: AtomicBool,
    /// Dead nodes swept, for the loop's health record.
    pub swept: AtomicU64,
    /// Set when the helper thread ends for any reason but [`Shared::done`] (a panic, its
    /// ports refused): the loop stops the process rather than run on without it.
    pub helper_gone: AtomicBool,
}

/// Sets [`Shared::helper_gone`] when dropped, unless the loop had ended first.
struct Gone<'a>(&'a Shared);

impl Drop for Gone<'_> {
    fn drop(&mut self) {
        if !self.0.done.load(Ordering::Acquire) {
            self.0.helper_gone.store(true, Ordering::Relaxed);
        }
    }
}

/// The loop's ends of the queues.
pub(crate) struct LoopSide<'q> {
    pub times: Producer<'q, (u64, u64), TIMES>,
    pub health: Producer<'q, HealthReport, HEALTHS>,
    pub full: Producer<'q, Box<SmoothingWindow>, WINDOWS>,
    pub free: Consumer<'q, Box<SmoothingWindow>, WINDOWS>,
    /// Offers dropped because a queue was full (the helper fell behind).
    pub dropped: u64,
}

/// The helper's ends.
pub(crate) struct HelperSide<'q> {
    pub times: Consumer<'q, (u64, u64), TIMES>,
    pub health: Consumer<'q, HealthReport, HEALTHS>,
    pub full: Consumer<'q, Box<SmoothingWindow>, WINDOWS>,
    pub free: Producer<'q, Box<SmoothingWindow>, WINDOWS>,
}

pub(crate) fn split(q: &mut Queues) -> (LoopSide<'_>, HelperSide<'_>) {
    let (tp, tc) = q.times.split();
    let (hp, hc) = q.health.split();
    let (fp, fc) = q.full.split();
    let (rp, rc) = q.free.split();
    (
        LoopSide {
            times: tp,
            health: hp,
            full: fp,
            free: rc,
            dropped: 0,
        },
        HelperSide {
            times: tc,
            health: hc,
            full: fc,
            free: rp,
        },
    )
}

/// The helper's ports, made on its own thread.
struct Ports {
    bus: Bus,
    health: HealthReporter,
    aiding: quadstate_bus::Pub<AidingStatus>,
    smoothed: quadstate_bus::Pub<StateEstimate>,
}

fn open_ports(ns: &Namespace, health_period_ns: u64) -> Result<Ports, ExitError> {
    let bus = Bus::open(ns, "quadstate-estimator-helper").map_err(ExitError::bus)?;
    let health =
        HealthReporter::new(&bus, Role::Estimator, health_period_ns).map_err(ExitError::bus)?;
    let smoothed = bus
        .publisher(topics::ESTIMATE_SMOOTHED)
        .map_err(ExitError::bus)?;
    let aiding = bus
        .publisher(topics::ESTIMATOR_AIDING)
        .map_err(ExitError::bus)?;
    Ok(Ports {
        bus,
        health,
        aiding,
        smoothed,
    })
}

/// The helper thread's body: opens its ports (reporting the outcome through `ready`), then
/// serves the loop until [`Shared::done`].
pub(crate) fn serve(
    ns: &Namespace,
    health_period_ns: u64,
    avoid_core: Option<usize>,
    mut q: HelperSide<'_>,
    shared: &Shared,
    ready: std::sync::mpsc::Sender<Result<(), ExitError>>,
) {
    let _gone = Gone(shared);
    let _ = quadstate_rt::become_helper(avoid_core);
    let mut ports = match open_ports(ns, health_period_ns) {
        Ok(p) => {
            let _ = ready.send(Ok(()));
            p
        }
        Err(e) => {
            let _ = ready.send(Err(e));
            return;
        }
    };
    let mut windows = LatencyWindows::default();
    let mut last_sweep_ns = 0u64;
    let mut sweep_when_back = false;
    loop {
        let done = shared.done.load(Ordering::Acquire);
        while let Some((e2e, compute)) = q.times.dequeue() {
            windows.record(e2e, compute);
        }
        while let Some(w) = q.full.dequeue() {
            if let Some(sm) = smooth_window(&w) {
                let _ = ports
                    .smoothed
                    .publish_now(sm, quadstate_rt::monotonic_now_ns);
            }
            // Back to the loop; the queue has room for every box there is.
            let _ = q.free.enqueue(w);
        }
        while let Some(HealthReport {
            health: mut h,
            aiding,
        }) = q.health.dequeue()
        {
            let _ = ports
                .aiding
                .publish_now(aiding, quadstate_rt::monotonic_now_ns);
            let (e2e, compute) = windows.take_window();
            // An empty window (the IMU silent) keeps the last figures.
            if e2e.count > 0 {
                h.latency_ns = e2e.as_array();
                h.compute_ns = compute.as_array();
            } else if let Some(last) = ports.health.last() {
                h.latency_ns = last.latency_ns;
                h.compute_ns = last.compute_ns;
            }
            h.dead_nodes_swept = shared.swept.load(Ordering::Relaxed);
            let _ = ports.health.publish(h, quadstate_rt::monotonic_now_ns());
        }
        let now = quadstate_rt::monotonic_now_ns();
        let silent_ns = now.saturating_sub(shared.last_imu_rx_ns.load(Ordering::Relaxed));
        if silent_ns >= SWEEP_ONCE_BACK_AFTER_NS {
            sweep_when_back = true;
        }
        // (At most one every SWEEP_BACK_EVERY_NS: a machine whose timer stalls 2 ms now and
        // then does not have this thread walk the namespace at each.)
        let back = sweep_when_back
            && silent_ns < SWEEP_ONCE_BACK_AFTER_NS
            && now.saturating_sub(last_sweep_ns) > SWEEP_BACK_EVERY_NS;
        // A sweep walks the namespace's files (≈0.1–1 ms, more with a dead node): for a real
        // silence only.
        if back
            || (silent_ns > SWEEP_AFTER_SILENCE_NS
                && now.saturating_sub(last_sweep_ns) > SWEEP_EVERY_NS)
        {
            sweep_when_back = false;
            shared
                .swept
                .fetch_add(ports.bus.sweep_dead_nodes(), Ordering::Relaxed);
            last_sweep_ns = now;
        }
        if done {
            return;
        }
        std::thread::sleep(Duration::from_millis(1));
    }
}
