//! The aiding sources, one file each: its measurement model, Jacobian, update and tests.
//! Every update records its outcome in the filter's status record for its source
//! ([`crate::status`]) and returns it.

pub mod feet;
pub mod gravity;
pub mod hard_iron;
pub mod legs;
pub mod magnetic_disturbance;
pub mod magnetometer;
pub mod mocap;
pub mod mocap_frame;
pub mod zero_rate;
pub mod zero_velocity;

use crate::{AidSource, Eskf, UpdateError};

impl<const N: usize> Eskf<N> {
    /// Records `result`, an update from `source` with innovation `innovation`, in that
    /// source's status record at the filter's time, and returns it.
    pub(crate) fn recorded(
        &mut self,
        source: AidSource,
        innovation: &[f64],
        result: Result<f64, UpdateError>,
    ) -> Result<f64, UpdateError> {
        let t_ns = self.time_ns;
        self.status
            .get_mut(source)
            .record(innovation, &result, t_ns);
        result
    }
}
