use super::*;
use quadstate_sim::{Plant, PlantParams};

fn at_rest() -> NominalState {
    NominalState {
        world_from_body: UnitQuaternion::identity(),
        pos_world_m: Vector3::new(0.0, 0.0, 0.32),
        vel_world_mps: Vector3::zeros(),
        gyro_bias_radps: Vector3::zeros(),
        accel_bias_mps2: Vector3::zeros(),
    }
}

/// A seeded stream of uniform values in [−1, 1) (a 64-bit LCG): the tests' random inputs.
fn uniform(mut seed: u64) -> impl FnMut() -> f64 {
    move || {
        seed = seed
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((seed >> 11) as f64 / (1u64 << 53) as f64) * 2.0 - 1.0
    }
}

fn sigma0() -> Vec15 {
    let mut s = Vec15::zeros();
    for i in 0..3 {
        s[TH + i] = 0.02;
        s[POS + i] = 0.01;
        s[VEL + i] = 0.05;
        s[BG + i] = 0.005;
        s[BA + i] = 0.05;
    }
    s
}

/// Error-state perturbation of a nominal state (the same convention as `inject`).
fn perturbed(x: &NominalState, dx: &Vec15) -> NominalState {
    let mut f = Eskf::new(FilterParams::default(), *x, &sigma0());
    f.inject(dx);
    f.x
}

fn numeric_jacobian<const M: usize>(
    x: &NominalState,
    h: impl Fn(&NominalState) -> SVector<f64, M>,
) -> SMatrix<f64, M, 15> {
    let mut j = SMatrix::<f64, M, 15>::zeros();
    let eps = 1e-6;
    for k in 0..15 {
        let mut dx = Vec15::zeros();
        dx[k] = eps;
        let plus = h(&perturbed(x, &dx));
        dx[k] = -eps;
        let minus = h(&perturbed(x, &dx));
        j.set_column(k, &((plus - minus) / (2.0 * eps)));
    }
    j
}

fn some_state() -> NominalState {
    NominalState {
        world_from_body: UnitQuaternion::from_euler_angles(0.05, -0.2, 0.3),
        pos_world_m: Vector3::new(0.3, 0.01, 0.31),
        vel_world_mps: Vector3::new(0.5, 0.0, -0.2),
        gyro_bias_radps: Vector3::new(0.01, -0.02, 0.005),
        accel_bias_mps2: Vector3::new(0.05, 0.02, -0.03),
    }
}

#[test]
fn the_gravity_update_jacobian_matches_finite_differences() {
    let x = some_state();
    let model_at =
        |s: &NominalState| Eskf::new(FilterParams::default(), *s, &sigma0()).gravity_model();
    let numeric = numeric_jacobian(&x, |s| model_at(s).0);
    let (_, analytic) = model_at(&x);
    assert!(
        (numeric - analytic).abs().max() < 1e-6,
        "{numeric} vs {analytic}"
    );
}

#[test]
fn the_stance_leg_jacobian_matches_finite_differences() {
    let x = some_state();
    let leg = StanceLeg {
        hip_body_m: Vector3::new(-0.27, 0.0, 0.0),
        angle_body_rad: 0.3,
        angle_rate_body_radps: -1.0,
        length_m: 0.31,
        length_rate_mps: 0.2,
    };
    let gyro_meas = Vector3::new(0.1, 1.5, -0.2);
    // The filter's own model, evaluated at perturbed states (the body rate it uses is the
    // measured rate minus the perturbed bias).
    let model_at = |s: &NominalState| {
        let mut f = Eskf::new(FilterParams::default(), *s, &sigma0());
        f.last_gyro_body_radps = gyro_meas - s.gyro_bias_radps;
        f.stance_leg_model(&leg)
    };
    let numeric = numeric_jacobian(&x, |s| model_at(s).0);
    let (_, analytic) = model_at(&x);
    assert!(
        (numeric - analytic).abs().max() < 1e-5,
        "{numeric}\nvs\n{analytic}"
    );
}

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
fn static_alignment_recovers_roll_and_pitch_from_the_specific_force() {
    let q = UnitQuaternion::from_euler_angles(0.1, -0.25, 0.0);
    let f_body = q.inverse() * Vector3::new(0.0, 0.0, GRAVITY_MPS2);
    let est = align_from_accel(&f_body, 0.0);
    assert!(est.angle_to(&q) < 1e-12);
}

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
fn the_block_covariance_propagation_equals_the_dense_product() {
    let mut rnd = uniform(7);
    let m = Mat15::from_fn(|_, _| rnd());
    let p = m * m.transpose();
    let w = Vector3::new(rnd(), rnd(), rnd());
    let a = Vector3::new(rnd(), rnd(), 9.8 + rnd());
    let r = UnitQuaternion::from_euler_angles(rnd(), rnd(), rnd())
        .to_rotation_matrix()
        .into_inner();
    let dt = 0.001;
    let mut phi = Mat15::identity();
    phi.fixed_view_mut::<3, 3>(TH, TH)
        .copy_from(&(Matrix3::identity() - skew(&w) * dt));
    phi.fixed_view_mut::<3, 3>(TH, BG)
        .copy_from(&(-Matrix3::identity() * dt));
    phi.fixed_view_mut::<3, 3>(POS, VEL)
        .copy_from(&(Matrix3::identity() * dt));
    phi.fixed_view_mut::<3, 3>(VEL, TH)
        .copy_from(&(-r * skew(&a) * dt));
    phi.fixed_view_mut::<3, 3>(VEL, BA).copy_from(&(-r * dt));
    let dense = phi * p * phi.transpose();
    let mut blocks = p;
    propagate_covariance(&mut blocks, &skew(&w), &(-r * skew(&a)), &(-r), dt);
    assert!(
        (dense - blocks).abs().max() < 1e-12,
        "{}",
        (dense - blocks).abs().max()
    );
}

