//! Motion capture: a frame is fused at its own stamp (the history from that cycle is
//! re-run), its two halves gated apart and then together; a frame older than the full
//! history is refused and counted `too_late`; frames rejected in a row reset the state to it, but
//! only when the stream moved as the IMU-propagated state moved over those frames (a wrong
//! stream, a replay or another body, must not take over the state: it is refused and counted
//! `inconsistent`, and the run starts over).

use super::*;
use crate::planar::planar_pose;
use quadstate_ekf::aiding::mocap_frame::MocapFrameFit;
use quadstate_ekf::planar::PlanarRejection;

/// The covariance a motion-capture sample carries, as the filter takes it.
pub fn mocap_covariance(m: &MocapSample) -> Mat6 {
    Mat6::from_fn(|i, j| m.pose_covariance[i][j])
}

/// How far from 1 a motion-capture quaternion's norm may be (a fit gives 1 to rounding; a
/// sender rounding to f32 to 1e-7).
pub(crate) const UNIT_QUATERNION_TOLERANCE: f64 = 1e-3;

/// The largest position a motion-capture sample may report, m (a capture volume).
pub(crate) const MAX_MOCAP_POS_M: f64 = 100.0;

/// Consecutive gated motion-capture frames that trigger a position reset.
pub(crate) const RESET_AFTER_REJECTIONS: u32 = 24;

/// How far the motion-capture stream's motion over a run of gated frames may differ from the
/// filter's own (IMU-propagated) motion for the reset to be taken: position, m (plus 3σ of
/// the filter's velocity over the window), and rotation, rad.
/// Over the ≈50 ms of the run the IMU's own motion is good to millimetres and hundredths of
/// a degree; both windows are taken at the frames' stamps (the filter from its history).
pub(crate) const TAKEOVER_POS_TOL_M: f64 = 0.01;
pub(crate) const TAKEOVER_ATT_TOL_RAD: f64 = 0.01;

/// How fast the levelling a frame is turned by may follow the fit, rad/s (0.01°/s). The fit
/// moves in a step each time a patch of ground closes, and a step of δ moves every later
/// frame's position by x·δ at x from the frame's origin: 0.005° at 10 m is 0.9 mm, against
/// frames trusted to 70 µm, and turned at once it had the filter gate frames and reset (5
/// resets in the 20 s of the estimator's tilted-camera test). Followed at this rate a step
/// takes half a second and moves a frame 10 µm at 30 m.
pub(crate) const LEVELLING_SLEW_RADPS: f64 = 1.745e-4;

/// The levelling applied to the frames: it follows the fit at no more than
/// [`LEVELLING_SLEW_RADPS`], timed by the frames' stamps (which only increase).
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Levelling {
    world_from_mocap: nalgebra::UnitQuaternion<f64>,
    last_stamp_ns: Option<u64>,
}

impl Default for Levelling {
    fn default() -> Self {
        Self {
            world_from_mocap: nalgebra::UnitQuaternion::identity(),
            last_stamp_ns: None,
        }
    }
}

impl Levelling {
    /// The levelling for a frame stamped `stamp_ns`, one step closer to `fit`.
    pub(crate) fn follow(
        &mut self,
        fit: &nalgebra::UnitQuaternion<f64>,
        stamp_ns: u64,
    ) -> nalgebra::UnitQuaternion<f64> {
        let dt_s = self
            .last_stamp_ns
            .map_or(0.0, |t| stamp_ns.saturating_sub(t) as f64 * 1e-9);
        self.last_stamp_ns = Some(stamp_ns);
        let to_fit = self.world_from_mocap.rotation_to(fit);
        let angle_rad = to_fit.angle();
        let max_rad = LEVELLING_SLEW_RADPS * dt_s;
        self.world_from_mocap = if angle_rad <= max_rad {
            *fit
        } else {
            to_fit.powf(max_rad / angle_rad) * self.world_from_mocap
        };
        self.world_from_mocap
    }
}

/// One leg pair's current stance as the camera saw it: the sums of its frames' foot and
/// body positions in the motion-capture frame, m.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub(crate) struct StanceFootholds {
    foot_sum_mocap_m: Vector3<f64>,
    body_sum_mocap_m: Vector3<f64>,
    frames: u32,
}

/// The first frame of a run of gated frames and the filter's pose when it came.
#[derive(Debug, Clone, Copy)]
pub(crate) struct TakeoverWindow {
    stamp_ns: u64,
    mocap_pos_world_m: Vector3<f64>,
    mocap_world_from_body: nalgebra::UnitQuaternion<f64>,
    filter_pos_world_m: Vector3<f64>,
    filter_world_from_body: nalgebra::UnitQuaternion<f64>,
}

