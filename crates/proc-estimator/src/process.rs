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
//! - The deadline contract: a cycle over `compute_budget_us`, or whose sample came after a
//!   missed input deadline, is flagged `DEADLINE_TROUBLE` (estimate and health) and counted;
//!   `max_consecutive_misses` misses or `max_consecutive_overruns` overruns in a row stop the
//!   process with exit code 70.

use core::time::Duration;
use std::sync::atomic::Ordering;

use quadstate_bus::{topics, Bus, Listen, Sub};
use quadstate_config::Config;
use quadstate_messages::{
    estimate_flags as ef, health_flags, reject_reason as reason, Health, ImuSample, MocapSample,
    Role, StateEstimate,
};
use quadstate_rt::health::HealthSchedule;
use quadstate_rt::monitor::DeadlineLimits;
use quadstate_rt::systemd::SystemdLink;
use quadstate_rt::{
    setup_realtime, Clock, DeadlineMonitor, ExitError, MonotonicClock, RtRequest, Shutdown,
};

use crate::helper::{self, LoopSide, Queues, Shared};
use crate::Estimator;

/// How the loop waits for the next IMU sample.
enum Waiter {
    Spin,
    Event(Listen),
}

/// A sample stamped further ahead of the estimator's clock than this is rejected, ns.
pub(crate) const FUTURE_TOLERANCE_NS: u64 = 2_000_000;

/// The record `health/estimator` carries from the loop (the helper adds the percentiles).
fn health_record(h: &Health, est: &Estimator, monitor: &DeadlineMonitor, flags: u32) -> Health {
    let mut out = *h;
    est.rejections.fill(&mut out);
    out.flags = flags;
    out.deadline_misses = monitor.deadline_misses;
    out.overruns = monitor.overruns;
    out.counters = [
        u64::from(est.resets),
        est.gate_rejections(),
        est.seq_gaps,
        est.saturated_samples,
    ];
    out
}

