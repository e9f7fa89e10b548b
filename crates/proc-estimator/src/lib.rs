//! `quadstate-estimator`: the EKF process.
//!
//! Contract:
//! - Its loop runs on `estimator.core` (pinned), optionally SCHED_FIFO with locked memory
//!   (the order and refusal rules of `quadstate-rt`), and waits for `imu` by spinning or on
//!   `imu/event` (`estimator.wait`).
//! - One `estimate` per IMU sample, stamped with the IMU sample's time of validity; its
//!   `sent_ns` is the publish time, so end-to-end latency = `sent_ns − stamp_ns`. The
//!   estimate is the prediction with that sample; the cycle's updates (gravity, legs, motion
//!   capture) run after it is published and reach the next estimate, so the IMU → estimate
//!   path holds only the prediction (offline runs do the same, in the same order).
//! - Motion capture is fused at its own time stamp: the residual is formed against the state
//!   of that time (a short history), then applied now; with
//!   `estimator.mocap_tilt_prior_sigma_rad` > 0 each frame is first levelled by the tilt the
//!   stance footholds show (`quadstate_ekf::aiding::mocap_frame`). Stance legs give the
//!   foot-on-ground and foot-at-rest updates; the accelerometer gives gravity direction near
//!   rest; a body still on no leg (`estimator.rest_*`) gets zero velocity.
//! - It never stops publishing because an input died: stale inputs are flagged; a silent IMU
//!   gives prediction-free estimates flagged `IMU_STALE`, invalid after
//!   `estimator.invalid_after_ms`. Bad samples (non-finite, stamps going backwards, duplicate
//!   sequence numbers) are rejected and counted, never fused.
//! - Steady state allocates nothing; no logging on the loop.
//!
//! - With each health record it publishes the filter's aiding status (`estimator/aiding`: one
//!   record per aiding source, from the filter's status records).
//!
//! Layout: the filter's orchestration around the EKF ([`Estimator`]), clock-free and shared
//! with the offline tools — this file (the state, initialisation, the cycle's estimate, the
//! aiding status), `inputs` (the checks of the IMU and leg samples), `mocap` (delayed fusion
//! and the reset, the footholds and the levelling), `cycle` (prediction and the per-cycle
//! updates), `rest` (the rest detector of the zero-velocity update), `planar` (the planar
//! model), `smoother` (the history's window and the fixed-lag pass); `process` is the
//! real-time loop; `helper` the thread that publishes health, the aiding status and the
//! smoothed estimate, records the latency histograms and sweeps dead nodes.
//!
//! # Example
//!
//! The estimator's orchestration without the process: a robot at rest seen by motion capture
//! every 2 ms gives valid estimates where the robot is.
//!
//! ```
//! use quadstate_config::EstimatorSection;
//! use quadstate_messages::{Header, ImuSample, MocapSample, GRAVITY_MPS2};
//! use quadstate_proc_estimator::Estimator;
//!
//! let mut est = Estimator::new(EstimatorSection::default());
//! let mut last = None;
//! for k in 0..1000u64 {
//!     let t_ns = 1_000_000_000 + k * 1_000_000;
//!     if k % 2 == 0 {
//!         est.offer_mocap(MocapSample {
//!             header: Header { seq: k / 2 + 1, stamp_ns: t_ns - 500_000, sent_ns: t_ns },
//!             pos_world_m: [0.0, 0.0, 0.32],
//!             world_from_body: [1.0, 0.0, 0.0, 0.0],
//!             ..Default::default()
//!         });
//!     }
//!     let imu = ImuSample {
//!         header: Header { seq: k + 1, stamp_ns: t_ns, sent_ns: t_ns },
//!         accel_mps2: [0.0, 0.0, GRAVITY_MPS2],
//!         ..Default::default()
//!     };
//!     last = est.step(&imu);
//! }
//! let e = last.expect("an estimate for a good sample");
//! assert!(e.is_valid());
//! assert!((e.pos_world_m[2] - 0.32).abs() < 1e-3, "{:?}", e.pos_world_m);
//! assert_eq!(est.rejected_inputs(), 0);
//! ```

mod cycle;
mod helper;
mod inputs;
mod mocap;
mod planar;
mod process;
mod rest;
mod smoother;
pub mod workload;

pub use process::run;

use heapless::Deque;
use nalgebra::Vector3;
use quadstate_ekf::planar::{PlanarEkf, PlanarLeg, PlanarParams, PlanarPose};
use quadstate_ekf::{
    align_from_accel, idx, ErrorSigma, Eskf, Mat6, NominalState, StanceLeg, UpdateError,
};
use quadstate_frames::{from_wxyz, pitch_of, wxyz};
use quadstate_messages::{
    aid_outcome, estimate_flags as ef, AidRecord, AidingStatus, Header, ImuSample, LegState,
    MocapSample, RejectReason, Rejections, StateEstimate,
};

pub use cycle::update_legs;
use cycle::{correct, cycle, predict, PendingCorrection};
pub use mocap::mocap_covariance;
pub use smoother::{smooth_window, SmoothingWindow};
use smoother::{Cycle, HISTORY};

/// The estimator's filter: the base state and the two stance feet (used with
/// `estimator.filter.stance_model = "foot_position"`; with `"foot_velocity"` the feet are
/// never placed and change nothing).
pub type Filter = Eskf<{ idx::LEGGED_DIM }>;

/// 1σ of a foot not yet placed, m (no measurement reads it before its touchdown sets it).
const UNPLACED_FOOT_SIGMA_M: f64 = 1.0;

/// An estimate without a state (initialising, or the cycle of a restart): not `VALID`, and
/// still a well-formed one, the identity rotation at the origin, so that nothing a consumer
/// reads of it is NaN or a zero quaternion (which a rotation library turns into NaN). It
/// names the inputs held, as every estimate does: what a replay rebuilds the live order from.
fn stateless(
    stamp_ns: u64,
    imu_seq: u64,
    flags: u32,
    resets: u32,
    held: (Option<MocapSample>, Option<LegState>),
) -> StateEstimate {
    StateEstimate {
        header: Header {
            stamp_ns,
            ..Default::default()
        },
        imu_seq,
        mocap_seq: held.0.map_or(0, |m| m.header.seq),
        legs_seq: held.1.map_or(0, |l| l.header.seq),
        flags: flags & !ef::VALID,
        resets,
        world_from_body: [1.0, 0.0, 0.0, 0.0],
        ..Default::default()
    }
}

