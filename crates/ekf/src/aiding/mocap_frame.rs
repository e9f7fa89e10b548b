//! The motion-capture frame's tilt against gravity, from where the stance feet stand.
//!
//! Contract: footholds in the motion-capture frame (a stance foot's position from the
//! camera's pose and the leg's encoders, no filter state involved) are gathered into patches
//! of ground by where the body stood: a foothold taken with the body farther than `patch_m`
//! from where it stood at the patch's first foothold starts the next patch. The closed
//! patches' mean footholds are fitted by a plane, z = a·x + b·y + c, in the least-squares
//! sense with a Gaussian prior on the two slopes (`tilt_prior_sigma_rad`, against a patch's
//! scatter `foothold_sigma_m`). A patch, not a foothold, is one observation: the ground's
//! unevenness is correlated over a stride or two, so footholds a few centimetres apart do
//! not average it out, and counting them apart made the fit swing to 0.15° on uneven ground
//! that has no tilt at all. Patches go by the body, not by the feet, because the front and
//! rear feet stand a hip separation apart: a robot that bounds within half a metre of one
//! place fills one patch and leaves the frame as it is. The floor is level in the world (the stance models'
//! assumption), so the plane's normal is the world's up seen in the camera's frame:
//! [`MocapFrameTilt::fit`] gives the rotation, without yaw, that takes it to +z, about the
//! motion-capture frame's origin. With footholds along one line only the slope across it
//! stays at the prior's zero, so a robot running straight is not tilted sideways by noise.
//! The fit keeps sums over the closed patches (no window, no allocation); the open patch is
//! not fitted until the body leaves it.

use nalgebra::{Matrix3, UnitQuaternion, Vector3};

/// The fitted levelling and what it is fitted on.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MocapFrameFit {
    /// world = this · mocap (identity before any closed patch, or with the prior off).
    pub world_from_mocap: UnitQuaternion<f64>,
    /// Footholds taken, and the closed patches the plane is fitted on.
    pub footholds: u64,
    pub patches: u64,
}

/// The patch of ground still open: where the body stood at its first foothold, and its
/// footholds' sum.
#[derive(Debug, Clone, Copy, PartialEq)]
struct OpenPatch {
    first_body_mocap_m: Vector3<f64>,
    foot_sum_mocap_m: Vector3<f64>,
    footholds: u32,
}

/// The closed patches' sums the plane fit needs, of their means' offsets (m) from the first
/// patch's mean (so the sums stay well conditioned far from the frame's origin).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
struct PlaneSums {
    patches: f64,
    x_m: f64,
    y_m: f64,
    z_m: f64,
    xx_m2: f64,
    xy_m2: f64,
    yy_m2: f64,
    xz_m2: f64,
    yz_m2: f64,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MocapFrameTilt {
    /// The prior on each slope (rad), a patch's scatter about the plane (m), and a patch's
    /// size (m).
    tilt_prior_sigma_rad: f64,
    foothold_sigma_m: f64,
    patch_m: f64,
    origin_m: Option<Vector3<f64>>,
    open: Option<OpenPatch>,
    footholds: u64,
    sums: PlaneSums,
}

impl MocapFrameTilt {
    pub fn new(tilt_prior_sigma_rad: f64, foothold_sigma_m: f64, patch_m: f64) -> Self {
        Self {
            tilt_prior_sigma_rad,
            foothold_sigma_m,
            patch_m,
            origin_m: None,
            open: None,
            footholds: 0,
            sums: PlaneSums::default(),
        }
    }

    /// One stance foot's position in the motion-capture frame and the body's when it stood
    /// there, m (a non-finite one is not taken).
    pub fn observe_foothold(&mut self, foot_mocap_m: &Vector3<f64>, body_mocap_m: &Vector3<f64>) {
        if !foot_mocap_m
            .iter()
            .chain(body_mocap_m.iter())
            .all(|v| v.is_finite())
        {
            return;
        }
        self.footholds += 1;
        let patch_m = self.patch_m;
        match &mut self.open {
            Some(p) if (body_mocap_m - p.first_body_mocap_m).xy().norm() <= patch_m => {
                p.foot_sum_mocap_m += foot_mocap_m;
                p.footholds += 1;
            }
            open => {
                let next = OpenPatch {
                    first_body_mocap_m: *body_mocap_m,
                    foot_sum_mocap_m: *foot_mocap_m,
                    footholds: 1,
                };
                if let Some(closed) = open.replace(next) {
                    self.add_patch(&(closed.foot_sum_mocap_m / f64::from(closed.footholds)));
                }
            }
        }
    }

