//! The estimator process: its real-time loop, with everything that can wait on its helper
//! thread (`helper`).
//!
//! Contract (besides the crate's):
//! - The loop thread is the process's main thread, set up as `estimator.core`,
//!   `estimator.fifo_priority`, `estimator.lock_memory` ask; it does the cycle only: receive,
//!   check, predict, publish the estimate, then the cycle's updates and motion capture in the
//!   past. It hands its cycle times, its health record and the smoother's window to the
//!   helper through preallocated queues; it publishes nothing but `estimate`, sweeps nothing,
//!   records no histogram and never logs.
//! - At start the loop thread, at normal policy on its own core, opens its ports and
//!   prefaults its stack while the helper, on the other cores, opens its own (a killed
//!   predecessor's ports, until the gait controller sweeps them, leave the spare publisher
//!   slots to the restart); the loop's first turn waits for the helper's ports, so no turn
//!   runs without them.
//! - The deadline contract: a cycle over `compute_budget_us`, or whose sample came after a
//!   missed input deadline, is flagged `DEADLINE_TROUBLE` (estimate and health) and counted;
//!   `max_consecutive_misses` misses or `max_consecutive_overruns` overruns in a row stop the
//!   process with exit code 70.

use core::time::Duration;
use std::sync::atomic::Ordering;

use quadstate_bus::{topics, Bus, Listen, Stamped, Sub, ZeroCopySend};
use quadstate_config::{Config, EstimatorWait};
use quadstate_messages::{
    estimate_flags as ef, health_flags, EstimatorCounters, Health, ImuSample, MocapSample,
    RejectReason, Role, RoleCounters, StateEstimate,
};
use quadstate_rt::fault::StallHook;
use quadstate_rt::health::HealthSchedule;
use quadstate_rt::monitor::DeadlineLimits;
use quadstate_rt::phase::PhaseLock;
use quadstate_rt::systemd::SystemdLink;
use quadstate_rt::task::{ReportsItself, RoleLoop, Turn};
use quadstate_rt::{
    setup_realtime, sleep_until_ns, Clock, DeadlineMonitor, ExitError, MonotonicClock, RtRequest,
    Shutdown,
};

use crate::helper::{self, HealthReport, LoopSide, Queues, Shared};
use crate::Estimator;

/// How the loop waits for the next IMU sample.
enum Waiter {
    Spin,
    Event(Listen),
    /// Sleep until the lock's wake time, then spin.
    Phase(PhaseLock),
}

/// With `wait = "phase"`, once a sample is later than the guard the loop polls in sleeps of
/// this long (a silent IMU must not have the loop hold the core), ns.
const PHASE_POLL_SLEEP_NS: u64 = 100_000;

/// The loop's stack kept resident: it holds the 64-cycle history (≈190 KB) and copies a
/// smoothing window.
const ESTIMATOR_STACK_BYTES: usize = 1024 * 1024;

/// A sample stamped further ahead of the estimator's clock than this is rejected, ns.
pub(crate) const FUTURE_TOLERANCE_NS: u64 = 2_000_000;

/// Offers every queued sample of an aiding input to the estimator: one stamped further
/// ahead of the cycle's receive time than [`FUTURE_TOLERANCE_NS`] is rejected
/// (`stamp_in_future`), a receive error ends the drain (`malformed`).
fn drain<T: core::fmt::Debug + ZeroCopySend + Copy + Stamped + 'static>(
    sub: &Sub<T>,
    rx_ns: u64,
    est: &mut Estimator,
    offer: fn(&mut Estimator, T),
) {
    loop {
        match sub.receive() {
            Ok(Some(s)) if s.header().stamp_ns > rx_ns + FUTURE_TOLERANCE_NS => {
                est.reject(RejectReason::StampInFuture)
            }
            Ok(Some(s)) => offer(est, s),
            Ok(None) => break,
            Err(_) => {
                est.reject(RejectReason::Malformed);
                break;
            }
        }
    }
}