/// The estimator's filter logic around the EKF, clock-free (times come with the samples).
pub struct Estimator {
    cfg: quadstate_config::EstimatorSection,
    filter: Option<Filter>,
    init_sum_accel: Vector3<f64>,
    init_sum_gyro: Vector3<f64>,
    init_n: u32,
    last_imu: Option<ImuSample>,
    latest_mocap: Option<MocapSample>,
    latest_legs: Option<LegState>,
    history: Deque<Cycle, HISTORY>,
    /// The motion-capture frame's tilt, fitted on the footholds (with
    /// `mocap_tilt_prior_sigma_rad` > 0).
    mocap_tilt: quadstate_ekf::aiding::mocap_frame::MocapFrameTilt,
    /// Per leg pair, the current stance's footholds so far.
    stance_footholds: [mocap::StanceFootholds; 2],
    /// The levelling the frames are turned by, following the fit.
    levelling: mocap::Levelling,
    pub resets: u32,
    /// Motion-capture positions rejected in a row (the reset trigger).
    mocap_rejections_in_row: u32,
    mocap_att_rejections_in_row: u32,
    /// The start of the current run of gated frames (the reset's agreement check).
    takeover: Option<mocap::TakeoverWindow>,
    /// Rejected inputs by reason (what `health/estimator` reports).
    pub rejections: Rejections,
    pub seq_gaps: u64,
    /// IMU sources that restarted (sequence numbers starting over with later stamps).
    pub imu_restarts: u64,
    /// IMU samples flagged saturated (used with inflated noise, not rejected).
    pub saturated_samples: u64,
    /// Times the filter's own state failed its check (non-finite or non-positive variance)
    /// and the filter was started again.
    pub numeric_faults: u64,
    /// Good motion-capture frames the process passed over while the IMU was silent.
    pub mocap_superseded: u64,
    reset_pending: bool,
    pending: Option<PendingCorrection>,
    /// Gate rejections already reported in an estimate's flags.
    rejections_reported: u64,
    /// The newest cycle's stamp when the fixed-lag smoother last ran.
    last_smoothed_ns: Option<u64>,
    /// The thesis's planar model, when `estimator.model = "planar"` (it then gives the
    /// published pose; the ESKF still runs for the checks, flags and its own history).
    planar: Option<PlanarEkf>,
    /// `estimator.model = "planar"`, read once.
    planar_model: bool,
    /// Cycles predicted since start (`updates_every_cycles` counts on it).
    cycles: u64,
    /// Whether the IMU has been still (the zero-velocity update on no leg, the zero rate).
    rest: rest::RestDetector,
    /// The smoother's window when it runs in place ([`Estimator::smooth_lagged`]), boxed
    /// (it is as large as the history) and taken out while in use.
    window: Option<Box<SmoothingWindow>>,
}

impl Estimator {
    pub fn new(cfg: quadstate_config::EstimatorSection) -> Self {
        let cfg_model_is_planar = cfg.model == quadstate_config::ProcessModel::Planar;
        let mocap_tilt = quadstate_ekf::aiding::mocap_frame::MocapFrameTilt::new(
            cfg.mocap_tilt_prior_sigma_rad,
            cfg.foothold_sigma_m,
            cfg.foothold_patch_m,
        );
        Self {
            cfg,
            filter: None,
            init_sum_accel: Vector3::zeros(),
            init_sum_gyro: Vector3::zeros(),
            init_n: 0,
            last_imu: None,
            latest_mocap: None,
            latest_legs: None,
            history: Deque::new(),
            mocap_tilt,
            stance_footholds: [mocap::StanceFootholds::default(); 2],
            levelling: mocap::Levelling::default(),
            resets: 0,
            mocap_rejections_in_row: 0,
            mocap_att_rejections_in_row: 0,
            takeover: None,
            rejections: Rejections::default(),
            seq_gaps: 0,
            imu_restarts: 0,
            saturated_samples: 0,
            numeric_faults: 0,
            mocap_superseded: 0,
            reset_pending: false,
            pending: None,
            rejections_reported: 0,
            last_smoothed_ns: None,
            planar: None,
            planar_model: cfg_model_is_planar,
            cycles: 0,
            rest: rest::RestDetector::default(),
            window: Some(Box::default()),
        }
    }

    /// The filter's parameters from the config. With the gravity and leg updates on one cycle
    /// in n, their noise is divided by √n: the same information per second from n times
    /// fewer updates (the measurements' noise is white at these rates).
    fn filter_params(&self) -> quadstate_ekf::FilterParams {
        let mut p = self.cfg.filter.params();
        let k = 1.0 / f64::from(self.cfg.updates_every_cycles.max(1)).sqrt();
        p.gravity_sigma_mps2 *= k;
        p.gravity_sigma_per_dev *= k;
        p.gravity_sigma_per_rate *= k;
        p.leg_height_sigma_m *= k;
        p.leg_vel_sigma_mps *= k;
        p
    }

    /// A filter at `x`: with the feet as states if the stance model uses them, else with
    /// only the base state in use (the cost of the base filter).
    fn new_filter(&self, x: NominalState, sigma: ErrorSigma) -> Filter {
        let f = Filter::new(
            self.filter_params(),
            x,
            &sigma.legged(UNPLACED_FOOT_SIGMA_M),
        );
        match self.cfg.filter.stance_model {
            quadstate_config::StanceModel::FootPosition => f,
            quadstate_config::StanceModel::FootVelocity => f.without_feet(),
        }
    }

    /// After a start, a gap, a reset or a restart: the cycles kept, the stillness seen and
    /// the open stances' footholds belong to a past the filter no longer continues.
    fn forget_the_past(&mut self) {
        self.history.clear();
        self.rest = rest::RestDetector::default();
        self.stance_footholds = [mocap::StanceFootholds::default(); 2];
    }

    fn fresh(stamp_ns: u64, now_ns: u64, limit_ms: f64) -> bool {
        (now_ns.saturating_sub(stamp_ns) as f64) < limit_ms * 1e6
    }

    /// One IMU sample in; the estimate out (`None` when the sample was rejected). Same as
    /// [`Estimator::predict_estimate`] then [`Estimator::correct`]: the estimate is the
    /// prediction, the cycle's updates reach the next one (as in the process).
    pub fn step(&mut self, s: &ImuSample) -> Option<StateEstimate> {
        let e = self.predict_estimate(s);
        self.correct();
        e
    }

    /// Applies the updates of the last predicted cycle (gravity direction, stance legs, at
    /// rest zero velocity and zero rate) and
    /// keeps the cycle in the history. The process calls it after publishing the estimate, so
    /// the updates' cost is off the IMU → estimate path.
    pub fn correct(&mut self) {
        let Some(p) = self.pending.take() else {
            return;
        };
        let Some(f) = self.filter.as_mut() else {
            return;
        };
        // Judged here, off the IMU → estimate path, on every predicted sample in order; the
        // verdict stays with the cycle for a re-run.
        let at_rest = self.rest.step(&self.cfg, &p.imu, p.dt_s);
        if p.updates {
            correct(f, &self.cfg, &p.imu, p.legs.as_ref(), at_rest);
        }
        if self.history.is_full() {
            self.history.pop_front();
        }
        let _ = self.history.push_back(Cycle {
            stamp_ns: p.stamp_ns,
            dt_s: p.dt_s,
            imu: p.imu,
            legs: p.legs,
            updates: p.updates,
            at_rest,
            after: f.clone(),
        });
    }

