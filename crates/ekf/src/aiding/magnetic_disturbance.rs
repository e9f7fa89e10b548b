//! Whether the magnetometer's field is the earth's: a disturbance detector for the heading
//! update ([`crate::aiding::magnetometer`]).
//!
//! Contract:
//! - Input per sample: the measured field in the world frame (the filter's attitude applied
//!   to the body-frame reading), the body's rate magnitude, the step. Output: use the field
//!   with this noise factor, or reject it.
//! - The field is described by its norm and its dip (the angle below or above the
//!   horizontal), both low-passed over `current_tau_s`. It is *undisturbed* while both stay
//!   within `norm_rel_threshold` (fraction of the reference norm) and `dip_threshold_rad` of
//!   the reference; it becomes undisturbed again only after `min_undisturbed_s` within
//!   (hysteresis). While undisturbed the reference follows the field over `reference_tau_s`
//!   (a slowly changing indoor field is learned on line).
//! - While disturbed the field is rejected, for at most `max_rejection_s` (the heading
//!   coasts on the gyro); past that it is used again with its noise × `rejection_sigma_factor`
//!   (a heading that drifts for ever is worse than a disturbed one). Undisturbed time pays the
//!   rejection time back twice as fast.
//! - A disturbed field that stays consistent for `new_field_s` of rotation (time counts while
//!   the rate is at least `new_field_min_rate_radps`, so that a field seen from many
//!   directions is one field, not a magnet's local one seen from one) becomes the new
//!   reference: the sensor moved to another place, or a magnet travels with it.
//! - No reference (never seeded, [`MagDisturbance::seed`]): the first consistent field over
//!   `new_field_s` becomes it; until then the field is used at the rejection noise.
//! - Pure math, `no_std`, no clock: time comes in as each step's `dt_s`.

/// Settings of [`MagDisturbance`] (see the module's contract).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MagDisturbanceParams {
    /// Largest difference of the field's norm from the reference's, fraction of it.
    pub norm_rel_threshold: f64,
    /// Largest difference of the field's dip from the reference's, rad.
    pub dip_threshold_rad: f64,
    /// Low-pass of the field's norm and dip before they are compared, s.
    pub current_tau_s: f64,
    /// The reference follows an undisturbed field over this long, s.
    pub reference_tau_s: f64,
    /// Time within the thresholds before a disturbed field counts as undisturbed again, s.
    pub min_undisturbed_s: f64,
    /// Longest rejection; past it the field is used at `rejection_sigma_factor`, s.
    pub max_rejection_s: f64,
    /// The heading noise's factor past the longest rejection and without a reference.
    pub rejection_sigma_factor: f64,
    /// Rotation time a consistent disturbed field needs to become the reference, s.
    pub new_field_s: f64,
    /// The rate from which that time counts, rad/s.
    pub new_field_min_rate_radps: f64,
}

impl Default for MagDisturbanceParams {
    fn default() -> Self {
        Self {
            norm_rel_threshold: 0.1,
            dip_threshold_rad: 10f64.to_radians(),
            current_tau_s: 0.05,
            reference_tau_s: 20.0,
            min_undisturbed_s: 0.5,
            max_rejection_s: 60.0,
            rejection_sigma_factor: 2.0,
            new_field_s: 20.0,
            new_field_min_rate_radps: 0.35,
        }
    }
}

/// What to do with this sample's field.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum MagVerdict {
    /// Use it, its heading noise multiplied by this factor.
    Use { sigma_factor: f64 },
    /// Disturbed: leave the heading to the gyro.
    Reject,
}

/// A field, as the detector compares fields: norm (the sensor's unit) and dip, rad.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FieldShape {
    pub norm: f64,
    pub dip_rad: f64,
}

impl FieldShape {
    /// The shape of a world-frame field (z up); `None` for a zero or non-finite field.
    pub fn of(field_world: &nalgebra::Vector3<f64>) -> Option<Self> {
        let horizontal = libm::hypot(field_world.x, field_world.y);
        let norm = libm::hypot(horizontal, field_world.z);
        (norm > 0.0 && norm.is_finite()).then(|| Self {
            norm,
            dip_rad: libm::atan2(-field_world.z, horizontal),
        })
    }

    fn blend(&mut self, to: &Self, alpha: f64) {
        self.norm += (to.norm - self.norm) * alpha;
        self.dip_rad += (to.dip_rad - self.dip_rad) * alpha;
    }

    fn near(&self, other: &Self, p: &MagDisturbanceParams) -> bool {
        libm::fabs(self.norm - other.norm) <= p.norm_rel_threshold * other.norm
            && libm::fabs(self.dip_rad - other.dip_rad) <= p.dip_threshold_rad
    }
}