impl TakeoverWindow {
    pub(crate) fn open(m: &MocapSample, f: &Filter) -> Self {
        Self {
            stamp_ns: m.header.stamp_ns,
            mocap_pos_world_m: Vector3::from(m.pos_world_m),
            mocap_world_from_body: from_wxyz(m.world_from_body),
            filter_pos_world_m: f.x.pos_world_m,
            filter_world_from_body: f.x.world_from_body,
        }
    }

    /// Whether the stream's motion since the window opened agrees with the filter's, in
    /// terms a wrong heading does not change (a filter whose yaw drifted must still be
    /// reset): the distance moved horizontally, the change of height, and the rotation in
    /// the body frame.
    pub(crate) fn agrees(&self, m: &MocapSample, f: &Filter) -> bool {
        let window_s = m.header.stamp_ns.saturating_sub(self.stamp_ns) as f64 * 1e-9;
        let moved_mocap_m = Vector3::from(m.pos_world_m) - self.mocap_pos_world_m;
        let moved_filter_m = f.x.pos_world_m - self.filter_pos_world_m;
        let vel_sigma_mps = f.sigma_of(quadstate_ekf::Block::Vel).max();
        let pos_tol_m = TAKEOVER_POS_TOL_M + 3.0 * vel_sigma_mps * window_s;
        let horizontal_m = (moved_mocap_m.xy().norm() - moved_filter_m.xy().norm()).abs();
        let vertical_m = (moved_mocap_m.z - moved_filter_m.z).abs();
        let turned_mocap = self.mocap_world_from_body.inverse() * from_wxyz(m.world_from_body);
        let turned_filter = self.filter_world_from_body.inverse() * f.x.world_from_body;
        horizontal_m <= pos_tol_m
            && vertical_m <= pos_tol_m
            && turned_mocap.angle_to(&turned_filter) <= TAKEOVER_ATT_TOL_RAD
    }
}