    /// The latency-critical half of a cycle: checks the sample, predicts, and returns the
    /// estimate; [`Estimator::correct`] does the rest.
    pub fn predict_estimate(&mut self, s: &ImuSample) -> Option<StateEstimate> {
        // A caller that skipped `correct` still gets every update, in order.
        self.correct();
        if !self.imu_ok(s) {
            return None;
        }
        let gyro = Vector3::from(s.gyro_radps);
        let accel = Vector3::from(s.accel_mps2);
        let now = s.header.stamp_ns;
        let mut flags = 0u32;
        let mocap_fresh = self
            .latest_mocap
            .is_some_and(|m| Self::fresh(m.header.stamp_ns, now, self.cfg.mocap_stale_ms));
        let legs_fresh = self
            .latest_legs
            .is_some_and(|l| Self::fresh(l.header.stamp_ns, now, self.cfg.legs_stale_ms));
        if !mocap_fresh {
            flags |= ef::MOCAP_STALE;
        }
        if !legs_fresh {
            flags |= ef::LEGS_STALE;
        }
        let gap_ns = self.last_imu.map_or(0, |l| now - l.header.stamp_ns);
        if s.flags & quadstate_messages::imu_flags::SATURATED != 0 {
            self.saturated_samples += 1;
        }
        // A long IMU gap invalidates the integrated pose and velocity. With fresh motion
        // capture: re-initialise them from it at once, keeping the biases (and their
        // covariance), which a gap does not change. Without: start over from the alignment.
        if self.filter.is_some() && gap_ns as f64 > self.cfg.invalid_after_ms * 1e6 {
            self.forget_the_past();
            self.resets += 1;
            flags |= ef::RESET;
            match (self.filter.as_mut(), self.latest_mocap) {
                (Some(f), Some(m)) if mocap_fresh => {
                    f.x.vel_world_mps = Vector3::zeros();
                    f.reset_attitude(&from_wxyz(m.world_from_body), 0.01);
                    f.reset_position(&Vector3::from(m.pos_world_m), 0.005, 0.5);
                    self.last_imu = Some(*s);
                    return Some(self.estimate(s, flags));
                }
                _ => {
                    self.filter = None;
                    self.init_n = 0;
                    self.init_sum_accel = Vector3::zeros();
                    self.init_sum_gyro = Vector3::zeros();
                }
            }
        }
        self.last_imu = Some(*s);
        // Started (or restarted) while the robot moves: the static alignment would be wrong and
        // slow, so take the pose from fresh motion capture at once; the biases start at zero
        // with their turn-on uncertainty.
        let moving =
            gyro.norm() > 0.3 || (accel.norm() - quadstate_messages::GRAVITY_MPS2).abs() > 3.0;
        if let (None, true, Some(m)) = (
            self.filter.as_ref(),
            moving && mocap_fresh,
            self.latest_mocap,
        ) {
            self.filter = Some(self.filter_from_mocap(&m));
            self.forget_the_past();
            return Some(self.estimate(s, flags));
        }
        let Some(f) = self.filter.as_mut() else {
            self.init_sum_accel += accel;
            self.init_sum_gyro += gyro;
            self.init_n += 1;
            if self.init_n >= self.cfg.init_samples {
                let n = f64::from(self.init_n);
                let yaw = self
                    .latest_mocap
                    .map_or(0.0, |m| from_wxyz(m.world_from_body).euler_angles().2);
                let pos = match self.latest_mocap {
                    Some(m) if mocap_fresh => Vector3::from(m.pos_world_m),
                    _ => Vector3::new(0.0, 0.0, self.cfg.leg_free_length_m),
                };
                let x = NominalState {
                    world_from_body: align_from_accel(&(self.init_sum_accel / n), yaw),
                    pos_world_m: pos,
                    vel_world_mps: Vector3::zeros(),
                    gyro_bias_radps: self.init_sum_gyro / n,
                    accel_bias_mps2: Vector3::zeros(),
                };
                let sigma = ErrorSigma {
                    att_rad: 0.01,
                    pos_m: if mocap_fresh { 0.005 } else { 0.05 },
                    vel_mps: 0.02,
                    gyro_bias_radps: 0.002,
                    accel_bias_mps2: 0.05,
                };
                self.filter = Some(self.new_filter(x, sigma));
                self.forget_the_past();
            }
            return Some(stateless(
                now,
                s.header.seq,
                flags | ef::INITIALISING,
                self.resets,
                (self.latest_mocap, self.latest_legs),
            ));
        };
        if core::mem::take(&mut self.reset_pending) {
            flags |= ef::RESET;
        }
        let dt_s = gap_ns as f64 * 1e-9;
        let legs = if legs_fresh { self.latest_legs } else { None };
        predict(f, s, dt_s);
        // The filter's own state checked every cycle (after the previous cycle's updates and
        // this prediction): a broken one is never published as valid.
        if f.check().is_err() {
            return Some(self.restart_after_numeric_fault(s, flags, mocap_fresh));
        }
        self.cycles += 1;
        self.pending = Some(PendingCorrection {
            stamp_ns: now,
            dt_s,
            imu: *s,
            legs,
            updates: self.cycles % u64::from(self.cfg.updates_every_cycles.max(1)) == 0,
        });
        // Rejections since the last estimate (updates of the previous cycle, motion capture).
        if f.rejected > self.rejections_reported {
            flags |= ef::MEAS_REJECTED;
            self.rejections_reported = f.rejected;
        }
        let mut e = self.estimate(s, flags);
        if self.planar_model {
            self.planar_cycle(s, dt_s, legs.as_ref(), &mut e);
        }
        Some(e)
    }

    /// A filter started from a motion-capture pose (for a start while moving and a restart):
    /// zero velocity and biases, with their start-up uncertainty.
    fn filter_from_mocap(&self, m: &MocapSample) -> Filter {
        let x = NominalState {
            world_from_body: from_wxyz(m.world_from_body),
            pos_world_m: Vector3::from(m.pos_world_m),
            vel_world_mps: Vector3::zeros(),
            gyro_bias_radps: Vector3::zeros(),
            accel_bias_mps2: Vector3::zeros(),
        };
        let sigma = ErrorSigma {
            att_rad: 0.01,
            pos_m: 0.005,
            vel_mps: 0.5,
            gyro_bias_radps: 0.005,
            accel_bias_mps2: 0.1,
        };
        self.new_filter(x, sigma)
    }

    /// The filter's state failed its check: count it, drop it and start again from the best
    /// measurement there is — fresh motion capture (its pose, zero velocity and biases, their
    /// start-up uncertainty), else the static alignment from the next samples. The estimate
    /// of this cycle is not valid (`RESET`, `INITIALISING`).
    fn restart_after_numeric_fault(
        &mut self,
        s: &ImuSample,
        flags: u32,
        mocap_fresh: bool,
    ) -> StateEstimate {
        self.numeric_faults += 1;
        self.resets += 1;
        self.forget_the_past();
        self.pending = None;
        self.init_n = 0;
        self.init_sum_accel = Vector3::zeros();
        self.init_sum_gyro = Vector3::zeros();
        self.filter = match self.latest_mocap {
            Some(m) if mocap_fresh => Some(self.filter_from_mocap(&m)),
            _ => None,
        };
        self.reset_pending = self.filter.is_some();
        stateless(
            s.header.stamp_ns,
            s.header.seq,
            (flags | ef::RESET | ef::INITIALISING) & !ef::VALID,
            self.resets,
            (self.latest_mocap, self.latest_legs),
        )
    }

    /// The estimate of the filter as it is now, for sample `s`.
    fn estimate(&self, s: &ImuSample, flags: u32) -> StateEstimate {
        let Some(f) = self.filter.as_ref() else {
            return stateless(
                s.header.stamp_ns,
                s.header.seq,
                flags | ef::INITIALISING,
                self.resets,
                (self.latest_mocap, self.latest_legs),
            );
        };
        // With the gyro scale stage, its share too.
        let sigma2 = f.variances();
        // At the sample's stamp: past the IMU's own delay.
        let x = quadstate_ekf::latency::ahead(&f.x, &f.last_gyro_body_radps, self.cfg.imu_delay_s);
        StateEstimate {
            header: Header {
                stamp_ns: s.header.stamp_ns,
                ..Default::default()
            },
            world_from_body: wxyz(&x.world_from_body),
            pos_world_m: x.pos_world_m.into(),
            vel_world_mps: x.vel_world_mps.into(),
            gyro_body_radps: f.last_gyro_body_radps.into(),
            gyro_bias_radps: x.gyro_bias_radps.into(),
            accel_bias_mps2: x.accel_bias_mps2.into(),
            cov_diag: core::array::from_fn(|i| sigma2[i]),
            imu_seq: s.header.seq,
            mocap_seq: self.latest_mocap.map_or(0, |m| m.header.seq),
            legs_seq: self.latest_legs.map_or(0, |l| l.header.seq),
            compute_ns: 0,
            flags: flags | ef::VALID,
            resets: self.resets,
            rejected: f.rejected as u32,
        }
    }