pub fn run(config: &Config, shutdown: &Shutdown, link: &SystemdLink) -> Result<(), ExitError> {
    let es = &config.estimator;
    let ns = quadstate_bus::Namespace::new(&config.bus.namespace)
        .map_err(|e| ExitError::config(e.to_string()))?;
    let mut queues = Queues::new();
    let shared = Shared::default();
    shared
        .last_imu_rx_ns
        .store(quadstate_rt::monotonic_now_ns(), Ordering::Relaxed);
    let (loop_side, helper_side) = helper::split(&mut queues);
    let health_period_ns = (1e9 / config.health.rate_hz) as u64;
    let avoid = es.exclusive_core.then_some(es.core);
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
        let ready = ready_rx.recv().unwrap_or_else(|_| {
            Err(ExitError::bus(
                "the helper thread ended before its ports were open",
            ))
        });
        let result = ready.and_then(|()| run_loop(config, &ns, shutdown, link, loop_side, &shared));
        shared.done.store(true, Ordering::Release);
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
) -> Result<(), ExitError> {
    let es = &config.estimator;
    let bus = Bus::for_role(ns, Role::Estimator).map_err(ExitError::bus)?;
    let imu_sub: Sub<ImuSample> = bus.subscriber(topics::IMU).map_err(ExitError::bus)?;
    let mocap_sub = bus.subscriber(topics::MOCAP).map_err(ExitError::bus)?;
    let legs_sub = bus.subscriber(topics::LEGS).map_err(ExitError::bus)?;
    let mut est_pub = bus.publisher(topics::ESTIMATE).map_err(ExitError::bus)?;
    let mut schedule = HealthSchedule::new((1e9 / config.health.rate_hz) as u64);
    let waiter = if es.wait == "event" {
        Waiter::Event(bus.listener(topics::IMU_EVENT).map_err(ExitError::bus)?)
    } else {
        Waiter::Spin
    };
    let report = setup_realtime(&RtRequest {
        core: Some(es.core),
        fifo_priority: (es.fifo_priority > 0).then_some(es.fifo_priority),
        lock_memory: es.lock_memory,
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
    let mut h = Health::default();
    let mut stall = config.fault_injection.hook()?;
    let mut last_rx_ns = clock.now_ns();
    let mut last_published: Option<StateEstimate> = None;
    let mut stale_published_at = 0u64;
    let mut held_mocap: Option<MocapSample> = None;
    let mut spare: Option<Box<crate::SmoothingWindow>> = None;
    // A miss or an overrun since the last health report: DEADLINE_TROUBLE in it.
    let mut trouble = false;
    // Hands the health record to the helper when one is due (no port, no syscall here).
    let mut report_health = |h: &Health,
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
        let mut r = health_record(h, est, monitor, flags);
        r.header.stamp_ns = now;
        if q.health.enqueue(r).is_err() {
            q.dropped += 1;
        }
        schedule.sent(now, flags & !health_flags::DEADLINE_TROUBLE);
        true
    };
    link.ready("estimator: ports open, loop starting");
    while !shutdown.requested() {
        link.tick();
        let sample = match imu_sub.receive() {
            Ok(s) => s,
            Err(_) => {
                est.reject(reason::MALFORMED);
                None
            }
        };
        let now = clock.now_ns();
        // A stamp ahead of our own clock is a jump forward: fusing it would make every later,
        // honest sample look like it went backwards.
        let sample = match sample {
            Some(s) if s.header.stamp_ns > now + FUTURE_TOLERANCE_NS => {
                est.reject(reason::STAMP_IN_FUTURE);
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
                    let _ = est_pub.publish_now(e, || clock.now_ns());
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
            if report_health(&h, &est, &monitor, flags, now, &mut q) {
                trouble = false;
            }
            // Motion capture goes on while the IMU is silent: hold the newest frame, so a
            // reader that comes back after a long gap is re-initialised from a fresh pose.
            if silent_ns > monitor.limits().imu_deadline_ns {
                if let Ok((Some(m), _)) = mocap_sub.latest() {
                    held_mocap = Some(m);
                }
            }
            match &waiter {
                Waiter::Spin => core::hint::spin_loop(),
                Waiter::Event(l) => {
                    l.wait(Duration::from_micros(500));
                }
            }
            continue;
        };
        let rx_ns = now;
        last_rx_ns = rx_ns;
        shared.last_imu_rx_ns.store(rx_ns, Ordering::Relaxed);
        if let Some(m) = held_mocap.take() {
            est.offer_mocap(m);
        }
        // The sample that ends a silence the loop watched comes after a missed deadline; so
        // does one that waited in the queue longer than the deadline while the loop itself
        // was held off its core (preempted, throttled): that one is counted as a miss here.
        let waited_ns = rx_ns.saturating_sub(s.header.sent_ns);
        let late = monitor.consecutive_misses > 0 || monitor.late_sample(waited_ns);
        monitor.imu_received(rx_ns);
        // A test's stall of the cycle (off on the robot): inside the compute budget's span.
        stall.poll();
        loop {
            match legs_sub.receive() {
                Ok(Some(l)) if l.header.stamp_ns > rx_ns + FUTURE_TOLERANCE_NS => {
                    est.reject(reason::STAMP_IN_FUTURE)
                }
                Ok(Some(l)) => est.offer_legs(l),
                Ok(None) => break,
                Err(_) => {
                    est.reject(reason::MALFORMED);
                    break;
                }
            }
        }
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
        loop {
            match mocap_sub.receive() {
                Ok(Some(m)) if m.header.stamp_ns > rx_ns + FUTURE_TOLERANCE_NS => {
                    est.reject(reason::STAMP_IN_FUTURE)
                }
                Ok(Some(m)) => est.offer_mocap(m),
                Ok(None) => break,
                Err(_) => {
                    est.reject(reason::MALFORMED);
                    break;
                }
            }
        }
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
        h.cycles += 1;
        let flags = if trouble {
            health_flags::RUNNING | health_flags::DEADLINE_TROUBLE
        } else {
            health_flags::RUNNING
        };
        if report_health(&h, &est, &monitor, flags, clock.now_ns(), &mut q) {
            trouble = false;
        }
    }
    link.stopping();
    if q.dropped > 0 {
        eprintln!(
            "quadstate-estimator: {} hand-offs to the helper thread dropped (its queues were full)",
            q.dropped
        );
    }
    Ok(())
}
