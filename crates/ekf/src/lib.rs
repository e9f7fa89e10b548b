//! The estimator's filter: an error-state EKF on the body state.
//!
//! Contract:
//! - Pure math: no I/O, no clock (time comes in with each input), no allocation (fixed-size
//!   nalgebra matrices), `no_std`.
//! - Nominal state: `world_from_body` (unit quaternion), position and velocity in the world
//!   frame, gyro bias and accelerometer bias in the body frame (the IMU is at the CoM, its
//!   axes the body's). Error state (15): attitude error in the body frame
//!   (`q_true = q ⊗ exp(δθ)`), δp, δv, δb_g, δb_a.
//! - Prediction from each IMU sample (a sample is an interval mean or an instant value:
//!   [`ImuSampling`]); updates: motion-capture pose (one 6-D update with the sample's own
//!   covariance, attitude and position gated apart), stance-leg kinematics
//!   (the stance foot is on the ground and does not move), gravity direction from the
//!   accelerometer weighted by how far the body is from quasi-static.
//! - Numerical health: Joseph-form update, symmetrised covariance, variance floors and
//!   ceilings, quaternion renormalisation, a chi-square gate on every update.
//! - Units SI; world z up, gravity −9.80665 m/s² along z.
//! - Feature `std` (default): the covariance kernels also built for AVX2 + FMA and picked at
//!   run time on x86-64; without it, one portable build. The results are identical.

#![cfg_attr(not(test), no_std)]

// Only for detecting the CPU's instruction sets at run time (`simd`); the filter itself
// needs nothing from std.
#[cfg(all(feature = "std", not(test)))]
extern crate std;

use nalgebra::{Matrix3, SMatrix, SVector, UnitQuaternion, Vector3};

pub type Mat15 = SMatrix<f64, 15, 15>;
pub type Vec15 = SVector<f64, 15>;
pub type Mat6 = SMatrix<f64, 6, 6>;

pub const GRAVITY_MPS2: f64 = 9.80665;

const TH: usize = 0;
const POS: usize = 3;
const VEL: usize = 6;
const BG: usize = 9;
const BA: usize = 12;

/// What one IMU sample is, which decides how the interval before it is integrated.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ImuSampling {
    /// The mean over the interval that ends at the sample (a sensor that averages or
    /// integrates internally): the interval is integrated with the sample alone.
    IntervalMean,
    /// The value at the sample's instant: the interval is integrated with the mean of its
    /// two ends (trapezoid). Integrated with the new sample alone it would lag by dt/2 —
    /// in a bound's stance, with the pitch rate changing by rad/s within 0.1 s, mrad of
    /// attitude.
    Instantaneous,
}

/// Noise and gating parameters (config section `[estimator.filter]`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FilterParams {
    /// What an IMU sample is (config `imu_samples`).
    pub imu_sampling: ImuSampling,
    /// Gyro white noise, rad/s/√Hz.
    pub gyro_noise_radps_rthz: f64,
    /// Accelerometer white noise, m/s²/√Hz.
    pub accel_noise_mps2_rthz: f64,
    /// Gyro bias random walk, rad/s²/√Hz.
    pub gyro_bias_walk_radps2_rthz: f64,
    /// Accelerometer bias random walk, m/s³/√Hz.
    pub accel_bias_walk_mps3_rthz: f64,
    /// Motion-capture noise beyond the covariance each sample carries (1σ, added in
    /// quadrature; alone for a sample without one): position m, orientation rad.
    pub mocap_pos_extra_sigma_m: f64,
    pub mocap_att_extra_sigma_rad: f64,
    /// Stance-foot height and velocity noise (1σ), m and m/s.
    pub leg_height_sigma_m: f64,
    pub leg_vel_sigma_mps: f64,
    /// Gravity update: base noise (1σ, m/s²) and growth per m/s² of |‖a‖ − g| and per rad/s
    /// of body rate; above `gravity_max_dev_mps2` the update is skipped.
    pub gravity_sigma_mps2: f64,
    pub gravity_sigma_per_dev: f64,
    pub gravity_sigma_per_rate: f64,
    pub gravity_max_dev_mps2: f64,
    /// Velocity uncertainty added per saturated accelerometer sample along each clipped
    /// axis, m/s² (1σ): the true specific force is unknown beyond the range; an impact can
    /// reach tens of g.
    pub saturated_accel_sigma_mps2: f64,
    /// The accelerometer's range, m/s²: a reading at its end is clipped.
    pub accel_range_mps2: f64,
    /// The gyro's range, rad/s: a reading at its end is clipped.
    pub gyro_range_radps: f64,
    /// Attitude-rate uncertainty added per sample with a clipped gyro axis, rad/s (1σ): the
    /// true rate is unknown beyond the range (a fall can spin the body past it).
    pub saturated_gyro_sigma_radps: f64,
    /// Chi-square gate probability mass (0.999 → 99.9 %), used per measurement dimension.
    pub gate_chi2_3: f64,
    pub gate_chi2_6: f64,
    pub gate_chi2_1: f64,
    pub gate_chi2_2: f64,
    /// Variance floor and ceiling applied to every diagonal element.
    pub var_floor: f64,
    pub var_ceiling: f64,
}

