//! The state: the nominal state, the error state's layout by name, and typed views of it.
//!
//! Error state (15): attitude error in the body frame (`q_true = q ⊗ exp(δθ)`), δp, δv, δb_g,
//! δb_a, each three elements from its [`idx`] constant. Nothing outside this module writes an
//! index as a number.

use nalgebra::{SMatrix, SVector, UnitQuaternion, Vector3};

/// An error-state covariance of a filter with `N` error states.
pub type MatN<const N: usize> = SMatrix<f64, N, N>;
/// An error-state vector of a filter with `N` error states.
pub type VecN<const N: usize> = SVector<f64, N>;
pub type Mat15 = MatN<15>;
pub type Vec15 = VecN<15>;
/// A covariance of attitude error (body frame) then position: the layout of a pose
/// measurement (see [`crate::Eskf::update_mocap_pose`]).
pub type Mat6 = SMatrix<f64, 6, 6>;

/// Where each block of the error state starts; each block is three elements.
pub mod idx {
    /// Attitude error, body frame, rad.
    pub const ATT: usize = 0;
    /// Position error, world frame, m.
    pub const POS: usize = 3;
    /// Velocity error, world frame, m/s.
    pub const VEL: usize = 6;
    /// Gyro bias error, body frame, rad/s.
    pub const GYRO_BIAS: usize = 9;
    /// Accelerometer bias error, body frame, m/s².
    pub const ACCEL_BIAS: usize = 12;
    /// The error state's dimension.
    pub const DIM: usize = 15;
    /// With the stance feet as states ([`crate::aiding::feet`]): the back and the front
    /// pair's foot, world x and z, two elements each.
    pub const FOOT_BACK: usize = 15;
    pub const FOOT_FRONT: usize = 17;
    /// The dimension of the legged filter (the base state and both feet).
    pub const LEGGED_DIM: usize = 19;
}

/// The error state's blocks, for typed access to them ([`crate::Eskf::sigma_of`],
/// [`crate::Eskf::cov_of`], [`block3`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Block {
    Att,
    Pos,
    Vel,
    GyroBias,
    AccelBias,
}

impl Block {
    /// Where the block starts in the error state (its [`idx`] constant).
    pub const fn start(self) -> usize {
        match self {
            Self::Att => idx::ATT,
            Self::Pos => idx::POS,
            Self::Vel => idx::VEL,
            Self::GyroBias => idx::GYRO_BIAS,
            Self::AccelBias => idx::ACCEL_BIAS,
        }
    }
}

// A pose measurement (attitude then position, `Mat6`) is the error state's first six
// elements: the motion-capture update and the consistency check rely on it.
const _: () = assert!(idx::ATT == 0 && idx::POS == idx::ATT + 3);

/// The nominal state.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NominalState {
    pub world_from_body: UnitQuaternion<f64>,
    pub pos_world_m: Vector3<f64>,
    pub vel_world_mps: Vector3<f64>,
    pub gyro_bias_radps: Vector3<f64>,
    pub accel_bias_mps2: Vector3<f64>,
}

/// One standard deviation per error-state block, the same on each of its three axes: the
/// initial uncertainty a filter starts with ([`crate::Eskf::new`] takes it as a [`Vec15`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ErrorSigma {
    pub att_rad: f64,
    pub pos_m: f64,
    pub vel_mps: f64,
    pub gyro_bias_radps: f64,
    pub accel_bias_mps2: f64,
}

impl From<ErrorSigma> for Vec15 {
    fn from(s: ErrorSigma) -> Self {
        let mut v = Vec15::zeros();
        for (start, sigma) in [
            (idx::ATT, s.att_rad),
            (idx::POS, s.pos_m),
            (idx::VEL, s.vel_mps),
            (idx::GYRO_BIAS, s.gyro_bias_radps),
            (idx::ACCEL_BIAS, s.accel_bias_mps2),
        ] {
            v.fixed_rows_mut::<3>(start).fill(sigma);
        }
        v
    }
}

impl ErrorSigma {
    /// The legged filter's initial 1σ: this for the base state, and `foot_m` for each foot
    /// (placed, with its own covariance, at its first touchdown).
    pub fn legged(self, foot_m: f64) -> VecN<{ idx::LEGGED_DIM }> {
        let mut v = VecN::<{ idx::LEGGED_DIM }>::from_element(foot_m);
        v.fixed_rows_mut::<15>(0).copy_from(&Vec15::from(self));
        v
    }
}

/// The three elements of one block of an error-state vector.
pub fn block3<const N: usize>(v: &VecN<N>, block: Block) -> Vector3<f64> {
    v.fixed_rows::<3>(block.start()).into_owned()
}
