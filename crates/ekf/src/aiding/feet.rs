//! Stance feet as states: a foot in stance stays where it landed, wherever that is.
//!
//! Contract (the legged filter, `Eskf<{idx::LEGGED_DIM}>`): each leg pair's foot is two
//! error states (world x and z, [`idx::FOOT_BACK`], [`idx::FOOT_FRONT`]). At touchdown
//! ([`Eskf::update_stance_foot`] on a leg not in stance) the foot is placed where the
//! kinematics put it, with the covariance that placement inherits from the attitude and
//! position plus the kinematics' own noise, and, if `ground_height_sigma_m` > 0, one update
//! of its height against the floor's nominal height (z = 0) with that noise: a prior on the
//! floor, not a flat-floor constraint. While in stance each cycle fuses the foot's x, z
//! from the encoders (hip → foot, no rates), gated; the foot's own position may wander by
//! `foot_walk_m_rthz` (slip the gate does not catch). A gated foot has slipped or already
//! left the ground: it is not trusted again until the leg has lifted and landed (counted in
//! [`FeetState::slips`]). The lateral (y)
//! axis is not measured: the legs are planar. Records [`AidSource::StanceLeg`].

use nalgebra::{Matrix2, SMatrix, Vector2, Vector3};

use crate::state::idx::{ATT, FOOT_BACK, FOOT_FRONT, LEGGED_DIM, POS};
use crate::{skew, AidSource, Eskf, StanceLeg, UpdateError};

/// The feet's nominal state and stance bookkeeping.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct FeetState {
    /// Each leg pair's foot, world x and z, m (meaningful while in stance).
    pub pos_world_m: [[f64; 2]; 2],
    /// Whether the foot is placed (in stance).
    pub stance: [bool; 2],
    /// A foot whose update was gated this stance: not trusted again until the leg lifts.
    pub distrusted: [bool; 2],
    /// Feet distrusted because their update was gated (a slip, a late lift-off or a false
    /// contact) until they lift and land again.
    pub slips: u64,
}

/// Where leg pair `i`'s foot starts in the error state.
const fn foot_index(i: usize) -> usize {
    if i == 0 {
        FOOT_BACK
    } else {
        FOOT_FRONT
    }
}

impl Eskf<LEGGED_DIM> {
    /// The foot of leg pair `i` (0 back, 1 front) in stance this cycle, as its encoders see
    /// it: placed at touchdown, then fused (see the module's contract).
    pub fn update_stance_foot(&mut self, i: usize, leg: &StanceLeg) -> Result<f64, UpdateError> {
        let i = i.min(1);
        if self.dim < LEGGED_DIM || self.feet.distrusted[i] {
            return Err(UpdateError::NotApplicable);
        }
        if !self.feet.stance[i] {
            self.place_foot(i, leg);
            self.feet.stance[i] = true;
            let sigma = self.params.ground_height_sigma_m;
            if sigma > 0.0 {
                return self.update_foot_height(i, sigma);
            }
            return Ok(0.0);
        }
        let (predicted, h) = self.stance_foot_model(i, leg);
        // Measured: the foot where it was placed (its state) is where the kinematics put it.
        let r = -predicted;
        let s = self.params.foot_kinematics_sigma_m;
        let rn = Matrix2::identity() * (s * s);
        let result = self.update(&r, &h, &rn, self.params.gate_chi2_2);
        let result = self.recorded(AidSource::StanceLeg, r.as_slice(), result);
        if matches!(result, Err(UpdateError::Gated { .. })) {
            // The foot is not where it was: it slid, or it is already in the air (a late
            // lift-off, a false contact). Not trusted again before its next touchdown.
            self.feet.slips += 1;
            self.feet.stance[i] = false;
            self.feet.distrusted[i] = true;
        }
        result
    }

    /// Leg pair `i` is not in stance (flight): its foot is no longer held.
    pub fn release_foot(&mut self, i: usize) {
        self.feet.stance[i.min(1)] = false;
        self.feet.distrusted[i.min(1)] = false;
    }

    /// The stance-foot model: (kinematic foot − foot state) in world x and z (zero when the
    /// foot has not moved), and its Jacobian with respect to the error state.
    pub fn stance_foot_model(
        &self,
        i: usize,
        leg: &StanceLeg,
    ) -> (Vector2<f64>, SMatrix<f64, 2, LEGGED_DIM>) {
        let (kin, jac) = self.kinematic_foot(leg);
        let f = foot_index(i);
        let foot = self.feet.pos_world_m[i];
        let mut h = jac;
        h[(0, f)] = -1.0;
        h[(1, f + 1)] = -1.0;
        (Vector2::new(kin.x - foot[0], kin.z - foot[1]), h)
    }

