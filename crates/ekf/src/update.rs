//! The generic measurement update: gate, gain, Joseph-form covariance, injection.
//!
//! Contract: a residual that is not finite, an innovation covariance S that is not positive
//! definite, or an update after which P would not be, is [`UpdateError::Singular`] and
//! changes nothing; one whose normalised squared size exceeds the gate is
//! [`UpdateError::Gated`], changes nothing but `rejected`; an accepted one leaves P exactly
//! symmetric and positive definite (it has a Cholesky factor), its diagonal in [floor,
//! ceiling], and the quaternion unit. With the gyro scale stage ([`crate::gyro_scale`]) the
//! gate sees the stage's share of the innovation covariance too, and an accepted update
//! passes through the stage, which may learn from it and then moves the nominal state by
//! sens·Δŝ. The aiding sources ([`crate::aiding`]) build their residual and Jacobian and
//! come here.

use nalgebra::{Cholesky, Const, Matrix3, SMatrix, SVector, UnitQuaternion, Vector3};

use crate::kernels::{has_cholesky_factor, joseph, mirror_upper, Jacobian};
use crate::state::idx::{
    ACCEL_BIAS, ATT, DIM, FOOT_BACK, FOOT_FRONT, GYRO_BIAS, LEGGED_DIM, POS, VEL,
};
use crate::{skew, Eskf, VecN};

/// Why an update was not applied.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum UpdateError {
    /// The innovation failed the chi-square gate (its normalised squared size is given).
    Gated { nis: f64 },
    /// An input was not finite, the innovation covariance is not positive definite (it has
    /// no Cholesky factor), or the covariance after the update would not be (the update is
    /// then refused and nothing changes).
    Singular,
    /// Not applicable now (e.g. the body is far from quasi-static for a gravity update).
    NotApplicable,
}

impl<const N: usize> Eskf<N> {
    /// Makes P exactly symmetric and clamps its diagonal into [floor, ceiling].
    pub(crate) fn condition(&mut self) {
        // The two triangles differ by rounding only.
        if self.dim < N {
            mirror_upper::<N, { DIM }>(&mut self.p);
        } else {
            mirror_upper::<N, N>(&mut self.p);
        }
        self.clamp_diagonal();
    }

    /// Clamps P's diagonal into [floor, ceiling], keeping P positive semi-definite: a
    /// variance raised to the floor adds a positive diagonal term; one above the ceiling has
    /// its whole row and column scaled by √(ceiling / variance) (D P D with D diagonal, which
    /// keeps the correlations), since lowering the diagonal alone can make P indefinite.
    /// A NaN variance stays NaN: the floor must not hide a broken covariance from
    /// [`Eskf::check`].
    pub(crate) fn clamp_diagonal(&mut self) {
        for i in 0..self.dim {
            let v = self.p[(i, i)];
            if v < self.params.var_floor {
                self.p[(i, i)] = self.params.var_floor;
            } else if v > self.params.var_ceiling {
                let scale = libm::sqrt(self.params.var_ceiling / v);
                for j in 0..self.dim {
                    self.p[(i, j)] *= scale;
                    self.p[(j, i)] *= scale;
                }
                self.p[(i, i)] = self.params.var_ceiling;
            }
        }
    }

    /// Generic gated Joseph-form update: residual `r = z − h(x)`, Jacobian `h`, noise `rn`.
    pub fn update<const M: usize>(
        &mut self,
        r: &SVector<f64, M>,
        h: &SMatrix<f64, M, N>,
        rn: &SMatrix<f64, M, M>,
        gate: f64,
    ) -> Result<f64, UpdateError> {
        if !r.iter().all(|v| v.is_finite()) {
            return Err(UpdateError::Singular);
        }
        // G = P Hᵀ from H's non-zero entries (every model here has a sparse H).
        let jacobian = Jacobian::Dense(h);
        let g = jacobian.right_of(&self.p);
        // S = H G + R, again from H's non-zero entries.
        let mut s = *rn;
        for m in 0..M {
            for c in 0..N {
                let hv = h[(m, c)];
                if hv != 0.0 {
                    for m2 in 0..M {
                        s[(m, m2)] += hv * g[(c, m2)];
                    }
                }
            }
        }
        self.gated_update(r, &g, &s, rn, jacobian, gate)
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
        let jacobian = Jacobian::Block { start };
        let g = jacobian.right_of(&self.p);
        let s = g.fixed_rows::<3>(start).into_owned() + rn;
        self.gated_update(r, &g, &s, rn, jacobian, gate)
    }