    /// The planar model, once started (`estimator.model = "planar"`).
    pub fn planar(&self) -> Option<&PlanarEkf> {
        self.planar.as_ref()
    }

    /// The filter (state and full covariance) after the last cycle; `None` while aligning.
    pub fn filter(&self) -> Option<&Filter> {
        self.filter.as_ref()
    }

    /// The sequence number of the newest motion-capture frame taken (0: none yet).
    pub fn newest_mocap_seq(&self) -> u64 {
        self.latest_mocap.map_or(0, |m| m.header.seq)
    }

    pub fn gate_rejections(&self) -> u64 {
        self.filter.as_ref().map_or(0, |f| f.rejected)
    }

    /// The filter's aiding status as `estimator/aiding` carries it, stamped `now_ns` (every
    /// record empty before the filter starts).
    pub fn aiding_status(&self, now_ns: u64) -> AidingStatus {
        let mut out = AidingStatus {
            header: Header {
                stamp_ns: now_ns,
                ..Default::default()
            },
            ..Default::default()
        };
        let Some(f) = self.filter.as_ref() else {
            return out;
        };
        for (slot, (_, s)) in out.sources.iter_mut().zip(f.status.iter()) {
            *slot = AidRecord {
                last_outcome: s.last_outcome.map_or(aid_outcome::NONE, |o| o as u8),
                innovation_dim: s.innovation_dim,
                _pad: [0; 6],
                innovation: s.innovation,
                nis: s.nis,
                fused: s.fused,
                gated: s.gated,
                singular: s.singular,
                not_applicable: s.not_applicable,
                last_fused_ns: s.last_fused_ns.unwrap_or(0),
            };
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use quadstate_messages::GRAVITY_MPS2;

    fn imu(seq: u64, t_ns: u64) -> ImuSample {
        ImuSample {
            header: Header {
                seq,
                stamp_ns: t_ns,
                sent_ns: t_ns,
            },
            accel_mps2: [0.0, 0.0, GRAVITY_MPS2],
            ..Default::default()
        }
    }

    fn mocap(seq: u64, t_ns: u64) -> MocapSample {
        MocapSample {
            header: Header {
                seq,
                stamp_ns: t_ns,
                sent_ns: t_ns,
            },
            pos_world_m: [0.0, 0.0, 0.32],
            world_from_body: [1.0, 0.0, 0.0, 0.0],
            ..Default::default()
        }
    }

    /// Runs `ms` milliseconds of a robot at rest seen by motion capture every 2 ms.
    fn feed(e: &mut Estimator, from_ms: u64, ms: u64) -> Option<StateEstimate> {
        let mut last = None;
        for k in from_ms..from_ms + ms {
            let t = 1_000_000_000 + k * 1_000_000;
            if k % 2 == 0 {
                e.offer_mocap(mocap(k / 2 + 1, t - 500_000));
            }
            last = e.step(&imu(k + 1, t));
        }
        last
    }

    /// The robot's estimator turning in yaw, back and forth (2 rad/s peak, 0.5 Hz: a bias
    /// cannot stand for a scale error), its gyro's z reading 2 % high, motion capture giving
    /// the true attitude every 2 ms: the z scale it ends with and its largest attitude error
    /// over the last 5 s, with the gyro scale stage's key at `sigma` (0: off).
    fn turning_with_a_scale_error(sigma: f64) -> (Option<Vector3<f64>>, f64) {
        let mut cfg = quadstate_config::EstimatorSection::default();
        cfg.init_samples = 100;
        cfg.filter.gyro_scale_sigma = sigma;
        let mut e = Estimator::new(cfg);
        let dt = 1e-3;
        let (mut yaw, mut worst_deg) = (0.0f64, 0.0f64);
        for k in 0..20_000u64 {
            let t_s = k as f64 * dt;
            let t_ns = 1_000_000_000 + k * 1_000_000;
            // At rest for the alignment, then turning.
            let rate = if t_s < 0.5 {
                0.0
            } else {
                2.0 * (2.0 * core::f64::consts::PI * 0.5 * (t_s - 0.5)).sin()
            };
            yaw += rate * dt;
            let truth = [(yaw / 2.0).cos(), 0.0, 0.0, (yaw / 2.0).sin()];
            if k % 2 == 0 {
                let mut m = mocap(k / 2 + 1, t_ns);
                m.world_from_body = truth;
                e.offer_mocap(m);
            }
            let mut s = imu(k + 1, t_ns);
            s.gyro_radps = [0.0, 0.0, 1.02 * rate];
            if let Some(est) = e.step(&s) {
                if t_s > 15.0 && est.is_valid() {
                    let err = from_wxyz(est.world_from_body).angle_to(&from_wxyz(truth));
                    worst_deg = worst_deg.max(err.to_degrees());
                }
            }
        }
        (e.filter().and_then(|f| f.gyro_scale()), worst_deg)
    }

    #[test]
    fn the_robots_estimator_learns_a_gyro_scale_error_when_the_stage_key_is_set() {
        let (learned, with_deg) = turning_with_a_scale_error(0.01);
        let (none, without_deg) = turning_with_a_scale_error(0.0);
        eprintln!(
            "learned {learned:?}, attitude error {with_deg:.4}° with the stage, {without_deg:.4}° without"
        );
        assert!(none.is_none());
        let s = learned.expect("the stage runs when its key is set");
        assert!((s.z - 0.02).abs() < 0.002, "z scale {}", s.z);
        assert!(s.x.abs() < 0.002 && s.y.abs() < 0.002, "{s:?}");
        // Motion capture holds the attitude either way; the stage takes the scale's share out
        // of what is left between frames (measured 0.0004° against 0.0233°).
        assert!(
            with_deg < without_deg / 10.0,
            "{with_deg}° against {without_deg}°"
        );
    }

    #[test]
    fn a_motion_capture_frame_older_than_the_history_is_refused_as_too_late_and_changes_nothing() {
        let mut cfg = quadstate_config::EstimatorSection::default();
        cfg.init_samples = 100;
        let mut e = Estimator::new(cfg);
        let last = feed(&mut e, 0, 400).expect("estimates");
        assert!(last.flags & ef::VALID != 0);
        // Then the stream falls behind: 200 ms of IMU with no frame.
        for k in 400..600u64 {
            e.step(&imu(k + 1, 1_000_000_000 + k * 1_000_000));
        }
        let oldest_ns = e.history.front().map(|c| c.stamp_ns).expect("a history");
        let before = e.filter().cloned().expect("a filter");
        // The next frame, 10 cm off and stamped just before the oldest cycle kept (newer than
        // the last frame): fused now it would move the state; it must be refused, counted.
        let mut late = mocap(10_000, oldest_ns - 1);
        late.pos_world_m[0] += 0.1;
        e.offer_mocap(late);
        assert_eq!(e.rejections.of(RejectReason::TooLate), 1);
        let after = e.filter().expect("a filter");
        assert_eq!(after.x, before.x);
        assert_eq!(after.p, before.p);
        // A frame within the history is fused at its own time, as before (0.1 mm off: after
        // 200 ms without a frame the position is known to about that, so it passes the gate).
        let mut within = mocap(10_001, oldest_ns + 1);
        within.pos_world_m[0] += 0.0001;
        e.offer_mocap(within);
        assert_eq!(e.rejections.of(RejectReason::TooLate), 1);
        assert_ne!(e.filter().expect("a filter").x, before.x);
    }

    /// A leg sample, both legs 0.3 m long and still, with these contact flags.
    fn legs_of_length_0_3(seq: u64, t_ns: u64, contact: [u8; 2]) -> LegState {
        LegState {
            header: Header {
                seq,
                stamp_ns: t_ns,
                sent_ns: t_ns,
            },
            length_m: [0.3; 2],
            contact,
            ..Default::default()
        }
    }

    /// A body carried along x over a level floor (still until 0.3 s, then 0.2 s at 5 m/s²,
    /// then 1 m/s to 20 s, the IMU reading the same), its leg pairs in stance in turn
    /// (100 ms each), seen by a camera frame tilted by `mocap_from_world`: the estimator
    /// after it. (The legs' rates are not the motion's: their updates are
    /// given noise enough not to weigh.)
    fn carried_past_a_tilted_camera(
        prior_sigma_rad: f64,
        mocap_from_world: nalgebra::UnitQuaternion<f64>,
    ) -> Estimator {
        let mut cfg = quadstate_config::EstimatorSection::default();
        cfg.init_samples = 100;
        cfg.mocap_tilt_prior_sigma_rad = prior_sigma_rad;
        cfg.foothold_sigma_m = 0.005;
        cfg.foothold_patch_m = 0.5;
        cfg.filter.leg_height_sigma_m = 100.0;
        cfg.filter.leg_vel_sigma_mps = 100.0;
        let mut e = Estimator::new(cfg);
        let x_at = |k: u64| {
            let t_s = k.saturating_sub(300) as f64 * 1e-3;
            if t_s < 0.2 {
                2.5 * t_s * t_s
            } else {
                0.1 + (t_s - 0.2)
            }
        };
        for k in 0..20_000u64 {
            let t = 1_000_000_000 + k * 1_000_000;
            let stance_pair = ((k / 100) % 2) as usize;
            let mut contact = [0u8; 2];
            contact[stance_pair] = 1;
            e.offer_legs(legs_of_length_0_3(k + 1, t, contact));
            let mut s = imu(k + 1, t);
            if (300..500).contains(&k) {
                s.accel_mps2[0] = 5.0;
            }
            e.step(&s);
            if k % 8 == 4 {
                // The feet, 0.3 m below the hips, are on the floor (z = 0); the frame is
                // 2 ms old.
                let pos_world_m = Vector3::new(x_at(k - 2), 0.0, 0.3);
                let mut m = mocap(k / 8 + 1, t - 2_000_000);
                m.pos_world_m = (mocap_from_world * pos_world_m).into();
                let q = mocap_from_world;
                m.world_from_body = [q.w, q.i, q.j, q.k];
                e.offer_mocap(m);
            }
        }
        e
    }

    #[test]
    fn a_camera_frame_tilted_against_the_floor_is_levelled_from_the_footholds() {
        let mocap_from_world =
            nalgebra::UnitQuaternion::from_euler_angles(0.0, 0.1f64.to_radians(), 0.0);
        let e = carried_past_a_tilted_camera(0.002, mocap_from_world);
        // The levelling follows the fit slowly enough that no frame is gated for its steps
        // (turned at once, each step moved the frames far from the origin by more than
        // the gate: 198 frames gated, 5 resets).
        assert_eq!((e.rejections.of(RejectReason::Gated), e.resets), (0, 0));
        let fit = e.mocap_frame_fit();
        let (footholds, patches) = (fit.footholds, fit.patches);
        // One foothold per stance: 100 stances of each pair in 20 s (the first ones before
        // the filter's alignment has a history, the last one still open). A patch closes
        // when the body has gone more than 0.5 m from where it stood at the patch's first
        // foothold, so at each 0.6 m (six stances of 0.1 m) of the 19.6 m travelled.
        assert!((195..=200).contains(&footholds), "{footholds}");
        assert!((31..=33).contains(&patches), "{patches}");
        let up = fit.world_from_mocap * (mocap_from_world * Vector3::z());
        let left_deg = up.angle(&Vector3::z()).to_degrees();
        assert!(left_deg < 0.002, "{left_deg}° of the camera's 0.1° left");
        // With the key at 0 the frame is taken as calibrated.
        let off = carried_past_a_tilted_camera(0.0, mocap_from_world).mocap_frame_fit();
        assert_eq!(
            (off.world_from_mocap, off.footholds, off.patches),
            (nalgebra::UnitQuaternion::identity(), 0, 0)
        );
    }

    #[test]
    fn with_updates_every_second_cycle_they_run_every_other_cycle_with_the_same_information() {
        let legs = |k: u64| LegState {
            header: Header {
                seq: k + 1,
                stamp_ns: 1_000_000_000 + k * 1_000_000,
                sent_ns: 1_000_000_000 + k * 1_000_000,
            },
            length_m: [0.32; 2],
            contact: [1, 1],
            ..Default::default()
        };
        let run = |n: u32| {
            let mut cfg = quadstate_config::EstimatorSection {
                updates_every_cycles: n,
                ..Default::default()
            };
            cfg.init_samples = 100;
            let mut e = Estimator::new(cfg);
            for k in 0..400 {
                e.offer_legs(legs(k));
                e.step(&imu(k + 1, 1_000_000_000 + k * 1_000_000));
            }
            e
        };
        let (every, second) = (run(1), run(2));
        let flags: Vec<bool> = second.history.iter().map(|c| c.updates).collect();
        assert!(flags.len() > 10);
        assert!(flags.windows(2).all(|w| w[0] != w[1]), "{flags:?}");
        assert!(every.history.iter().all(|c| c.updates));
        // Half the stance-leg height updates, each with its noise divided by √2: the same
        // information per second, so the height is as certain (and not the same run twice).
        let var_z = |e: &Estimator| {
            e.filter()
                .map(|f| f.cov_of(quadstate_ekf::Block::Pos)[(2, 2)])
                .unwrap_or(0.0)
        };
        let (a, b) = (var_z(&every), var_z(&second));
        assert!(a > 0.0 && (b / a - 1.0).abs() < 0.05, "{b} vs {a}");
        assert!(a != b);
    }

    #[test]
    fn with_the_planar_model_selected_the_published_pose_is_the_planar_filters() {
        let cfg = quadstate_config::EstimatorSection {
            model: quadstate_config::ProcessModel::Planar,
            ..Default::default()
        };
        let mut e = Estimator::new(cfg);
        let est = feed(&mut e, 0, 1000).unwrap();
        assert!(est.is_valid());
        let p = e.planar.as_ref().expect("planar filter started");
        // The plane's state, as published: pitch only, y = 0, its own variances.
        assert_eq!(est.pos_world_m, [p.x[0], 0.0, p.x[1]]);
        assert_eq!(est.cov_diag[0], 0.0);
        assert_eq!(est.cov_diag[1], p.p[(2, 2)]);
        // At rest where motion capture sees it (no legs: the model is ballistic between
        // frames, and the frames hold it).
        assert!((est.pos_world_m[2] - 0.32).abs() < 0.002, "{est:?}");
        assert!(from_wxyz(est.world_from_body).angle() < 0.002, "{est:?}");
        // The 3D filter still runs underneath (its alignment, flags and history).
        assert!(e.filter.is_some());
    }

    #[test]
    fn a_corrupted_state_is_reset_from_motion_capture_and_recovers() {
        let mut e = Estimator::new(quadstate_config::EstimatorSection::default());
        let est = feed(&mut e, 0, 800).unwrap();
        assert!(est.is_valid());
        // Corrupt the state: 20° of pitch and 30 cm of position, with a confident covariance.
        if let Some(f) = e.filter.as_mut() {
            f.x.world_from_body = nalgebra::UnitQuaternion::from_euler_angles(0.0, 0.35, 0.0);
            f.x.pos_world_m.x += 0.3;
            f.p *= 1e-6;
        }
        // The corruption is older than the delayed-fusion history (else the replay undoes it).
        e.history.clear();
        let est = feed(&mut e, 800, 200).unwrap();
        assert!(e.resets >= 1, "no reset");
        let q = from_wxyz(est.world_from_body);
        assert!(
            q.angle().to_degrees() < 0.5,
            "attitude still {}°",
            q.angle().to_degrees()
        );
        assert!(
            (est.pos_world_m[0]).abs() < 0.005,
            "position still {}",
            est.pos_world_m[0]
        );
    }

    #[test]
    fn an_estimate_without_a_state_is_invalid_but_well_formed() {
        let mut e = Estimator::new(quadstate_config::EstimatorSection::default());
        let first = e.step(&imu(1, 1_000_000_000)).unwrap();
        assert_ne!(first.flags & ef::INITIALISING, 0);
        assert!(!first.is_valid());
        assert!(first.is_finite(), "{first:?}");
        assert_eq!(first.world_from_body, [1.0, 0.0, 0.0, 0.0]);
    }

    #[test]
    fn a_stream_that_moves_otherwise_than_the_imu_never_takes_over_the_state() {
        let mut e = Estimator::new(quadstate_config::EstimatorSection::default());
        assert!(feed(&mut e, 0, 800).unwrap().is_valid());
        let resets = e.resets;
        // A foreign stream: 30 cm away and drifting at 0.5 m/s, turning at 20°/s, while the
        // IMU says the robot stands still.
        let mut last = None;
        for k in 800..2800u64 {
            let t = 1_000_000_000 + k * 1_000_000;
            if k % 2 == 0 {
                let dt = (k - 800) as f64 * 1e-3;
                let mut m = mocap(k / 2 + 1, t - 500_000);
                m.pos_world_m[0] = 0.3 + 0.5 * dt;
                let q = nalgebra::UnitQuaternion::from_euler_angles(0.0, 0.0, 0.35 * dt);
                m.world_from_body = quadstate_frames::wxyz(&q);
                e.offer_mocap(m);
            }
            last = e.step(&imu(k + 1, t));
        }
        let est = last.unwrap();
        assert_eq!(e.resets, resets, "the foreign stream took over");
        let refused = e.rejections.of(RejectReason::Inconsistent);
        assert!(refused >= 10, "{refused} takeovers refused");
        assert!(est.pos_world_m[0].abs() < 0.05, "{:?}", est.pos_world_m);
        assert!(from_wxyz(est.world_from_body).angle() < 0.02, "{est:?}");
        // The same offset without the motion (a camera re-calibrated, a state that drifted)
        // is taken at once after the run of gated frames.
        for k in 2800..3000u64 {
            let t = 1_000_000_000 + k * 1_000_000;
            if k % 2 == 0 {
                let mut m = mocap(k / 2 + 1, t - 500_000);
                m.pos_world_m[0] = 0.3;
                e.offer_mocap(m);
            }
            last = e.step(&imu(k + 1, t));
        }
        assert_eq!(e.resets, resets + 1);
        assert!((last.unwrap().pos_world_m[0] - 0.3).abs() < 0.01);
    }

    #[test]
    fn the_aiding_status_on_the_wire_names_and_codes_each_source_as_the_filter_does() {
        use quadstate_ekf::{AidOutcome, AidSource};
        use quadstate_messages::aid_source;
        assert_eq!(AidSource::COUNT, aid_source::COUNT);
        for (i, s) in AidSource::ALL.into_iter().enumerate() {
            assert_eq!((s as usize, s.name()), (i, aid_source::NAMES[i]));
        }
        for (o, code) in [
            (AidOutcome::Fused, aid_outcome::FUSED),
            (AidOutcome::Gated, aid_outcome::GATED),
            (AidOutcome::Singular, aid_outcome::SINGULAR),
            (AidOutcome::NotApplicable, aid_outcome::NOT_APPLICABLE),
        ] {
            assert_eq!(o as u8, code, "{o:?}");
        }
    }

    #[test]
    fn a_robot_at_rest_under_motion_capture_reports_each_source_fused_at_its_last_cycle() {
        let mut e = Estimator::new(quadstate_config::EstimatorSection::default());
        assert_eq!(
            e.aiding_status(1).sources[0].fused,
            0,
            "no filter, no records"
        );
        feed(&mut e, 0, 1000);
        let a = e.aiding_status(7);
        assert_eq!(a.header.stamp_ns, 7);
        let last_cycle_ns = 1_000_000_000 + 999 * 1_000_000;
        let f = e.filter().unwrap();
        for source in [
            quadstate_ekf::AidSource::MocapAttitude,
            quadstate_ekf::AidSource::MocapPosition,
            quadstate_ekf::AidSource::Gravity,
        ] {
            let r = &a.sources[source as usize];
            let s = f.status.get(source);
            assert!(r.fused > 100, "{source:?}: {r:?}");
            assert_eq!((r.fused, r.gated), (s.fused, s.gated), "{source:?}");
            assert_eq!(r.last_outcome, aid_outcome::FUSED, "{source:?}");
            // Motion capture every 2 ms: fused within the last two cycles.
            assert!(
                last_cycle_ns - r.last_fused_ns <= 2_000_000,
                "{source:?} last fused at {}",
                r.last_fused_ns
            );
        }
        // No legs, no magnetometer, no zero-velocity or zero-rate pseudo-measurement here.
        for source in [
            quadstate_ekf::AidSource::StanceLeg,
            quadstate_ekf::AidSource::Magnetometer,
            quadstate_ekf::AidSource::ZeroVelocity,
            quadstate_ekf::AidSource::ZeroRate,
        ] {
            let r = &a.sources[source as usize];
            assert_eq!(
                (r.fused, r.last_outcome),
                (0, aid_outcome::NONE),
                "{source:?}"
            );
        }
    }

    /// A body at rest is shoved (0.1 s at 5 m/s² up: 0.5 m/s the filter integrates, with
    /// nothing to correct it), then lies still for 1 s, under the estimator settings `cfg`:
    /// its estimated vertical velocity after, and the zero-velocity updates fused.
    /// `contact`: the legs' flags (None: no leg data at all).
    fn shoved_then_still(
        mut cfg: quadstate_config::EstimatorSection,
        contact: Option<[u8; 2]>,
    ) -> (f64, u64) {
        cfg.init_samples = 100;
        let mut e = Estimator::new(cfg);
        for k in 0..1300u64 {
            let t = 1_000_000_000 + k * 1_000_000;
            if let Some(contact) = contact {
                e.offer_legs(legs_of_length_0_3(k + 1, t, contact));
            }
            let mut s = imu(k + 1, t);
            if (200..300).contains(&k) {
                s.accel_mps2[2] += 5.0;
            }
            e.step(&s);
        }
        let vz = e.filter().map_or(f64::NAN, |f| f.x.vel_world_mps.z);
        let fused =
            e.aiding_status(0).sources[quadstate_ekf::AidSource::ZeroVelocity as usize].fused;
        (vz, fused)
    }

    #[test]
    fn a_body_lying_still_on_no_leg_has_its_velocity_held_at_zero() {
        // With the estimator settings that ship: the robot's and the simulated robot's.
        for (name, text) in [
            ("robot.toml", include_str!("../../../config/robot.toml")),
            ("sim.toml", include_str!("../../../config/sim.toml")),
        ] {
            let shipped = quadstate_config::Config::parse(text, std::path::Path::new(name))
                .unwrap()
                .estimator;
            assert_eq!(shipped.rest_velocity_sigma_mps, 0.02, "{name}");
            // With no leg data, and with legs that report no contact (a robot on its back).
            for contact in [None, Some([0, 0])] {
                let (held, fused) = shoved_then_still(shipped.clone(), contact);
                assert!(
                    held.abs() < 0.01,
                    "{name}, {contact:?}: {held} m/s after 1 s still"
                );
                // The low-pass (τ = 50 ms) forgets the shove's 5 m/s² to within 0.3 in
                // 0.14 s, and rest is judged after 0.2 s still after that: about 0.66 s of
                // the 1 s.
                assert!((600..=700).contains(&fused), "{name}, {contact:?}: {fused}");
            }
            // On a leg the stance update holds the body; the rest update stays out of it.
            let (_, on_a_leg) = shoved_then_still(shipped.clone(), Some([1, 0]));
            assert_eq!(on_a_leg, 0, "{name}");
            // Off, the shove's 0.5 m/s stays.
            let mut off = shipped;
            off.rest_velocity_sigma_mps = 0.0;
            let (unheld, none) = shoved_then_still(off, None);
            assert!((unheld - 0.5).abs() < 0.05, "{name}: {unheld}");
            assert_eq!(none, 0, "{name}");
        }
    }

    /// A still, level robot whose gyro starts reading 0.01 rad/s about z at 0.5 s (a bias
    /// that moved after the start's alignment), with the robot's estimator settings and the
    /// zero-rate update's 1σ `sigma` (0: off), for 4 s: its gyro bias about z at the end, the
    /// yaw it turned in the last second, and the zero-rate updates fused.
    fn still_with_a_moved_bias(sigma: f64) -> (f64, f64, u64) {
        let mut cfg = quadstate_config::Config::parse(
            include_str!("../../../config/robot.toml"),
            std::path::Path::new("robot.toml"),
        )
        .unwrap()
        .estimator;
        assert_eq!(
            cfg.rest_zero_rate_sigma_radps, 0.0,
            "robot.toml ships it off"
        );
        cfg.init_samples = 100;
        cfg.rest_zero_rate_sigma_radps = sigma;
        let mut e = Estimator::new(cfg);
        let mut yaw_at_3s = f64::NAN;
        for k in 0..4000u64 {
            let mut s = imu(k + 1, 1_000_000_000 + k * 1_000_000);
            if k >= 500 {
                s.gyro_radps[2] = 0.01;
            }
            e.step(&s);
            if k == 3000 {
                yaw_at_3s = e
                    .filter()
                    .map_or(f64::NAN, |f| f.x.world_from_body.euler_angles().2);
            }
        }
        let f = e.filter().unwrap();
        let turned = f.x.world_from_body.euler_angles().2 - yaw_at_3s;
        let fused = e.aiding_status(0).sources[quadstate_ekf::AidSource::ZeroRate as usize].fused;
        (f.x.gyro_bias_radps.z, turned, fused)
    }

    #[test]
    fn a_still_robot_learns_a_gyro_bias_about_the_vertical_when_the_zero_rate_key_is_set() {
        let (bias_on, turned_on, fused_on) = still_with_a_moved_bias(0.02);
        let (bias_off, turned_off, fused_off) = still_with_a_moved_bias(0.0);
        eprintln!(
            "bias z {bias_on} / {bias_off} rad/s, turned {turned_on} / {turned_off} rad in the \
             last second, {fused_on} / {fused_off} fused (on / off)"
        );
        // Gravity cannot see a bias about the vertical of a level body: off, the filter
        // takes the 0.01 rad/s for a turn.
        assert!(bias_off.abs() < 1e-3, "{bias_off}");
        assert!((turned_off - 0.01).abs() < 1e-3, "{turned_off}");
        assert_eq!(fused_off, 0);
        // On, at the ADIS16354's own noise per 1 kHz sample (0.02 rad/s), the rest
        // detector's verdict (0.2 s still, the rate low-passed) stays at rest through the
        // step, and the bias is learned (0.00921 rad/s after the 3.5 s: the heading the bias
        // turned before it was learned shares the innovation) while the heading stops
        // turning (3e-5 rad in the last second, against 0.01 off).
        assert!((bias_on - 0.01).abs() < 1e-3, "{bias_on}");
        assert!(turned_on.abs() < 1e-4, "{turned_on}");
        assert!(fused_on > 3500, "{fused_on}");
    }

    #[test]
    fn the_estimate_published_past_the_imus_delay_leads_the_filters_state_by_the_turn_in_it() {
        // The robot's settings, turning at 1 rad/s about z from the start's alignment on.
        let run = |delay_s: f64| {
            let mut cfg = quadstate_config::Config::parse(
                include_str!("../../../config/robot.toml"),
                std::path::Path::new("robot.toml"),
            )
            .unwrap()
            .estimator;
            assert_eq!(cfg.imu_delay_s, 0.0, "robot.toml ships it off");
            cfg.init_samples = 100;
            cfg.imu_delay_s = delay_s;
            let mut e = Estimator::new(cfg);
            let mut last = None;
            for k in 0..1000u64 {
                let mut s = imu(k + 1, 1_000_000_000 + k * 1_000_000);
                if k >= 100 {
                    s.gyro_radps[2] = 1.0;
                }
                if let Some(published) = e.step(&s) {
                    last = Some(published);
                }
            }
            let published = last.unwrap();
            let q = |w: [f64; 4]| {
                nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
                    w[0], w[1], w[2], w[3],
                ))
            };
            let filter = e.filter().unwrap().x.world_from_body;
            (q(published.world_from_body), filter)
        };
        let (late, late_filter) = run(0.0);
        let (ahead, ahead_filter) = run(0.002);
        // The filter runs the same either way; what is published leads by 1 rad/s × 2 ms.
        assert!(late_filter.angle_to(&ahead_filter) < 1e-12);
        let lead_rad = (late.inverse() * ahead).scaled_axis();
        assert!((lead_rad.z - 0.002).abs() < 1e-5, "{lead_rad:?}");
        assert!(lead_rad.xy().norm() < 1e-6, "{lead_rad:?}");
    }