    /// The foot as the kinematics put it (world), and the Jacobian of its x, z with respect
    /// to the base error state: ∂/∂δp = I, ∂/∂δθ = −R [r]×.
    fn kinematic_foot(&self, leg: &StanceLeg) -> (Vector3<f64>, SMatrix<f64, 2, LEGGED_DIM>) {
        let rot = self.x.world_from_body.to_rotation_matrix().into_inner();
        let r_foot_b = leg.hip_body_m + leg.leg_body();
        let foot = self.x.pos_world_m + rot * r_foot_b;
        let hth = -(rot * skew(&r_foot_b));
        let mut h = SMatrix::<f64, 2, LEGGED_DIM>::zeros();
        for (row, axis) in [(0, 0), (1, 2)] {
            h[(row, POS + axis)] = 1.0;
            for j in 0..3 {
                h[(row, ATT + j)] = hth[(axis, j)];
            }
        }
        (foot, h)
    }

    /// Places foot `i` where the kinematics put it: its error is J δx plus the kinematics'
    /// noise, so its covariance row is J P and its block J P Jᵀ + σ² I (its old rows are
    /// dropped first: a foot in flight is no information).
    fn place_foot(&mut self, i: usize, leg: &StanceLeg) {
        let (kin, jac) = self.kinematic_foot(leg);
        let f = foot_index(i);
        self.feet.pos_world_m[i] = [kin.x, kin.z];
        for k in 0..2 {
            for j in 0..LEGGED_DIM {
                self.p[(f + k, j)] = 0.0;
                self.p[(j, f + k)] = 0.0;
            }
        }
        // J has no entries on the foot's own columns, so J P reads nothing just dropped.
        let jp: SMatrix<f64, 2, LEGGED_DIM> = jac * self.p;
        let s = self.params.foot_kinematics_sigma_m;
        let block = jp * jac.transpose() + Matrix2::identity() * (s * s);
        for k in 0..2 {
            for j in 0..LEGGED_DIM {
                self.p[(f + k, j)] = jp[(k, j)];
                self.p[(j, f + k)] = jp[(k, j)];
            }
        }
        // The foot's own block last (the rows above wrote zeros into it), exactly symmetric.
        let off = 0.5 * (block[(0, 1)] + block[(1, 0)]);
        self.p[(f, f)] = block[(0, 0)];
        self.p[(f + 1, f + 1)] = block[(1, 1)];
        self.p[(f, f + 1)] = off;
        self.p[(f + 1, f)] = off;
        // The placed foot's error is J δx: so is its sensitivity to the gyro scale error.
        if let Some(s) = self.gyro_scale.as_mut() {
            s.place_rows(f, &jac);
        }
        self.condition();
    }