impl Default for FilterParams {
    fn default() -> Self {
        Self {
            imu_sampling: ImuSampling::IntervalMean,
            gyro_noise_radps_rthz: 0.0009,
            accel_noise_mps2_rthz: 0.006,
            gyro_bias_walk_radps2_rthz: 2e-5,
            accel_bias_walk_mps3_rthz: 2e-4,
            mocap_pos_extra_sigma_m: 0.00005,
            mocap_att_extra_sigma_rad: 0.0002,
            leg_height_sigma_m: 0.004,
            leg_vel_sigma_mps: 0.05,
            gravity_sigma_mps2: 0.3,
            gravity_sigma_per_dev: 4.0,
            gravity_sigma_per_rate: 2.0,
            gravity_max_dev_mps2: 1.5,
            saturated_accel_sigma_mps2: 500.0,
            accel_range_mps2: 1.7 * GRAVITY_MPS2,
            gyro_range_radps: 300.0 * core::f64::consts::PI / 180.0,
            saturated_gyro_sigma_radps: 5.0,
            gate_chi2_1: 10.83,
            gate_chi2_2: 13.82,
            gate_chi2_3: 16.27,
            gate_chi2_6: 22.46,
            var_floor: 1e-14,
            var_ceiling: 1e4,
        }
    }
}

/// The nominal state.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NominalState {
    pub world_from_body: UnitQuaternion<f64>,
    pub pos_world_m: Vector3<f64>,
    pub vel_world_mps: Vector3<f64>,
    pub gyro_bias_radps: Vector3<f64>,
    pub accel_bias_mps2: Vector3<f64>,
}

/// Why an update was not applied.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum UpdateError {
    /// The innovation failed the chi-square gate (its normalised squared size is given).
    Gated { nis: f64 },
    /// The innovation covariance could not be inverted, or an input was not finite.
    Singular,
    /// Not applicable now (e.g. the body is far from quasi-static for a gravity update).
    NotApplicable,
}

/// One stance leg as the encoders see it, body frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StanceLeg {
    /// Hip position in the body frame, m.
    pub hip_body_m: Vector3<f64>,
    /// Leg angle relative to the body's −z axis, about +y, and its rate.
    pub angle_body_rad: f64,
    pub angle_rate_body_radps: f64,
    pub length_m: f64,
    pub length_rate_mps: f64,
}

impl StanceLeg {
    /// Hip→foot vector in the body frame.
    fn leg_body(&self) -> Vector3<f64> {
        let (s, c) = (
            libm::sin(self.angle_body_rad),
            libm::cos(self.angle_body_rad),
        );
        Vector3::new(-s, 0.0, -c) * self.length_m
    }

    /// d/dt of the hip→foot vector in the body frame.
    fn leg_body_rate(&self) -> Vector3<f64> {
        let (s, c) = (
            libm::sin(self.angle_body_rad),
            libm::cos(self.angle_body_rad),
        );
        Vector3::new(-s, 0.0, -c) * self.length_rate_mps
            + Vector3::new(-c, 0.0, s) * (self.length_m * self.angle_rate_body_radps)
    }
}

/// Skew-symmetric matrix: `skew(a) * b == a × b`.
pub fn skew(a: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -a.z, a.y, a.z, 0.0, -a.x, -a.y, a.x, 0.0)
}

/// The error-state EKF.
#[derive(Debug, Clone)]
pub struct Eskf {
    pub params: FilterParams,
    pub x: NominalState,
    /// The error-state covariance, exactly symmetric: every method keeps it so (and the
    /// prediction relies on it), so one set from outside must be too.
    pub p: Mat15,
    /// Last bias-corrected body rate, rad/s (used by the leg update).
    pub last_gyro_body_radps: Vector3<f64>,
    /// The last sample's raw rate and specific force (for [`ImuSampling::Instantaneous`]).
    pub last_input: Option<(Vector3<f64>, Vector3<f64>)>,
    /// Updates rejected by the gate since start.
    pub rejected: u64,
}

impl Eskf {
    /// A filter at `x` with the diagonal covariance `sigma` (1σ per error-state element).
    pub fn new(params: FilterParams, x: NominalState, sigma: &Vec15) -> Self {
        let mut p = Mat15::zeros();
        for i in 0..15 {
            p[(i, i)] = sigma[i] * sigma[i];
        }
        Self {
            params,
            x,
            p,
            last_gyro_body_radps: Vector3::zeros(),
            last_input: None,
            rejected: 0,
        }
    }

    /// Propagates by `dt_s` with one IMU sample (body-frame rate and specific force).
    pub fn predict(&mut self, gyro_radps: &Vector3<f64>, accel_mps2: &Vector3<f64>, dt_s: f64) {
        self.predict_with(gyro_radps, accel_mps2, dt_s, false);
    }

