//! The planar bounding quadruped as a hybrid plant.
//!
//! Sagittal dynamics (x, z, pitch θ) of one rigid body with two leg pairs (back at −d, front
//! at +d along body x). Each pair is a massless prismatic leg of stiffness 2K and damping 2b
//! (two legs per pair, the thesis's table), free length L plus a commanded rest-length offset
//! (the thrust actuator), and a hip torque τ. In stance the foot does not slip; the leg
//! transmits the spring force along itself and τ/l across it. In flight the leg angle follows
//! its target with a first-order lag. Touchdown: the foot reaches the ground (located inside
//! the integration step, so the spring starts at its rest length). Lift-off: the leg is back at
//! its rest length and extending.

use nalgebra::{UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Deserialize;

use crate::rotation::{body_rate_from_euler_rates, world_from_body_euler};

/// Physical parameters; defaults are the thesis's table (seed-notes.md).
#[derive(Debug, Clone, Copy, PartialEq, Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct PlantParams {
    pub mass_kg: f64,
    /// Pitch inertia about the CoM, kg·m².
    pub inertia_kgm2: f64,
    /// Per leg (a pair has two), N/m.
    pub leg_stiffness_npm: f64,
    /// Per leg, N·s/m.
    pub leg_damping_nspm: f64,
    pub leg_free_length_m: f64,
    /// Distance between back and front hips (2d), m.
    pub hip_separation_m: f64,
    /// Flight leg-angle servo time constant, s.
    pub leg_servo_tau_s: f64,
    /// Slew-rate limit of the rest-length (thrust) actuator, m/s.
    pub thrust_rate_mps: f64,
    /// Integration step, s.
    pub step_s: f64,
    /// Amplitudes of the lateral / roll / yaw disturbance overlay (m, rad, rad).
    pub lateral_amplitude_m: f64,
    pub roll_amplitude_rad: f64,
    pub yaw_amplitude_rad: f64,
}

impl Default for PlantParams {
    fn default() -> Self {
        Self {
            mass_kg: 11.0,
            inertia_kgm2: 2.917,
            leg_stiffness_npm: 3349.0,
            leg_damping_nspm: 15.0,
            leg_free_length_m: 0.33,
            hip_separation_m: 0.54,
            leg_servo_tau_s: 0.015,
            thrust_rate_mps: 2.0,
            step_s: 0.0002,
            lateral_amplitude_m: 0.004,
            roll_amplitude_rad: 0.008,
            yaw_amplitude_rad: 0.008,
        }
    }
}

/// Command to one leg pair.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct LegInput {
    /// Hip torque on the leg about +y, N·m (reaction on the body).
    pub hip_torque_nm: f64,
    /// Flight leg angle target relative to the body's −z axis, rad.
    pub angle_target_body_rad: f64,
    /// Rest-length offset (thrust), m.
    pub rest_length_offset_m: f64,
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum LegPhase {
    Flight { angle_body_rad: f64 },
    Stance { foot_x_m: f64 },
}

/// Sagittal state.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
struct Sagittal {
    x: f64,
    z: f64,
    theta: f64,
    vx: f64,
    vz: f64,
    w: f64,
}

impl Sagittal {
    fn add(&self, d: &Sagittal, h: f64) -> Sagittal {
        Sagittal {
            x: self.x + d.x * h,
            z: self.z + d.z * h,
            theta: self.theta + d.theta * h,
            vx: self.vx + d.vx * h,
            vz: self.vz + d.vz * h,
            w: self.w + d.w * h,
        }
    }
}

/// One seeded sum-of-sines channel with analytic derivatives.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Wobble {
    terms: [(f64, f64, f64); 3], // amplitude, rad/s, phase
}

impl Wobble {
    fn new(rng: &mut ChaCha8Rng, amplitude: f64) -> Self {
        let mut terms = [(0.0, 0.0, 0.0); 3];
        for (i, t) in terms.iter_mut().enumerate() {
            let f_hz = [0.4, 1.3, 2.9][i] * rng.gen_range(0.8..1.25);
            *t = (
                amplitude / (i as f64 + 1.0),
                2.0 * core::f64::consts::PI * f_hz,
                rng.gen_range(0.0..core::f64::consts::TAU),
            );
        }
        Self { terms }
    }