    #[test]
    fn a_zero_or_non_unit_quaternion_or_a_position_off_the_volume_is_refused_as_out_of_range() {
        let mut e = Estimator::new(quadstate_config::EstimatorSection::default());
        feed(&mut e, 0, 600);
        let before = e.filter().unwrap().x;
        let t = 1_000_000_000 + 600 * 1_000_000;
        // A default sample: quaternion [0, 0, 0, 0], which from_wxyz would turn into NaN.
        let mut zero = MocapSample::default();
        zero.header.stamp_ns = t;
        e.offer_mocap(zero);
        let mut long = mocap(1000, t + 1);
        long.world_from_body = [1.2, 0.0, 0.0, 0.0];
        e.offer_mocap(long);
        let mut far = mocap(1001, t + 2);
        far.pos_world_m[0] = 1e6;
        e.offer_mocap(far);
        assert_eq!(e.rejections.of(RejectReason::OutOfRange), 3);
        assert_eq!(e.filter().unwrap().x, before, "nothing of them fused");
        let est = e.step(&imu(601, t + 1_000_000)).unwrap();
        assert!(est.is_valid() && est.is_finite(), "{est:?}");
    }

    #[test]
    fn a_broken_filter_state_is_never_published_valid_and_the_filter_restarts_from_motion_capture()
    {
        let mut e = Estimator::new(quadstate_config::EstimatorSection::default());
        feed(&mut e, 0, 600);
        assert!(e.filter().unwrap().check().is_ok());
        // What a numerical failure leaves behind.
        e.filter.as_mut().unwrap().x.vel_world_mps.x = f64::NAN;
        let t = 1_000_000_000 + 600 * 1_000_000;
        let est = e.step(&imu(601, t)).unwrap();
        assert!(!est.is_valid(), "{est:?}");
        assert!(est.flags & ef::RESET != 0 && est.flags & ef::INITIALISING != 0);
        assert_eq!((e.numeric_faults, est.resets), (1, 1));
        // Motion capture was fresh: the filter started again from its pose at once.
        let f = e.filter().expect("restarted from motion capture");
        assert!(f.check().is_ok());
        let after = feed(&mut e, 601, 200).unwrap();
        assert!(after.is_valid() && after.is_finite(), "{after:?}");
        assert!((after.pos_world_m[2] - 0.32).abs() < 0.01, "{after:?}");
        assert_eq!(e.numeric_faults, 1);
    }

