//! The motion-capture frame's tilt against gravity, from where the stance feet stand.
//!
//! Contract: footholds in the motion-capture frame (a stance foot's position from the
//! camera's pose and the leg's encoders, no filter state involved) are gathered into patches
//! of ground `patch_m` across (a foothold farther than that from the patch's first one starts
//! the next patch), and the patches' mean footholds are fitted by a plane, z = a·x + b·y + c,
//! in the least-squares sense with a Gaussian prior on the two slopes (`tilt_prior_sigma_rad`,
//! against a patch's scatter `foothold_sigma_m`). A patch, not a foothold, is one observation:
//! the ground's unevenness is correlated over a stride or two, so footholds a few centimetres
//! apart do not average it out, and counting them apart made the fit swing to 0.15° on
//! uneven ground that has no tilt at all. The floor
//! is level in the world (the stance models' assumption), so the plane's normal is the
//! world's up seen in the camera's frame: [`MocapFrameTilt::world_from_mocap`] is the
//! rotation, without yaw, that takes it to +z. With footholds along one line only the slope
//! across it stays at the prior's zero, so a robot running straight is not tilted sideways
//! by noise. The fit keeps sums over every patch (no window, no allocation), and a robot in
//! place (on a treadmill) fills one patch and leaves the frame as it is.

use nalgebra::{Matrix3, UnitQuaternion, Vector3};

/// The footholds' sums the plane fit needs (centred on the first foothold, so the sums stay
/// well conditioned far from the camera frame's origin).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MocapFrameTilt {
    /// The prior on each slope (rad), a patch's scatter about the plane (m), and a patch's
    /// size (m).
    tilt_prior_sigma_rad: f64,
    foothold_sigma_m: f64,
    patch_m: f64,
    origin_m: Option<Vector3<f64>>,
    /// The open patch: its first foothold, and its footholds' sum and count.
    patch: Option<(Vector3<f64>, Vector3<f64>, u32)>,
    footholds: u64,
    n: f64,
    sx: f64,
    sy: f64,
    sz: f64,
    sxx: f64,
    sxy: f64,
    syy: f64,
    sxz: f64,
    syz: f64,
}

impl MocapFrameTilt {
    pub fn new(tilt_prior_sigma_rad: f64, foothold_sigma_m: f64, patch_m: f64) -> Self {
        Self {
            tilt_prior_sigma_rad,
            foothold_sigma_m,
            patch_m,
            origin_m: None,
            patch: None,
            footholds: 0,
            n: 0.0,
            sx: 0.0,
            sy: 0.0,
            sz: 0.0,
            sxx: 0.0,
            sxy: 0.0,
            syy: 0.0,
            sxz: 0.0,
            syz: 0.0,
        }
    }

    /// Footholds taken so far, and the closed patches the plane is fitted on.
    pub fn footholds(&self) -> (u64, u64) {
        (self.footholds, self.n as u64)
    }

    /// One stance foot's position in the motion-capture frame, m (a non-finite one is not
    /// taken).
    pub fn observe_foothold(&mut self, foot_mocap_m: &Vector3<f64>) {
        if !foot_mocap_m.iter().all(|v| v.is_finite()) {
            return;
        }
        self.footholds += 1;
        match &mut self.patch {
            Some((first, sum, n)) if (foot_mocap_m - *first).xy().norm() <= self.patch_m => {
                *sum += foot_mocap_m;
                *n += 1;
            }
            open => {
                if let Some((_, sum, n)) = open.replace((*foot_mocap_m, *foot_mocap_m, 1)) {
                    self.add_patch(&(sum / f64::from(n)));
                }
            }
        }
    }

    fn add_patch(&mut self, mean_mocap_m: &Vector3<f64>) {
        let o = *self.origin_m.get_or_insert(*mean_mocap_m);
        let d = mean_mocap_m - o;
        self.n += 1.0;
        self.sx += d.x;
        self.sy += d.y;
        self.sz += d.z;
        self.sxx += d.x * d.x;
        self.sxy += d.x * d.y;
        self.syy += d.y * d.y;
        self.sxz += d.x * d.z;
        self.syz += d.y * d.z;
    }