    /// As [`Eskf::predict`]; `accel_saturated` marks a sample the sensor flagged as clipped:
    /// along each accelerometer axis at the end of its range (`accel_range_mps2`) the true
    /// specific force is unknown, so the velocity uncertainty along that axis grows by
    /// `saturated_accel_sigma_mps2` for that sample; the axes within range are still
    /// measured. A flagged sample with no axis at either range (a range misconfigured) gets
    /// it along all three.
    pub fn predict_with(
        &mut self,
        gyro_radps: &Vector3<f64>,
        accel_mps2: &Vector3<f64>,
        dt_s: f64,
        accel_saturated: bool,
    ) {
        if !(dt_s > 0.0 && dt_s < 1.0) {
            return;
        }
        // The rate and specific force over the interval (see [`ImuSampling`]).
        let (gyro_mean, accel_mean) = match (self.params.imu_sampling, self.last_input) {
            (ImuSampling::Instantaneous, Some((g0, a0))) => {
                ((g0 + gyro_radps) * 0.5, (a0 + accel_mps2) * 0.5)
            }
            _ => (*gyro_radps, *accel_mps2),
        };
        self.last_input = Some((*gyro_radps, *accel_mps2));
        self.last_gyro_body_radps = gyro_radps - self.x.gyro_bias_radps;
        let w = gyro_mean - self.x.gyro_bias_radps;
        let a = accel_mean - self.x.accel_bias_mps2;
        let r = self.x.world_from_body.to_rotation_matrix().into_inner();
        let g = Vector3::new(0.0, 0.0, -GRAVITY_MPS2);
        let acc_world = r * a + g;
        self.x.pos_world_m += self.x.vel_world_mps * dt_s + acc_world * (0.5 * dt_s * dt_s);
        self.x.vel_world_mps += acc_world * dt_s;
        self.x.world_from_body = UnitQuaternion::new_normalize(
            *(self.x.world_from_body * UnitQuaternion::from_scaled_axis(w * dt_s)).quaternion(),
        );

        // Φ = I + F·dt (first order is ample at 1 kHz); Φ P Φᵀ by blocks, F being sparse.
        propagate_covariance(&mut self.p, &skew(&w), &(-r * skew(&a)), &(-r), dt_s);

        let pr = &self.params;
        let qg = pr.gyro_noise_radps_rthz * pr.gyro_noise_radps_rthz * dt_s;
        let qa = pr.accel_noise_mps2_rthz * pr.accel_noise_mps2_rthz * dt_s;
        let qbg = pr.gyro_bias_walk_radps2_rthz * pr.gyro_bias_walk_radps2_rthz * dt_s;
        let qba = pr.accel_bias_walk_mps3_rthz * pr.accel_bias_walk_mps3_rthz * dt_s;
        // A clipped gyro axis: the angle about it is uncertain by (unknown excess rate)·dt.
        let clip = 0.999 * pr.gyro_range_radps;
        let mut gyro_clipped = false;
        for i in 0..3 {
            if libm::fabs(gyro_radps[i]) >= clip {
                let q = pr.saturated_gyro_sigma_radps * dt_s;
                self.p[(TH + i, TH + i)] += q * q;
                gyro_clipped = true;
            }
        }
        // A clipped accelerometer axis: the velocity along it (world: R eᵢ) is uncertain by
        // (unknown excess specific force)·dt.
        if accel_saturated {
            let clip = 0.999 * pr.accel_range_mps2;
            let at_range = |i: usize| libm::fabs(accel_mps2[i]) >= clip;
            let none_at_range = !(at_range(0) || at_range(1) || at_range(2));
            let qs = pr.saturated_accel_sigma_mps2 * pr.saturated_accel_sigma_mps2 * dt_s * dt_s;
            for i in 0..3 {
                if at_range(i) || (none_at_range && !gyro_clipped) {
                    let col = r.column(i);
                    for a in 0..3 {
                        for b in 0..3 {
                            let v = qs * col[a] * col[b];
                            self.p[(VEL + a, VEL + b)] += v;
                            self.p[(POS + a, POS + b)] += v * dt_s * dt_s * 0.25;
                        }
                    }
                }
            }
        }
        for i in 0..3 {
            self.p[(TH + i, TH + i)] += qg;
            self.p[(VEL + i, VEL + i)] += qa;
            self.p[(POS + i, POS + i)] += qa * dt_s * dt_s * 0.25;
            self.p[(BG + i, BG + i)] += qbg;
            self.p[(BA + i, BA + i)] += qba;
        }
        // The propagation leaves P exactly symmetric; of the noise terms only the clipped
        // accelerometer's are off the diagonal (in the block (θ, p, v) × (θ, p, v)), and
        // their two triangles may differ by rounding.
        if accel_saturated {
            mirror_upper_block::<9>(&mut self.p);
        }
        self.clamp_diagonal();
    }

    /// Makes P exactly symmetric and clamps its diagonal into [floor, ceiling].
    fn condition(&mut self) {
        // The two triangles differ by rounding only.
        mirror_upper(&mut self.p);
        self.clamp_diagonal();
    }

    /// Clamps P's diagonal into [floor, ceiling].
    fn clamp_diagonal(&mut self) {
        for i in 0..15 {
            let v = self.p[(i, i)];
            if !(v >= self.params.var_floor) {
                self.p[(i, i)] = self.params.var_floor;
            } else if v > self.params.var_ceiling {
                self.p[(i, i)] = self.params.var_ceiling;
            }
        }
    }

    /// Generic gated Joseph-form update: residual `r = z − h(x)`, Jacobian `h`, noise `rn`.
    pub fn update<const M: usize>(
        &mut self,
        r: &SVector<f64, M>,
        h: &SMatrix<f64, M, 15>,
        rn: &SMatrix<f64, M, M>,
        gate: f64,
    ) -> Result<f64, UpdateError> {
        if !r.iter().all(|v| v.is_finite()) {
            return Err(UpdateError::Singular);
        }
        // G = P Hᵀ from H's non-zero entries (every model here has a sparse H; P symmetric, so
        // column m of G is Σ_c H[m,c]·P[:,c]).
        let mut g = SMatrix::<f64, 15, M>::zeros();
        for m in 0..M {
            for c in 0..15 {
                let hv = h[(m, c)];
                if hv != 0.0 {
                    let mut col = g.column_mut(m);
                    col.axpy(hv, &self.p.column(c), 1.0);
                }
            }
        }
        // S = H G + R, again from H's non-zero entries.
        let mut s = *rn;
        for m in 0..M {
            for c in 0..15 {
                let hv = h[(m, c)];
                if hv != 0.0 {
                    for m2 in 0..M {
                        s[(m, m2)] += hv * g[(c, m2)];
                    }
                }
            }
        }
        self.gated_update(r, &g, &s, gate)
    }

