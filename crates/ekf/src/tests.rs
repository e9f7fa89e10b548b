//! Tests of the whole filter.

use crate::testing::*;
use quadstate_sim::{Plant, PlantParams};

#[test]
fn the_filter_tracks_the_simulated_plant_from_a_perfect_imu_and_mocap() {
    let mut plant = Plant::in_flight(PlantParams::default(), 2, 0.40, 0.3, 0.0, 0.5);
    let t0 = plant.truth();
    let x0 = NominalState {
        world_from_body: t0.world_from_body,
        pos_world_m: t0.pos_world_m,
        vel_world_mps: t0.vel_world_mps,
        gyro_bias_radps: Vector3::zeros(),
        accel_bias_mps2: Vector3::zeros(),
    };
    let mut f = Eskf::new(FilterParams::default(), x0, &sigma0());
    let four_marker_fit =
        Mat6::from_diagonal(&SVector::<f64, 6>::new(4e-6, 4e-6, 4e-6, 9e-8, 9e-8, 9e-8));
    let mut worst_pitch: f64 = 0.0;
    for k in 0..3000 {
        let before = plant.truth();
        plant.advance(0.001);
        let t = plant.truth();
        // Specific force and rate at the midpoint (the sample represents the interval).
        let g_mid = (before.gyro_body_radps + t.gyro_body_radps) * 0.5;
        let q_mid = before.world_from_body.slerp(&t.world_from_body, 0.5);
        let a_mid = (before.acc_world_mps2 + t.acc_world_mps2) * 0.5;
        let f_body = q_mid.inverse() * (a_mid + Vector3::new(0.0, 0.0, GRAVITY_MPS2));
        f.predict(&g_mid, &f_body, 0.001);
        if k % 2 == 0 {
            // Declared as a four-marker fit with 0.5 mm marker noise would (the sample's
            // covariance): the midpoint samples do not represent a touchdown's interval
            // exactly, and a 0.05 mm claim would gate its 0.15 mm.
            let _ = f.update_mocap_pose(&t.pos_world_m, &t.world_from_body, &four_marker_fit);
        }
        let err = (f.x.world_from_body.inverse() * t.world_from_body).angle();
        worst_pitch = worst_pitch.max(err);
    }
    assert!(
        worst_pitch.to_degrees() < 0.1,
        "worst attitude error {}°",
        worst_pitch.to_degrees()
    );
    assert_eq!(f.rejected, 0);
}

#[test]
fn a_legged_filter_without_its_feet_gives_the_base_filters_results_to_the_bit() {
    use crate::state::idx::LEGGED_DIM;
    let x0 = some_state();
    let mut sigma = VecN::<LEGGED_DIM>::from_element(1.0);
    sigma.fixed_rows_mut::<15>(0).copy_from(&sigma0());
    let mut base: Eskf = Eskf::new(FilterParams::default(), x0, &sigma0());
    let mut legged = Eskf::<LEGGED_DIM>::new(FilterParams::default(), x0, &sigma).without_feet();
    assert_eq!(legged.dim(), 15);
    let leg = StanceLeg {
        hip_body_m: Vector3::new(-0.27, 0.0, 0.0),
        angle_body_rad: 0.1,
        angle_rate_body_radps: 0.3,
        length_m: 0.31,
        length_rate_mps: -0.2,
    };
    let mut rnd = uniform(5);
    for k in 0..400 {
        let gyro = Vector3::new(rnd(), rnd(), rnd()) * 0.5;
        let accel = Vector3::new(rnd(), rnd(), 9.8 + rnd());
        base.predict(&gyro, &accel, 0.001);
        legged.predict(&gyro, &accel, 0.001);
        assert_eq!(base.update_gravity(&accel), legged.update_gravity(&accel));
        assert_eq!(base.update_stance_leg(&leg), legged.update_stance_leg(&leg));
        if k % 2 == 0 {
            let p = x0.pos_world_m + Vector3::new(rnd(), rnd(), rnd()) * 0.002;
            assert_eq!(
                base.update_mocap(&p, &x0.world_from_body),
                legged.update_mocap(&p, &x0.world_from_body)
            );
        }
        // The feet are not used: their updates change nothing.
        assert_eq!(
            legged.update_stance_foot(0, &leg),
            Err(UpdateError::NotApplicable)
        );
    }
    assert_eq!(base.x, legged.x);
    assert_eq!(base.p, legged.base_cov());
    // The feet's rows stayed as they started: uncorrelated, their initial variance.
    for i in 15..LEGGED_DIM {
        for j in 0..LEGGED_DIM {
            let expected = if i == j { 1.0 } else { 0.0 };
            assert_eq!(legged.p[(i, j)], expected, "({i}, {j})");
        }
    }
}

