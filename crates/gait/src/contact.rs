//! Contact detection from the leg signals, as a robot without foot switches does it.
//!
//! Contract: with `source = "leg_length"` a leg pair is in stance while its compression —
//! the rest length the controller commanded (through a model of the thrust actuator's slew
//! rate) minus the measured leg length — is above a threshold: touchdown needs
//! `touchdown_compression_m` and lift-off a compression below `liftoff_compression_m`
//! (hysteresis), each held for `confirm_s` (a delay that rejects single-sample noise). The
//! detector never sees the plant's contact flag. With `source = "plant"` (the ideal
//! scenarios) the plant's flag passes through unchanged.

use serde::Deserialize;

/// Where the controller's contact flags come from (`gait.contact.source`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, serde::Serialize)]
pub enum ContactSource {
    /// The simulated plant's own flag (ideal: no detection error).
    #[serde(rename = "plant")]
    Plant,
    /// Detected from the measured leg length against the commanded rest length.
    #[serde(rename = "leg_length")]
    LegLength,
}

/// Contact detection parameters (config section `[gait.contact]`).
#[derive(Debug, Clone, Copy, PartialEq, Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct ContactParams {
    pub source: ContactSource,
    /// Compression that starts a stance, m.
    pub touchdown_compression_m: f64,
    /// Compression below which a stance ends, m (below the touchdown threshold: hysteresis).
    pub liftoff_compression_m: f64,
    /// How long a crossing must hold before the state changes, s.
    pub confirm_s: f64,
    /// The thrust actuator's slew rate as the detector models it, m/s.
    pub actuator_rate_mps: f64,
}

impl Default for ContactParams {
    fn default() -> Self {
        Self {
            source: ContactSource::Plant,
            touchdown_compression_m: 0.004,
            liftoff_compression_m: 0.002,
            confirm_s: 0.002,
            actuator_rate_mps: 2.0,
        }
    }
}

/// The detector of both leg pairs.
#[derive(Debug, Clone)]
pub struct ContactDetector {
    p: ContactParams,
    leg_free_length_m: f64,
    stance: [bool; 2],
    /// Since when the opposite state's condition has held.
    crossing_since_s: [Option<f64>; 2],
    /// The modelled actuator's rest-length offset and the last command.
    offset_m: [f64; 2],
    command_m: [f64; 2],
    last_t_s: Option<f64>,
}

impl ContactDetector {
    /// Starts with both pairs in stance (the robot starts standing).
    pub fn new(p: ContactParams, leg_free_length_m: f64) -> Self {
        Self {
            p,
            leg_free_length_m,
            stance: [true; 2],
            crossing_since_s: [None; 2],
            offset_m: [0.0; 2],
            command_m: [0.0; 2],
            last_t_s: None,
        }
    }

    pub fn source(&self) -> ContactSource {
        self.p.source
    }

    /// The rest-length offsets the controller just commanded (its outputs of this cycle).
    pub fn commanded(&mut self, rest_length_offset_m: [f64; 2]) {
        self.command_m = rest_length_offset_m;
    }

    /// The contact flags at `t_s` from the measured leg lengths; `plant` is what the plant
    /// says, used only with `source = "plant"`.
    pub fn detect(&mut self, t_s: f64, length_m: [f64; 2], plant: [bool; 2]) -> [bool; 2] {
        let dt = self.last_t_s.map_or(0.0, |t0| (t_s - t0).max(0.0));
        self.last_t_s = Some(t_s);
        for i in 0..2 {
            let step = self.p.actuator_rate_mps * dt;
            let want = self.command_m[i] - self.offset_m[i];
            self.offset_m[i] += want.clamp(-step, step);
        }
        if self.p.source == ContactSource::Plant {
            self.stance = plant;
            return plant;
        }
        for (i, length) in length_m.into_iter().enumerate() {
            let compression = self.leg_free_length_m + self.offset_m[i] - length;
            let crossing = if self.stance[i] {
                compression < self.p.liftoff_compression_m
            } else {
                compression > self.p.touchdown_compression_m
            };
            if !crossing {
                self.crossing_since_s[i] = None;
                continue;
            }
            let since = *self.crossing_since_s[i].get_or_insert(t_s);
            // (A nanosecond's slack: clock steps summed in floating point.)
            if t_s - since >= self.p.confirm_s - 1e-9 {
                self.stance[i] = !self.stance[i];
                self.crossing_since_s[i] = None;
            }
        }
        self.stance
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn detector() -> ContactDetector {
        let p = ContactParams {
            source: ContactSource::LegLength,
            ..ContactParams::default()
        };
        ContactDetector::new(p, 0.33)
    }

    #[test]
    fn a_compression_held_past_the_delay_starts_a_stance_and_a_release_ends_it() {
        let mut d = detector();
        // In flight: the leg at its rest length.
        let mut t = 0.0;
        for _ in 0..10 {
            t += 0.001;
            d.detect(t, [0.33; 2], [true; 2]);
        }
        assert_eq!(
            d.detect(t, [0.33; 2], [true; 2]),
            [false; 2],
            "the plant's flag is not read"
        );
        // Compressed by 5 mm: stance only once it has held for `confirm_s`.
        t += 0.001;
        assert_eq!(d.detect(t, [0.325, 0.33], [false; 2]), [false; 2]);
        t += 0.001;
        assert_eq!(d.detect(t, [0.325, 0.33], [false; 2]), [false; 2]);
        t += 0.001;
        assert_eq!(d.detect(t, [0.325, 0.33], [false; 2]), [true, false]);
        // Between the thresholds (3 mm): stays in stance (hysteresis).
        for _ in 0..5 {
            t += 0.001;
            assert_eq!(d.detect(t, [0.327, 0.33], [false; 2]), [true, false]);
        }
        // Released below 2 mm: lift-off after the delay.
        for _ in 0..2 {
            t += 0.001;
            assert_eq!(d.detect(t, [0.3295, 0.33], [false; 2]), [true, false]);
        }
        t += 0.001;
        assert_eq!(d.detect(t, [0.3295, 0.33], [false; 2]), [false, false]);
    }

    #[test]
    fn a_single_noisy_sample_does_not_change_the_state() {
        let mut d = detector();
        let mut t = 0.0;
        for _ in 0..5 {
            t += 0.001;
            d.detect(t, [0.33; 2], [false; 2]);
        }
        for k in 0..20 {
            t += 0.001;
            let l = if k % 2 == 0 { 0.32 } else { 0.33 };
            assert_eq!(d.detect(t, [l; 2], [false; 2]), [false; 2]);
        }
    }

    #[test]
    fn a_retracted_leg_is_judged_against_its_commanded_rest_length() {
        let mut d = detector();
        let mut t = 0.0;
        d.commanded([-0.03, 0.0]);
        // The modelled actuator needs 15 ms for 3 cm; the leg follows it in flight.
        for k in 1..=40 {
            t += 0.001;
            let l = 0.33 - (0.002 * k as f64).min(0.03);
            d.detect(t, [l, 0.33], [false; 2]);
        }
        assert_eq!(d.detect(t, [0.30, 0.33], [false; 2]), [false; 2]);
    }

    #[test]
    fn with_the_plant_as_source_the_flags_pass_through() {
        let mut d = ContactDetector::new(ContactParams::default(), 0.33);
        assert_eq!(d.detect(0.0, [0.2; 2], [false, true]), [false, true]);
    }
}