    /// One update of foot `i`'s height against the floor's nominal height (z = 0).
    fn update_foot_height(&mut self, i: usize, sigma_m: f64) -> Result<f64, UpdateError> {
        let f = foot_index(i);
        let mut h = SMatrix::<f64, 1, LEGGED_DIM>::zeros();
        h[(0, f + 1)] = 1.0;
        let r = nalgebra::Vector1::new(-self.feet.pos_world_m[i][1]);
        let rn = nalgebra::Matrix1::new(sigma_m * sigma_m);
        let result = self.update(&r, &h, &rn, self.params.gate_chi2_1);
        self.recorded(AidSource::StanceLeg, r.as_slice(), result)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::state::VecN;
    use crate::testing::*;

    fn legged(x: &NominalState) -> Eskf<LEGGED_DIM> {
        let mut sigma = VecN::<LEGGED_DIM>::from_element(1.0);
        sigma.fixed_rows_mut::<15>(0).copy_from(&sigma0());
        Eskf::new(FilterParams::default(), *x, &sigma)
    }

    fn leg() -> StanceLeg {
        StanceLeg {
            hip_body_m: Vector3::new(-0.27, 0.0, 0.0),
            angle_body_rad: 0.2,
            angle_rate_body_radps: 0.0,
            length_m: 0.31,
            length_rate_mps: 0.0,
        }
    }

    /// With the gyro scale stage, a foot placed from the kinematics is J δx: its
    /// sensitivity to the scale error is J·sens, not what its rows held before.
    #[test]
    fn a_placed_foot_takes_the_kinematics_sensitivity_to_the_gyro_scale() {
        let mut sigma = VecN::<LEGGED_DIM>::from_element(1.0);
        sigma.fixed_rows_mut::<15>(0).copy_from(&sigma0());
        let params = FilterParams {
            ground_height_sigma_m: 0.0,
            ..with_gyro_scale_stage()
        };
        let mut f = Eskf::<LEGGED_DIM>::new(params, some_state(), &sigma);
        turn(&mut f, 200);
        let (_, jac) = f.kinematic_foot(&leg());
        let (sens_before, _) = f.gyro_scale.as_ref().unwrap().parts();
        let expected = jac * sens_before;
        assert!(expected.amax() > 1e-6, "{expected}");
        f.update_stance_foot(1, &leg()).unwrap();
        let (sens, _) = f.gyro_scale.as_ref().unwrap().parts();
        let placed = sens.fixed_rows::<2>(FOOT_FRONT).into_owned();
        assert!(
            (placed - expected).amax() < 1e-15,
            "{placed}\nvs\n{expected}"
        );
    }

    #[test]
    fn the_stance_foot_jacobian_matches_finite_differences() {
        let x = some_state();
        let mut f = legged(&x);
        f.feet.pos_world_m[1] = [0.4, 0.01];
        let model_at = |s: &NominalState| {
            let mut g = f.clone();
            g.x = *s;
            g.stance_foot_model(1, &leg())
        };
        let numeric = numeric_jacobian(&x, |s| model_at(s).0);
        let (_, analytic) = model_at(&x);
        let base = analytic.fixed_columns::<15>(0).into_owned();
        assert!((numeric - base).abs().max() < 1e-5, "{numeric}\nvs\n{base}");
        // The foot's own columns: the model is (kinematic − foot).
        assert_eq!(analytic[(0, FOOT_FRONT)], -1.0);
        assert_eq!(analytic[(1, FOOT_FRONT + 1)], -1.0);
    }

    #[test]
    fn a_placed_foot_inherits_the_body_uncertainty_and_stays_definite() {
        let mut f = legged(&at_rest());
        let before = f.p;
        f.update_stance_foot(0, &leg())
            .expect("placed, then its height fused");
        assert!(f.feet.stance[0]);
        // Correlated with the position: the foot is where the body says it is.
        assert!(f.p[(FOOT_BACK, POS)] != 0.0);
        // At least the position's own uncertainty along x (plus the attitude's lever arm).
        assert!(f.p[(FOOT_BACK, FOOT_BACK)] >= before[(POS, POS)] - 1e-12);
        assert!(crate::kernels::has_cholesky_factor::<LEGGED_DIM, LEGGED_DIM>(&f.p));
    }

    #[test]
    fn a_placed_foots_covariance_is_the_augmentation_j_p_and_j_p_jt_plus_its_noise() {
        let mut f = legged(&some_state());
        // A correlated base covariance, and the other foot placed (correlated too).
        let mut rnd = uniform(3);
        let m = SMatrix::<f64, 15, 15>::from_fn(|_, _| rnd() * 0.01);
        f.p.fixed_view_mut::<15, 15>(0, 0)
            .copy_from(&(m * m.transpose()));
        f.place_foot(1, &leg());
        let before = f.p;
        f.place_foot(0, &leg());
        let (_, jac) = f.kinematic_foot(&leg());
        let jp = jac * before;
        let s2 = f.params.foot_kinematics_sigma_m.powi(2);
        let block = jp * jac.transpose() + Matrix2::identity() * s2;
        for k in 0..2 {
            for j in 0..LEGGED_DIM {
                if j != FOOT_BACK && j != FOOT_BACK + 1 {
                    assert!(
                        (f.p[(FOOT_BACK + k, j)] - jp[(k, j)]).abs() < 1e-15,
                        "({k}, {j})"
                    );
                    assert_eq!(f.p[(FOOT_BACK + k, j)], f.p[(j, FOOT_BACK + k)]);
                }
            }
            for l in 0..2 {
                assert!((f.p[(FOOT_BACK + k, FOOT_BACK + l)] - block[(k, l)]).abs() < 1e-15);
            }
        }
        // The other foot's block is untouched; the placed one is correlated with it.
        assert_eq!(
            f.p.fixed_view::<2, 2>(FOOT_FRONT, FOOT_FRONT),
            before.fixed_view::<2, 2>(FOOT_FRONT, FOOT_FRONT)
        );
        assert!(f.p[(FOOT_BACK, FOOT_FRONT)] != 0.0);
    }

    #[test]
    fn a_held_foot_pulls_a_drifting_body_back_and_a_sliding_one_is_placed_anew() {
        let x = at_rest();
        let mut f = legged(&x);
        f.update_stance_foot(0, &leg()).expect("placed");
        // The body believes it moved 1 mm forward while the leg says the foot is still where
        // it was relative to the hip: the body did not move.
        let placed = f.feet.pos_world_m[0];
        f.x.pos_world_m.x += 0.001;
        for _ in 0..50 {
            let _ = f.update_stance_foot(0, &leg());
        }
        let (kin, _) = f.kinematic_foot(&leg());
        assert!(
            (kin.x - f.feet.pos_world_m[0][0]).abs() < 1e-4,
            "the kinematics and the foot agree again"
        );
        assert_eq!(f.feet.slips, 0);
        assert!((f.feet.pos_world_m[0][0] - placed[0]).abs() < 0.001);
        // Now the foot jumps 20 cm: gated, counted, and not trusted for the rest of the stance.
        let slips = f.feet.slips;
        f.x.pos_world_m.x += 0.2;
        let outcome = f.update_stance_foot(0, &leg());
        assert!(
            matches!(outcome, Err(UpdateError::Gated { .. })),
            "{outcome:?}"
        );
        assert_eq!(f.feet.slips, slips + 1);
        let x_after = f.x;
        assert_eq!(
            f.update_stance_foot(0, &leg()),
            Err(UpdateError::NotApplicable)
        );
        assert_eq!(f.x, x_after, "a distrusted foot changes nothing");
        // After lift-off it lands again: placed where it is now.
        f.release_foot(0);
        assert!(!f.feet.stance[0]);
        f.update_stance_foot(0, &leg()).expect("placed again");
        assert!(f.feet.stance[0]);
        assert!((f.feet.pos_world_m[0][0] - placed[0] - 0.2).abs() < 0.02);
    }
}