    /// The update for a measurement of three consecutive error-state elements from `start`
    /// (H = [0 I 0]): G and S are slices of P, no product at all.
    pub fn update_block3(
        &mut self,
        start: usize,
        r: &Vector3<f64>,
        rn: &Matrix3<f64>,
        gate: f64,
    ) -> Result<f64, UpdateError> {
        if !r.iter().all(|v| v.is_finite()) {
            return Err(UpdateError::Singular);
        }
        let g: SMatrix<f64, 15, 3> = self.p.fixed_columns::<3>(start).into_owned();
        let s = g.fixed_rows::<3>(start).into_owned() + rn;
        self.gated_update(r, &g, &s, gate)
    }

    /// Gate, gain, Joseph-form covariance and injection, from G = P Hᵀ and S = H P Hᵀ + R.
    fn gated_update<const M: usize>(
        &mut self,
        r: &SVector<f64, M>,
        g: &SMatrix<f64, 15, M>,
        s: &SMatrix<f64, M, M>,
        gate: f64,
    ) -> Result<f64, UpdateError> {
        match gate_nis(r, s, gate) {
            Ok((nis, s_inv)) => {
                self.apply_update(r, g, s, &s_inv);
                Ok(nis)
            }
            Err(e) => {
                if matches!(e, UpdateError::Gated { .. }) {
                    self.rejected += 1;
                }
                Err(e)
            }
        }
    }

    /// Gain, Joseph-form covariance and injection of an accepted measurement.
    fn apply_update<const M: usize>(
        &mut self,
        r: &SVector<f64, M>,
        g: &SMatrix<f64, 15, M>,
        s: &SMatrix<f64, M, M>,
        s_inv: &SMatrix<f64, M, M>,
    ) {
        let k = g * s_inv;
        let dx = k * r;
        joseph(&mut self.p, &k, g, s);
        self.inject(&dx);
        self.clamp_diagonal();
    }

    /// Folds an error-state correction into the nominal state.
    fn inject(&mut self, dx: &Vec15) {
        let dth = Vector3::new(dx[TH], dx[TH + 1], dx[TH + 2]);
        self.x.world_from_body = UnitQuaternion::new_normalize(
            *(self.x.world_from_body * UnitQuaternion::from_scaled_axis(dth)).quaternion(),
        );
        self.x.pos_world_m += dx.fixed_rows::<3>(POS);
        self.x.vel_world_mps += dx.fixed_rows::<3>(VEL);
        self.x.gyro_bias_radps += dx.fixed_rows::<3>(BG);
        self.x.accel_bias_mps2 += dx.fixed_rows::<3>(BA);
        // The reset Jacobian of the attitude error is I − ½[δθ]×; at these step sizes the
        // correction to P is below the floor, so it is left out.
    }

    /// A pose measured `dt_s` after the state's time, moved back to it with the state's
    /// velocity and body rate. Motion-capture frames (480 Hz) fall between IMU cycles (1 kHz):
    /// fused unshifted, a frame up to 1 ms off carries v·dt of position (0.5 mm at 0.5 m/s)
    /// and ω·dt of attitude (2 mrad at 2 rad/s), more than the fit's own error.
    pub fn pose_at_state_time(
        &self,
        pos_world_m: &Vector3<f64>,
        world_from_body: &UnitQuaternion<f64>,
        dt_s: f64,
    ) -> (Vector3<f64>, UnitQuaternion<f64>) {
        (
            pos_world_m - self.x.vel_world_mps * dt_s,
            world_from_body * UnitQuaternion::from_scaled_axis(-self.last_gyro_body_radps * dt_s),
        )
    }

    /// Motion-capture pose update (world frame) with no covariance of its own: the configured
    /// extra noise alone. See [`Eskf::update_mocap_pose`].
    pub fn update_mocap(
        &mut self,
        pos_world_m: &Vector3<f64>,
        world_from_body: &UnitQuaternion<f64>,
    ) -> Result<f64, UpdateError> {
        match self.update_mocap_pose(pos_world_m, world_from_body, &Mat6::zeros()) {
            (Ok(a), Ok(p)) => Ok(a + p),
            (Err(e), _) | (_, Err(e)) => Err(e),
        }
    }

