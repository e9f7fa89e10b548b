//! Motion-capture pose: orientation and position in the world frame, with the fit's own
//! covariance.
//!
//! Contract: one 6-D update whose noise is the sample's covariance plus the configured extra
//! noise; orientation and position are gated apart, each on its marginal innovation, so a
//! bad position (a jump) does not take a good orientation with it; when both pass they are
//! gated together at the 6-D gate and fused together with their correlation (failing it,
//! neither is fused). Records [`AidSource::MocapAttitude`] and
//! [`AidSource::MocapPosition`].

use nalgebra::{Matrix3, SMatrix, SVector, UnitQuaternion, Vector3};

use crate::state::idx::{ATT, POS};
use crate::update::gate_nis_with;
use crate::{AidSource, Eskf, Jacobian, Mat6, UpdateError};

impl<const N: usize> Eskf<N> {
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
    /// orientation with it; when both pass they are gated together at the 6-D gate and fused
    /// together, with their correlation (the fit's attitude error moves the CoM it reports
    /// through the markers' lever arm); refused there, each half is `Gated` with its own NIS.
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
            for source in [AidSource::MocapAttitude, AidSource::MocapPosition] {
                let _ = self.recorded(source, &[], Err(UpdateError::Singular));
            }
            return (Err(UpdateError::Singular), Err(UpdateError::Singular));
        }
        let mut rn = *fit_cov;
        let ea = self.params.mocap_att_extra_sigma_rad * self.params.mocap_att_extra_sigma_rad;
        let ep = self.params.mocap_pos_extra_sigma_m * self.params.mocap_pos_extra_sigma_m;
        for i in 0..3 {
            rn[(ATT + i, ATT + i)] += ea;
            rn[(POS + i, POS + i)] += ep;
        }
        // Attitude and position are the error state's first six elements: H = [I 0].
        let jacobian = Jacobian::Block { start: ATT };
        let g: SMatrix<f64, N, 6> = jacobian.right_of(&self.p);
        let s = g.fixed_rows::<6>(ATT).into_owned() + rn;
        let gate = self.params.gate_chi2_3;
        // The gates see the whole innovation covariance: with the gyro scale stage, its own
        // uncertainty's share too (`gate_nis_with`); the gain is the scale-free filter's.
        let hs = self.scale_sensitivity(jacobian);
        let share = hs.as_ref().map(|hs| self.stage_innovation_cov(hs));
        // Each half's gate on its marginal; its S⁻¹ is kept for a half fused alone.
        let marginal = |start: usize| {
            let block = |m: &SMatrix<f64, 6, 6>| -> Matrix3<f64> {
                m.fixed_view::<3, 3>(start, start).into_owned()
            };
            let rb: Vector3<f64> = r.fixed_rows::<3>(start).into_owned();
            gate_nis_with(&rb, &block(&s), share.as_ref().map(block).as_ref(), gate)
        };
        let (att, pos) = (marginal(ATT), marginal(POS));
        for v in [&att, &pos] {
            if matches!(v, Err(UpdateError::Gated { .. })) {
                self.rejected += 1;
            }
        }
        // Each half's outcome: its NIS, or why it was not fused.
        let (att_nis, pos_nis) = match (&att, &pos) {
            // Both halves pass: the pose is fused whole, and gated whole, at the 6-D gate (two
            // halves each just inside their gate, or correlated against the fit's own
            // covariance, can make a 6-D innovation that is not plausible). Refused there,
            // each half is `Gated` with its own NIS, inside its own gate.
            (Ok((na, _)), Ok((np, _))) => {
                let whole = gate_nis_with(&r, &s, share.as_ref(), self.params.gate_chi2_6)
                    .and_then(|(_, c)| self.apply_update(&r, &g, &c, &rn, jacobian, hs.as_ref()));
                match whole {
                    Ok(()) => (Ok(*na), Ok(*np)),
                    Err(UpdateError::Gated { .. }) => {
                        self.rejected += 2;
                        (
                            Err(UpdateError::Gated { nis: *na }),
                            Err(UpdateError::Gated { nis: *np }),
                        )
                    }
                    Err(e) => (Err(e), Err(e)),
                }
            }
            // One half passes: it alone is fused; the other keeps its own refusal.
            (Ok((n, c)), Err(e)) | (Err(e), Ok((n, c))) => {
                let start = if att.is_ok() { ATT } else { POS };
                let g3: SMatrix<f64, N, 3> = g.fixed_columns::<3>(start).into_owned();
                let rn3: Matrix3<f64> = rn.fixed_view::<3, 3>(start, start).into_owned();
                let r3: Vector3<f64> = r.fixed_rows::<3>(start).into_owned();
                // The half's sensitivity: its rows of the pose's (H = [0 I 0] on either).
                let hs3 = hs.map(|m| m.fixed_rows::<3>(start).into_owned());
                let fused = self
                    .apply_update(&r3, &g3, c, &rn3, Jacobian::Block { start }, hs3.as_ref())
                    .map(|()| *n);
                if start == ATT {
                    (fused, Err(*e))
                } else {
                    (Err(*e), fused)
                }
            }
            (Err(a), Err(p)) => (Err(*a), Err(*p)),
        };
        let att_nis = self.recorded(
            AidSource::MocapAttitude,
            &r.as_slice()[ATT..ATT + 3],
            att_nis,
        );
        let pos_nis = self.recorded(
            AidSource::MocapPosition,
            &r.as_slice()[POS..POS + 3],
            pos_nis,
        );
        (att_nis, pos_nis)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::*;

    #[test]
    fn a_thirty_centimetre_mocap_jump_is_gated_and_leaves_the_state_unchanged() {
        let mut f = Eskf::new(FilterParams::default(), at_rest(), &sigma0());
        for _ in 0..200 {
            f.predict(
                &Vector3::zeros(),
                &Vector3::new(0.0, 0.0, GRAVITY_MPS2),
                0.001,
            );
            f.update_mocap(&Vector3::new(0.0, 0.0, 0.32), &UnitQuaternion::identity())
                .unwrap();
        }
        let before = f.x;
        let r = f.update_mocap(&Vector3::new(0.3, 0.0, 0.32), &UnitQuaternion::identity());
        assert!(matches!(r, Err(UpdateError::Gated { .. })));
        assert_eq!(f.x, before);
        assert_eq!(f.rejected, 1);
    }

    #[test]
    fn two_halves_each_inside_their_gate_are_refused_together_when_the_whole_pose_is_not() {
        let base = Eskf::new(FilterParams::default(), at_rest(), &sigma0());
        // P is diagonal here, so the 6-D NIS is the two halves' sum: each half at NIS 12
        // (inside χ²₃'s 16.27), together 24 (outside χ²₆'s 22.46); at 8 each, 16 passes.
        let pose_at = |nis_each: f64| {
            let s_att = base.p[(ATT, ATT)] + base.params.mocap_att_extra_sigma_rad.powi(2);
            let s_pos = base.p[(POS, POS)] + base.params.mocap_pos_extra_sigma_m.powi(2);
            let q = UnitQuaternion::from_scaled_axis(Vector3::x() * (nis_each * s_att).sqrt());
            let p = base.x.pos_world_m + Vector3::x() * (nis_each * s_pos).sqrt();
            (p, q)
        };
        let mut f = base.clone();
        let (p, q) = pose_at(12.0);
        let (att, pos) = f.update_mocap_pose(&p, &q, &Mat6::zeros());
        let gated = |r: &Result<f64, UpdateError>| match r {
            Err(UpdateError::Gated { nis }) => *nis,
            other => panic!("not gated: {other:?}"),
        };
        // Each half refused with its own NIS (inside its own gate): the whole was not.
        assert!((gated(&att) - 12.0).abs() < 1e-6, "{att:?}");
        assert!((gated(&pos) - 12.0).abs() < 1e-6, "{pos:?}");
        assert_eq!(f.x, base.x);
        assert_eq!(f.p, base.p);
        assert_eq!(f.rejected, 2);
        let mut f = base.clone();
        let (p, q) = pose_at(8.0);
        let (att, pos) = f.update_mocap_pose(&p, &q, &Mat6::zeros());
        assert!(att.is_ok() && pos.is_ok(), "{att:?} {pos:?}");
        assert_ne!(f.x, base.x);
    }

    #[test]
    fn each_half_of_a_pose_records_its_own_outcome_and_the_jump_its_innovation() {
        let mut f = Eskf::new(FilterParams::default(), at_rest(), &sigma0());
        for k in 1..=200u64 {
            f.set_time_ns(k * 1_000_000);
            f.predict(
                &Vector3::zeros(),
                &Vector3::new(0.0, 0.0, GRAVITY_MPS2),
                0.001,
            );
            f.update_mocap(&Vector3::new(0.0, 0.0, 0.32), &UnitQuaternion::identity())
                .unwrap();
        }
        f.set_time_ns(201_000_000);
        let r = f.update_mocap(&Vector3::new(0.3, 0.0, 0.32), &UnitQuaternion::identity());
        let Err(UpdateError::Gated { nis }) = r else {
            panic!("the jump was not gated: {r:?}")
        };
        let pos = f.status.get(AidSource::MocapPosition);
        assert_eq!((pos.fused, pos.gated, pos.total()), (200, 1, 201));
        assert_eq!(pos.last_outcome, Some(AidOutcome::Gated));
        assert_eq!(pos.nis, nis);
        assert_eq!(pos.innovation_dim, 3);
        assert!(
            (pos.innovation[0] - 0.3).abs() < 1e-9,
            "{:?}",
            pos.innovation
        );
        // The last fused position was the frame before the jump.
        assert_eq!(pos.last_fused_ns, Some(200_000_000));
        let att = f.status.get(AidSource::MocapAttitude);
        assert_eq!((att.fused, att.gated), (201, 0));
        assert_eq!(att.last_fused_ns, Some(201_000_000));
        assert_eq!(att.last_outcome, Some(AidOutcome::Fused));
    }

    #[test]
    fn a_non_finite_pose_is_refused_as_singular_in_both_records_and_changes_nothing() {
        let mut f = Eskf::new(FilterParams::default(), at_rest(), &sigma0());
        let before = (f.x, f.p);
        let (att, pos) = f.update_mocap_pose(
            &Vector3::new(f64::NAN, 0.0, 0.3),
            &UnitQuaternion::identity(),
            &Mat6::zeros(),
        );
        assert_eq!(
            (att, pos),
            (Err(UpdateError::Singular), Err(UpdateError::Singular))
        );
        assert_eq!((f.x, f.p), before);
        for source in [AidSource::MocapAttitude, AidSource::MocapPosition] {
            assert_eq!(f.status.get(source).singular, 1, "{source:?}");
        }
    }

    /// A pose covariance with attitude–position correlation, as a marker fit gives.
    fn correlated_pose_covariance() -> Mat6 {
        let a = Mat6::from_fn(|i, j| {
            1e-4 * (1.0 + ((3 * i + 5 * j) % 7) as f64) / (1.0 + (i + j) as f64)
        });
        a * a.transpose() + Mat6::identity() * 1e-9
    }

    #[test]
    fn the_pose_update_is_one_six_dimensional_update_with_the_sample_covariance_plus_the_extra_noise(
    ) {
        let base = Eskf::new(FilterParams::default(), some_state(), &sigma0());
        let cov = correlated_pose_covariance();
        let dth = Vector3::new(0.002, -0.001, 0.003);
        let dp = Vector3::new(0.001, 0.002, -0.0015);
        let q = base.x.world_from_body * UnitQuaternion::from_scaled_axis(dth);
        let p = base.x.pos_world_m + dp;

        let mut joint = base.clone();
        let (att, pos) = joint.update_mocap_pose(&p, &q, &cov);
        assert!(att.is_ok() && pos.is_ok());

        let mut generic = base.clone();
        let mut h = SMatrix::<f64, 6, 15>::zeros();
        h.fixed_view_mut::<6, 6>(0, ATT)
            .copy_from(&Mat6::identity());
        let mut rn = cov;
        let pr = FilterParams::default();
        for i in 0..3 {
            rn[(i, i)] += pr.mocap_att_extra_sigma_rad.powi(2);
            rn[(POS + i, POS + i)] += pr.mocap_pos_extra_sigma_m.powi(2);
        }
        let r = SVector::<f64, 6>::new(dth.x, dth.y, dth.z, dp.x, dp.y, dp.z);
        generic.update(&r, &h, &rn, f64::INFINITY).unwrap();
        assert!((joint.p - generic.p).abs().max() < 1e-15);
        assert!((joint.x.pos_world_m - generic.x.pos_world_m).norm() < 1e-15);
        assert!(joint.x.world_from_body.angle_to(&generic.x.world_from_body) < 1e-12);

        // The correlation is used: without it the result differs.
        let mut uncorrelated = base.clone();
        let diagonal = Mat6::from_diagonal(&cov.diagonal());
        let _ = uncorrelated.update_mocap_pose(&p, &q, &diagonal);
        assert!((uncorrelated.x.pos_world_m - joint.x.pos_world_m).norm() > 1e-6);
    }

    #[test]
    fn a_gated_position_leaves_the_orientation_update_with_its_marginal_noise() {
        let mut f = Eskf::new(FilterParams::default(), at_rest(), &sigma0());
        let cov = correlated_pose_covariance();
        for _ in 0..200 {
            f.predict(
                &Vector3::zeros(),
                &Vector3::new(0.0, 0.0, GRAVITY_MPS2),
                0.001,
            );
            let (a, p) = f.update_mocap_pose(
                &Vector3::new(0.0, 0.0, 0.32),
                &UnitQuaternion::identity(),
                &cov,
            );
            assert!(a.is_ok() && p.is_ok());
        }
        let dth = Vector3::new(0.0005, -0.0003, 0.0002);
        let q = f.x.world_from_body * UnitQuaternion::from_scaled_axis(dth);
        let jump = f.x.pos_world_m + Vector3::new(0.3, 0.0, 0.0);
        let mut attitude_only = f.clone();
        let (att, pos) = f.update_mocap_pose(&jump, &q, &cov);
        assert!(att.is_ok());
        assert!(matches!(pos, Err(UpdateError::Gated { .. })));
        assert_eq!(f.rejected, 1);
        let mut rn: Matrix3<f64> = cov.fixed_view::<3, 3>(0, 0).into_owned();
        rn += Matrix3::identity() * FilterParams::default().mocap_att_extra_sigma_rad.powi(2);
        attitude_only
            .update_block3(ATT, &dth, &rn, f64::INFINITY)
            .unwrap();
        assert!((f.p - attitude_only.p).abs().max() < 1e-15);
        assert!(
            f.x.world_from_body
                .angle_to(&attitude_only.x.world_from_body)
                < 1e-14
        );
        assert!((f.x.pos_world_m - attitude_only.x.pos_world_m).norm() < 1e-15);
    }
}