    #[test]
    fn without_motion_capture_a_broken_filter_starts_again_from_the_static_alignment() {
        let mut e = Estimator::new(quadstate_config::EstimatorSection::default());
        let mut k = 0u64;
        let mut step = |e: &mut Estimator| {
            k += 1;
            e.step(&imu(k, 1_000_000_000 + k * 1_000_000))
        };
        for _ in 0..600 {
            step(&mut e);
        }
        assert!(e.filter().is_some());
        // (A negative variance alone the prediction's floor repairs; a NaN it cannot.)
        let f = e.filter.as_mut().unwrap();
        f.p[(4, 7)] = f64::NAN;
        f.p[(7, 4)] = f64::NAN;
        let est = step(&mut e).unwrap();
        assert!(!est.is_valid() && e.filter().is_none(), "{est:?}");
        let mut last = None;
        for _ in 0..e.cfg.init_samples + 10 {
            last = step(&mut e);
        }
        assert!(last.unwrap().is_valid(), "aligned again");
        assert_eq!(e.numeric_faults, 1);
    }

    #[test]
    fn samples_with_stamps_going_backwards_or_nan_are_rejected_and_counted() {
        let mut e = Estimator::new(quadstate_config::EstimatorSection::default());
        feed(&mut e, 0, 600);
        let mut bad = imu(10_000, 1_000_000_000 + 599 * 1_000_000 - 1);
        assert!(e.step(&bad).is_none());
        bad = imu(10_001, 1_000_000_000 + 600 * 1_000_000);
        bad.gyro_radps[1] = f64::NAN;
        assert!(e.step(&bad).is_none());
        assert_eq!(e.rejected_inputs(), 2);
        assert_eq!(
            e.rejections.by_reason[RejectReason::StampNotIncreasing.index()],
            1
        );
        assert_eq!(e.rejections.by_reason[RejectReason::NonFinite.index()], 1);
        assert_eq!(e.rejections.last, RejectReason::NonFinite as u8 + 1);
        let est = feed(&mut e, 601, 50).unwrap();
        assert!(est.is_valid());
        assert!(from_wxyz(est.world_from_body).angle() < 1e-3);
    }

