//! The estimator's filter: an error-state EKF on the body state.
//!
//! Contract:
//! - Pure math: no I/O, no clock (time comes in with each input: a step with each IMU
//!   sample, the state's time for status records with [`Eskf::set_time_ns`]), no allocation
//!   (fixed-size nalgebra matrices), `no_std`.
//! - Nominal state: `world_from_body` (unit quaternion), position and velocity in the world
//!   frame, gyro bias and accelerometer bias in the body frame (the IMU is at the CoM, its
//!   axes the body's). Error state (15), laid out by name in [`idx`]: attitude error in the
//!   body frame (`q_true = q ⊗ exp(δθ)`), δp, δv, δb_g, δb_a.
//! - Prediction from each IMU sample ([`predict`]; a sample is an interval mean or an
//!   instant value: [`ImuSampling`]); the generic gated update ([`update`]); one file per
//!   aiding source ([`aiding`]): motion-capture pose (one 6-D update with the sample's own
//!   covariance, attitude and position gated apart), stance-leg kinematics (the stance foot
//!   is on the ground and does not move), gravity direction from the accelerometer weighted
//!   by how far the body is from quasi-static, magnetometer heading, a velocity
//!   pseudo-measurement. Each source records its outcome in its status record
//!   ([`Eskf::status`], [`status`]).
//! - Options of every filter, the robot's and recorded data's alike: the gyro's scale
//!   factors estimated beside the state ([`gyro_scale`], `FilterParams::gyro_scale_sigma`)
//!   and velocity noise that grows with the linear acceleration.
//! - The orientation filter of recorded data ([`orientation`]): this filter with the aiding
//!   a body that does not travel far allows (zero velocity, gravity at rest, the
//!   magnetometer's heading with its lag and disturbances), one sample at a time.
//! - Numerical health: the Joseph form as the product, the attitude reset Jacobian, S solved
//!   by Cholesky, symmetrised covariance, variance floors and a ceiling that keeps P
//!   definite, quaternion renormalisation, a chi-square gate on every update; an update that
//!   would leave P without a Cholesky factor is refused and changes nothing.
//! - Units SI; world z up, gravity −9.80665 m/s² along z.
//! - Feature `std` (default): the covariance kernels ([`kernels`]) also built for AVX2 + FMA
//!   and picked at run time on x86-64; without it, one portable build. The results are
//!   identical.
//!
//! # Example
//!
//! A filter started 3° off level, one second of a still IMU with gravity updates: the
//! accelerometer levels it, and every update is in the gravity source's record.
//!
//! ```
//! use nalgebra::{UnitQuaternion, Vector3};
//! use quadstate_ekf::{AidOutcome, AidSource, ErrorSigma, Eskf, FilterParams, NominalState};
//!
//! let x = NominalState {
//!     world_from_body: UnitQuaternion::from_euler_angles(3f64.to_radians(), 0.0, 0.0),
//!     pos_world_m: Vector3::new(0.0, 0.0, 0.3),
//!     vel_world_mps: Vector3::zeros(),
//!     gyro_bias_radps: Vector3::zeros(),
//!     accel_bias_mps2: Vector3::zeros(),
//! };
//! let sigma = ErrorSigma {
//!     att_rad: 0.1,
//!     pos_m: 0.01,
//!     vel_mps: 0.01,
//!     gyro_bias_radps: 0.001,
//!     accel_bias_mps2: 0.05,
//! };
//! let mut f = Eskf::new(FilterParams::default(), x, &sigma.into());
//! let still = Vector3::new(0.0, 0.0, quadstate_ekf::GRAVITY_MPS2);
//! for k in 1..=1000u64 {
//!     f.set_time_ns(k * 1_000_000);
//!     f.predict(&Vector3::zeros(), &still, 1e-3);
//!     f.update_gravity(&still).expect("a still accelerometer is fused");
//! }
//! let tilt_deg = f.x.world_from_body.angle().to_degrees();
//! assert!(tilt_deg < 0.3, "still {tilt_deg}° off level");
//! let gravity = f.status.get(AidSource::Gravity);
//! assert_eq!((gravity.fused, gravity.last_outcome), (1000, Some(AidOutcome::Fused)));
//! assert_eq!(gravity.last_fused_ns, Some(1_000_000_000));
//! ```