    /// Motion-capture pose update (world frame). `fit_cov` is the sample's own covariance
    /// (attitude error in the body frame, then position; zero when not given); the
    /// configured extra noise is added to it. Orientation and position are gated apart, each
    /// on its marginal innovation, so a bad position (a jump) does not take a good
    /// orientation with it; when both pass they are fused together, with their correlation
    /// (the fit's attitude error moves the CoM it reports through the markers' lever arm).
    /// Returns (orientation, position), each its NIS or why it was not applied.
    pub fn update_mocap_pose(
        &mut self,
        pos_world_m: &Vector3<f64>,
        world_from_body: &UnitQuaternion<f64>,
        fit_cov: &Mat6,
    ) -> (Result<f64, UpdateError>, Result<f64, UpdateError>) {
        let att = (self.x.world_from_body.inverse() * world_from_body).scaled_axis();
        let dp = pos_world_m - self.x.pos_world_m;
        let r = SVector::<f64, 6>::new(att.x, att.y, att.z, dp.x, dp.y, dp.z);
        if !r.iter().chain(fit_cov.iter()).all(|v| v.is_finite()) {
            return (Err(UpdateError::Singular), Err(UpdateError::Singular));
        }
        let mut rn = *fit_cov;
        let ea = self.params.mocap_att_extra_sigma_rad * self.params.mocap_att_extra_sigma_rad;
        let ep = self.params.mocap_pos_extra_sigma_m * self.params.mocap_pos_extra_sigma_m;
        for i in 0..3 {
            rn[(TH + i, TH + i)] += ea;
            rn[(POS + i, POS + i)] += ep;
        }
        // Attitude and position are the error state's first six elements: H = [I 0].
        let g: SMatrix<f64, 15, 6> = self.p.fixed_columns::<6>(TH).into_owned();
        let s = g.fixed_rows::<6>(TH).into_owned() + rn;
        let gate = self.params.gate_chi2_3;
        // Each half's gate on its marginal; its S⁻¹ is kept for a half fused alone.
        let marginal = |start: usize| {
            let sb: Matrix3<f64> = s.fixed_view::<3, 3>(start, start).into_owned();
            let rb: Vector3<f64> = r.fixed_rows::<3>(start).into_owned();
            gate_nis(&rb, &sb, gate)
        };
        let (att, pos) = (marginal(TH), marginal(POS));
        for v in [&att, &pos] {
            if matches!(v, Err(UpdateError::Gated { .. })) {
                self.rejected += 1;
            }
        }
        let applied = match (&att, &pos) {
            (Ok(_), Ok(_)) => match s.cholesky() {
                Some(c) => {
                    self.apply_update(&r, &g, &s, &c.inverse());
                    Ok(())
                }
                None => Err(UpdateError::Singular),
            },
            (Ok((_, s_inv)), Err(_)) | (Err(_), Ok((_, s_inv))) => {
                let start = if att.is_ok() { TH } else { POS };
                let g3: SMatrix<f64, 15, 3> = g.fixed_columns::<3>(start).into_owned();
                let s3: Matrix3<f64> = s.fixed_view::<3, 3>(start, start).into_owned();
                let r3: Vector3<f64> = r.fixed_rows::<3>(start).into_owned();
                self.apply_update(&r3, &g3, &s3, s_inv);
                Ok(())
            }
            (Err(_), Err(_)) => Ok(()),
        };
        let (att_nis, pos_nis) = (att.map(|(n, _)| n), pos.map(|(n, _)| n));
        match applied {
            Ok(()) => (att_nis, pos_nis),
            Err(e) => (Err(e), Err(e)),
        }
    }

    /// Re-initialises the attitude from a trusted one (motion capture), with its covariance
    /// re-inflated and decorrelated from the rest of the state.
    pub fn reset_attitude(&mut self, world_from_body: &UnitQuaternion<f64>, att_sigma_rad: f64) {
        self.x.world_from_body = *world_from_body;
        for i in TH..TH + 3 {
            for j in 0..15 {
                self.p[(i, j)] = 0.0;
                self.p[(j, i)] = 0.0;
            }
            self.p[(i, i)] = att_sigma_rad * att_sigma_rad;
        }
        self.condition();
    }

    /// Re-initialises position and velocity from a trusted position (the thesis's reset,
    /// done properly): the state jumps, and its covariance rows are re-inflated and
    /// decorrelated so the filter neither over-trusts the old velocity nor the new fix.
    pub fn reset_position(
        &mut self,
        pos_world_m: &Vector3<f64>,
        pos_sigma_m: f64,
        vel_sigma_mps: f64,
    ) {
        self.x.pos_world_m = *pos_world_m;
        for i in POS..VEL + 3 {
            for j in 0..15 {
                self.p[(i, j)] = 0.0;
                self.p[(j, i)] = 0.0;
            }
        }
        for i in 0..3 {
            self.p[(POS + i, POS + i)] = pos_sigma_m * pos_sigma_m;
            self.p[(VEL + i, VEL + i)] = vel_sigma_mps * vel_sigma_mps;
        }
        self.condition();
    }

    /// Stance-leg update: the foot is on the ground (z = 0) and does not move (x, z velocity).
    pub fn update_stance_leg(&mut self, leg: &StanceLeg) -> Result<f64, UpdateError> {
        let (predicted, h) = self.stance_leg_model(leg);
        // Measured: the foot on the ground (z = 0) and at rest (x, z velocity 0).
        let r = -predicted;
        let sh = self.params.leg_height_sigma_m * self.params.leg_height_sigma_m;
        let sv = self.params.leg_vel_sigma_mps * self.params.leg_vel_sigma_mps;
        let rn = SMatrix::<f64, 3, 3>::from_diagonal(&Vector3::new(sh, sv, sv));
        self.update(&r, &h, &rn, self.params.gate_chi2_3)
    }

    /// The stance-leg measurement model at the current state: the predicted stance-foot
    /// height and x, z velocity (world frame), and its Jacobian with respect to the error
    /// state.
    pub fn stance_leg_model(&self, leg: &StanceLeg) -> (Vector3<f64>, SMatrix<f64, 3, 15>) {
        let rot = self.x.world_from_body.to_rotation_matrix().into_inner();
        let r_foot_b = leg.hip_body_m + leg.leg_body();
        let u = self.last_gyro_body_radps.cross(&r_foot_b) + leg.leg_body_rate();
        let foot_z = self.x.pos_world_m.z + (rot * r_foot_b).z;
        let foot_v = self.x.vel_world_mps + rot * u;
        let mut h = SMatrix::<f64, 3, 15>::zeros();
        // Height row: ∂/∂δp_z = 1, ∂/∂δθ = −e_zᵀ R [r]×.
        h[(0, POS + 2)] = 1.0;
        let hth = -(rot * skew(&r_foot_b));
        for j in 0..3 {
            h[(0, TH + j)] = hth[(2, j)];
        }
        // Velocity rows (x, z): ∂/∂δv = I, ∂/∂δθ = −R [u]×, ∂/∂δb_g = R [r]×.
        let hvth = -(rot * skew(&u));
        let hvbg = rot * skew(&r_foot_b);
        for (row, axis) in [(1, 0), (2, 2)] {
            h[(row, VEL + axis)] = 1.0;
            for j in 0..3 {
                h[(row, TH + j)] = hvth[(axis, j)];
                h[(row, BG + j)] = hvbg[(axis, j)];
            }
        }
        (Vector3::new(foot_z, foot_v.x, foot_v.z), h)
    }