impl Estimator {
    /// The checks every motion-capture frame passes before anything is done with it: values
    /// finite, a unit quaternion, a position a capture volume can hold, a stamp after the
    /// newest frame taken (`newer_than`, or the estimator's own newest frame when `None`).
    /// A failed check is counted under its reason.
    pub fn screen_mocap(&mut self, m: &MocapSample, newer_than: Option<&MocapSample>) -> bool {
        let finite = m
            .pos_world_m
            .iter()
            .chain(&m.world_from_body)
            .all(|v| v.is_finite());
        if !finite {
            self.rejections.count(RejectReason::NonFinite);
            return false;
        }
        // A rotation must be a unit quaternion ([0, 0, 0, 0], a default sample, would become
        // NaN), and the body somewhere a capture volume can be.
        let q = m.world_from_body;
        let norm = (q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]).sqrt();
        let in_range = m.pos_world_m.iter().all(|v| v.abs() <= MAX_MOCAP_POS_M);
        if (norm - 1.0).abs() > UNIT_QUATERNION_TOLERANCE || !in_range {
            self.rejections.count(RejectReason::OutOfRange);
            return false;
        }
        let newer = newer_than
            .or(self.latest_mocap.as_ref())
            .is_none_or(|l| m.header.stamp_ns > l.header.stamp_ns);
        if !newer {
            self.rejections.count(RejectReason::StampNotIncreasing);
            return false;
        }
        true
    }

    pub fn offer_mocap(&mut self, m: MocapSample) {
        if !self.screen_mocap(&m, None) {
            return;
        }
        // The footholds are the camera's own (unlevelled) view, taken once the frame is fused.
        let raw = m;
        let m = self.levelled(m);
        self.latest_mocap = Some(m);
        if let Some(p) = self.planar.as_mut() {
            // The planar model keeps no history: the frame is fused with its age against the
            // model's time (the last IMU sample's), and with its own covariance.
            let state_ns = self
                .last_imu
                .map_or(m.header.stamp_ns, |s| s.header.stamp_ns);
            let age_s = state_ns.saturating_sub(m.header.stamp_ns) as f64 * 1e-9;
            match p.update_pose(&planar_pose(&m), age_s) {
                Ok(()) => {}
                Err(PlanarRejection::Gated) => self.rejections.count(RejectReason::Gated),
                Err(PlanarRejection::NonFinite) => self.rejections.count(RejectReason::NonFinite),
            }
        }
        if self.filter.is_none() {
            return;
        }
        // The current cycle belongs in the history before anything is fused in the past.
        self.correct();
        // Too late (older than every cycle a full history keeps; see `fuse_mocap`): refused.
        // It was still taken as the latest frame above: the replay rebuilds the live order
        // from the sequence numbers estimates hold, and, older than `mocap_stale_ms`, it
        // leaves motion capture stale.
        let Some((att, pos)) = self.fuse_mocap(&m) else {
            self.rejections.count(RejectReason::TooLate);
            return;
        };
        let gated = |r: &Result<f64, UpdateError>| matches!(r, Err(UpdateError::Gated { .. }));
        if gated(&att) || gated(&pos) {
            self.rejections.count(RejectReason::Gated);
        }
        // Only a frame fused whole gives footholds (not a gated nor a singular one).
        if att.is_ok() && pos.is_ok() {
            self.observe_footholds(&raw);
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
        if self.mocap_att_rejections_in_row == 0 && self.mocap_rejections_in_row == 0 {
            self.takeover = None;
        } else if self.takeover.is_none() {
            self.takeover = self
                .filter_at(m.header.stamp_ns)
                .map(|f| TakeoverWindow::open(&m, f));
        }
        // Consistently rejected: the state, not the camera, is wrong (the thesis's reset, done
        // properly). Re-initialise from motion capture with re-inflated covariance.
        let reset_att = self.mocap_att_rejections_in_row >= RESET_AFTER_REJECTIONS;
        let reset_pos = self.mocap_rejections_in_row >= RESET_AFTER_REJECTIONS;
        let agrees = || match (self.takeover, self.filter_at(m.header.stamp_ns)) {
            (Some(w), Some(f)) => w.agrees(&m, f),
            _ => false,
        };
        if (reset_att || reset_pos) && !agrees() {
            // The stream moved otherwise than the robot: not obeyed; the run starts over.
            self.rejections.count(RejectReason::Inconsistent);
            self.mocap_rejections_in_row = 0;
            self.mocap_att_rejections_in_row = 0;
            self.takeover = None;
            return;
        }
        if reset_att || reset_pos {
            if let Some(f) = self.filter.as_mut() {
                if reset_att {
                    f.reset_attitude(&from_wxyz(m.world_from_body), 0.01);
                }
                if reset_pos {
                    f.reset_position(&Vector3::from(m.pos_world_m), 0.002, 0.3);
                }
            }
            self.forget_the_past();
            self.mocap_rejections_in_row = 0;
            self.mocap_att_rejections_in_row = 0;
            self.takeover = None;
            self.resets += 1;
            self.reset_pending = true;
        }
    }

    /// The filter as it was at `stamp_ns` (the last cycle of the history at or before it;
    /// the current filter when the history does not reach back that far).
    pub(crate) fn filter_at(&self, stamp_ns: u64) -> Option<&Filter> {
        self.history
            .iter()
            .rev()
            .find(|c| c.stamp_ns <= stamp_ns)
            .map(|c| &c.after)
            .or(self.filter.as_ref())
    }

    /// The stance feet at the frame's time in the frame's own coordinates, from the camera's
    /// pose and the legs of the cycle the frame falls in (no filter state: the fit does not
    /// see its own correction), for a frame the filter fused. Each stance gives the fit one
    /// foothold, its frames' mean, with the body's mean place, when a frame finds the leg
    /// lifted (the frames of one stance are one foothold, not tens). A frame before every
    /// cycle of the history, or more than `legs_stale_ms` after the one it falls in (after an
    /// IMU silence), gives none.
    fn observe_footholds(&mut self, m: &MocapSample) {
        if self.cfg.mocap_tilt_prior_sigma_rad <= 0.0 {
            return;
        }
        let stale_ns = (self.cfg.legs_stale_ms * 1e6) as u64;
        let Some(legs) = self
            .history
            .iter()
            .rev()
            .find(|c| c.stamp_ns <= m.header.stamp_ns)
            .filter(|c| m.header.stamp_ns - c.stamp_ns <= stale_ns)
            .and_then(|c| c.legs)
        else {
            return;
        };
        let mocap_from_body = from_wxyz(m.world_from_body);
        let body_mocap_m = Vector3::from(m.pos_world_m);
        for i in 0..2 {
            let stance = &mut self.stance_footholds[i];
            if legs.contact[i] != 0 {
                let foot_body_m = crate::cycle::stance_leg(&self.cfg, &legs, i).foot_body_m();
                stance.foot_sum_mocap_m += body_mocap_m + mocap_from_body * foot_body_m;
                stance.body_sum_mocap_m += body_mocap_m;
                stance.frames += 1;
            } else if stance.frames > 0 {
                let n = f64::from(stance.frames);
                self.mocap_tilt.observe_foothold(
                    &(stance.foot_sum_mocap_m / n),
                    &(stance.body_sum_mocap_m / n),
                );
                *stance = StanceFootholds::default();
            }
        }
    }

    /// The frame in the levelled world: its pose turned by the levelling (which follows the
    /// fitted world_from_mocap, [`Levelling`]) about the motion-capture frame's origin, and its position covariance with it (the attitude
    /// error is the body's, which the turn does not change). The fit's own uncertainty is
    /// not added: docs/decisions.md, "The motion-capture frame levelled from the footholds".
    fn levelled(&mut self, mut m: MocapSample) -> MocapSample {
        if self.cfg.mocap_tilt_prior_sigma_rad <= 0.0 {
            return m;
        }
        let world_from_mocap = self
            .levelling
            .follow(&self.mocap_tilt.fit().world_from_mocap, m.header.stamp_ns);
        let p = world_from_mocap * Vector3::from(m.pos_world_m);
        let q = world_from_mocap * from_wxyz(m.world_from_body);
        m.pos_world_m = p.into();
        m.world_from_body = [q.w, q.i, q.j, q.k];
        let mut turn = Mat6::identity();
        turn.fixed_view_mut::<3, 3>(3, 3)
            .copy_from(world_from_mocap.to_rotation_matrix().matrix());
        let cov = turn * mocap_covariance(&m) * turn.transpose();
        for (i, row) in m.pose_covariance.iter_mut().enumerate() {
            for (j, v) in row.iter_mut().enumerate() {
                *v = cov[(i, j)];
            }
        }
        m
    }

    /// The fitted levelling of the motion-capture frame and what it is fitted on (the
    /// identity and nothing with `estimator.mocap_tilt_prior_sigma_rad` = 0).
    pub fn mocap_frame_fit(&self) -> MocapFrameFit {
        if self.cfg.mocap_tilt_prior_sigma_rad <= 0.0 {
            return MocapFrameFit {
                world_from_mocap: nalgebra::UnitQuaternion::identity(),
                footholds: 0,
                patches: 0,
            };
        }
        self.mocap_tilt.fit()
    }

    /// Fuses a motion-capture sample at its own time: from the filter of the last cycle at or
    /// before its stamp, update, then re-run the later cycles with their stored inputs.
    /// `None` (nothing changed) for a frame older than every cycle of a full history: it
    /// cannot be fused at its own time, and fused now it would pull the state towards a past
    /// pose. Until the history is full, after a start or a reset, such a frame is fused now,
    /// as the frames in flight then are.
    pub(crate) fn fuse_mocap(
        &mut self,
        m: &MocapSample,
    ) -> Option<(Result<f64, UpdateError>, Result<f64, UpdateError>)> {
        let q_m = from_wxyz(m.world_from_body);
        let p_m = Vector3::from(m.pos_world_m);
        let cov = mocap_covariance(m);
        let Some(idx) = self
            .history
            .iter()
            .rposition(|c| c.stamp_ns <= m.header.stamp_ns)
        else {
            if self.history.is_full() {
                return None;
            }
            // Older than a history that is not full yet, or no history yet: fuse now.
            let Some(f) = self.filter.as_mut() else {
                return Some((
                    Err(UpdateError::NotApplicable),
                    Err(UpdateError::NotApplicable),
                ));
            };
            return Some(f.update_mocap_pose(&p_m, &q_m, &cov));
        };
        let cfg = &self.cfg;
        let mut iter = self.history.iter_mut().skip(idx);
        let Some(first) = iter.next() else {
            return Some((
                Err(UpdateError::NotApplicable),
                Err(UpdateError::NotApplicable),
            ));
        };
        // The frame falls between two cycles: moved back to this one's time.
        let dt_s = m.header.stamp_ns.saturating_sub(first.stamp_ns) as f64 * 1e-9;
        let (p_c, q_c) = first.after.pose_at_state_time(&p_m, &q_m, dt_s);
        let (att, pos) = first.after.update_mocap_pose(&p_c, &q_c, &cov);
        let mut f = first.after.clone();
        for c in iter {
            cycle(
                &mut f,
                cfg,
                &c.imu,
                c.dt_s,
                c.legs.as_ref(),
                c.updates,
                c.at_rest,
            );
            c.after = f.clone();
        }
        self.filter = Some(f);
        Some((att, pos))
    }
}
