//! The inputs' checks: an IMU sample that is not finite, that the sensor flagged
//! (`SENSOR_ERROR`: a DIAG_STAT fault), that is beyond what the sensor's words can hold
//! (`estimator.imu_gyro_limit_radps`, `imu_accel_limit_mps2`), repeats a sequence number or
//! does not move forward in time is rejected and counted by reason, never fused; leg
//! readings are kept for the next cycle.

use super::*;

impl Estimator {
    /// Inputs rejected since start.
    pub fn rejected_inputs(&self) -> u64 {
        self.rejections.total()
    }

    /// Counts an input the caller rejected (e.g. a stamp ahead of the process's clock).
    pub fn reject(&mut self, reason: RejectReason) {
        self.rejections.count(reason);
    }

    pub(crate) fn imu_check(&mut self, s: &ImuSample) -> Result<(), RejectReason> {
        let finite = s
            .gyro_radps
            .iter()
            .chain(&s.accel_mps2)
            .chain(core::iter::once(&s.temperature_c))
            .all(|v| v.is_finite());
        if !finite {
            return Err(RejectReason::NonFinite);
        }
        if s.flags & quadstate_messages::imu_flags::SENSOR_ERROR != 0 {
            return Err(RejectReason::SensorFault);
        }
        let beyond = |v: &[f64; 3], limit: f64| v.iter().any(|x| x.abs() > limit);
        if beyond(&s.gyro_radps, self.cfg.imu_gyro_limit_radps)
            || beyond(&s.accel_mps2, self.cfg.imu_accel_limit_mps2)
        {
            return Err(RejectReason::OutOfRange);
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

    pub(crate) fn imu_ok(&mut self, s: &ImuSample) -> bool {
        match self.imu_check(s) {
            Ok(()) => true,
            Err(r) => {
                self.rejections.count(r);
                false
            }
        }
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
}