    /// Gate, gain, Joseph-form covariance and injection, from G = P Hᵀ and S = H P Hᵀ + R.
    fn gated_update<const M: usize>(
        &mut self,
        r: &SVector<f64, M>,
        g: &SMatrix<f64, N, M>,
        s: &SMatrix<f64, M, M>,
        rn: &SMatrix<f64, M, M>,
        h: Jacobian<'_, M, N>,
        gate: f64,
    ) -> Result<f64, UpdateError> {
        let hs = self.scale_sensitivity(h);
        let share = hs.as_ref().map(|hs| self.stage_innovation_cov(hs));
        match gate_nis_with(r, s, share.as_ref(), gate) {
            Ok((nis, c)) => self
                .apply_update(r, g, &c, rn, h, hs.as_ref())
                .map(|()| nis),
            Err(e) => {
                if matches!(e, UpdateError::Gated { .. }) {
                    self.rejected += 1;
                }
                Err(e)
            }
        }
    }

    /// Gain, Joseph-form covariance and injection of an accepted measurement; refused
    /// ([`UpdateError::Singular`], nothing changed) when the new covariance would not be
    /// positive definite. `hs`: the measurement's sensitivity to the gyro scale stage's
    /// error before the update ([`Eskf::scale_sensitivity`]; `None` without the stage).
    pub(crate) fn apply_update<const M: usize>(
        &mut self,
        r: &SVector<f64, M>,
        g: &SMatrix<f64, N, M>,
        s_chol: &Cholesky<f64, Const<M>>,
        rn: &SMatrix<f64, M, M>,
        h: Jacobian<'_, M, N>,
        hs: Option<&SMatrix<f64, M, 3>>,
    ) -> Result<(), UpdateError> {
        let (x0, p0) = (self.x, self.p);
        // K = G S⁻¹, S⁻¹ from S's Cholesky factor (M × M: cheaper than solving for 15 columns).
        let k = g * s_chol.inverse();
        if self.dim < N {
            joseph::<M, N, { DIM }>(&mut self.p, &k, g, rn, h);
        } else {
            joseph::<M, N, N>(&mut self.p, &k, g, rn, h);
        }
        self.inject(&(k * r));
        self.clamp_diagonal();
        // A measurement far more precise than the state (a gain of 1e9 against variances of
        // 1e4) leaves rounding that the gain multiplies, which no form short of a square-root
        // filter avoids: an update that would leave P indefinite is refused, and nothing
        // changes. (Cholesky succeeds on a matrix within rounding of a positive definite
        // one. It was the dearest part of an update, about 40 % of a cycle's instructions,
        // docs/results.md "Estimator cost"; its LDLᵀ form since 2026-12-25 costs less:
        // "The orientation path's cost".)
        let definite = if self.dim < N {
            has_cholesky_factor::<N, { DIM }>(&self.p)
        } else {
            has_cholesky_factor::<N, N>(&self.p)
        };
        if !definite {
            (self.x, self.p) = (x0, p0);
            return Err(UpdateError::Singular);
        }
        // The scale stage sees the update the filter applied (and may learn from it): its
        // estimate moves the state by sens·Δŝ, the covariance untouched.
        if let (Some(hs), Some(stage)) = (hs, self.gyro_scale.as_mut()) {
            if !self.gyro_scale_learns {
                stage.pass(&k, hs);
            } else if let Some(dx) = stage.update(&k, r, &(h.left_of(g) + rn), hs) {
                self.shift_nominal(&dx);
            }
        }
        Ok(())
    }