    fn add_patch(&mut self, mean_mocap_m: &Vector3<f64>) {
        let o = *self.origin_m.get_or_insert(*mean_mocap_m);
        let d = mean_mocap_m - o;
        let s = &mut self.sums;
        s.patches += 1.0;
        s.x_m += d.x;
        s.y_m += d.y;
        s.z_m += d.z;
        s.xx_m2 += d.x * d.x;
        s.xy_m2 += d.x * d.y;
        s.yy_m2 += d.y * d.y;
        s.xz_m2 += d.x * d.z;
        s.yz_m2 += d.y * d.z;
    }

    /// The plane's slopes (dz/dx, dz/dy) in the motion-capture frame; zero before any closed
    /// patch, or with the prior off.
    pub fn slopes(&self) -> (f64, f64) {
        let s = &self.sums;
        if s.patches < 1.0 || self.tilt_prior_sigma_rad <= 0.0 {
            return (0.0, 0.0);
        }
        let k = (self.foothold_sigma_m / self.tilt_prior_sigma_rad).powi(2);
        // Normal equations of [a b c] with the prior on a and b.
        let a = Matrix3::new(
            s.xx_m2 + k,
            s.xy_m2,
            s.x_m,
            s.xy_m2,
            s.yy_m2 + k,
            s.y_m,
            s.x_m,
            s.y_m,
            s.patches,
        );
        let rhs = Vector3::new(s.xz_m2, s.yz_m2, s.z_m);
        match a.cholesky() {
            Some(c) => {
                let x = c.solve(&rhs);
                (x.x, x.y)
            }
            None => (0.0, 0.0),
        }
    }

