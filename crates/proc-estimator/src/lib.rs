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
//!   of that time (a short history), then applied now. Stance legs give the foot-on-ground and
//!   foot-at-rest updates; the accelerometer gives gravity direction near rest.
//! - It never stops publishing because an input died: stale inputs are flagged; a silent IMU
//!   gives prediction-free estimates flagged `IMU_STALE`, invalid after
//!   `estimator.invalid_after_ms`. Bad samples (non-finite, stamps going backwards, duplicate
//!   sequence numbers) are rejected and counted, never fused.
//! - Steady state allocates nothing; no logging on the loop.
//!
//! Layout: this file is the filter's orchestration around the EKF ([`Estimator`]: checks,
//! initialisation, delayed fusion, the history, the fixed-lag smoother's window and pass),
//! clock-free and shared with the offline tools; `process` is the real-time loop; `helper`
//! the thread that publishes health and the smoothed estimate, records the latency
//! histograms and sweeps dead nodes.

mod helper;
mod process;
pub mod workload;

pub use process::run;

use heapless::Deque;
use nalgebra::Vector3;
use quadstate_ekf::planar::{PlanarEkf, PlanarLeg, PlanarParams};
use quadstate_ekf::{align_from_accel, Eskf, Mat6, NominalState, StanceLeg, UpdateError, Vec15};
use quadstate_frames::{from_wxyz, pitch_of, wxyz};
use quadstate_messages::{
    estimate_flags as ef, Header, ImuSample, LegState, MocapSample, RejectReason, Rejections,
    StateEstimate,
};

/// One filter cycle kept for delayed measurements: the filter after the cycle, and the
/// inputs of the cycle, so a late motion-capture frame can be fused at its own time and the
/// cycles after it re-run.
#[derive(Clone)]
struct Cycle {
    stamp_ns: u64,
    dt_s: f64,
    imu: ImuSample,
    legs: Option<LegState>,
    /// Whether the gravity and leg updates ran on this cycle (`updates_every_cycles`).
    updates: bool,
    after: Eskf,
}

/// Cycles kept: 64 ms at 1 kHz, above the motion-capture latency of every scenario.
const HISTORY: usize = 64;

/// The cycles one fixed-lag smoothing pass needs, oldest first (the smoothed cycle is the
/// first), copied out of the history so the pass can run on another thread.
#[derive(Clone, Default)]
pub struct SmoothingWindow {
    cycles: heapless::Vec<Cycle, HISTORY>,
    resets: u32,
}

/// The RTS pass over a window: the smoothed state of its oldest cycle (`None` for a window
/// of fewer than two cycles).
pub fn smooth_window(w: &SmoothingWindow) -> Option<StateEstimate> {
    use quadstate_ekf::smoothing::{backward_step, transition};
    let n = w.cycles.len();
    if n < 2 {
        return None;
    }
    let newest = &w.cycles[n - 1];
    let mut x_s = newest.after.x;
    // Walk back from the newest cycle to the oldest.
    let mut later = newest;
    for k in (0..n - 1).rev() {
        let c = &w.cycles[k];
        // The prior of the later cycle, from this cycle's posterior and the later inputs.
        let mut f = c.after.clone();
        let gyro = Vector3::from(later.imu.gyro_radps);
        let accel = Vector3::from(later.imu.accel_mps2);
        let wb = gyro - f.x.gyro_bias_radps;
        let a = accel - f.x.accel_bias_mps2;
        let r = f.x.world_from_body.to_rotation_matrix().into_inner();
        predict(&mut f, &later.imu, later.dt_s);
        let phi = transition(&wb, &a, &r, later.dt_s);
        // A prior that is not positive definite (a diverged stretch): start over from
        // this cycle's posterior rather than give up the window.
        x_s = backward_step(&c.after.x, &c.after.p, &phi, &f.x, &f.p, &x_s).unwrap_or(c.after.x);
        later = c;
    }
    let oldest = later;
    let sigma2 = oldest.after.p.diagonal();
    Some(StateEstimate {
        header: Header {
            stamp_ns: oldest.stamp_ns,
            ..Default::default()
        },
        world_from_body: wxyz(&x_s.world_from_body),
        pos_world_m: x_s.pos_world_m.into(),
        vel_world_mps: x_s.vel_world_mps.into(),
        gyro_body_radps: (Vector3::from(oldest.imu.gyro_radps) - x_s.gyro_bias_radps).into(),
        gyro_bias_radps: x_s.gyro_bias_radps.into(),
        accel_bias_mps2: x_s.accel_bias_mps2.into(),
        cov_diag: core::array::from_fn(|i| sigma2[i]),
        imu_seq: oldest.imu.header.seq,
        flags: ef::VALID | ef::SMOOTHED,
        resets: w.resets,
        ..Default::default()
    })
}