/// Takes every motion-capture frame queued while the IMU is silent: each is screened as a fused
/// frame is (and a failure counted), the newest good one is held, and a good one it replaces is
/// counted `mocap_superseded`.
fn hold_newest_mocap(
    sub: &Sub<MocapSample>,
    now_ns: u64,
    est: &mut Estimator,
    held: &mut Option<MocapSample>,
) {
    loop {
        match sub.receive() {
            Ok(Some(m)) if m.header.stamp_ns > now_ns + FUTURE_TOLERANCE_NS => {
                est.reject(RejectReason::StampInFuture)
            }
            Ok(Some(m)) => {
                if est.screen_mocap(&m, held.as_ref()) && held.replace(m).is_some() {
                    est.mocap_superseded += 1;
                }
            }
            Ok(None) => break,
            Err(_) => {
                est.reject(RejectReason::Malformed);
                break;
            }
        }
    }
}

/// The record `health/estimator` carries from the loop (the helper adds the percentiles).
fn health_record(h: &Health, est: &Estimator, monitor: &DeadlineMonitor, flags: u32) -> Health {
    let mut out = *h;
    est.rejections.fill(&mut out);
    out.flags = flags;
    out.deadline_misses = monitor.deadline_misses;
    out.overruns = monitor.overruns;
    out.set_counters(RoleCounters::Estimator(EstimatorCounters {
        resets: u64::from(est.resets),
        gate_rejections: est.gate_rejections(),
        seq_gaps: est.seq_gaps,
        saturated_samples: est.saturated_samples,
        numeric_faults: est.numeric_faults,
        mocap_superseded: est.mocap_superseded,
    }));
    out
}

pub fn run(config: &Config, shutdown: &Shutdown, link: &SystemdLink) -> Result<(), ExitError> {
    let es = &config.estimator;
    let ns = config
        .bus
        .namespace()
        .map_err(|e| ExitError::config(e.to_string()))?;
    let mut queues = Queues::new();
    let shared = Shared::default();
    shared
        .last_imu_rx_ns
        .store(quadstate_rt::monotonic_now_ns(), Ordering::Relaxed);
    let (loop_side, helper_side) = helper::split(&mut queues);
    let health_period_ns = (1e9 / config.health.rate_hz) as u64;
    let avoid = es.exclusive_core.then_some(es.core);
    // systemd starts the process pinned at SCHED_FIFO: until the loop's set-up below this
    // thread is a normal one, on its own core (idle: its predecessor is gone) while the
    // helper, started from it, moves to the others; so the two open their ports side by
    // side instead of taking turns on one core with the rest of the set.
    let _ = quadstate_rt::become_normal_on(es.core, avoid);
    std::thread::scope(|scope| {
        let (ready_tx, ready_rx) = std::sync::mpsc::channel();
        let shared_ref = &shared;
        let ns_ref = &ns;
        let helper = std::thread::Builder::new()
            .name("est-helper".into())
            .spawn_scoped(scope, move || {
                helper::serve(
                    ns_ref,
                    health_period_ns,
                    avoid,
                    helper_side,
                    shared_ref,
                    ready_tx,
                )
            })
            .map_err(|e| ExitError::bus(format!("cannot start the helper thread: {e}")))?;
        // The loop opens its own ports while the helper opens its; it waits for the helper
        // only before its first turn.
        let helper_ready = || {
            ready_rx.recv().unwrap_or_else(|_| {
                Err(ExitError::bus(
                    "the helper thread ended before its ports were open",
                ))
            })
        };
        // However the loop ends (a panic too), the helper is told, or the scope would wait
        // for it forever.
        struct Done<'a>(&'a Shared);
        impl Drop for Done<'_> {
            fn drop(&mut self) {
                self.0.done.store(true, Ordering::Release);
            }
        }
        let result = {
            let _done = Done(&shared);
            run_loop(
                config,
                &ns,
                shutdown,
                link,
                loop_side,
                &shared,
                helper_ready,
            )
        };
        let _ = helper.join();
        result
    })
}

