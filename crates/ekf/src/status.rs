//! One status record per aiding source: what became of its last measurement and how many
//! were fused or refused, and why.
//!
//! Contract: every aiding update ([`crate::aiding`]) records its outcome here before it
//! returns, fused or not; the generic [`crate::Eskf::update`] records nothing (it has no
//! source). Records are stamped with the filter's time ([`crate::Eskf::set_time_ns`]).

use crate::UpdateError;

/// The filter's aiding sources, one record each (both stance legs share one: the record
/// holds the last leg's measurement, the counts both legs').
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u8)]
pub enum AidSource {
    /// Motion-capture orientation (half of the pose update, gated apart).
    MocapAttitude = 0,
    /// Motion-capture position (the other half).
    MocapPosition = 1,
    /// A stance leg's kinematics (foot on the ground, at rest).
    StanceLeg = 2,
    /// Gravity direction from the accelerometer.
    Gravity = 3,
    /// Heading from the magnetometer.
    Magnetometer = 4,
    /// A velocity pseudo-measurement (zero velocity of a body that does not travel).
    ZeroVelocity = 5,
    /// The gyro bias read at rest (zero rate).
    ZeroRate = 6,
}

impl AidSource {
    pub const COUNT: usize = 7;
    /// Every source, in index order.
    pub const ALL: [Self; Self::COUNT] = [
        Self::MocapAttitude,
        Self::MocapPosition,
        Self::StanceLeg,
        Self::Gravity,
        Self::Magnetometer,
        Self::ZeroVelocity,
        Self::ZeroRate,
    ];

    /// Its name in reports and JSON.
    pub const fn name(self) -> &'static str {
        match self {
            Self::MocapAttitude => "mocap_attitude",
            Self::MocapPosition => "mocap_position",
            Self::StanceLeg => "stance_leg",
            Self::Gravity => "gravity",
            Self::Magnetometer => "magnetometer",
            Self::ZeroVelocity => "zero_velocity",
            Self::ZeroRate => "zero_rate",
        }
    }
}

/// What became of one measurement.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum AidOutcome {
    /// Fused into the state.
    Fused = 1,
    /// Refused by the chi-square innovation gate.
    Gated = 2,
    /// Refused: the innovation covariance was singular, or an input was not finite.
    Singular = 3,
    /// Not applicable now (e.g. the body far from quasi-static for a gravity update).
    NotApplicable = 4,
}

impl AidOutcome {
    /// The outcome of an update's result.
    pub fn of(result: &Result<f64, UpdateError>) -> Self {
        match result {
            Ok(_) => Self::Fused,
            Err(UpdateError::Gated { .. }) => Self::Gated,
            Err(UpdateError::Singular) => Self::Singular,
            Err(UpdateError::NotApplicable) => Self::NotApplicable,
        }
    }
}

/// The status of one aiding source.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AidStatus {
    /// The last measurement's outcome (`None`: no measurement yet).
    pub last_outcome: Option<AidOutcome>,
    /// The last measurement's innovation `z − h(x)`, its first `innovation_dim` elements (the
    /// rest zero); empty (`innovation_dim` 0) for a measurement that was not applicable or
    /// not finite.
    pub innovation: [f64; 3],
    pub innovation_dim: u8,
    /// The last measurement's normalised innovation squared (NaN when it was not computed).
    pub nis: f64,
    /// Measurements by outcome since start.
    pub fused: u64,
    pub gated: u64,
    pub singular: u64,
    pub not_applicable: u64,
    /// The filter's time ([`crate::Eskf::set_time_ns`]) when the last measurement was fused,
    /// ns (`None`: none fused yet; 0 when the owner never set a time).
    pub last_fused_ns: Option<u64>,
}

impl Default for AidStatus {
    fn default() -> Self {
        Self {
            last_outcome: None,
            innovation: [0.0; 3],
            innovation_dim: 0,
            nis: f64::NAN,
            fused: 0,
            gated: 0,
            singular: 0,
            not_applicable: 0,
            last_fused_ns: None,
        }
    }
}

impl AidStatus {
    /// Records one measurement: its innovation (empty when not computed), its result, the
    /// filter's time.
    pub fn record(&mut self, innovation: &[f64], result: &Result<f64, UpdateError>, t_ns: u64) {
        let outcome = AidOutcome::of(result);
        self.last_outcome = Some(outcome);
        self.innovation = [0.0; 3];
        let n = if innovation.iter().all(|v| v.is_finite()) {
            innovation.len().min(3)
        } else {
            0
        };
        self.innovation[..n].copy_from_slice(&innovation[..n]);
        self.innovation_dim = n as u8;
        self.nis = match result {
            Ok(nis) | Err(UpdateError::Gated { nis }) => *nis,
            Err(_) => f64::NAN,
        };
        match outcome {
            AidOutcome::Fused => {
                self.fused += 1;
                self.last_fused_ns = Some(t_ns);
            }
            AidOutcome::Gated => self.gated += 1,
            AidOutcome::Singular => self.singular += 1,
            AidOutcome::NotApplicable => self.not_applicable += 1,
        }
    }

    /// Measurements seen since start.
    pub fn total(&self) -> u64 {
        self.fused + self.gated + self.singular + self.not_applicable
    }
}

/// The records of every source, indexed by [`AidSource`].
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct AidStatusSet {
    records: [AidStatus; AidSource::COUNT],
}

impl AidStatusSet {
    pub fn get(&self, source: AidSource) -> &AidStatus {
        &self.records[source as usize]
    }

    pub fn get_mut(&mut self, source: AidSource) -> &mut AidStatus {
        &mut self.records[source as usize]
    }

    /// Every record with its source, in index order.
    pub fn iter(&self) -> impl Iterator<Item = (AidSource, &AidStatus)> {
        AidSource::ALL.into_iter().zip(self.records.iter())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_record_keeps_the_last_outcome_counts_every_one_and_drops_a_non_finite_innovation() {
        let mut s = AidStatus::default();
        s.record(&[0.1, 0.2, 0.3], &Ok(1.5), 10);
        s.record(&[9.0], &Err(UpdateError::Gated { nis: 81.0 }), 20);
        assert_eq!((s.fused, s.gated, s.total()), (1, 1, 2));
        assert_eq!(
            (s.nis, s.innovation_dim, s.innovation),
            (81.0, 1, [9.0, 0.0, 0.0])
        );
        assert_eq!(s.last_fused_ns, Some(10));
        s.record(&[f64::NAN, 0.0, 0.0], &Err(UpdateError::Singular), 30);
        assert_eq!(
            (s.singular, s.innovation_dim, s.last_outcome),
            (1, 0, Some(AidOutcome::Singular))
        );
        assert!(s.nis.is_nan());
    }
}