/// The estimator's filter logic around the EKF, clock-free (times come with the samples).
pub struct Estimator {
    cfg: quadstate_config::EstimatorSection,
    filter: Option<Eskf>,
    init_sum_accel: Vector3<f64>,
    init_sum_gyro: Vector3<f64>,
    init_n: u32,
    last_imu: Option<ImuSample>,
    latest_mocap: Option<MocapSample>,
    latest_legs: Option<LegState>,
    history: Deque<Cycle, HISTORY>,
    pub resets: u32,
    /// Motion-capture positions rejected in a row (the reset trigger).
    mocap_rejections_in_row: u32,
    mocap_att_rejections_in_row: u32,
    /// Rejected inputs by reason (what `health/estimator` reports).
    pub rejections: Rejections,
    pub seq_gaps: u64,
    /// IMU sources that restarted (sequence numbers starting over with later stamps).
    pub imu_restarts: u64,
    /// IMU samples flagged saturated (used with inflated noise, not rejected).
    pub saturated_samples: u64,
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
    /// The smoother's window when it runs in place ([`Estimator::smooth_lagged`]), boxed
    /// (it is as large as the history) and taken out while in use.
    window: Option<Box<SmoothingWindow>>,
}

/// The covariance a motion-capture sample carries, as the filter takes it.
pub fn mocap_covariance(m: &MocapSample) -> Mat6 {
    Mat6::from_fn(|i, j| m.pose_covariance[i][j])
}

/// The planar model started from a (valid) 3D estimate: its sagittal pose and rates, with
/// the start's uncertainty (3 mm / 3 mrad, 0.05 m/s / 0.05 rad/s).
fn planar_from_estimate(params: PlanarParams, e: &StateEstimate) -> PlanarEkf {
    use quadstate_ekf::planar::Vec6;
    let q = from_wxyz(e.world_from_body);
    let x0 = Vec6::new(
        e.pos_world_m[0],
        e.pos_world_m[2],
        pitch_of(&q),
        e.vel_world_mps[0],
        e.vel_world_mps[2],
        e.gyro_body_radps[1],
    );
    let sigma = Vec6::new(0.003, 0.003, 0.003, 0.05, 0.05, 0.05);
    PlanarEkf::new(params, x0, sigma)
}

/// The planar model's inputs from a `legs` sample.
fn planar_legs(l: &LegState) -> [PlanarLeg; 2] {
    core::array::from_fn(|i| PlanarLeg {
        stance: l.contact[i] != 0,
        angle_body_rad: l.angle_body_rad[i],
        length_m: l.length_m[i],
        length_rate_mps: l.length_rate_mps[i],
        hip_torque_nm: l.hip_torque_nm[i],
    })
}

/// Consecutive gated motion-capture frames that trigger a position reset.
const RESET_AFTER_REJECTIONS: u32 = 24;

/// The prediction of one IMU sample.
fn predict(f: &mut Eskf, imu: &ImuSample, dt_s: f64) {
    let gyro = Vector3::from(imu.gyro_radps);
    let accel = Vector3::from(imu.accel_mps2);
    let saturated = imu.flags & quadstate_messages::imu_flags::SATURATED != 0;
    f.predict_with(&gyro, &accel, dt_s, saturated);
}