fn run_loop(
    config: &Config,
    ns: &quadstate_bus::Namespace,
    shutdown: &Shutdown,
    link: &SystemdLink,
    mut q: LoopSide<'_>,
    shared: &Shared,
    helper_ready: impl FnOnce() -> Result<(), ExitError>,
) -> Result<(), ExitError> {
    let es = &config.estimator;
    let bus = Bus::for_role(ns, Role::Estimator).map_err(ExitError::bus)?;
    let imu_sub: Sub<ImuSample> = bus.subscriber(topics::IMU).map_err(ExitError::bus)?;
    let mocap_sub = bus.subscriber(topics::MOCAP).map_err(ExitError::bus)?;
    let legs_sub = bus.subscriber(topics::LEGS).map_err(ExitError::bus)?;
    let mut est_pub = bus.publisher(topics::ESTIMATE).map_err(ExitError::bus)?;
    let mut schedule = HealthSchedule::new((1e9 / config.health.rate_hz) as u64);
    let mut waiter = match es.wait {
        EstimatorWait::Event => {
            Waiter::Event(bus.listener(topics::IMU_EVENT).map_err(ExitError::bus)?)
        }
        EstimatorWait::Spin => Waiter::Spin,
        EstimatorWait::Phase => Waiter::Phase(PhaseLock::new(
            (1e9 / config.imu.rate_hz) as u64,
            (es.wake_guard_us * 1e3) as u64,
        )),
    };
    // Touched now, while the helper may still be opening its ports (set-up below finds the
    // pages resident).
    quadstate_rt::prefault_stack(ESTIMATOR_STACK_BYTES);
    helper_ready()?;
    let report = setup_realtime(&RtRequest {
        core: Some(es.core),
        fifo_priority: (es.fifo_priority > 0).then_some(es.fifo_priority),
        lock_memory: es.lock_memory,
        // Resident already (above).
        stack_prefault_bytes: 0,
    });
    for w in report.warnings() {
        if es.require_realtime {
            return Err(ExitError::config(format!(
                "estimator.require_realtime is set and {w}"
            )));
        }
        eprintln!("quadstate-estimator: warning: {w}");
    }
    // A loop that never sleeps at SCHED_FIFO is taken off its core by the kernel's real-time
    // throttling (period − runtime of every period; and on kernels with the fair server, the
    // time it lends normal tasks, whatever these settings say).
    if matches!(waiter, Waiter::Spin) && es.fifo_priority > 0 {
        match quadstate_rt::rt_throttling_us() {
            Some((-1, _)) => eprintln!(
                "quadstate-estimator: note: estimator.wait = \"spin\" at SCHED_FIFO with real-time throttling off: the kernel's fair server may still lend the core to normal tasks (docs/decisions.md)"
            ),
            Some((runtime, period)) => eprintln!(
                "quadstate-estimator: warning: estimator.wait = \"spin\" at SCHED_FIFO with kernel.sched_rt_runtime_us = {runtime} of sched_rt_period_us = {period}: the kernel stalls the loop for up to {} ms every {} ms (docs/decisions.md)",
                (period - runtime).max(0) / 1000,
                period / 1000
            ),
            None => eprintln!(
                "quadstate-estimator: warning: estimator.wait = \"spin\" at SCHED_FIFO and the kernel's real-time throttling settings are unreadable"
            ),
        }
    }
    let clock = MonotonicClock;
    let period_ns = 1e9 / config.imu.rate_hz;
    let mut monitor = DeadlineMonitor::new(DeadlineLimits {
        imu_deadline_ns: (period_ns * es.imu_deadline_periods) as u64,
        compute_budget_ns: (es.compute_budget_us * 1e3) as u64,
    });
    let mut est = Estimator::new(es.clone());
    let mut stall = config.fault_injection.hook()?;
    let mut last_rx_ns = clock.now_ns();
    let mut last_published: Option<StateEstimate> = None;
    let mut stale_published_at = 0u64;
    let mut held_mocap: Option<MocapSample> = None;
    let mut spare: Option<Box<crate::SmoothingWindow>> = None;
    // A sample received while confirming a silence, handled on the next turn.
    let mut stashed: Option<ImuSample> = None;
    // A miss or an overrun since the last health report: DEADLINE_TROUBLE in it.
    let mut trouble = false;
    // Hands the health record to the helper when one is due (no port, no syscall here).
    // `turn`: this turn, which the role loop counts only when the cycle returns; the record
    // going out now counts a cycle already.
    let mut report_health = |h: &Health,
                             turn: Turn,
                             est: &Estimator,
                             monitor: &DeadlineMonitor,
                             flags: u32,
                             now: u64,
                             q: &mut LoopSide<'_>|
     -> bool {
        // DEADLINE_TROUBLE is latched until a report carries it; its appearance alone does
        // not make a report due (during a silence it would come with every miss).
        if !schedule.due(now, flags & !health_flags::DEADLINE_TROUBLE) {
            return false;
        }
        let mut health = health_record(h, est, monitor, flags);
        health.header.stamp_ns = now;
        if turn == Turn::Cycle {
            health.cycles += 1;
        }
        let report = HealthReport {
            health,
            aiding: est.aiding_status(now),
        };
        if q.health.enqueue(report).is_err() {
            // Not handed over: the flags stay latched for the next turn.
            q.dropped += 1;
            return false;
        }
        schedule.sent(now, flags & !health_flags::DEADLINE_TROUBLE);
        true
    };
    // The loop's turn is the role loop's (watchdog, shutdown); its health goes to the helper
    // from inside the cycle, with the filter's aiding status, and its stall is inside the
    // cycle's compute span.
    let role_loop = RoleLoop::new(
        Role::Estimator,
        shutdown,
        link,
        StallHook::off(),
        ReportsItself,
    );
    let result = role_loop.run("estimator: ports open, loop starting", |h| {
        let sample = match stashed
            .take()
            .map_or_else(|| imu_sub.receive(), |s| Ok(Some(s)))
        {
            Ok(s) => s,
            Err(_) => {
                est.reject(RejectReason::Malformed);
                None
            }
        };
        // The helper gone (it panicked): health and the smoother would go silent while
        // estimates flow; fail instead, and be restarted whole.
        if shared.helper_gone.load(Ordering::Relaxed) {
            return Err(ExitError::bus("the estimator's helper thread stopped"));
        }
        let now = clock.now_ns();
        // A stamp ahead of our own clock is a jump forward: fusing it would make every later,
        // honest sample look like it went backwards.
        let sample = match sample {
            Some(s) if s.header.stamp_ns > now + FUTURE_TOLERANCE_NS => {
                est.reject(RejectReason::StampInFuture);
                None
            }
            other => other,
        };
        let Some(s) = sample else {
            if monitor.check_imu_deadline(now) {
                trouble = true;
                h.deadline_misses = monitor.deadline_misses;
                if es.max_consecutive_misses > 0
                    && monitor.consecutive_misses >= es.max_consecutive_misses
                {
                    // The loop may have been held off between its receive and its clock read:
                    // a sample that came meanwhile ends the silence instead.
                    if let Ok(Some(s)) = imu_sub.receive() {
                        stashed = Some(s);
                        return Ok(Turn::Idle);
                    }
                    return Err(ExitError::deadline(format!(
                        "{} consecutive IMU deadline misses (estimator.max_consecutive_misses = {})",
                        monitor.consecutive_misses, es.max_consecutive_misses
                    )));
                }
            }
            // IMU silent: keep publishing the last state, flagged, every input deadline.
            let silent_ns = now.saturating_sub(last_rx_ns);
            if silent_ns > monitor.limits().imu_deadline_ns
                && now - stale_published_at > monitor.limits().imu_deadline_ns
            {
                if let Some(mut e) = last_published {
                    e.flags |= ef::IMU_STALE | ef::DEADLINE_TROUBLE;
                    if silent_ns as f64 > es.invalid_after_ms * 1e6 {
                        e.flags &= !ef::VALID;
                    }
                    e.header.stamp_ns = now;
                    // The newest frame taken: a replay rebuilds from it which frames the
                    // cycle before the silence took, before the loop started holding them.
                    e.mocap_seq = est.newest_mocap_seq();
                    // `published` counts every sample on `estimate`, these included.
                    if est_pub.publish_now(e, || clock.now_ns()).is_ok() {
                        h.published += 1;
                    }
                    stale_published_at = now;
                }
            }
            let mut flags = health_flags::RUNNING;
            if silent_ns > monitor.limits().imu_deadline_ns {
                flags |= health_flags::INPUT_STALE;
            }
            if trouble {
                flags |= health_flags::DEADLINE_TROUBLE;
            }
            if report_health(h, Turn::Idle, &est, &monitor, flags, now, &mut q) {
                trouble = false;
            }
            // Motion capture goes on while the IMU is silent: hold the newest frame, so a
            // reader that comes back after a long gap is re-initialised from a fresh pose.
            // Every frame passes the same checks as a fused one (a broken frame is counted
            // whether or not the IMU runs); a good one held is superseded by a newer, counted.
            if silent_ns > monitor.limits().imu_deadline_ns {
                hold_newest_mocap(&mocap_sub, now, &mut est, &mut held_mocap);
            }
            match &waiter {
                Waiter::Spin => core::hint::spin_loop(),
                Waiter::Event(l) => {
                    l.wait(Duration::from_micros(500));
                }
                Waiter::Phase(lock) => match (lock.wake_at_ns(), lock.next_expected_ns()) {
                    // No sample yet: poll in short sleeps.
                    (None, None) => sleep_until_ns(now + PHASE_POLL_SLEEP_NS),
                    // Early: sleep to shortly before the sample is due.
                    (Some(wake), _) if wake > now => sleep_until_ns(wake),
                    // Late past the guard: poll in short sleeps until it comes.
                    (_, Some(due)) if now > due + (es.wake_guard_us * 1e3) as u64 => {
                        sleep_until_ns(now + PHASE_POLL_SLEEP_NS)
                    }
                    _ => core::hint::spin_loop(),
                },
            }
            return Ok(Turn::Idle);
        };
        let rx_ns = now;
        last_rx_ns = rx_ns;
        if let Waiter::Phase(lock) = &mut waiter {
            // A restarted reader (sequence numbers from the start) is a new stream.
            if last_published.is_some_and(|e| s.header.seq < e.imu_seq) {
                lock.reset();
            }
            lock.sample(s.header.sent_ns);
        }
        shared.last_imu_rx_ns.store(rx_ns, Ordering::Relaxed);
        if let Some(m) = held_mocap.take() {
            est.offer_mocap(m);
        }
        // Misses are counted in one place, by the time since the last sample (also when the
        // loop itself was held off its core and finds samples queued). The sample that ends
        // such a gap is late, and so is one that waited in the queue past the deadline.
        monitor.check_imu_deadline(rx_ns);
        let waited_ns = rx_ns.saturating_sub(s.header.sent_ns);
        let late = monitor.consecutive_misses > 0 || monitor.is_late(waited_ns);
        monitor.imu_received(rx_ns);
        // A test's stall of the cycle (off on the robot): inside the compute budget's span.
        stall.poll();
        drain(&legs_sub, rx_ns, &mut est, Estimator::offer_legs);
        if let Some(mut e) = est.predict_estimate(&s) {
            let done_ns = clock.now_ns();
            e.compute_ns = (done_ns - rx_ns).min(u64::from(u32::MAX)) as u32;
            let over = monitor.check_compute(rx_ns, done_ns);
            if over || late {
                e.flags |= ef::DEADLINE_TROUBLE;
                trouble = true;
            }
            if est_pub.publish_now(e, || clock.now_ns()).is_ok() {
                h.published += 1;
            }
            let publish_ns = clock.now_ns();
            if q.times
                .enqueue(monitor.cycle(s.header.stamp_ns, rx_ns, publish_ns))
                .is_err()
            {
                q.dropped += 1;
            }
            last_published = Some(e);
            if es.max_consecutive_overruns > 0
                && monitor.consecutive_overruns >= es.max_consecutive_overruns
            {
                return Err(ExitError::deadline(format!(
                    "{} consecutive compute-budget overruns (estimator.max_consecutive_overruns = {}, budget {} µs)",
                    monitor.consecutive_overruns, es.max_consecutive_overruns, es.compute_budget_us
                )));
            }
        }
        // The updates are applied after the estimate is out: the IMU → estimate path holds
        // only the prediction. Motion capture, fused in the past, re-runs the cycles since the
        // frame's stamp (tens of µs). Both corrections reach the next cycle's estimate.
        est.correct();
        drain(&mocap_sub, rx_ns, &mut est, Estimator::offer_mocap);
        // The smoother's window to the helper when it is due, in a box from the free queue
        // (none free: the helper is behind, and the pass waits for one).
        if spare.is_none() {
            spare = q.free.dequeue();
        }
        if let Some(w) = spare.as_mut() {
            if est.take_smoothing_window(w) {
                if let Some(w) = spare.take() {
                    if let Err(w) = q.full.enqueue(w) {
                        q.dropped += 1;
                        spare = Some(w);
                    }
                }
            }
        }
        let flags = if trouble {
            health_flags::RUNNING | health_flags::DEADLINE_TROUBLE
        } else {
            health_flags::RUNNING
        };
        if report_health(h, Turn::Cycle, &est, &monitor, flags, clock.now_ns(), &mut q) {
            trouble = false;
        }
        Ok(Turn::Cycle)
    });
    if q.dropped > 0 {
        eprintln!(
            "quadstate-estimator: {} hand-offs to the helper thread dropped (its queues were full)",
            q.dropped
        );
    }
    result
}

