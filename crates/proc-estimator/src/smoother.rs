//! The history of cycles and the fixed-lag smoother: the window a pass needs, copied out of
//! the history (so it can run on the helper thread), and the RTS pass over it.

use super::*;

/// One filter cycle kept for delayed measurements: the filter after the cycle, and the
/// inputs of the cycle, so a late motion-capture frame can be fused at its own time and the
/// cycles after it re-run.
#[derive(Clone)]
pub(crate) struct Cycle {
    pub(crate) stamp_ns: u64,
    pub(crate) dt_s: f64,
    pub(crate) imu: ImuSample,
    pub(crate) legs: Option<LegState>,
    /// Whether the gravity and leg updates ran on this cycle (`updates_every_cycles`).
    pub(crate) updates: bool,
    /// Still for `estimator.rest_s` up to this cycle (the zero-velocity update's condition).
    pub(crate) at_rest: bool,
    pub(crate) after: Filter,
}

/// Cycles kept: 64 ms at 1 kHz, above the motion-capture latency of every scenario.
pub(crate) const HISTORY: usize = 64;

/// The cycles one fixed-lag smoothing pass needs, oldest first (the smoothed cycle is the
/// first), copied out of the history so the pass can run on another thread.
#[derive(Clone, Default)]
pub struct SmoothingWindow {
    pub(crate) cycles: heapless::Vec<Cycle, HISTORY>,
    pub(crate) resets: u32,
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
        // Φ's rate and force as the prediction takes them (the interval's, the rate
        // corrected by the scale stage).
        let (wb, a) = f.interval_inputs(
            &Vector3::from(later.imu.gyro_radps),
            &Vector3::from(later.imu.accel_mps2),
        );
        let r = f.x.world_from_body.to_rotation_matrix().into_inner();
        predict(&mut f, &later.imu, later.dt_s);
        let phi = transition(&wb, &a, &r, later.dt_s);
        // A prior that is not positive definite (a diverged stretch): start over from
        // this cycle's posterior rather than give up the window.
        x_s = backward_step(
            &c.after.x,
            &c.after.base_cov(),
            &phi,
            &f.x,
            &f.base_cov(),
            &x_s,
        )
        .unwrap_or(c.after.x);
        later = c;
    }
    let oldest = later;
    let sigma2 = oldest.after.variances();
    Some(StateEstimate {
        header: Header {
            stamp_ns: oldest.stamp_ns,
            ..Default::default()
        },
        world_from_body: wxyz(&x_s.world_from_body),
        pos_world_m: x_s.pos_world_m.into(),
        vel_world_mps: x_s.vel_world_mps.into(),
        gyro_body_radps: (oldest
            .after
            .corrected_rate(&Vector3::from(oldest.imu.gyro_radps))
            - x_s.gyro_bias_radps)
            .into(),
        gyro_bias_radps: x_s.gyro_bias_radps.into(),
        accel_bias_mps2: x_s.accel_bias_mps2.into(),
        cov_diag: core::array::from_fn(|i| sigma2[i]),
        imu_seq: oldest.imu.header.seq,
        flags: ef::VALID | ef::SMOOTHED,
        resets: w.resets,
        ..Default::default()
    })
}

impl Estimator {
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
}