    /// Velocity update (world frame), e.g. a zero-velocity pseudo-measurement for a body
    /// that does not travel: it bounds the integrated specific force, so persistent tilt
    /// errors (which integrate into velocity) are corrected while short translational
    /// accelerations average out.
    pub fn update_velocity(
        &mut self,
        vel_world_mps: &Vector3<f64>,
        sigma_mps: f64,
    ) -> Result<f64, UpdateError> {
        let r = vel_world_mps - self.x.vel_world_mps;
        let rn = Matrix3::identity() * (sigma_mps * sigma_mps);
        self.update_block3(VEL, &r, &rn, f64::INFINITY)
    }

    /// Gravity-direction update from the accelerometer, weighted by how far the body is from
    /// quasi-static (|‖a‖ − g| and body rate); skipped far from it.
    pub fn update_gravity(&mut self, accel_mps2: &Vector3<f64>) -> Result<f64, UpdateError> {
        let dev = libm::fabs(accel_mps2.norm() - GRAVITY_MPS2);
        if dev > self.params.gravity_max_dev_mps2 {
            return Err(UpdateError::NotApplicable);
        }
        let rate = self.last_gyro_body_radps.norm();
        let sigma = self.params.gravity_sigma_mps2
            + self.params.gravity_sigma_per_dev * dev
            + self.params.gravity_sigma_per_rate * rate;
        self.update_gravity_with_sigma(accel_mps2, sigma)
    }

    /// Gravity-direction update with a given noise (1σ, m/s²), e.g. at detected rest.
    pub fn update_gravity_with_sigma(
        &mut self,
        accel_mps2: &Vector3<f64>,
        sigma: f64,
    ) -> Result<f64, UpdateError> {
        let (predicted, h) = self.gravity_model();
        let r = accel_mps2 - predicted;
        let rn = Matrix3::identity() * (sigma * sigma);
        self.update(&r, &h, &rn, self.params.gate_chi2_3)
    }

    /// The accelerometer-at-rest model: the predicted specific force (gravity seen in the
    /// body frame plus the bias) and its Jacobian with respect to the error state.
    pub fn gravity_model(&self) -> (Vector3<f64>, SMatrix<f64, 3, 15>) {
        let rot = self.x.world_from_body.to_rotation_matrix().into_inner();
        let up_body = rot.transpose() * Vector3::new(0.0, 0.0, GRAVITY_MPS2);
        let mut h = SMatrix::<f64, 3, 15>::zeros();
        h.fixed_view_mut::<3, 3>(0, TH).copy_from(&skew(&up_body));
        h.fixed_view_mut::<3, 3>(0, BA)
            .copy_from(&Matrix3::identity());
        (up_body + self.x.accel_bias_mps2, h)
    }

    /// Heading update from a magnetometer: the horizontal part of the field, seen in the world
    /// frame, points to magnetic north (+y of an east-north-up world). Only heading is
    /// corrected; the field's inclination and magnitude are not used, so a disturbed field can
    /// only tilt nothing. `sigma_rad` is the heading noise (1σ).
    pub fn update_heading_from_magnetometer(
        &mut self,
        mag_body: &Vector3<f64>,
        sigma_rad: f64,
    ) -> Result<f64, UpdateError> {
        let (r, h) = self
            .magnetic_heading_measurement(mag_body)
            .ok_or(UpdateError::NotApplicable)?;
        let rn = SMatrix::<f64, 1, 1>::new(sigma_rad * sigma_rad);
        self.update(&r, &h, &rn, self.params.gate_chi2_1)
    }

    /// The residual and Jacobian [`Eskf::update_heading_from_magnetometer`] applies: the
    /// heading information only, the Jacobian projected onto rotations about the world
    /// vertical (in the body frame, Rᵀ e_z), so the field cannot tilt the estimate. `None`
    /// when the field is (nearly) vertical.
    pub fn magnetic_heading_measurement(
        &self,
        mag_body: &Vector3<f64>,
    ) -> Option<(SVector<f64, 1>, SMatrix<f64, 1, 15>)> {
        let (psi, h) = self.magnetic_heading_model(mag_body)?;
        let up_body = self.x.world_from_body.inverse() * Vector3::z();
        let h_th = Vector3::new(h[(0, TH)], h[(0, TH + 1)], h[(0, TH + 2)]);
        let h_yaw = up_body * h_th.dot(&up_body);
        let mut h = SMatrix::<f64, 1, 15>::zeros();
        for j in 0..3 {
            h[(0, TH + j)] = h_yaw[j];
        }
        Some((SVector::<f64, 1>::new(-psi), h))
    }

    /// The magnetic heading model: the angle of the field's horizontal part from north
    /// (`atan2(h_east, h_north)`) and its Jacobian; `None` when the field is (nearly) vertical.
    pub fn magnetic_heading_model(
        &self,
        mag_body: &Vector3<f64>,
    ) -> Option<(f64, SMatrix<f64, 1, 15>)> {
        let rot = self.x.world_from_body.to_rotation_matrix().into_inner();
        let h = rot * mag_body;
        let n2 = h.x * h.x + h.y * h.y;
        if !(n2 > 1e-6 * mag_body.norm_squared().max(1e-30)) {
            return None;
        }
        let psi = libm::atan2(h.x, h.y);
        // dh = −R [m]× δθ; dψ = (h_y dh_x − h_x dh_y) / (h_x² + h_y²).
        let dh = -(rot * skew(mag_body));
        let mut jac = SMatrix::<f64, 1, 15>::zeros();
        for j in 0..3 {
            jac[(0, TH + j)] = (h.y * dh[(0, j)] - h.x * dh[(1, j)]) / n2;
        }
        Some((psi, jac))
    }