/// The per-cycle updates of one IMU sample: gravity direction, stance legs.
fn correct(
    f: &mut Eskf,
    cfg: &quadstate_config::EstimatorSection,
    imu: &ImuSample,
    legs: Option<&LegState>,
) {
    let accel = Vector3::from(imu.accel_mps2);
    let saturated = imu.flags & quadstate_messages::imu_flags::SATURATED != 0;
    if !saturated {
        let _ = f.update_gravity(&accel);
    }
    if let Some(l) = legs {
        let d = cfg.hip_separation_m / 2.0;
        for i in 0..2 {
            if l.contact[i] != 0 {
                let leg = StanceLeg {
                    hip_body_m: Vector3::new(if i == 0 { -d } else { d }, 0.0, 0.0),
                    angle_body_rad: l.angle_body_rad[i],
                    angle_rate_body_radps: l.angle_rate_body_radps[i],
                    length_m: l.length_m[i],
                    length_rate_mps: l.length_rate_mps[i],
                };
                let _ = f.update_stance_leg(&leg);
            }
        }
    }
}

/// Prediction and the per-cycle updates of one IMU sample (the updates when `updates`).
fn cycle(
    f: &mut Eskf,
    cfg: &quadstate_config::EstimatorSection,
    imu: &ImuSample,
    dt_s: f64,
    legs: Option<&LegState>,
    updates: bool,
) {
    predict(f, imu, dt_s);
    if updates {
        correct(f, cfg, imu, legs);
    }
}

/// The corrections of the last predicted cycle, still to be applied.
#[derive(Clone, Copy)]
struct PendingCorrection {
    stamp_ns: u64,
    dt_s: f64,
    imu: ImuSample,
    legs: Option<LegState>,
    updates: bool,
}