/// The two-stage split is exact for an update: the scale-free filter's correction plus the
/// stage's, sens·Δŝ, is what the augmented filter (error state and scale error together,
/// covariance [[P + sens Σ sensᵀ, sens Σ], [Σ sensᵀ, Σ]]) corrects, and Δŝ is its scale
/// correction. Checked on the stance-leg update, whose model reads the corrected rate itself
/// (the direct term H_bg·diag(ω_m)), after 0.2 s of turning has built the sensitivity.
#[test]
fn the_gyro_scale_stage_corrects_as_the_augmented_filter_does_for_a_stance_leg() {
    let params = FilterParams {
        gate_chi2_3: f64::INFINITY,
        ..with_gyro_scale_stage()
    };
    let mut f = Eskf::new(params, some_state(), &sigma0());
    turn(&mut f, 200);
    let gyro = f.last_input.unwrap().0;
    let leg = moving_leg();
    let (predicted, h) = f.stance_leg_model(&leg);
    let r = Vector3::new(-predicted.x, -predicted.y, -predicted.z);
    let sh = params.leg_height_sigma_m * params.leg_height_sigma_m;
    let sv = params.leg_vel_sigma_mps * params.leg_vel_sigma_mps;
    let rn = Matrix3::from_diagonal(&Vector3::new(sh, sv, sv));
    let (sens, sigma) = f.gyro_scale.as_ref().unwrap().parts();
    assert!(
        sens.abs().max() > 1e-4,
        "the turning built no sensitivity: {sens}"
    );
    // The augmented filter's gain.
    let mut p_aug = SMatrix::<f64, 18, 18>::zeros();
    p_aug
        .fixed_view_mut::<15, 15>(0, 0)
        .copy_from(&(f.p + sens * sigma * sens.transpose()));
    p_aug
        .fixed_view_mut::<15, 3>(0, 15)
        .copy_from(&(sens * sigma));
    p_aug
        .fixed_view_mut::<3, 15>(15, 0)
        .copy_from(&(sigma * sens.transpose()));
    p_aug.fixed_view_mut::<3, 3>(15, 15).copy_from(&sigma);
    let direct = h.fixed_columns::<3>(idx::GYRO_BIAS) * Matrix3::from_diagonal(&gyro);
    let mut h_aug = SMatrix::<f64, 3, 18>::zeros();
    h_aug.fixed_columns_mut::<15>(0).copy_from(&h);
    h_aug.fixed_columns_mut::<3>(15).copy_from(&direct);
    let s_aug = h_aug * p_aug * h_aug.transpose() + rn;
    let k_aug = p_aug * h_aug.transpose() * s_aug.try_inverse().unwrap();
    let expected = k_aug * r;
    // The two-stage filter's.
    let before = f.clone();
    f.update_stance_leg(&leg).unwrap();
    let moved = crate::smoothing::error_between(&f.x, &before.x);
    let ds = f.gyro_scale().unwrap() - before.gyro_scale().unwrap();
    let want_x = expected.fixed_rows::<15>(0).into_owned();
    let want_s = expected.fixed_rows::<3>(15).into_owned();
    eprintln!(
        "state: moved {:.3e}, off the augmented filter's by {:.3e}; scale: {:.3e}, off by {:.3e}",
        want_x.amax(),
        (moved - want_x).amax(),
        want_s.amax(),
        (ds - want_s).amax()
    );
    // Equal to first order (the nominal state composes rotations, the error state adds:
    // 1e-4 of the correction here); the scale's correction is the same arithmetic.
    assert!(
        (moved - want_x).amax() < 1e-3 * want_x.amax(),
        "state moved {moved}\nthe augmented filter: {want_x}"
    );
    assert!(
        (ds - want_s).amax() < 1e-9 * want_s.amax(),
        "scale moved {ds}\nthe augmented filter: {want_s}"
    );
    // Without the direct term the scale's correction would differ: the term matters here.
    let h_no_direct = {
        let mut m = h_aug;
        m.fixed_columns_mut::<3>(15).fill(0.0);
        m
    };
    let s_nd = h_no_direct * p_aug * h_no_direct.transpose() + rn;
    let k_nd = p_aug * h_no_direct.transpose() * s_nd.try_inverse().unwrap();
    let without = (k_nd * r).fixed_rows::<3>(15).into_owned();
    assert!(
        (without - want_s).amax() > 10.0 * (ds - want_s).amax(),
        "{without} vs {want_s}"
    );
}