#![cfg_attr(not(test), no_std)]

// Only for detecting the CPU's instruction sets at run time (`kernels`); the filter itself
// needs nothing from std.
#[cfg(all(feature = "std", not(test)))]
extern crate std;

use nalgebra::{Matrix3, Vector3};

pub mod aiding;
pub mod check;
pub mod gyro_scale;
pub mod kernels;
pub mod latency;
pub mod orientation;
pub mod params;
pub mod planar;
pub mod predict;
pub mod reset;
pub mod smoothing;
pub mod state;
pub mod status;
pub mod update;

pub use aiding::legs::StanceLeg;
pub use check::NumericFault;
pub use kernels::{joseph, propagate_covariance, Jacobian};
pub use params::{FilterParams, ImuSampling};
pub use reset::align_from_accel;
pub use state::{idx, Block, ErrorSigma, Mat15, Mat6, MatN, NominalState, Vec15, VecN};
pub use status::{AidOutcome, AidSource, AidStatus, AidStatusSet};
pub use update::UpdateError;

pub const GRAVITY_MPS2: f64 = 9.80665;

/// The attitude block of the transition as `I − M·dt`, with M = [w]× − [w]×²·dt/2: the
/// exact exp(−[w·dt]×) to second order. The first order, I − [w·dt]×, grows the attitude
/// variance across the rate by (1 + |w·dt|²) per step, which is nothing at 1 kHz and 5 rad/s
/// (+2.5 %/s) but doubles it every second at 14 rad/s and 285 Hz (BROAD's fast rotations),
/// over-weighting whatever aids the attitude next.
pub fn attitude_rate_matrix(w_body_radps: &Vector3<f64>, dt_s: f64) -> Matrix3<f64> {
    let s = skew(w_body_radps);
    s - s * s * (0.5 * dt_s)
}

/// Skew-symmetric matrix: `skew(a) * b == a × b`.
pub fn skew(a: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -a.z, a.y, a.z, 0.0, -a.x, -a.y, a.x, 0.0)
}

/// The error-state EKF with `N` error states: the base state (15, [`idx`]), and with
/// [`idx::LEGGED_DIM`] the two stance feet too ([`aiding::feet`]).
#[derive(Debug, Clone)]
pub struct Eskf<const N: usize = 15> {
    pub params: FilterParams,
    pub x: NominalState,
    /// The error-state covariance, exactly symmetric: every method keeps it so (and the
    /// prediction relies on it), so one set from outside must be too.
    pub p: MatN<N>,
    /// Last body rate, bias- and (with the stage) scale-corrected, rad/s (used by the leg
    /// update).
    pub last_gyro_body_radps: Vector3<f64>,
    /// The last sample's raw rate and specific force (for [`ImuSampling::Instantaneous`]).
    pub last_input: Option<(Vector3<f64>, Vector3<f64>)>,
    /// The last sample's measured rate, rad/s: what `last_gyro_body_radps` was corrected from
    /// (the scale stage's direct term in a model that reads that rate).
    last_gyro_measured_radps: Vector3<f64>,
    /// Set by an update whose model reads `last_gyro_body_radps` (the stance leg's foot
    /// velocity) for the duration of that update: the scale error then reaches the
    /// measurement directly too, not only through the state.
    model_reads_rate: bool,
    /// Updates rejected by the gate since start.
    pub rejected: u64,
    /// One status record per aiding source.
    pub status: AidStatusSet,
    /// The stance feet (used by the legged filter only: [`aiding::feet`]).
    pub feet: aiding::feet::FeetState,
    /// The state's time, ns, as the owner last set it: it stamps the status records.
    time_ns: u64,
    /// The error states in use (≤ N): the covariance kernels visit only these, so a legged
    /// filter whose feet are not used ([`Eskf::without_feet`]) costs what the base one does.
    dim: usize,
    /// The gyro scale stage, when `params.gyro_scale_sigma` > 0.
    gyro_scale: Option<gyro_scale::GyroScale<N>>,
    /// Whether the next updates may teach the gyro scale stage (they always pass through
    /// it): the orientation filter turns it off for an update whose innovation is not the
    /// scale's (a zero-velocity pseudo-measurement during a translation, a field's heading).
    pub(crate) gyro_scale_learns: bool,
}