    /// The measurement's sensitivity to the scale stage's remaining error (`None` without
    /// the stage): through the state, H·sens, and, for a model that reads the corrected
    /// rate itself (`model_reads_rate`), directly: the rate's error is −δb − diag(ω_m)·δs,
    /// so the direct term is H's gyro-bias columns times diag(ω_m).
    pub(crate) fn scale_sensitivity<const M: usize>(
        &self,
        h: Jacobian<'_, M, N>,
    ) -> Option<SMatrix<f64, M, 3>> {
        let stage = self.gyro_scale.as_ref()?;
        let mut hs = stage.through_state(h);
        if let (true, Jacobian::Dense(hm)) = (self.model_reads_rate, h) {
            for m in 0..M {
                for j in 0..3 {
                    hs[(m, j)] += hm[(m, GYRO_BIAS + j)] * self.last_gyro_measured_radps[j];
                }
            }
        }
        Some(hs)
    }

    /// What the scale stage's own uncertainty adds to an innovation covariance (zero
    /// without the stage).
    pub(crate) fn stage_innovation_cov<const M: usize>(
        &self,
        hs: &SMatrix<f64, M, 3>,
    ) -> SMatrix<f64, M, M> {
        self.gyro_scale
            .as_ref()
            .map_or_else(SMatrix::zeros, |s| s.innovation_cov(hs))
    }

    /// Folds an error-state correction into the nominal state and turns the covariance's
    /// attitude block with it (the reset).
    pub(crate) fn inject(&mut self, dx: &VecN<N>) {
        self.shift_nominal(dx);
        self.reset_attitude_covariance(&Vector3::new(dx[ATT], dx[ATT + 1], dx[ATT + 2]));
    }

    /// Moves the nominal state by an error-state vector, the covariance untouched (what the
    /// gyro scale stage does when its own estimate moves the filter's, [`crate::gyro_scale`]).
    pub(crate) fn shift_nominal(&mut self, dx: &VecN<N>) {
        let dth = Vector3::new(dx[ATT], dx[ATT + 1], dx[ATT + 2]);
        self.x.world_from_body = UnitQuaternion::new_normalize(
            *(self.x.world_from_body * UnitQuaternion::from_scaled_axis(dth)).quaternion(),
        );
        self.x.pos_world_m += dx.fixed_rows::<3>(POS);
        self.x.vel_world_mps += dx.fixed_rows::<3>(VEL);
        self.x.gyro_bias_radps += dx.fixed_rows::<3>(GYRO_BIAS);
        self.x.accel_bias_mps2 += dx.fixed_rows::<3>(ACCEL_BIAS);
        if self.dim >= LEGGED_DIM {
            for (foot, start) in self
                .feet
                .pos_world_m
                .iter_mut()
                .zip([FOOT_BACK, FOOT_FRONT])
            {
                foot[0] += dx[start];
                foot[1] += dx[start + 1];
            }
        }
    }

    /// The reset of an attitude correction `dth`.
    fn reset_attitude_covariance(&mut self, dth: &Vector3<f64>) {
        // The reset: the attitude error is now taken about the corrected attitude, so its
        // covariance turns with it, P ← G P Gᵀ with G = I − ½[δθ]× on the attitude block
        // (the other blocks are additive: their G is I). Small for small corrections, but
        // not below the floor: a 10 mrad correction turns a 1 mrad² attitude block's
        // correlations by 0.5 %.
        let a = Matrix3::identity() - skew(dth) * 0.5;
        let rows = a * self.p.fixed_rows::<3>(ATT);
        self.p.fixed_rows_mut::<3>(ATT).copy_from(&rows);
        let cols = self.p.fixed_columns::<3>(ATT) * a.transpose();
        self.p.fixed_columns_mut::<3>(ATT).copy_from(&cols);
        // Rows and columns outside the attitude block are mirrors of each other bit for bit
        // (the same products); the block itself is made symmetric.
        for i in ATT..ATT + 3 {
            for j in i + 1..ATT + 3 {
                self.p[(j, i)] = self.p[(i, j)];
            }
        }
    }
}