    /// The rotation taking the fitted floor's normal (in the motion-capture frame) to the
    /// world's +z, with no rotation about it, and what it is fitted on.
    pub fn fit(&self) -> MocapFrameFit {
        let (a, b) = self.slopes();
        let normal = Vector3::new(-a, -b, 1.0);
        MocapFrameFit {
            world_from_mocap: UnitQuaternion::rotation_between(&normal, &Vector3::z())
                .unwrap_or_default(),
            footholds: self.footholds,
            patches: self.sums.patches as u64,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Footholds on a level floor seen by a camera frame tilted by `tilt` (world_from_mocap
    /// = `tilt`), over `x_m` × `y_m` of ground, with a deterministic ±`scatter_m` of height.
    fn footholds(
        tilt: &UnitQuaternion<f64>,
        x_m: f64,
        y_m: f64,
        scatter_m: f64,
    ) -> Vec<Vector3<f64>> {
        let offset = Vector3::new(3.0, -2.0, 0.001);
        (0..400)
            .map(|k| {
                let (i, j) = ((k % 20) as f64, (k / 20) as f64);
                let bump = if (k * 7919) % 3 == 0 {
                    scatter_m
                } else {
                    -scatter_m / 2.0
                };
                let world = Vector3::new(i / 19.0 * x_m, j / 19.0 * y_m, bump);
                tilt.inverse() * world + offset
            })
            .collect()
    }

    #[test]
    fn a_tilted_camera_frame_is_levelled_from_its_footholds() {
        let tilt =
            UnitQuaternion::from_euler_angles(0.1f64.to_radians(), -0.07f64.to_radians(), 0.3);
        let mut fit = MocapFrameTilt::new(0.01, 0.005, 1e-3);
        for f in footholds(&tilt, 20.0, 5.0, 0.005) {
            fit.observe_foothold(&f, &f);
        }
        // The world's up, seen by the camera and brought back, is up again.
        let up = fit.fit().world_from_mocap * (tilt.inverse() * Vector3::z());
        let err_rad = up.angle(&Vector3::z());
        assert!(
            err_rad < 0.002f64.to_radians(),
            "{} deg",
            err_rad.to_degrees()
        );
        // Against the tilt's own size: 0.12°.
        let before = (tilt.inverse() * Vector3::z()).angle(&Vector3::z());
        assert!(before > 0.1f64.to_radians());
        // No yaw: x keeps its heading (a y component is of second order in the tilt).
        let x = fit.fit().world_from_mocap * Vector3::x();
        assert!(x.y.abs() < 1e-5 && x.z.abs() < 0.01, "{x}");
    }

    #[test]
    fn footholds_along_one_line_leave_the_slope_across_it_at_the_prior() {
        let tilt = UnitQuaternion::from_euler_angles(0.0, 0.1f64.to_radians(), 0.0);
        let mut fit = MocapFrameTilt::new(0.01, 0.005, 1e-3);
        for f in footholds(&tilt, 30.0, 0.0, 0.005) {
            fit.observe_foothold(&f, &f);
        }
        let (a, b) = fit.slopes();
        // The slope along the line is the camera's (a pitch of 0.1° about y), across it none.
        assert!((a - 0.1f64.to_radians().tan()).abs() < 2e-5, "{a}");
        assert!(b.abs() < 1e-9, "{b}");
    }

    #[test]
    fn without_footholds_or_with_the_prior_off_the_frame_is_left_as_it_is() {
        let fit = MocapFrameTilt::new(0.01, 0.005, 1e-3);
        assert_eq!(fit.fit().world_from_mocap, UnitQuaternion::identity());
        let mut off = MocapFrameTilt::new(0.0, 0.005, 1e-3);
        let tilt = UnitQuaternion::from_euler_angles(0.01, 0.0, 0.0);
        for f in footholds(&tilt, 10.0, 10.0, 0.0) {
            off.observe_foothold(&f, &f);
        }
        assert_eq!(off.slopes(), (0.0, 0.0));
        off.observe_foothold(&Vector3::new(f64::NAN, 0.0, 0.0), &Vector3::zeros());
        let counts = off.fit();
        assert_eq!(
            (counts.footholds, counts.patches),
            (400, 399),
            "the last patch still open"
        );
    }

    #[test]
    fn the_footholds_of_one_patch_of_ground_are_one_observation() {
        // A robot bounding in place (on a treadmill), its front and rear feet a hip
        // separation (0.54 m) apart, more than a patch (0.5 m): its body never leaves the
        // first patch, so however sloped the footholds look, the frame is left as it is.
        let mut fit = MocapFrameTilt::new(0.01, 0.005, 0.5);
        for k in 0..1000 {
            let body = Vector3::new((k % 10) as f64 * 0.01, 0.0, 0.3);
            let x = body.x + if k % 2 == 0 { 0.27 } else { -0.27 };
            fit.observe_foothold(&Vector3::new(x, 0.0, 0.01 * x), &body);
        }
        let f = fit.fit();
        assert_eq!((f.footholds, f.patches), (1000, 0));
        assert_eq!(fit.slopes(), (0.0, 0.0));
        // Travelling on, a patch closes each time the body has gone half a metre from its
        // first foothold's place, and the patches' means are fitted.
        let tilt = UnitQuaternion::from_euler_angles(0.0, 0.1f64.to_radians(), 0.0);
        for k in 0..2000 {
            let body_world = Vector3::new(k as f64 * 0.01, 0.0, 0.3);
            let side = if k % 2 == 0 { 0.27 } else { -0.27 };
            let foot_world = Vector3::new(body_world.x + side, 0.0, 0.0);
            fit.observe_foothold(
                &(tilt.inverse() * foot_world),
                &(tilt.inverse() * body_world),
            );
        }
        let f = fit.fit();
        assert_eq!(f.footholds, 3000);
        // 20 m of travel in patches of 0.51 m (the first foothold past 0.5 m opens the next),
        // the in-place one closed first and the last one still open.
        assert!((39..=40).contains(&f.patches), "{}", f.patches);
        let (a, _) = fit.slopes();
        // The in-place patch's mean lies 0.35 mm above the travelled line's plane (its
        // sloped footholds about x = 0.045 m): the slope is off by 0.17 %.
        let expected = 0.1f64.to_radians().tan();
        assert!(
            (a - expected).abs() < 0.005 * expected,
            "{a} against {expected}"
        );
    }
}