    /// 1σ of the error state (square root of P's diagonal).
    pub fn sigma(&self) -> Vec15 {
        Vec15::from_fn(|i, _| libm::sqrt(self.p[(i, i)]))
    }
}

/// The NIS of residual `r` with innovation covariance `s` and S⁻¹, or why it fails the gate.
fn gate_nis<const M: usize>(
    r: &SVector<f64, M>,
    s: &SMatrix<f64, M, M>,
    gate: f64,
) -> Result<(f64, SMatrix<f64, M, M>), UpdateError> {
    let s_inv = s.try_inverse().ok_or(UpdateError::Singular)?;
    let nis = (r.transpose() * s_inv * r)[(0, 0)];
    if !nis.is_finite() {
        Err(UpdateError::Singular)
    } else if nis > gate {
        Err(UpdateError::Gated { nis })
    } else {
        Ok((nis, s_inv))
    }
}

/// The Joseph form (I − KH) P (I − KH)ᵀ + K R Kᵀ, for any gain K, from G = P Hᵀ and
/// S = H P Hᵀ + R: expanded, it is P − K Gᵀ − G Kᵀ + K S Kᵀ = P − K Gᵀ + (K S − G) Kᵀ.
/// Two rank-M updates of P instead of three dense 15×15 products; the upper triangle is
/// mirrored so the result is exactly symmetric.
/// In place: element (i, j) needs only P[i, j] besides K, G, S.
pub fn joseph<const M: usize>(
    p: &mut Mat15,
    k: &SMatrix<f64, 15, M>,
    g: &SMatrix<f64, 15, M>,
    s: &SMatrix<f64, M, M>,
) {
    #[cfg(all(feature = "std", target_arch = "x86_64"))]
    if simd::wide() {
        // SAFETY: `simd::wide` checked at run time that this CPU has AVX2 and FMA.
        unsafe { simd::joseph(p, k, g, s) };
        return;
    }
    joseph_kernel(p, k, g, s);
}

/// The body of [`joseph`], inlined into each instruction-set variant.
#[inline(always)]
fn joseph_kernel<const M: usize>(
    p: &mut Mat15,
    k: &SMatrix<f64, 15, M>,
    g: &SMatrix<f64, 15, M>,
    s: &SMatrix<f64, M, M>,
) {
    // W = K S − G: zero for the optimal gain up to rounding, kept so the form holds for any K.
    let w = k * s - g;
    // The upper triangle, column j from row 0 down to the diagonal rounded up to whole
    // 4-row blocks (141 of 225 elements): fixed lengths vectorise, where the triangle's exact
    // ragged columns measured slower than whole ones. What falls below the diagonal is
    // overwritten by the mirror.
    let (ks, gs, ws) = (k.as_slice(), g.as_slice(), w.as_slice());
    for (j, col) in p.as_mut_slice().chunks_exact_mut(15).enumerate() {
        match j {
            0..=3 => joseph_column::<4, M>(col, j, ws, ks, gs),
            4..=7 => joseph_column::<8, M>(col, j, ws, ks, gs),
            8..=11 => joseph_column::<12, M>(col, j, ws, ks, gs),
            _ => joseph_column::<15, M>(col, j, ws, ks, gs),
        }
    }
    mirror_upper(p);
}

/// Rows 0..N of column j of the Joseph update: P[i, j] += Σ_m W[i, m] K[j, m] − K[i, m] G[j, m]
/// (the sum in the order m = 0, 1, …), from the column-major slices of W, K and G.
#[inline(always)]
fn joseph_column<const N: usize, const M: usize>(
    col: &mut [f64],
    j: usize,
    ws: &[f64],
    ks: &[f64],
    gs: &[f64],
) {
    let col = &mut col[..N];
    for ((wm, km), gm) in ws
        .chunks_exact(15)
        .zip(ks.chunks_exact(15))
        .zip(gs.chunks_exact(15))
    {
        let (kj, gj) = (km[j], gm[j]);
        for ((c, wi), ki) in col.iter_mut().zip(&wm[..N]).zip(&km[..N]) {
            *c += wi * kj - ki * gj;
        }
    }
}

/// Copies the upper triangle of `p` onto the lower: exactly symmetric afterwards.
fn mirror_upper(p: &mut Mat15) {
    mirror_upper_block::<15>(p);
}

/// Copies the upper triangle of `p`'s leading N × N block onto its lower triangle.
#[inline]
fn mirror_upper_block<const N: usize>(p: &mut Mat15) {
    for j in 1..N {
        for i in 0..j {
            p[(j, i)] = p[(i, j)];
        }
    }
}

/// Φ P Φᵀ for Φ = I + F·dt with the error-state F of this filter:
/// F[θ,θ] = −[ω]×, F[θ,b_g] = −I, F[p,v] = I, F[v,θ] = `v_th` (−R[a]×), F[v,b_a] = `v_ba` (−R).
/// Only the blocks F touches are computed: first the rows θ, p, v of A = Φ P (column by
/// column), then the upper 3×3 blocks of (θ, p, v) × (θ, p, v) of A Φᵀ (row by row); the
/// rest of that block and the bias rows of its columns are mirrored (the result is exactly
/// symmetric for a symmetric P), everything else is copied.
/// In place: each column (then row) is read before it is written, so no copy is made.
pub fn propagate_covariance(
    p: &mut Mat15,
    w_skew: &Matrix3<f64>,
    v_th: &Matrix3<f64>,
    v_ba: &Matrix3<f64>,
    dt: f64,
) {
    #[cfg(all(feature = "std", target_arch = "x86_64"))]
    if simd::wide() {
        // SAFETY: `simd::wide` checked at run time that this CPU has AVX2 and FMA.
        unsafe { simd::propagate_covariance(p, w_skew, v_th, v_ba, dt) };
        return;
    }
    propagate_covariance_kernel(p, w_skew, v_th, v_ba, dt);
}