    #[test]
    fn a_duplicate_sequence_number_is_rejected_as_such() {
        let mut e = Estimator::new(quadstate_config::EstimatorSection::default());
        feed(&mut e, 0, 600);
        let dup = imu(600, 1_000_000_000 + 600 * 1_000_000);
        assert!(e.step(&dup).is_none());
        assert_eq!(
            e.rejections.by_reason[RejectReason::DuplicateSeq.index()],
            1
        );
        assert_eq!(e.rejected_inputs(), 1);
    }

    #[test]
    fn a_restarted_reader_counting_from_one_is_accepted_without_a_reset_after_a_short_gap() {
        let mut e = Estimator::new(quadstate_config::EstimatorSection::default());
        feed(&mut e, 0, 600);
        let resets = e.resets;
        // 60 ms of silence (under invalid_after_ms), then seq 1, 2, … with later stamps.
        let t0 = 1_000_000_000 + 660 * 1_000_000;
        let mut last = None;
        for k in 0..20u64 {
            last = e.step(&imu(1 + k, t0 + k * 1_000_000));
            assert!(
                last.is_some(),
                "sample {k} of the restarted reader rejected"
            );
        }
        assert!(last.unwrap().is_valid());
        assert_eq!(e.imu_restarts, 1);
        assert_eq!(e.resets, resets, "a 60 ms gap must not re-initialise");
        assert_eq!(e.rejected_inputs(), 0);
    }