#[test]
fn the_update_is_the_joseph_form() {
    let mut f = Eskf::new(FilterParams::default(), some_state(), &sigma0());
    let p0 = f.p;
    let mut h = SMatrix::<f64, 3, 15>::zeros();
    h.fixed_view_mut::<3, 3>(0, POS)
        .copy_from(&Matrix3::identity());
    h[(1, TH)] = 0.3;
    let rn = Matrix3::identity() * 1e-4;
    let r = Vector3::new(0.001, -0.002, 0.0005);
    f.update(&r, &h, &rn, f64::INFINITY).unwrap();
    let s = h * p0 * h.transpose() + rn;
    let k = p0 * h.transpose() * s.try_inverse().unwrap();
    let ikh = Mat15::identity() - k * h;
    let joseph = ikh * p0 * ikh.transpose() + k * rn * k.transpose();
    let sym = (joseph + joseph.transpose()) * 0.5;
    assert!((f.p - sym).abs().max() < 1e-12);
}

#[test]
fn the_magnetic_heading_jacobian_matches_finite_differences() {
    let x = some_state();
    let mag = Vector3::new(20.0, 5.0, -40.0);
    let model_at = |s: &NominalState| {
        Eskf::new(FilterParams::default(), *s, &sigma0())
            .magnetic_heading_model(&mag)
            .unwrap()
    };
    let numeric = numeric_jacobian(&x, |s| SVector::<f64, 1>::new(model_at(s).0));
    let (_, analytic) = model_at(&x);
    assert!(
        (numeric - analytic).abs().max() < 1e-6,
        "{numeric} vs {analytic}"
    );
}

#[test]
fn a_clipped_gyro_axis_makes_the_angle_about_it_uncertain() {
    let mut clipped = Eskf::new(FilterParams::default(), at_rest(), &sigma0());
    let mut normal = clipped.clone();
    let range = clipped.params.gyro_range_radps;
    let accel = Vector3::new(0.0, 0.0, GRAVITY_MPS2);
    for _ in 0..100 {
        clipped.predict(&Vector3::new(0.0, range, 0.0), &accel, 0.001);
        normal.predict(&Vector3::new(0.0, 0.9 * range, 0.0), &accel, 0.001);
    }
    // About y: 100 samples of 5 rad/s · 1 ms of unknown rate add (0.005 rad)² each.
    let extra = clipped.p[(1, 1)] - normal.p[(1, 1)];
    assert!(
        (extra / (100.0 * 0.005f64.powi(2)) - 1.0).abs() < 0.2,
        "{extra}"
    );
    // About x and z: nothing clipped, nothing added beyond the coupling of the motion.
    assert!((clipped.p[(0, 0)] - normal.p[(0, 0)]).abs() < 0.1 * extra);
    assert!((clipped.p[(2, 2)] - normal.p[(2, 2)]).abs() < 0.1 * extra);
}