/// A reset decorrelates the state it sets from the scale error too: the stage's sensitivity
/// rows of the reset blocks are cleared, the others kept. (And the variances the filter
/// reports include the scale's share.)
#[test]
fn a_reset_clears_the_gyro_scale_stages_rows_of_what_it_sets() {
    let mut f = Eskf::new(with_gyro_scale_stage(), some_state(), &sigma0());
    turn(&mut f, 200);
    let rows = |f: &Eskf, start: usize| {
        f.gyro_scale
            .as_ref()
            .unwrap()
            .parts()
            .0
            .fixed_rows::<3>(start)
            .amax()
    };
    assert!(rows(&f, ATT) > 0.0 && rows(&f, POS) > 0.0 && rows(&f, VEL) > 0.0);
    // The variances it reports hold the scale's share: more than P's own where the
    // sensitivity is, exactly P's without the stage.
    let v = f.variances();
    for i in ATT..ATT + 3 {
        assert!(v[i] > f.p[(i, i)], "{i}: {} against {}", v[i], f.p[(i, i)]);
    }
    let plain = Eskf::new(FilterParams::default(), some_state(), &sigma0());
    assert_eq!(plain.variances(), plain.p.diagonal());
    let mut a = f.clone();
    a.reset_attitude(&UnitQuaternion::identity(), 0.01);
    assert_eq!(rows(&a, ATT), 0.0);
    assert!(rows(&a, POS) > 0.0);
    let mut p = f.clone();
    p.reset_position(&Vector3::zeros(), 0.005, 0.5);
    assert_eq!((rows(&p, POS), rows(&p, VEL)), (0.0, 0.0));
    assert!(rows(&p, ATT) > 0.0);
}

/// The scale error reaches the stance leg's foot velocity directly through the corrected
/// rate: the direct term the filter adds (H_bg·diag(ω_m)) is the model's derivative with
/// respect to the scale, by finite differences.
#[test]
fn the_stance_legs_direct_sensitivity_to_the_scale_is_the_models_derivative() {
    let mut f = Eskf::new(with_gyro_scale_stage(), some_state(), &sigma0());
    turn(&mut f, 1);
    let measured = f.last_input.unwrap().0;
    let leg = moving_leg();
    let at_scale = |s: &Vector3<f64>| {
        let mut g = f.clone();
        g.last_gyro_body_radps = crate::gyro_scale::unscaled(&measured, s) - g.x.gyro_bias_radps;
        g.stance_leg_model(&leg).0
    };
    let eps = 1e-6;
    let numeric = SMatrix::<f64, 3, 3>::from_fn(|m, j| {
        let mut d = Vector3::zeros();
        d[j] = eps;
        (at_scale(&d)[m] - at_scale(&-d)[m]) / (2.0 * eps)
    });
    let (_, h) = f.stance_leg_model(&leg);
    f.model_reads_rate = true;
    let with = f.scale_sensitivity(Jacobian::Dense(&h)).unwrap();
    f.model_reads_rate = false;
    let through_state = f.scale_sensitivity(Jacobian::Dense(&h)).unwrap();
    let direct = with - through_state;
    assert!(
        (direct - numeric).amax() < 1e-6 * numeric.amax().max(1.0),
        "{direct}\nvs\n{numeric}"
    );
    assert!(numeric.amax() > 0.01, "{numeric}");
}

/// The gate sees the scale's uncertainty: the same gravity residual has a smaller
/// normalised size with the stage than without, the filters otherwise equal (the stage has
/// learned nothing yet, so both ran on the same rates).
#[test]
fn the_gate_counts_the_gyro_scale_stages_share_of_the_innovation() {
    let with = FilterParams {
        gyro_scale_sigma: 0.05,
        ..FilterParams::default()
    };
    let mut f = Eskf::new(with, some_state(), &sigma0());
    let mut g = Eskf::new(FilterParams::default(), some_state(), &sigma0());
    for _ in 0..500 {
        for e in [&mut f, &mut g] {
            e.predict(
                &Vector3::new(0.4, 3.0, -0.8),
                &Vector3::new(0.0, 0.0, GRAVITY_MPS2),
                0.001,
            );
        }
    }
    assert_eq!((f.x, f.p), (g.x, g.p));
    let accel = Vector3::new(0.2, -0.1, GRAVITY_MPS2);
    let (nis_with, nis_without) = (
        f.update_gravity(&accel).unwrap(),
        g.update_gravity(&accel).unwrap(),
    );
    assert!(nis_with < nis_without, "{nis_with} against {nis_without}");
}