    #[test]
    fn a_long_gap_with_fresh_motion_capture_resets_the_pose_at_once_and_keeps_the_biases() {
        let mut e = Estimator::new(quadstate_config::EstimatorSection::default());
        let mut gyro_bias = [0.0; 3];
        for k in 0..600u64 {
            let t = 1_000_000_000 + k * 1_000_000;
            let mut s = imu(k + 1, t);
            s.gyro_radps = [0.002, -0.001, 0.0005];
            if k % 2 == 0 {
                e.offer_mocap(mocap(k / 2 + 1, t));
            }
            if let Some(est) = e.step(&s) {
                gyro_bias = est.gyro_bias_radps;
            }
        }
        assert!((gyro_bias[0] - 0.002).abs() < 5e-4, "{gyro_bias:?}");
        let resets = e.resets;
        // 300 ms without IMU (motion capture goes on), then the reader is back.
        let t_back = 1_000_000_000 + 900 * 1_000_000;
        e.offer_mocap(mocap(1000, t_back - 2_000_000));
        let mut s = imu(1, t_back);
        s.gyro_radps = [0.002, -0.001, 0.0005];
        let est = e.step(&s).unwrap();
        assert!(
            est.is_valid(),
            "not valid at the first sample after the gap"
        );
        assert_ne!(est.flags & ef::RESET, 0);
        assert_eq!(e.resets, resets + 1);
        assert!(
            (est.gyro_bias_radps[0] - gyro_bias[0]).abs() < 1e-9,
            "bias lost"
        );
        assert!((est.pos_world_m[2] - 0.32).abs() < 1e-6);
    }

    #[test]
    fn a_start_while_moving_takes_the_pose_from_motion_capture_without_waiting_for_rest() {
        let mut e = Estimator::new(quadstate_config::EstimatorSection::default());
        let t = 1_000_000_000;
        let mut m = mocap(1, t);
        m.world_from_body = wxyz(&nalgebra::UnitQuaternion::from_euler_angles(0.0, 0.2, 0.5));
        e.offer_mocap(m);
        let mut s = imu(1, t + 1_000_000);
        s.gyro_radps = [0.0, 1.5, 0.0];
        let est = e.step(&s).unwrap();
        assert!(est.is_valid());
        let q = from_wxyz(est.world_from_body);
        assert!((q.euler_angles().1 - 0.2).abs() < 1e-6);
        // At rest the static alignment is still used (not valid before init_samples).
        let mut e = Estimator::new(quadstate_config::EstimatorSection::default());
        e.offer_mocap(mocap(1, t));
        assert!(!e.step(&imu(1, t + 1_000_000)).unwrap().is_valid());
    }
}