    /// value, first and second derivative at t.
    fn eval(&self, t: f64) -> (f64, f64, f64) {
        let mut out = (0.0, 0.0, 0.0);
        for &(a, w, p) in &self.terms {
            let (s, c) = (w * t + p).sin_cos();
            out.0 += a * s;
            out.1 += a * w * c;
            out.2 -= a * w * w * s;
        }
        out
    }
}

/// Full 3D truth of the body at one instant.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Truth {
    pub t_s: f64,
    pub world_from_body: UnitQuaternion<f64>,
    pub pos_world_m: Vector3<f64>,
    pub vel_world_mps: Vector3<f64>,
    pub acc_world_mps2: Vector3<f64>,
    pub gyro_body_radps: Vector3<f64>,
    pub pitch_rad: f64,
    pub foot_world_m: [[f64; 2]; 2],
    pub contact: [bool; 2],
    pub leg_angle_body_rad: [f64; 2],
    pub leg_angle_rate_body_radps: [f64; 2],
    pub leg_length_m: [f64; 2],
    pub leg_length_rate_mps: [f64; 2],
    /// The body is on the floor now.
    pub fallen: bool,
}

/// Per-leg forces and kinematics at one state.
#[derive(Debug, Clone, Copy, Default)]
struct LegEval {
    force_x: f64,
    force_z: f64,
    torque_y: f64,
    length: f64,
    length_rate: f64,
    angle_world: f64,
    angle_world_rate: f64,
}

/// The hybrid plant.
#[derive(Debug, Clone)]
pub struct Plant {
    p: PlantParams,
    s: Sagittal,
    legs: [LegPhase; 2],
    input: [LegInput; 2],
    /// Actual rest-length offsets (the actuator slews toward the command).
    offset_m: [f64; 2],
    t_s: f64,
    wobble: [Wobble; 3], // lateral, roll, yaw
    fallen: bool,
    falls: u64,
}

const G: f64 = quadstate_messages::GRAVITY_MPS2;

impl Plant {
    /// A plant at rest, standing on both leg pairs (static equilibrium), at x = 0.
    pub fn standing(p: PlantParams, seed: u64) -> Self {
        let k_total = 4.0 * p.leg_stiffness_npm;
        let z = p.leg_free_length_m - p.mass_kg * G / k_total;
        let mut plant = Self::in_flight(p, seed, z, 0.0, 0.0, 0.0);
        let d = p.hip_separation_m / 2.0;
        plant.legs = [
            LegPhase::Stance { foot_x_m: -d },
            LegPhase::Stance { foot_x_m: d },
        ];
        plant
    }