/// As [`gate_nis`], the gate on S plus `share` (the gyro scale stage's share of the
/// innovation covariance, when there is a stage), the factor S's own: the scale-free
/// filter's gain is solved with it.
pub(crate) fn gate_nis_with<const M: usize>(
    r: &SVector<f64, M>,
    s: &SMatrix<f64, M, M>,
    share: Option<&SMatrix<f64, M, M>>,
    gate: f64,
) -> Result<(f64, Cholesky<f64, Const<M>>), UpdateError> {
    match share {
        None => gate_nis(r, s, gate),
        Some(share) => {
            let (nis, _) = gate_nis(r, &(s + share), gate)?;
            let (_, c) = gate_nis(r, s, f64::INFINITY)?;
            Ok((nis, c))
        }
    }
}

/// The NIS of residual `r` with innovation covariance `s` and S's Cholesky factor (what the
/// gain is solved with), or why it fails the gate.
pub(crate) fn gate_nis<const M: usize>(
    r: &SVector<f64, M>,
    s: &SMatrix<f64, M, M>,
    gate: f64,
) -> Result<(f64, Cholesky<f64, Const<M>>), UpdateError> {
    // S is a covariance: Cholesky both proves it positive definite (else the update is
    // refused as singular) and solves with it more stably than a general inverse.
    let c = s.cholesky().ok_or(UpdateError::Singular)?;
    let nis = r.dot(&c.solve(r));
    if !nis.is_finite() {
        Err(UpdateError::Singular)
    } else if nis > gate {
        Err(UpdateError::Gated { nis })
    } else {
        Ok((nis, c))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::*;

    #[test]
    fn a_zero_innovation_leaves_the_state_unchanged_and_shrinks_the_covariance() {
        let mut f = Eskf::new(FilterParams::default(), at_rest(), &sigma0());
        let before = f.x;
        let trace = f.p.trace();
        f.update_mocap(&before.pos_world_m, &before.world_from_body)
            .unwrap();
        assert!((f.x.pos_world_m - before.pos_world_m).norm() < 1e-15);
        assert!(f.x.world_from_body.angle_to(&before.world_from_body) < 1e-12);
        assert!(f.p.trace() < trace);
    }

    #[test]
    fn the_covariance_stays_symmetric_positive_definite_and_the_quaternion_unit() {
        let mut f = Eskf::new(FilterParams::default(), some_state(), &sigma0());
        let mut rnd = uniform(12345);
        for k in 0..5000 {
            let g = Vector3::new(rnd(), rnd(), rnd()) * 3.0;
            let a = Vector3::new(rnd() * 20.0, rnd() * 20.0, 9.8 + rnd() * 20.0);
            f.predict(&g, &a, 0.001);
            if k % 7 == 0 {
                let q = UnitQuaternion::from_euler_angles(rnd(), rnd(), rnd());
                let _ = f.update_mocap(&Vector3::new(rnd(), rnd(), rnd()), &q);
            }
            if k % 3 == 0 {
                let _ = f.update_gravity(&a);
            }
            assert!((f.p - f.p.transpose()).abs().max() < 1e-12);
            assert!((f.x.world_from_body.quaternion().norm() - 1.0).abs() < 1e-12);
        }
        assert!(f.p.cholesky().is_some(), "P lost positive definiteness");
    }

    #[test]
    fn the_update_is_the_joseph_form() {
        let mut f = Eskf::new(FilterParams::default(), some_state(), &sigma0());
        // With correlations and an anisotropic attitude block (an isotropic one commutes
        // with the reset's rotation).
        let mut rnd = uniform(7);
        let a = Mat15::from_fn(|_, _| rnd() * 0.03);
        f.p += a * a.transpose();
        let p0 = f.p;
        let mut h = SMatrix::<f64, 3, 15>::zeros();
        h.fixed_view_mut::<3, 3>(0, POS)
            .copy_from(&Matrix3::identity());
        h[(1, ATT)] = 0.3;
        let rn = Matrix3::identity() * 1e-4;
        let r = Vector3::new(0.001, -0.002, 0.0005);
        f.update(&r, &h, &rn, f64::INFINITY).unwrap();
        let s = h * p0 * h.transpose() + rn;
        let k = p0 * h.transpose() * s.try_inverse().unwrap();
        let ikh = Mat15::identity() - k * h;
        let joseph = ikh * p0 * ikh.transpose() + k * rn * k.transpose();
        // Then the reset to the corrected attitude: G = I − ½[δθ]× on the attitude block.
        let dth = (k * r).fixed_rows::<3>(ATT).into_owned();
        let mut g = Mat15::identity();
        g.fixed_view_mut::<3, 3>(ATT, ATT)
            .copy_from(&(Matrix3::identity() - skew(&dth) * 0.5));
        let expected = g * joseph * g.transpose();
        let sym = (expected + expected.transpose()) * 0.5;
        assert!(dth.norm() > 1e-4, "the test needs an attitude correction");
        assert!((f.p - sym).abs().max() < 1e-12);
        // Without the reset the two differ by more than rounding.
        let plain = (joseph + joseph.transpose()) * 0.5;
        let reset = (f.p - plain).abs().max();
        assert!(reset > 1e-9, "the reset changed P by {reset}");
    }

    #[test]
    fn the_kernel_is_the_joseph_form_for_any_gain_not_only_the_optimal_one() {
        let f = Eskf::new(FilterParams::default(), some_state(), &sigma0());
        let mut rnd = uniform(99);
        // A covariance with correlations: A Aᵀ + P0.
        let a = Mat15::from_fn(|_, _| rnd() * 0.05);
        let p0 = a * a.transpose() + f.p;
        let h = SMatrix::<f64, 3, 15>::from_fn(|_, _| rnd());
        let rn = Matrix3::identity() * 1e-3;
        let g = p0 * h.transpose();
        let optimal = g * (h * g + rn).try_inverse().unwrap();
        for k in [
            optimal,
            optimal * 0.5,
            optimal + SMatrix::<f64, 15, 3>::from_fn(|_, _| rnd() * 0.3),
        ] {
            let mut p = p0;
            joseph::<3, 15, 15>(&mut p, &k, &g, &rn, Jacobian::Dense(&h));
            let ikh = Mat15::identity() - k * h;
            let dense = ikh * p0 * ikh.transpose() + k * rn * k.transpose();
            let err = (p - dense).abs().max() / dense.abs().max();
            assert!(err < 1e-12, "relative difference {err}");
        }
    }

    #[test]
    fn a_variance_above_the_ceiling_is_lowered_with_its_correlations_so_p_stays_definite() {
        let mut f = Eskf::new(FilterParams::default(), some_state(), &sigma0());
        // Position x and velocity x correlated at 0.999, x's variance far above the ceiling.
        let ceiling = f.params.var_ceiling;
        let (vx, vv) = (ceiling * 100.0, 1.0);
        f.p[(POS, POS)] = vx;
        f.p[(VEL, VEL)] = vv;
        let c = 0.999 * (vx * vv).sqrt();
        f.p[(POS, VEL)] = c;
        f.p[(VEL, POS)] = c;
        f.clamp_diagonal();
        assert_eq!(f.p[(POS, POS)], ceiling);
        assert!(f.p.cholesky().is_some(), "P indefinite after the ceiling");
        let corr = f.p[(POS, VEL)] / (f.p[(POS, POS)] * f.p[(VEL, VEL)]).sqrt();
        assert!((corr - 0.999).abs() < 1e-12, "correlation {corr}");
    }

    #[test]
    fn the_block_update_equals_the_generic_update_with_a_selection_jacobian() {
        let base = Eskf::new(FilterParams::default(), some_state(), &sigma0());
        for start in [ATT, POS, VEL] {
            let (mut a, mut b) = (base.clone(), base.clone());
            let mut h = SMatrix::<f64, 3, 15>::zeros();
            h.fixed_view_mut::<3, 3>(0, start)
                .copy_from(&Matrix3::identity());
            let rn = Matrix3::identity() * 2e-4;
            let r = Vector3::new(0.004, -0.001, 0.002);
            let na = a.update(&r, &h, &rn, f64::INFINITY).unwrap();
            let nb = b.update_block3(start, &r, &rn, f64::INFINITY).unwrap();
            assert!((na - nb).abs() < 1e-12);
            assert!(
                (a.p - b.p).abs().max() < 1e-15,
                "{}",
                (a.p - b.p).abs().max()
            );
            assert_eq!(a.x, b.x);
        }
    }
}