    /// The plane's slopes (dz/dx, dz/dy) in the motion-capture frame; zero before any
    /// foothold.
    pub fn slopes(&self) -> (f64, f64) {
        if self.n < 1.0 || self.tilt_prior_sigma_rad <= 0.0 {
            return (0.0, 0.0);
        }
        let k = (self.foothold_sigma_m / self.tilt_prior_sigma_rad).powi(2);
        // Normal equations of [a b c] with the prior on a and b.
        let a = Matrix3::new(
            self.sxx + k,
            self.sxy,
            self.sx,
            self.sxy,
            self.syy + k,
            self.sy,
            self.sx,
            self.sy,
            self.n,
        );
        let rhs = Vector3::new(self.sxz, self.syz, self.sz);
        match a.cholesky() {
            Some(c) => {
                let x = c.solve(&rhs);
                (x.x, x.y)
            }
            None => (0.0, 0.0),
        }
    }

    /// The rotation taking the fitted floor's normal (in the motion-capture frame) to the
    /// world's +z, with no rotation about it: world = this · mocap.
    pub fn world_from_mocap(&self) -> UnitQuaternion<f64> {
        let (a, b) = self.slopes();
        let normal = Vector3::new(-a, -b, 1.0);
        UnitQuaternion::rotation_between(&normal, &Vector3::z()).unwrap_or_default()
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
        let mut fit = MocapFrameTilt::new(0.01, 0.005, 0.0);
        for f in footholds(&tilt, 20.0, 5.0, 0.005) {
            fit.observe_foothold(&f);
        }
        // The world's up, seen by the camera and brought back, is up again.
        let up = fit.world_from_mocap() * (tilt.inverse() * Vector3::z());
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
        let x = fit.world_from_mocap() * Vector3::x();
        assert!(x.y.abs() < 1e-5 && x.z.abs() < 0.01, "{x}");
    }

    #[test]
    fn footholds_along_one_line_leave_the_slope_across_it_at_the_prior() {
        let tilt = UnitQuaternion::from_euler_angles(0.0, 0.1f64.to_radians(), 0.0);
        let mut fit = MocapFrameTilt::new(0.01, 0.005, 0.0);
        for f in footholds(&tilt, 30.0, 0.0, 0.005) {
            fit.observe_foothold(&f);
        }
        let (a, b) = fit.slopes();
        // The slope along the line is the camera's (a pitch of 0.1° about y), across it none.
        assert!((a - 0.1f64.to_radians().tan()).abs() < 2e-5, "{a}");
        assert!(b.abs() < 1e-9, "{b}");
    }

    #[test]
    fn without_footholds_or_with_the_prior_off_the_frame_is_left_as_it_is() {
        let fit = MocapFrameTilt::new(0.01, 0.005, 0.0);
        assert_eq!(fit.world_from_mocap(), UnitQuaternion::identity());
        let mut off = MocapFrameTilt::new(0.0, 0.005, 0.0);
        let tilt = UnitQuaternion::from_euler_angles(0.01, 0.0, 0.0);
        for f in footholds(&tilt, 10.0, 10.0, 0.0) {
            off.observe_foothold(&f);
        }
        assert_eq!(off.slopes(), (0.0, 0.0));
        off.observe_foothold(&Vector3::new(f64::NAN, 0.0, 0.0));
        assert_eq!(off.footholds(), (400, 399), "the last patch still open");
    }

    #[test]
    fn the_footholds_of_one_patch_of_ground_are_one_observation() {
        // A robot in place (on a treadmill): its footholds never leave the first patch, so
        // however sloped they look, the frame is left as it is.
        let mut fit = MocapFrameTilt::new(0.01, 0.005, 1.0);
        for k in 0..1000 {
            let x = (k % 10) as f64 * 0.05;
            fit.observe_foothold(&Vector3::new(x, 0.0, 0.01 * x));
        }
        assert_eq!(fit.footholds(), (1000, 0));
        assert_eq!(fit.slopes(), (0.0, 0.0));
        // Travelling on, each metre closes a patch, and the patches' means are fitted.
        let tilt = UnitQuaternion::from_euler_angles(0.0, 0.1f64.to_radians(), 0.0);
        for k in 0..2000 {
            let world = Vector3::new(k as f64 * 0.01, 0.0, 0.0);
            fit.observe_foothold(&(tilt.inverse() * world));
        }
        let (footholds, patches) = fit.footholds();
        assert_eq!(footholds, 3000);
        assert!((19..=21).contains(&patches), "{patches}");
        let (a, _) = fit.slopes();
        assert!((a - 0.1f64.to_radians().tan()).abs() < 2e-4, "{a}");
    }
}