    /// A plant in flight at height `z_m`, forward speed `vx_mps`, pitch and pitch rate.
    pub fn in_flight(p: PlantParams, seed: u64, z_m: f64, vx_mps: f64, theta: f64, w: f64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x9e37_79b9_7f4a_7c15);
        let wobble = [
            Wobble::new(&mut rng, p.lateral_amplitude_m),
            Wobble::new(&mut rng, p.roll_amplitude_rad),
            Wobble::new(&mut rng, p.yaw_amplitude_rad),
        ];
        Self {
            p,
            s: Sagittal {
                x: 0.0,
                z: z_m,
                theta,
                vx: vx_mps,
                vz: 0.0,
                w,
            },
            legs: [LegPhase::Flight {
                angle_body_rad: 0.0,
            }; 2],
            input: [LegInput::default(); 2],
            offset_m: [0.0; 2],
            t_s: 0.0,
            wobble,
            fallen: false,
            falls: 0,
        }
    }

    pub fn params(&self) -> &PlantParams {
        &self.p
    }

    pub fn time_s(&self) -> f64 {
        self.t_s
    }

    pub fn set_input(&mut self, input: [LegInput; 2]) {
        self.input = input;
    }

    /// Falls (the body reaching the floor) since start.
    pub fn falls(&self) -> u64 {
        self.falls
    }

    pub fn contact(&self) -> [bool; 2] {
        [
            matches!(self.legs[0], LegPhase::Stance { .. }),
            matches!(self.legs[1], LegPhase::Stance { .. }),
        ]
    }

    fn hip(&self, s: &Sagittal, i: usize) -> (f64, f64) {
        let d = self.p.hip_separation_m / 2.0 * if i == 0 { -1.0 } else { 1.0 };
        (s.x + d * s.theta.cos(), s.z - d * s.theta.sin())
    }

    fn hip_vel(&self, s: &Sagittal, i: usize) -> (f64, f64) {
        let (hx, hz) = self.hip(s, i);
        let (rx, rz) = (hx - s.x, hz - s.z);
        // v + ω ŷ × r = v + ω (r_z, −r_x)
        (s.vx + s.w * rz, s.vz - s.w * rx)
    }

    fn rest_length(&self, i: usize) -> f64 {
        self.p.leg_free_length_m + self.offset_m[i]
    }

    fn eval_leg(&self, s: &Sagittal, i: usize) -> LegEval {
        let (hx, hz) = self.hip(s, i);
        let (vhx, vhz) = self.hip_vel(s, i);
        match self.legs[i] {
            LegPhase::Flight { angle_body_rad } => LegEval {
                length: self.rest_length(i),
                angle_world: angle_body_rad + s.theta,
                angle_world_rate: s.w
                    + (self.input[i].angle_target_body_rad - angle_body_rad)
                        / self.p.leg_servo_tau_s,
                ..Default::default()
            },
            LegPhase::Stance { foot_x_m } => {
                let (rx, rz) = (hx - foot_x_m, hz); // foot → hip
                let l = (rx * rx + rz * rz).sqrt().max(1e-6);
                let (ux, uz) = (rx / l, rz / l);
                let l_dot = ux * vhx + uz * vhz;
                let k = 2.0 * self.p.leg_stiffness_npm;
                let b = 2.0 * self.p.leg_damping_nspm;
                let spring = (k * (self.rest_length(i) - l) - b * l_dot).max(0.0);
                let tau = self.input[i].hip_torque_nm;
                let g_t = tau / l;
                let (tx, tz) = (uz, -ux);
                let fx = spring * ux + g_t * tx;
                let fz = spring * uz + g_t * tz;
                let (ax, az) = (hx - s.x, hz - s.z);
                // (a × F)_y = a_z F_x − a_x F_z, then the motor's reaction −τ.
                let torque = az * fx - ax * fz - tau;
                // angle of the hip→foot vector: (−sin φ, −cos φ) = −u
                // hip→foot = l·(−sin φ, −cos φ) = −l·u, so φ = atan2(u_x, u_z).
                let angle_world = ux.atan2(uz);
                // d/dt of atan2(ux, uz): (uz·u̇x − ux·u̇z); u̇ = (v_h − u l̇)/l
                let udx = (vhx - ux * l_dot) / l;
                let udz = (vhz - uz * l_dot) / l;
                let angle_world_rate = uz * udx - ux * udz;
                LegEval {
                    force_x: fx,
                    force_z: fz,
                    torque_y: torque,
                    length: l,
                    length_rate: l_dot,
                    angle_world,
                    angle_world_rate,
                }
            }
        }
    }

    /// Hips below the ground are held up by a stiff, damped floor (a fall).
    fn floor_force(&self, s: &Sagittal) -> (f64, f64, f64) {
        let mut f = (0.0, 0.0, 0.0);
        for i in 0..2 {
            let (hx, hz) = self.hip(s, i);
            if hz < 0.0 {
                let (vhx, vhz) = self.hip_vel(s, i);
                let fz = (-2.0e4 * hz - 400.0 * vhz).max(0.0);
                let fx = -0.8 * fz * vhx.signum().min(1.0) * (vhx.abs() / 0.05).min(1.0);
                let (ax, az) = (hx - s.x, hz - s.z);
                f.0 += fx;
                f.1 += fz;
                f.2 += az * fx - ax * fz;
            }
        }
        f
    }

    fn deriv(&self, s: &Sagittal) -> Sagittal {
        let mut fx = 0.0;
        let mut fz = -self.p.mass_kg * G;
        let mut ty = 0.0;
        for i in 0..2 {
            let e = self.eval_leg(s, i);
            fx += e.force_x;
            fz += e.force_z;
            ty += e.torque_y;
        }
        let fl = self.floor_force(s);
        fx += fl.0;
        fz += fl.1;
        ty += fl.2;
        Sagittal {
            x: s.vx,
            z: s.vz,
            theta: s.w,
            vx: fx / self.p.mass_kg,
            vz: fz / self.p.mass_kg,
            w: ty / self.p.inertia_kgm2,
        }
    }

    /// Advances by `dt_s`, in integration steps of at most `step_s`.
    pub fn advance(&mut self, dt_s: f64) {
        let n = (dt_s / self.p.step_s).ceil().max(1.0) as usize;
        let h = dt_s / n as f64;
        for _ in 0..n {
            self.step(h);
        }
    }

    fn rk4(&self, s: &Sagittal, h: f64) -> Sagittal {
        let k1 = self.deriv(s);
        let k2 = self.deriv(&s.add(&k1, h / 2.0));
        let k3 = self.deriv(&s.add(&k2, h / 2.0));
        let k4 = self.deriv(&s.add(&k3, h));
        let mut n = *s;
        n.x += h / 6.0 * (k1.x + 2.0 * k2.x + 2.0 * k3.x + k4.x);
        n.z += h / 6.0 * (k1.z + 2.0 * k2.z + 2.0 * k3.z + k4.z);
        n.theta += h / 6.0 * (k1.theta + 2.0 * k2.theta + 2.0 * k3.theta + k4.theta);
        n.vx += h / 6.0 * (k1.vx + 2.0 * k2.vx + 2.0 * k3.vx + k4.vx);
        n.vz += h / 6.0 * (k1.vz + 2.0 * k2.vz + 2.0 * k3.vz + k4.vz);
        n.w += h / 6.0 * (k1.w + 2.0 * k2.w + 2.0 * k3.w + k4.w);
        n
    }

    /// Height of a flight leg's foot above the ground at state `s`.
    fn flight_foot_z(&self, s: &Sagittal, i: usize, angle_body_rad: f64) -> f64 {
        let (_, hz) = self.hip(s, i);
        hz - self.rest_length(i) * (angle_body_rad + s.theta).cos()
    }

    fn step(&mut self, h: f64) {
        let before = self.s;
        let after = self.rk4(&before, h);
        // Touchdown is located inside the step (linear in the foot height) so that the spring
        // starts exactly at its rest length: no energy appears at impact.
        let mut first: Option<(f64, usize)> = None;
        for i in 0..2 {
            if let LegPhase::Flight { angle_body_rad } = self.legs[i] {
                let z0 = self.flight_foot_z(&before, i, angle_body_rad);
                let z1 = self.flight_foot_z(&after, i, angle_body_rad);
                let (_, vhz) = self.hip_vel(&after, i);
                if z1 <= 0.0 && vhz < 0.0 {
                    let alpha = if z0 > 0.0 { z0 / (z0 - z1) } else { 0.0 };
                    if first.is_none_or(|(a, _)| alpha < a) {
                        first = Some((alpha, i));
                    }
                }
            }
        }
        if let Some((alpha, i)) = first {
            let h1 = alpha * h;
            self.s = if h1 > 0.0 {
                self.rk4(&before, h1)
            } else {
                before
            };
            self.t_s += h1;
            self.servo_legs(h1);
            if let LegPhase::Flight { angle_body_rad } = self.legs[i] {
                let (hx, hz) = self.hip(&self.s, i);
                let l0 = self.rest_length(i);
                let phi = angle_body_rad + self.s.theta;
                // A foot swung into the ground touches where its arc meets the ground, at
                // rest length; otherwise along the leg's current direction.
                let phi = if hz < l0 * phi.cos() {
                    (hz / l0).clamp(-1.0, 1.0).acos().copysign(phi)
                } else {
                    phi
                };
                self.legs[i] = LegPhase::Stance {
                    foot_x_m: hx - l0 * phi.sin(),
                };
            }
            let rest = h - h1;
            if rest > 1e-12 {
                self.step(rest);
            }
            return;
        }
        self.s = after;
        self.t_s += h;
        self.servo_legs(h);
        for i in 0..2 {
            if let LegPhase::Stance { .. } = self.legs[i] {
                let e = self.eval_leg(&self.s, i);
                // The foot leaves once the leg is back at its rest length and extending (a
                // massless leg cannot pull; until then the damped force is clamped at zero).
                if e.length >= self.rest_length(i) && e.length_rate > 0.0 {
                    self.legs[i] = LegPhase::Flight {
                        angle_body_rad: e.angle_world - self.s.theta,
                    };
                }
            }
        }
        // Down = the body (a hip) is on the floor or the CoM is that low; counted per fall.
        let down =
            self.s.z < 0.12 || self.hip(&self.s, 0).1 < 0.02 || self.hip(&self.s, 1).1 < 0.02;
        if down && !self.fallen {
            self.falls += 1;
        }
        self.fallen = down;
    }

    /// Flight legs follow their angle target with a first-order lag; a leg whose foot is
    /// already below the ground (a retracted leg being swung) is not swung into it.
    fn servo_legs(&mut self, h: f64) {
        for i in 0..2 {
            let max_step = self.p.thrust_rate_mps * h;
            let want = self.input[i].rest_length_offset_m - self.offset_m[i];
            self.offset_m[i] += want.clamp(-max_step, max_step);
            if let LegPhase::Flight { angle_body_rad } = self.legs[i] {
                let target = self.input[i].angle_target_body_rad;
                let a = angle_body_rad
                    + (target - angle_body_rad) * (h / self.p.leg_servo_tau_s).min(1.0);
                self.legs[i] = LegPhase::Flight { angle_body_rad: a };
            }
        }
    }

    /// Mechanical energy (kinetic + gravitational + leg springs), J.
    pub fn energy_j(&self) -> f64 {
        let s = &self.s;
        let mut e = 0.5 * self.p.mass_kg * (s.vx * s.vx + s.vz * s.vz)
            + 0.5 * self.p.inertia_kgm2 * s.w * s.w
            + self.p.mass_kg * G * s.z;
        for i in 0..2 {
            if let LegPhase::Stance { .. } = self.legs[i] {
                let l = self.eval_leg(s, i).length;
                let dl = self.rest_length(i) - l;
                e += 0.5 * 2.0 * self.p.leg_stiffness_npm * dl * dl;
            }
        }
        e
    }

    /// The 3D truth at the current instant.
    pub fn truth(&self) -> Truth {
        let s = &self.s;
        let d = self.deriv(s);
        let t = self.t_s;
        let (y, vy, ay) = self.wobble[0].eval(t);
        let (roll, roll_d, _) = self.wobble[1].eval(t);
        let (yaw, yaw_d, _) = self.wobble[2].eval(t);
        let euler = Vector3::new(roll, s.theta, yaw);
        let rates = Vector3::new(roll_d, s.w, yaw_d);
        let mut foot = [[0.0; 2]; 2];
        let mut angle = [0.0; 2];
        let mut angle_rate = [0.0; 2];
        let mut length = [0.0; 2];
        let mut length_rate = [0.0; 2];
        for i in 0..2 {
            let e = self.eval_leg(s, i);
            let (hx, hz) = self.hip(s, i);
            angle[i] = e.angle_world - s.theta;
            angle_rate[i] = e.angle_world_rate - s.w;
            length[i] = e.length;
            length_rate[i] = e.length_rate;
            foot[i] = [
                hx - e.length * e.angle_world.sin(),
                hz - e.length * e.angle_world.cos(),
            ];
        }
        Truth {
            t_s: t,
            world_from_body: world_from_body_euler(roll, s.theta, yaw),
            pos_world_m: Vector3::new(s.x, y, s.z),
            vel_world_mps: Vector3::new(s.vx, vy, s.vz),
            acc_world_mps2: Vector3::new(d.vx, ay, d.vz),
            gyro_body_radps: body_rate_from_euler_rates(euler, rates),
            pitch_rad: s.theta,
            foot_world_m: foot,
            contact: self.contact(),
            leg_angle_body_rad: angle,
            leg_angle_rate_body_radps: angle_rate,
            leg_length_m: length,
            leg_length_rate_mps: length_rate,
            fallen: self.fallen,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn conservative() -> PlantParams {
        PlantParams {
            leg_damping_nspm: 0.0,
            ..PlantParams::default()
        }
    }

    #[test]
    fn energy_is_conserved_with_damping_and_actuation_off() {
        // Dropped with a pitch rate so both legs bounce at different times.
        let mut plant = Plant::in_flight(conservative(), 1, 0.40, 0.0, 0.02, 0.3);
        let e0 = plant.energy_j();
        let mut touchdowns = 0;
        let mut last = plant.contact();
        for _ in 0..1500 {
            plant.advance(0.001);
            let c = plant.contact();
            touchdowns += (0..2).filter(|&i| c[i] && !last[i]).count();
            last = c;
            let e = plant.energy_j();
            assert!((e - e0).abs() / e0 < 1e-4, "energy {e} vs {e0}");
            assert!(!plant.truth().fallen);
        }
        assert!(touchdowns >= 4, "only {touchdowns} touchdowns");
    }

    #[test]
    fn damping_only_ever_removes_energy() {
        let mut plant = Plant::in_flight(PlantParams::default(), 1, 0.40, 0.0, 0.01, 0.2);
        let e0 = plant.energy_j();
        let mut last = e0;
        for _ in 0..1500 {
            plant.advance(0.001);
            let e = plant.energy_j();
            assert!(e <= last + 1e-6 * e0, "energy rose from {last} to {e}");
            last = e;
        }
        assert!(last < 0.95 * e0);
    }

    #[test]
    fn a_leg_switches_to_stance_at_touchdown_and_to_flight_at_liftoff() {
        let mut plant = Plant::in_flight(conservative(), 1, 0.40, 0.0, 0.0, 0.0);
        assert_eq!(plant.contact(), [false, false]);
        let mut saw_stance = false;
        let mut saw_flight_after = false;
        for _ in 0..1000 {
            plant.advance(0.001);
            let c = plant.contact();
            let t = plant.truth();
            if c[0] {
                saw_stance = true;
                // In stance the foot is on the ground.
                assert!(t.foot_world_m[0][1].abs() < 1e-9);
            } else if saw_stance {
                saw_flight_after = true;
            }
        }
        assert!(saw_stance && saw_flight_after);
    }

    #[test]
    fn the_truth_acceleration_is_the_derivative_of_the_truth_velocity() {
        let mut plant = Plant::in_flight(PlantParams::default(), 3, 0.36, 0.5, 0.01, 0.2);
        for _ in 0..300 {
            plant.advance(0.001);
            let a = plant.truth();
            let mut p2 = plant.clone();
            p2.advance(1e-5);
            let b = p2.truth();
            let numeric = (b.vel_world_mps - a.vel_world_mps) / 1e-5;
            if a.contact == b.contact {
                assert!(
                    (numeric - a.acc_world_mps2).norm() < 0.05 * (1.0 + a.acc_world_mps2.norm()),
                    "{numeric} vs {}",
                    a.acc_world_mps2
                );
            }
        }
    }

    #[test]
    fn the_same_seed_gives_the_same_motion_to_the_bit() {
        let run = |seed| {
            let mut p = Plant::in_flight(PlantParams::default(), seed, 0.4, 0.2, 0.0, 0.0);
            for _ in 0..500 {
                p.advance(0.001);
            }
            p.truth()
        };
        assert_eq!(run(7), run(7));
        assert_ne!(run(7).pos_world_m.y, run(8).pos_world_m.y);
    }
}