/// The detector's state; see the module's contract.
#[derive(Debug, Clone, PartialEq)]
pub struct MagDisturbance {
    pub params: MagDisturbanceParams,
    reference: Option<FieldShape>,
    current: Option<FieldShape>,
    candidate: Option<FieldShape>,
    candidate_s: f64,
    within_s: f64,
    rejected_s: f64,
    disturbed: bool,
    /// Samples rejected, and times a new reference was taken (for status records).
    pub rejected: u64,
    pub new_references: u64,
}

impl MagDisturbance {
    pub fn new(params: MagDisturbanceParams) -> Self {
        Self {
            params,
            reference: None,
            current: None,
            candidate: None,
            candidate_s: 0.0,
            within_s: 0.0,
            rejected_s: 0.0,
            disturbed: false,
            rejected: 0,
            new_references: 0,
        }
    }

    /// Takes `shape` as the earth's field here (e.g. the mean over a rest at start-up).
    pub fn seed(&mut self, shape: FieldShape) {
        self.reference = Some(shape);
        self.current = Some(shape);
        self.disturbed = false;
        self.within_s = self.params.min_undisturbed_s;
    }

    pub fn reference(&self) -> Option<FieldShape> {
        self.reference
    }

    pub fn is_disturbed(&self) -> bool {
        self.disturbed || self.reference.is_none()
    }

    /// One sample: the field in the world frame, the body's rate magnitude, the step.
    pub fn step(
        &mut self,
        field_world: &nalgebra::Vector3<f64>,
        rate_radps: f64,
        dt_s: f64,
    ) -> MagVerdict {
        let p = self.params;
        let Some(now) = FieldShape::of(field_world) else {
            self.rejected += 1;
            return MagVerdict::Reject;
        };
        let dt = if dt_s.is_finite() { dt_s.max(0.0) } else { 0.0 };
        let current = match self.current.as_mut() {
            Some(c) => {
                c.blend(&now, dt / (p.current_tau_s + dt));
                *c
            }
            None => *self.current.insert(now),
        };
        let Some(mut reference) = self.reference else {
            self.track_candidate(current, rate_radps, dt);
            if let (true, Some(c)) = (self.candidate_s >= p.new_field_s, self.candidate) {
                self.take_reference(c);
                return MagVerdict::Use { sigma_factor: 1.0 };
            }
            return MagVerdict::Use {
                sigma_factor: p.rejection_sigma_factor,
            };
        };
        if current.near(&reference, &p) {
            self.within_s += dt;
            if self.within_s >= p.min_undisturbed_s {
                self.disturbed = false;
            }
        } else {
            self.within_s = 0.0;
            self.disturbed = true;
        }
        if !self.disturbed {
            reference.blend(&current, dt / (p.reference_tau_s + dt));
            self.reference = Some(reference);
            self.rejected_s = (self.rejected_s - 2.0 * dt).max(0.0);
            // A candidate is a disturbed field's: none while the field is the reference.
            self.candidate = None;
            self.candidate_s = 0.0;
            return MagVerdict::Use { sigma_factor: 1.0 };
        }
        self.track_candidate(current, rate_radps, dt);
        if let (true, Some(c)) = (self.candidate_s >= p.new_field_s, self.candidate) {
            self.take_reference(c);
            return MagVerdict::Use { sigma_factor: 1.0 };
        }
        self.rejected_s += dt;
        if self.rejected_s > p.max_rejection_s {
            MagVerdict::Use {
                sigma_factor: p.rejection_sigma_factor,
            }
        } else {
            self.rejected += 1;
            MagVerdict::Reject
        }
    }

    /// A consistent field seen while rotating is a candidate reference; its time counts
    /// only while the rate is at least `new_field_min_rate_radps`.
    fn track_candidate(&mut self, current: FieldShape, rate_radps: f64, dt: f64) {
        let p = self.params;
        match self.candidate.as_mut() {
            Some(c) if current.near(c, &p) => {
                c.blend(&current, dt / (p.reference_tau_s + dt));
                if rate_radps >= p.new_field_min_rate_radps {
                    self.candidate_s += dt;
                }
            }
            _ => {
                self.candidate = Some(current);
                self.candidate_s = 0.0;
            }
        }
    }