#[test]
fn the_block_update_equals_the_generic_update_with_a_selection_jacobian() {
    let base = Eskf::new(FilterParams::default(), some_state(), &sigma0());
    for start in [TH, POS, VEL] {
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

/// A pose covariance with attitude–position correlation, as a marker fit gives.
fn correlated_pose_covariance() -> Mat6 {
    let a =
        Mat6::from_fn(|i, j| 1e-4 * (1.0 + ((3 * i + 5 * j) % 7) as f64) / (1.0 + (i + j) as f64));
    a * a.transpose() + Mat6::identity() * 1e-9
}

#[test]
fn the_pose_update_is_one_six_dimensional_update_with_the_sample_covariance_plus_the_extra_noise() {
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
    h.fixed_view_mut::<6, 6>(0, 0).copy_from(&Mat6::identity());
    let mut rn = cov;
    let pr = FilterParams::default();
    for i in 0..3 {
        rn[(i, i)] += pr.mocap_att_extra_sigma_rad.powi(2);
        rn[(3 + i, 3 + i)] += pr.mocap_pos_extra_sigma_m.powi(2);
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
        .update_block3(TH, &dth, &rn, f64::INFINITY)
        .unwrap();
    assert!((f.p - attitude_only.p).abs().max() < 1e-15);
    assert!(
        f.x.world_from_body
            .angle_to(&attitude_only.x.world_from_body)
            < 1e-14
    );
    assert!((f.x.pos_world_m - attitude_only.x.pos_world_m).norm() < 1e-15);
}

#[test]
fn a_clipped_accelerometer_axis_makes_the_velocity_along_it_uncertain_and_no_other() {
    // Pitched by 0.5 rad: the body z axis is not the world's, so the added velocity
    // uncertainty must follow it.
    let x = NominalState {
        world_from_body: UnitQuaternion::from_euler_angles(0.0, 0.5, 0.0),
        ..at_rest()
    };
    let base = Eskf::new(FilterParams::default(), x, &sigma0());
    let range = base.params.accel_range_mps2;
    let after = |az: f64, flagged: bool| {
        let mut f = base.clone();
        f.predict_with(
            &Vector3::zeros(),
            &Vector3::new(0.1, 0.0, az),
            0.001,
            flagged,
        );
        f.p.fixed_view::<3, 3>(6, 6).into_owned()
    };
    let per_axis = (500.0f64 * 0.001).powi(2);
    // z at the end of its range, flagged: the velocity along the body z axis only.
    let added = after(range, true) - after(range, false);
    let body_z = x.world_from_body * Vector3::z();
    let expected = body_z * body_z.transpose() * per_axis;
    assert!(
        (added - expected).abs().max() < 1e-12,
        "{added}\nvs\n{expected}"
    );
    // Flagged with no axis at either range (a range misconfigured): all three axes.
    let added = after(0.5 * range, true) - after(0.5 * range, false);
    let expected = Matrix3::identity() * per_axis;
    assert!(
        (added - expected).abs().max() < 1e-12,
        "{added}\nvs\n{expected}"
    );
}

/// Both instruction-set variants of the covariance kernels give bit-identical results (no
/// fused multiply-add is introduced), so a log's estimate does not depend on the CPU.
#[cfg(all(feature = "std", target_arch = "x86_64"))]
#[test]
fn the_wide_kernels_give_the_portable_kernels_results_bit_for_bit() {
    if !simd::wide() {
        eprintln!("this CPU has no AVX2 + FMA: only the portable kernels run here");
        return;
    }
    let mut rnd = uniform(11);
    for _ in 0..20 {
        let m = Mat15::from_fn(|_, _| rnd());
        let p = m * m.transpose();
        let w = skew(&Vector3::new(rnd(), rnd(), rnd()));
        let v_th = Matrix3::from_fn(|_, _| rnd());
        let v_ba = Matrix3::from_fn(|_, _| rnd());
        let (mut portable, mut wide) = (p, p);
        propagate_covariance_kernel(&mut portable, &w, &v_th, &v_ba, 0.001);
        // SAFETY: `simd::wide` returned true above.
        unsafe { simd::propagate_covariance(&mut wide, &w, &v_th, &v_ba, 0.001) };
        assert_eq!(portable, wide);
        let k = SMatrix::<f64, 15, 6>::from_fn(|_, _| rnd());
        let g = SMatrix::<f64, 15, 6>::from_fn(|_, _| rnd());
        let s = SMatrix::<f64, 6, 6>::from_fn(|_, _| rnd());
        let (mut portable, mut wide) = (p, p);
        joseph_kernel(&mut portable, &k, &g, &s);
        // SAFETY: as above.
        unsafe { simd::joseph(&mut wide, &k, &g, &s) };
        assert_eq!(portable, wide);
    }
}