/// The body of [`propagate_covariance`], inlined into each instruction-set variant.
#[inline(always)]
fn propagate_covariance_kernel(
    p: &mut Mat15,
    w_skew: &Matrix3<f64>,
    v_th: &Matrix3<f64>,
    v_ba: &Matrix3<f64>,
    dt: f64,
) {
    let ws = w_skew * dt;
    let vt = v_th * dt;
    let vb = v_ba * dt;
    let a = p;
    for c in 0..15 {
        let pt = [a[(TH, c)], a[(TH + 1, c)], a[(TH + 2, c)]];
        let pv = [a[(VEL, c)], a[(VEL + 1, c)], a[(VEL + 2, c)]];
        let pbg = [a[(BG, c)], a[(BG + 1, c)], a[(BG + 2, c)]];
        let pba = [a[(BA, c)], a[(BA + 1, c)], a[(BA + 2, c)]];
        for r in 0..3 {
            let wp = ws[(r, 0)] * pt[0] + ws[(r, 1)] * pt[1] + ws[(r, 2)] * pt[2];
            a[(TH + r, c)] = pt[r] - wp - dt * pbg[r];
            a[(POS + r, c)] += dt * pv[r];
            a[(VEL + r, c)] = pv[r]
                + vt[(r, 0)] * pt[0]
                + vt[(r, 1)] * pt[1]
                + vt[(r, 2)] * pt[2]
                + vb[(r, 0)] * pba[0]
                + vb[(r, 1)] * pba[1]
                + vb[(r, 2)] * pba[2];
        }
    }
    let out = a;
    // Rows θ, p, v only: the bias rows of columns θ, p, v are the bias columns of rows θ, p,
    // v (P' symmetric, and Φ leaves the bias rows alone), copied after; and of the block
    // (θ, p, v) × (θ, p, v) its upper part by 3×3 blocks, the rest mirrored.
    for r in 0..9 {
        let at = [out[(r, TH)], out[(r, TH + 1)], out[(r, TH + 2)]];
        let av = [out[(r, VEL)], out[(r, VEL + 1)], out[(r, VEL + 2)]];
        let abg = [out[(r, BG)], out[(r, BG + 1)], out[(r, BG + 2)]];
        let aba = [out[(r, BA)], out[(r, BA + 1)], out[(r, BA + 2)]];
        let block_row = r / 3;
        for j in 0..3 {
            if block_row == 0 {
                // (A Φᵀ)[r, θ_j] = a_θ[j] − Σ_i a_θ[i]·(ω×)[j,i]·dt − a_bg[j]·dt
                let wa = ws[(j, 0)] * at[0] + ws[(j, 1)] * at[1] + ws[(j, 2)] * at[2];
                out[(r, TH + j)] = at[j] - wa - dt * abg[j];
            }
            if block_row <= 1 {
                out[(r, POS + j)] += dt * av[j];
            }
            out[(r, VEL + j)] = av[j]
                + vt[(j, 0)] * at[0]
                + vt[(j, 1)] * at[1]
                + vt[(j, 2)] * at[2]
                + vb[(j, 0)] * aba[0]
                + vb[(j, 1)] * aba[1]
                + vb[(j, 2)] * aba[2];
        }
    }
    mirror_upper_block::<9>(out);
    for r in BG..15 {
        for c in 0..9 {
            out[(r, c)] = out[(c, r)];
        }
    }
}

/// Static alignment: attitude (roll, pitch) from the mean specific force, yaw given.
pub fn align_from_accel(mean_accel_mps2: &Vector3<f64>, yaw_rad: f64) -> UnitQuaternion<f64> {
    let a = mean_accel_mps2;
    let roll = libm::atan2(a.y, a.z);
    let pitch = libm::atan2(-a.x, libm::sqrt(a.y * a.y + a.z * a.z));
    UnitQuaternion::from_euler_angles(roll, pitch, yaw_rad)
}

/// The covariance kernels compiled a second time for AVX2 + FMA, chosen at run time: the
/// release build targets every x86-64 (a robot's computer may be an Atom without AVX), and
/// the wide registers make the whole cycle about 15 % cheaper where they exist. Rust never
/// fuses a multiply and an add on its own, so both variants do the same operations in the
/// same order and give bit-identical results.
#[cfg(all(feature = "std", target_arch = "x86_64"))]
mod simd {
    use super::{Mat15, Matrix3, SMatrix};

    /// Whether this CPU has AVX2 and FMA (detected once, then a cached load).
    pub(super) fn wide() -> bool {
        std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma")
    }

    #[target_feature(enable = "avx2,fma")]
    pub(super) fn joseph<const M: usize>(
        p: &mut Mat15,
        k: &SMatrix<f64, 15, M>,
        g: &SMatrix<f64, 15, M>,
        s: &SMatrix<f64, M, M>,
    ) {
        super::joseph_kernel(p, k, g, s);
    }

    #[target_feature(enable = "avx2,fma")]
    pub(super) fn propagate_covariance(
        p: &mut Mat15,
        w_skew: &Matrix3<f64>,
        v_th: &Matrix3<f64>,
        v_ba: &Matrix3<f64>,
        dt: f64,
    ) {
        super::propagate_covariance_kernel(p, w_skew, v_th, v_ba, dt);
    }
}

pub mod planar;
pub mod smoothing;

#[cfg(test)]
mod tests;