    fn take_reference(&mut self, shape: FieldShape) {
        self.reference = Some(shape);
        self.new_references += 1;
        self.disturbed = false;
        self.within_s = self.params.min_undisturbed_s;
        self.rejected_s = 0.0;
        self.candidate = None;
        self.candidate_s = 0.0;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector3;

    /// An east-north-up earth field: 48 µT, dipping 60° down.
    fn earth() -> Vector3<f64> {
        let (n, dip) = (48.0, 60f64.to_radians());
        Vector3::new(0.0, n * dip.cos(), -n * dip.sin())
    }

    fn run(d: &mut MagDisturbance, field: Vector3<f64>, rate: f64, secs: f64) -> (u64, u64) {
        let (mut used, mut rejected) = (0, 0);
        let dt = 0.0035;
        for _ in 0..(secs / dt) as usize {
            match d.step(&field, rate, dt) {
                MagVerdict::Use { .. } => used += 1,
                MagVerdict::Reject => rejected += 1,
            }
        }
        (used, rejected)
    }

    #[test]
    fn a_field_step_is_rejected_at_once_and_used_again_only_after_the_hysteresis() {
        let mut d = MagDisturbance::new(MagDisturbanceParams::default());
        d.seed(FieldShape::of(&earth()).unwrap());
        assert_eq!(run(&mut d, earth(), 1.0, 1.0).1, 0);
        // 30 % stronger and 20° steeper for 2 s: every sample after the low-pass's first
        // few is rejected.
        let disturbed = {
            let (n, dip) = (48.0 * 1.3, 80f64.to_radians());
            Vector3::new(0.0, n * dip.cos(), -n * dip.sin())
        };
        let (used, rejected) = run(&mut d, disturbed, 1.0, 2.0);
        assert!(
            used < 10 && rejected > 550,
            "{used} used, {rejected} rejected"
        );
        assert!(d.is_disturbed());
        // Back to the earth's field: rejected for the hysteresis (0.5 s), then used.
        let (used, rejected) = run(&mut d, earth(), 1.0, 1.0);
        let hysteresis = (0.5 / 0.0035) as u64;
        assert!(
            rejected >= hysteresis && rejected < hysteresis + 20,
            "{rejected} rejected"
        );
        assert!(used > 0 && !d.is_disturbed());
    }

    #[test]
    fn a_slow_change_of_the_field_is_learned_and_a_new_place_becomes_the_reference() {
        let mut d = MagDisturbance::new(MagDisturbanceParams::default());
        d.seed(FieldShape::of(&earth()).unwrap());
        // 5 % weaker: within the threshold, learned over reference_tau_s (after 5 τ, 2.4 µT
        // · e⁻⁵ = 0.016 µT are left).
        let weaker = earth() * 0.95;
        assert_eq!(run(&mut d, weaker, 1.0, 100.0).1, 0);
        let r = d.reference().unwrap();
        assert!((r.norm - 48.0 * 0.95).abs() < 0.03, "{r:?}");
        // Another place, 40 % stronger: rejected until 20 s of rotation in it, then the
        // reference; while still (no rotation), never.
        let mut still = d.clone();
        let other = earth() * 1.4;
        let (_, rejected) = run(&mut still, other, 0.0, 30.0);
        assert_eq!(still.new_references, 0);
        assert!(rejected > (29.0 / 0.0035) as u64);
        let (_, rejected) = run(&mut d, other, 1.0, 30.0);
        assert_eq!(d.new_references, 1);
        assert!(
            (rejected as f64 * 0.0035 - 20.0).abs() < 0.5,
            "{rejected} rejected"
        );
        assert!(!d.is_disturbed());
    }

    #[test]
    fn past_the_longest_rejection_the_field_is_used_with_more_noise() {
        let p = MagDisturbanceParams {
            max_rejection_s: 2.0,
            ..MagDisturbanceParams::default()
        };
        let mut d = MagDisturbance::new(p);
        d.seed(FieldShape::of(&earth()).unwrap());
        // Still, so no new reference: rejected for 2 s, then used at twice the noise.
        let mut verdicts = Vec::new();
        for _ in 0..(3.0 / 0.0035) as usize {
            verdicts.push(d.step(&(earth() * 2.0), 0.0, 0.0035));
        }
        let rejected = verdicts
            .iter()
            .filter(|v| **v == MagVerdict::Reject)
            .count();
        assert!((rejected as f64 * 0.0035 - 2.0).abs() < 0.05, "{rejected}");
        assert_eq!(
            verdicts.last(),
            Some(&MagVerdict::Use { sigma_factor: 2.0 })
        );
    }

    #[test]
    fn a_zero_or_non_finite_field_is_rejected() {
        let mut d = MagDisturbance::new(MagDisturbanceParams::default());
        assert_eq!(d.step(&Vector3::zeros(), 0.0, 0.0035), MagVerdict::Reject);
        assert_eq!(
            d.step(&Vector3::new(f64::NAN, 0.0, 1.0), 0.0, 0.0035),
            MagVerdict::Reject
        );
    }
}