impl Estimator {
    pub fn new(cfg: quadstate_config::EstimatorSection) -> Self {
        let cfg_model_is_planar = cfg.model == quadstate_config::ProcessModel::Planar;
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
            resets: 0,
            mocap_rejections_in_row: 0,
            mocap_att_rejections_in_row: 0,
            rejections: Rejections::default(),
            seq_gaps: 0,
            imu_restarts: 0,
            saturated_samples: 0,
            reset_pending: false,
            pending: None,
            rejections_reported: 0,
            last_smoothed_ns: None,
            planar: None,
            planar_model: cfg_model_is_planar,
            cycles: 0,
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

    /// Inputs rejected since start.
    pub fn rejected_inputs(&self) -> u64 {
        self.rejections.total()
    }

    /// Counts an input the caller rejected (e.g. a stamp ahead of the process's clock).
    pub fn reject(&mut self, reason: RejectReason) {
        self.rejections.count(reason);
    }

    fn imu_check(&mut self, s: &ImuSample) -> Result<(), RejectReason> {
        let finite = s
            .gyro_radps
            .iter()
            .chain(&s.accel_mps2)
            .chain(core::iter::once(&s.temperature_c))
            .all(|v| v.is_finite());
        if !finite {
            return Err(RejectReason::NonFinite);
        }
        let Some(l) = self.last_imu else {
            return Ok(());
        };
        if s.header.seq == l.header.seq {
            return Err(RejectReason::DuplicateSeq);
        }
        if s.header.stamp_ns <= l.header.stamp_ns {
            return Err(RejectReason::StampNotIncreasing);
        }
        if s.header.seq < l.header.seq {
            // Later stamps, sequence numbers from the start: a restarted reader.
            self.imu_restarts += 1;
        } else if s.header.seq > l.header.seq + 1 + self.cfg.seq_gap_tolerance {
            self.seq_gaps += 1;
        }
        Ok(())
    }

    fn imu_ok(&mut self, s: &ImuSample) -> bool {
        match self.imu_check(s) {
            Ok(()) => true,
            Err(r) => {
                self.rejections.count(r);
                false
            }
        }
    }

    pub fn offer_mocap(&mut self, m: MocapSample) {
        let finite = m
            .pos_world_m
            .iter()
            .chain(&m.world_from_body)
            .all(|v| v.is_finite());
        let newer = self
            .latest_mocap
            .is_none_or(|l| m.header.stamp_ns > l.header.stamp_ns);
        if !finite {
            self.rejections.count(RejectReason::NonFinite);
            return;
        }
        if !newer {
            self.rejections.count(RejectReason::StampNotIncreasing);
            return;
        }
        self.latest_mocap = Some(m);
        if let Some(p) = self.planar.as_mut() {
            // The thesis's filter: the frame fused on arrival.
            let q = from_wxyz(m.world_from_body);
            let pitch = pitch_of(&q);
            if p.update_pose(m.pos_world_m[0], m.pos_world_m[2], pitch)
                .is_err()
            {
                self.rejections.count(RejectReason::Gated);
            }
        }
        if self.filter.is_none() {
            return;
        }
        // The current cycle belongs in the history before anything is fused in the past.
        self.correct();
        let (att, pos) = self.fuse_mocap(&m);
        let gated = |r: &Result<f64, UpdateError>| matches!(r, Err(UpdateError::Gated { .. }));
        if gated(&att) || gated(&pos) {
            self.rejections.count(RejectReason::Gated);
        }
        self.mocap_att_rejections_in_row = if gated(&att) {
            self.mocap_att_rejections_in_row + 1
        } else {
            0
        };
        self.mocap_rejections_in_row = if gated(&pos) {
            self.mocap_rejections_in_row + 1
        } else {
            0
        };
        // Consistently rejected: the state, not the camera, is wrong (the thesis's reset, done
        // properly). Re-initialise from motion capture with re-inflated covariance.
        let reset_att = self.mocap_att_rejections_in_row >= RESET_AFTER_REJECTIONS;
        let reset_pos = self.mocap_rejections_in_row >= RESET_AFTER_REJECTIONS;
        if reset_att || reset_pos {
            if let Some(f) = self.filter.as_mut() {
                if reset_att {
                    f.reset_attitude(&from_wxyz(m.world_from_body), 0.01);
                }
                if reset_pos {
                    f.reset_position(&Vector3::from(m.pos_world_m), 0.002, 0.3);
                }
            }
            self.history.clear();
            self.mocap_rejections_in_row = 0;
            self.mocap_att_rejections_in_row = 0;
            self.resets += 1;
            self.reset_pending = true;
        }
    }

    /// Fuses a motion-capture sample at its own time: from the filter of the last cycle at or
    /// before its stamp, update, then re-run the later cycles with their stored inputs.
    fn fuse_mocap(
        &mut self,
        m: &MocapSample,
    ) -> (Result<f64, UpdateError>, Result<f64, UpdateError>) {
        let q_m = from_wxyz(m.world_from_body);
        let p_m = Vector3::from(m.pos_world_m);
        let cov = mocap_covariance(m);
        let Some(idx) = self
            .history
            .iter()
            .rposition(|c| c.stamp_ns <= m.header.stamp_ns)
        else {
            // Older than the history (or no history yet): fuse now.
            let Some(f) = self.filter.as_mut() else {
                return (
                    Err(UpdateError::NotApplicable),
                    Err(UpdateError::NotApplicable),
                );
            };
            return f.update_mocap_pose(&p_m, &q_m, &cov);
        };
        let cfg = &self.cfg;
        let mut iter = self.history.iter_mut().skip(idx);
        let Some(first) = iter.next() else {
            return (
                Err(UpdateError::NotApplicable),
                Err(UpdateError::NotApplicable),
            );
        };
        // The frame falls between two cycles: moved back to this one's time.
        let dt_s = m.header.stamp_ns.saturating_sub(first.stamp_ns) as f64 * 1e-9;
        let (p_c, q_c) = first.after.pose_at_state_time(&p_m, &q_m, dt_s);
        let (att, pos) = first.after.update_mocap_pose(&p_c, &q_c, &cov);
        let mut f = first.after.clone();
        for c in iter {
            cycle(&mut f, cfg, &c.imu, c.dt_s, c.legs.as_ref(), c.updates);
            c.after = f.clone();
        }
        self.filter = Some(f);
        (att, pos)
    }

    pub fn offer_legs(&mut self, l: LegState) {
        let finite = l
            .angle_body_rad
            .iter()
            .chain(&l.length_m)
            .chain(&l.length_rate_mps)
            .chain(&l.angle_rate_body_radps)
            .all(|v| v.is_finite());
        if finite {
            self.latest_legs = Some(l);
        } else {
            self.rejections.count(RejectReason::NonFinite);
        }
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

    /// Applies the updates of the last predicted cycle (gravity direction, stance legs) and
    /// keeps the cycle in the history. The process calls it after publishing the estimate, so
    /// the updates' cost is off the IMU → estimate path.
    pub fn correct(&mut self) {
        let Some(p) = self.pending.take() else {
            return;
        };
        let Some(f) = self.filter.as_mut() else {
            return;
        };
        if p.updates {
            correct(f, &self.cfg, &p.imu, p.legs.as_ref());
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
            self.history.clear();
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
            let x = NominalState {
                world_from_body: from_wxyz(m.world_from_body),
                pos_world_m: Vector3::from(m.pos_world_m),
                vel_world_mps: Vector3::zeros(),
                gyro_bias_radps: Vector3::zeros(),
                accel_bias_mps2: Vector3::zeros(),
            };
            let mut sigma = Vec15::zeros();
            for i in 0..3 {
                sigma[i] = 0.01;
                sigma[3 + i] = 0.005;
                sigma[6 + i] = 0.5;
                sigma[9 + i] = 0.005;
                sigma[12 + i] = 0.1;
            }
            self.filter = Some(Eskf::new(self.filter_params(), x, &sigma));
            self.history.clear();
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
                let mut sigma = Vec15::zeros();
                for i in 0..3 {
                    sigma[i] = 0.01;
                    sigma[3 + i] = if mocap_fresh { 0.005 } else { 0.05 };
                    sigma[6 + i] = 0.02;
                    sigma[9 + i] = 0.002;
                    sigma[12 + i] = 0.05;
                }
                self.filter = Some(Eskf::new(self.filter_params(), x, &sigma));
                self.history.clear();
            }
            return Some(StateEstimate {
                header: Header {
                    stamp_ns: now,
                    ..Default::default()
                },
                imu_seq: s.header.seq,
                flags: flags | ef::INITIALISING,
                resets: self.resets,
                ..Default::default()
            });
        };
        if core::mem::take(&mut self.reset_pending) {
            flags |= ef::RESET;
        }
        let dt_s = gap_ns as f64 * 1e-9;
        let legs = if legs_fresh { self.latest_legs } else { None };
        predict(f, s, dt_s);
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

    /// The planar model's cycle: started from the ESKF's first valid estimate, then
    /// predicted with the legs and corrected with the gyro's pitch rate; its state replaces
    /// the published pose, velocity and their variances (roll, yaw and y stay 0: a plane).
    fn planar_cycle(
        &mut self,
        s: &ImuSample,
        dt_s: f64,
        legs: Option<&LegState>,
        e: &mut StateEstimate,
    ) {
        use quadstate_ekf::planar::{THETA, VX, VZ, W, X, Z};
        match self.planar.as_mut() {
            None => {
                if e.flags & ef::VALID == 0 {
                    return;
                }
                self.planar = Some(planar_from_estimate(self.cfg.planar_params(), e));
            }
            Some(p) => {
                let inputs = legs.map_or([PlanarLeg::default(); 2], planar_legs);
                p.predict(&inputs, dt_s);
                if p.update_pitch_rate(s.gyro_radps[1]).is_err() {
                    self.rejections.count(RejectReason::Gated);
                }
            }
        }
        if let Some(p) = self.planar.as_ref() {
            let q = nalgebra::UnitQuaternion::from_axis_angle(&Vector3::y_axis(), p.x[THETA]);
            e.world_from_body = wxyz(&q);
            e.pos_world_m = [p.x[X], 0.0, p.x[Z]];
            e.vel_world_mps = [p.x[VX], 0.0, p.x[VZ]];
            e.gyro_body_radps = [0.0, p.x[W], 0.0];
            e.cov_diag[0] = 0.0;
            e.cov_diag[1] = p.p[(THETA, THETA)];
            e.cov_diag[2] = 0.0;
            e.cov_diag[3] = p.p[(X, X)];
            e.cov_diag[4] = 0.0;
            e.cov_diag[5] = p.p[(Z, Z)];
        }
    }

    /// The estimate of the filter as it is now, for sample `s`.
    fn estimate(&self, s: &ImuSample, flags: u32) -> StateEstimate {
        let Some(f) = self.filter.as_ref() else {
            return StateEstimate {
                header: Header {
                    stamp_ns: s.header.stamp_ns,
                    ..Default::default()
                },
                imu_seq: s.header.seq,
                flags: flags | ef::INITIALISING,
                resets: self.resets,
                ..Default::default()
            };
        };
        let sigma2 = f.p.diagonal();
        let x = f.x;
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

    /// The fixed-lag smoother: every `fixed_lag_every_ms` of IMU time, an RTS pass over the
    /// history back to the newest cycle at least `fixed_lag_ms` old (priors re-predicted from
    /// the stored posteriors and inputs), returning the smoothed state of that cycle, stamped
    /// with that cycle's time and flagged `SMOOTHED`. `None` in between, while aligning, with
    /// the smoother off, or before the history is long enough. Allocation-free; a few hundred
    /// µs per run. The same as [`Estimator::take_smoothing_window`] then [`smooth_window`]
    /// (what the process does, the pass on its helper thread).
    pub fn smooth_lagged(&mut self) -> Option<StateEstimate> {
        let mut w = self.window.take()?;
        let out = if self.take_smoothing_window(&mut w) {
            smooth_window(&w)
        } else {
            None
        };
        self.window = Some(w);
        out
    }

    /// When the fixed-lag smoother is due (see [`Estimator::smooth_lagged`]), copies the
    /// cycles it needs (from the newest one at least `fixed_lag_ms` old to the newest) into
    /// `w` and returns true; else leaves `w` alone and returns false.
    pub fn take_smoothing_window(&mut self, w: &mut SmoothingWindow) -> bool {
        let n = self.history.len();
        if self.cfg.fixed_lag_ms <= 0.0 || n < 2 {
            return false;
        }
        let Some(newest) = self.history.back() else {
            return false;
        };
        let lag_ns = (self.cfg.fixed_lag_ms * 1e6) as u64;
        let every_ns = (self.cfg.fixed_lag_every_ms * 1e6) as u64;
        if self
            .last_smoothed_ns
            .is_some_and(|last| newest.stamp_ns < last.saturating_add(every_ns))
        {
            return false;
        }
        let newest_ns = newest.stamp_ns;
        let Some(oldest) = (0..n - 1).rev().find(|&k| {
            self.history
                .iter()
                .nth(k)
                .is_some_and(|c| newest_ns.saturating_sub(c.stamp_ns) >= lag_ns)
        }) else {
            return false;
        };
        self.last_smoothed_ns = Some(newest_ns);
        w.cycles.clear();
        for c in self.history.iter().skip(oldest) {
            // The window holds as many cycles as the history.
            let _ = w.cycles.push(c.clone());
        }
        w.resets = self.resets;
        true
    }

    /// The planar model, once started (`estimator.model = "planar"`).
    pub fn planar(&self) -> Option<&PlanarEkf> {
        self.planar.as_ref()
    }

    /// The filter (state and full covariance) after the last cycle; `None` while aligning.
    pub fn filter(&self) -> Option<&Eskf> {
        self.filter.as_ref()
    }

    pub fn gate_rejections(&self) -> u64 {
        self.filter.as_ref().map_or(0, |f| f.rejected)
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
        let var_z = |e: &Estimator| e.filter().map(|f| f.p[(5, 5)]).unwrap_or(0.0);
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