#[cfg(test)]
mod tests {
    use super::*;
    use quadstate_bus::Namespace;
    use quadstate_messages::Header;

    fn frame(seq: u64, stamp_ns: u64) -> MocapSample {
        MocapSample {
            header: Header {
                seq,
                stamp_ns,
                sent_ns: stamp_ns,
            },
            pos_world_m: [0.0, 0.0, 0.32],
            world_from_body: [1.0, 0.0, 0.0, 0.0],
            ..Default::default()
        }
    }

    #[test]
    fn frames_taken_while_the_imu_is_silent_are_screened_and_every_one_passed_over_is_counted() {
        let ns = Namespace::new(&format!("t-hold-{}", std::process::id())).unwrap();
        {
            let bus = Bus::open(&ns, "t-hold").unwrap();
            let mut publisher = bus.publisher(topics::MOCAP).unwrap();
            let sub = bus.subscriber(topics::MOCAP).unwrap();
            let mut est = Estimator::new(quadstate_config::EstimatorSection::default());
            let now_ns = 10_000_000_000;
            let mut broken = frame(2, now_ns - 3_000_000);
            broken.pos_world_m[2] = f64::NAN;
            let mut unnormalised = frame(4, now_ns - 1_500_000);
            unnormalised.world_from_body = [0.0; 4];
            for m in [
                frame(1, now_ns - 4_000_000),
                broken,
                frame(3, now_ns - 2_000_000),
                unnormalised,
                // Older than the frame held: refused, it does not replace it.
                frame(5, now_ns - 2_500_000),
                frame(6, now_ns + 3_600_000_000_000),
            ] {
                publisher.publish_as_is(m).unwrap();
            }
            let mut held = None;
            hold_newest_mocap(&sub, now_ns, &mut est, &mut held);
            assert_eq!(held.map(|m| m.header.seq), Some(3));
            let by = |r: RejectReason| est.rejections.by_reason[r.index()];
            assert_eq!(by(RejectReason::NonFinite), 1);
            assert_eq!(by(RejectReason::OutOfRange), 1);
            assert_eq!(by(RejectReason::StampNotIncreasing), 1);
            assert_eq!(by(RejectReason::StampInFuture), 1);
            assert_eq!(est.mocap_superseded, 1, "frame 1, replaced by frame 3");
            // The frame held is then offered as any other: it passes the same checks.
            let before = est.rejected_inputs();
            est.offer_mocap(held.unwrap());
            assert_eq!(est.rejected_inputs(), before);
        }
        quadstate_bus::remove_namespace_leftovers(&ns).unwrap();
        assert!(quadstate_bus::shm_files(&ns).is_empty());
    }
}