impl<const N: usize> Eskf<N> {
    /// A filter at `x` with the diagonal covariance `sigma` (1σ per error-state element).
    pub fn new(params: FilterParams, x: NominalState, sigma: &VecN<N>) -> Self {
        let mut p = MatN::<N>::zeros();
        for i in 0..N {
            p[(i, i)] = sigma[i] * sigma[i];
        }
        Self {
            params,
            x,
            p,
            last_gyro_body_radps: Vector3::zeros(),
            last_input: None,
            last_gyro_measured_radps: Vector3::zeros(),
            model_reads_rate: false,
            rejected: 0,
            status: AidStatusSet::default(),
            feet: aiding::feet::FeetState::default(),
            time_ns: 0,
            dim: N,
            gyro_scale: (params.gyro_scale_sigma >= gyro_scale::MIN_SIGMA)
                .then(|| gyro_scale::GyroScale::new(params.gyro_scale_sigma)),
            gyro_scale_learns: true,
        }
    }

    /// The gyro scale factors the stage has learned (`None`: not estimated).
    pub fn gyro_scale(&self) -> Option<Vector3<f64>> {
        self.gyro_scale.as_ref().map(gyro_scale::GyroScale::scale)
    }

    /// The same filter with only the base state in use: the feet's error states stay at
    /// their initial variance, uncorrelated, and nothing reads or changes them (the foot
    /// updates are not applicable).
    pub fn without_feet(mut self) -> Self {
        let base = state::idx::DIM;
        // Whatever the feet held: uncorrelated from here on, as the kernels then assume.
        for i in base..N {
            for j in 0..N {
                if i != j {
                    self.p[(i, j)] = 0.0;
                    self.p[(j, i)] = 0.0;
                }
            }
        }
        self.feet = aiding::feet::FeetState::default();
        self.dim = self.dim.min(base);
        self
    }

    /// The error states in use.
    pub fn dim(&self) -> usize {
        self.dim
    }

    /// Sets the state's time (the owner's clock, ns): the status records are stamped with it.
    pub fn set_time_ns(&mut self, t_ns: u64) {
        self.time_ns = t_ns;
    }

    /// The state's time as last set, ns.
    pub fn time_ns(&self) -> u64 {
        self.time_ns
    }

    /// The error state's variances: P's diagonal, and with the gyro scale stage what the
    /// scale's own uncertainty adds through the sensitivity, diag(sens Σ sensᵀ) (P is the
    /// scale-free part).
    pub fn variances(&self) -> VecN<N> {
        let mut v = self.p.diagonal();
        if let Some(s) = self.gyro_scale.as_ref() {
            v += s.variances_added();
        }
        v
    }

    /// 1σ of the error state (the square roots of [`Eskf::variances`]).
    pub fn sigma(&self) -> VecN<N> {
        self.variances().map(libm::sqrt)
    }

    /// 1σ of one error-state block, per axis.
    pub fn sigma_of(&self, block: Block) -> Vector3<f64> {
        state::block3(&self.sigma(), block)
    }

    /// The covariance of the base state (the first 15 error states), for what knows only it
    /// (the smoother's transition).
    pub fn base_cov(&self) -> Mat15 {
        self.p.fixed_view::<15, 15>(0, 0).into_owned()
    }

    /// The 3 × 3 covariance of one error-state block (with the gyro scale stage, its share
    /// too, as [`Eskf::variances`]).
    pub fn cov_of(&self, block: Block) -> Matrix3<f64> {
        let s = block.start();
        let own = self.p.fixed_view::<3, 3>(s, s).into_owned();
        self.gyro_scale
            .as_ref()
            .map_or(own, |g| own + g.block_added(s))
    }
}

#[cfg(test)]
mod testing;
#[cfg(test)]
mod tests;
