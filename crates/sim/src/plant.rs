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
//!
//! Beyond the thesis's ideal floor, each off by default (the ideal scenarios): ground that is
//! not flat ([`Terrain`]: a seeded undulation and level steps, flat for the first half metre
//! where the robot starts), a compliant ground (a spring-damper under a massless foot, so the
//! foot sinks by the force it carries), and Coulomb feet (a stance foot slides while the leg's
//! horizontal force exceeds μ times its vertical force; the sliding foot moves at the excess
//! force over `slip_damping_nspm`, a regularised friction that keeps the plant smooth).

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
    /// The ground under the feet.
    pub ground: Ground,
    /// With `ground = "compliant"`: its stiffness (N/m) and damping (N·s/m) under one leg
    /// pair's foot (the plant is planar: a pair is one leg).
    pub ground_stiffness_npm: f64,
    pub ground_damping_nspm: f64,
    /// Whether a stance foot can slide.
    pub feet: Feet,
    /// With `feet = "coulomb"`: the friction coefficient μ and the sliding foot's damping
    /// (its speed = the force beyond the cone / this), N·s/m.
    pub friction_coefficient: f64,
    pub slip_damping_nspm: f64,
    /// Amplitude of the seeded height undulation (its largest term), m.
    pub terrain_undulation_m: f64,
    /// Largest level step: each segment's level is uniform in ±this, m.
    pub terrain_step_m: f64,
    /// Length of one level segment, m.
    pub terrain_step_spacing_m: f64,
    /// A treadmill: the ground under the feet moves at −this along world x (a stance foot
    /// is carried back with it), m/s; 0 = a floor.
    pub belt_speed_mps: f64,
}

/// The ground's mechanics (`sim.plant.ground`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, serde::Serialize)]
pub enum Ground {
    /// A foot in stance stays on the surface.
    #[serde(rename = "rigid")]
    Rigid,
    /// A foot sinks into a spring-damper ground.
    #[serde(rename = "compliant")]
    Compliant,
}

/// The feet's grip (`sim.plant.feet`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, serde::Serialize)]
pub enum Feet {
    /// A stance foot never slides (the thesis's model, and the filter's).
    #[serde(rename = "sticking")]
    Sticking,
    /// Coulomb friction: a foot slides while the horizontal force leaves the cone.
    #[serde(rename = "coulomb")]
    Coulomb,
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
            ground: Ground::Rigid,
            ground_stiffness_npm: 1.0e5,
            ground_damping_nspm: 300.0,
            feet: Feet::Sticking,
            friction_coefficient: 0.8,
            slip_damping_nspm: 100.0,
            terrain_undulation_m: 0.0,
            terrain_step_m: 0.0,
            terrain_step_spacing_m: 1.5,
            belt_speed_mps: 0.0,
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
    Flight {
        angle_body_rad: f64,
    },
    Stance {
        foot_x_m: f64,
        /// The surface's height under the foot.
        ground_z_m: f64,
        /// How far the foot has sunk into a compliant ground (≥ 0).
        sink_m: f64,
        /// Where the stance began (carried with a treadmill's belt), for the slip count.
        touchdown_x_m: f64,
        /// The foot's own velocity (world x: belt and slide; z: the ground giving), from
        /// the last step's foot motion: the leg's length and angle rates are the hip's
        /// motion relative to it.
        foot_vel_mps: [f64; 2],
    },
}

/// A stance whose foot slid farther than this counts as a slip event, m.
const SLIP_EVENT_M: f64 = 0.001;

/// The ground's height along x: flat (0) where the robot starts, then a seeded undulation
/// plus level steps.
#[derive(Debug, Clone, PartialEq)]
pub struct Terrain {
    undulation: [(f64, f64, f64); 3], // amplitude, rad/m, phase
    /// Both amplitudes zero: the thesis's flat floor (and no trigonometry per step).
    flat: bool,
    step_spacing_m: f64,
    levels_m: Vec<f64>,
}

/// The terrain is flat for x below this, and blends in over the next metre, m.
const FLAT_START_M: f64 = 0.5;

impl Terrain {
    fn new(p: &PlantParams, seed: u64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x7e44_a1c3);
        let mut undulation = [(0.0, 0.0, 0.0); 3];
        for (i, u) in undulation.iter_mut().enumerate() {
            let wavelength_m = [3.0, 1.1, 0.45][i] * rng.gen_range(0.8..1.25);
            *u = (
                p.terrain_undulation_m / (i as f64 + 1.0),
                core::f64::consts::TAU / wavelength_m,
                rng.gen_range(0.0..core::f64::consts::TAU),
            );
        }
        // Enough segments for a few hundred metres of travel; beyond, the last level holds.
        let levels_m = (0..256)
            .map(|k| {
                if k == 0 || p.terrain_step_m <= 0.0 {
                    0.0
                } else {
                    rng.gen_range(-p.terrain_step_m..=p.terrain_step_m)
                }
            })
            .collect();
        Self {
            undulation,
            flat: p.terrain_undulation_m == 0.0 && p.terrain_step_m == 0.0,
            step_spacing_m: p.terrain_step_spacing_m.max(0.01),
            levels_m,
        }
    }

    /// The ground's height at `x_m`.
    pub fn height_m(&self, x_m: f64) -> f64 {
        if self.flat || x_m <= FLAT_START_M {
            return 0.0;
        }
        let blend = ((x_m - FLAT_START_M) / 1.0).min(1.0);
        let wave: f64 = self
            .undulation
            .iter()
            .map(|&(a, k, phase)| a * ((k * x_m + phase).sin() - phase.sin()))
            .sum();
        let segment = ((x_m - FLAT_START_M) / self.step_spacing_m) as usize;
        let level = self
            .levels_m
            .get(segment)
            .or(self.levels_m.last())
            .copied()
            .unwrap_or(0.0);
        blend * wave + level
    }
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
    terrain: Terrain,
    slip_events: u64,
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
            LegPhase::Stance {
                foot_x_m: -d,
                ground_z_m: 0.0,
                sink_m: 0.0,
                touchdown_x_m: -d,
                foot_vel_mps: [-p.belt_speed_mps, 0.0],
            },
            LegPhase::Stance {
                foot_x_m: d,
                ground_z_m: 0.0,
                sink_m: 0.0,
                touchdown_x_m: d,
                foot_vel_mps: [-p.belt_speed_mps, 0.0],
            },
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
            terrain: Terrain::new(&p, seed),
            slip_events: 0,
        }
    }

    /// The ground the plant stands on.
    pub fn terrain(&self) -> &Terrain {
        &self.terrain
    }

    /// Stances whose foot slid farther than 1 mm, since start.
    pub fn slip_events(&self) -> u64 {
        self.slip_events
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
            LegPhase::Stance {
                foot_x_m,
                ground_z_m,
                sink_m,
                foot_vel_mps,
                ..
            } => {
                let (rx, rz) = (hx - foot_x_m, hz - (ground_z_m - sink_m)); // foot → hip
                                                                            // The hip's velocity relative to the foot.
                let (vhx, vhz) = (vhx - foot_vel_mps[0], vhz - foot_vel_mps[1]);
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
            let below = hz - self.terrain.height_m(hx);
            if below < 0.0 {
                let (vhx, vhz) = self.hip_vel(s, i);
                let fz = (-2.0e4 * below - 400.0 * vhz).max(0.0);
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
        let (hx, hz) = self.hip(s, i);
        let phi = angle_body_rad + s.theta;
        let l0 = self.rest_length(i);
        hz - l0 * phi.cos() - self.terrain.height_m(hx - l0 * phi.sin())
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
            // The feet already down move over the part of the step before the touchdown too.
            if h1 > 0.0 {
                self.move_feet(h1);
            }
            if let LegPhase::Flight { angle_body_rad } = self.legs[i] {
                let (hx, hz) = self.hip(&self.s, i);
                let l0 = self.rest_length(i);
                let phi = angle_body_rad + self.s.theta;
                // A foot swung into the ground touches where its arc meets the ground, at
                // rest length; otherwise along the leg's current direction. (The ground's
                // height is taken where the leg's direction meets it.)
                let ground = self.terrain.height_m(hx - l0 * phi.sin());
                let above = hz - ground;
                let phi = if above < l0 * phi.cos() {
                    (above / l0).clamp(-1.0, 1.0).acos().copysign(phi)
                } else {
                    phi
                };
                let foot_x_m = hx - l0 * phi.sin();
                self.legs[i] = LegPhase::Stance {
                    foot_x_m,
                    // Where the foot is, which on a step's edge need not be where the leg's
                    // first direction met the ground.
                    ground_z_m: self.terrain.height_m(foot_x_m),
                    sink_m: 0.0,
                    touchdown_x_m: foot_x_m,
                    foot_vel_mps: [-self.p.belt_speed_mps, 0.0],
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
        self.move_feet(h);
        for i in 0..2 {
            if let LegPhase::Stance {
                foot_x_m,
                touchdown_x_m,
                ..
            } = self.legs[i]
            {
                let e = self.eval_leg(&self.s, i);
                // The foot leaves once the leg is back at its rest length and extending (a
                // massless leg cannot pull; until then the damped force is clamped at zero).
                if e.length >= self.rest_length(i) && e.length_rate > 0.0 {
                    if (foot_x_m - touchdown_x_m).abs() > SLIP_EVENT_M {
                        self.slip_events += 1;
                    }
                    self.legs[i] = LegPhase::Flight {
                        angle_body_rad: e.angle_world - self.s.theta,
                    };
                }
            }
        }
        // Down = the body (a hip) is on the floor or the CoM is that low (above the ground
        // under it); counted per fall.
        let ground_at = |x: f64| self.terrain.height_m(x);
        let (h0, h1) = (self.hip(&self.s, 0), self.hip(&self.s, 1));
        let down = self.s.z - ground_at(self.s.x) < 0.12
            || h0.1 - ground_at(h0.0) < 0.02
            || h1.1 - ground_at(h1.0) < 0.02;
        if down && !self.fallen {
            self.falls += 1;
        }
        self.fallen = down;
    }

    /// The stance feet's own motion over `h` (explicit: both are slow against the step): a
    /// compliant ground's sink follows the leg's vertical force, and a Coulomb foot slides
    /// while the leg's horizontal force leaves the friction cone.
    fn move_feet(&mut self, h: f64) {
        if self.p.ground == Ground::Rigid
            && self.p.feet == Feet::Sticking
            && self.p.belt_speed_mps == 0.0
        {
            return;
        }
        for i in 0..2 {
            let e = self.eval_leg(&self.s, i);
            if let LegPhase::Stance {
                foot_x_m,
                ground_z_m,
                sink_m,
                foot_vel_mps,
                touchdown_x_m,
            } = &mut self.legs[i]
            {
                let (x0, sink0) = (*foot_x_m, *sink_m);
                if self.p.ground == Ground::Compliant {
                    let k = self.p.ground_stiffness_npm;
                    let c = self.p.ground_damping_nspm;
                    // Implicit in the ground's own spring (stable for any stiffness and step).
                    *sink_m = ((*sink_m + h * e.force_z / c) / (1.0 + h * k / c)).max(0.0);
                }
                if self.p.belt_speed_mps != 0.0 {
                    // The belt carries the foot (a treadmill has no terrain to follow); a
                    // slip is a slide over the belt.
                    *foot_x_m -= self.p.belt_speed_mps * h;
                    *touchdown_x_m -= self.p.belt_speed_mps * h;
                }
                if self.p.feet == Feet::Coulomb {
                    let excess = e.force_x.abs() - self.p.friction_coefficient * e.force_z.max(0.0);
                    if excess > 0.0 {
                        // The ground cannot hold the leg's push: the foot gives way against it.
                        *foot_x_m -= e.force_x.signum() * excess / self.p.slip_damping_nspm * h;
                        *ground_z_m = self.terrain.height_m(*foot_x_m);
                    }
                }
                // Vertically the ground's giving only: a slide over a riser is a jump of the
                // surface under the foot, and along a slope a small part of the slide.
                *foot_vel_mps = [(*foot_x_m - x0) / h, -(*sink_m - sink0) / h];
            }
        }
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
    fn the_terrain_is_flat_where_the_robot_starts_and_within_its_amplitudes_beyond() {
        let p = PlantParams {
            terrain_undulation_m: 0.01,
            terrain_step_m: 0.02,
            ..PlantParams::default()
        };
        let t = Terrain::new(&p, 5);
        assert_eq!(t.height_m(-1.0), 0.0);
        assert_eq!(t.height_m(0.5), 0.0);
        let heights: Vec<f64> = (0..3000)
            .map(|k| t.height_m(0.5 + k as f64 * 0.01))
            .collect();
        // The undulation's three terms (a, a/2, a/3), each moved to start at zero, and a level.
        let bound = 2.0 * 0.01 * (1.0 + 0.5 + 1.0 / 3.0) + 0.02;
        assert!(heights.iter().all(|h| h.abs() <= bound));
        let spread = heights.iter().cloned().fold(f64::MIN, f64::max)
            - heights.iter().cloned().fold(f64::MAX, f64::min);
        assert!(spread > 0.02, "not flat: spread {spread}");
        assert_eq!(Terrain::new(&PlantParams::default(), 5).height_m(7.0), 0.0);
    }

    #[test]
    fn a_compliant_ground_gives_by_the_load_over_its_stiffness() {
        let p = PlantParams {
            ground: Ground::Compliant,
            lateral_amplitude_m: 0.0,
            roll_amplitude_rad: 0.0,
            yaw_amplitude_rad: 0.0,
            ..PlantParams::default()
        };
        let mut plant = Plant::standing(p, 1);
        let z_rigid = plant.truth().pos_world_m.z;
        for _ in 0..2000 {
            plant.advance(0.001);
        }
        let t = plant.truth();
        // Each pair carries half the weight; its foot sinks by that over the ground's
        // stiffness, and the body with it.
        let sink = p.mass_kg * G / 2.0 / p.ground_stiffness_npm;
        for foot in t.foot_world_m {
            assert!(
                (foot[1] + sink).abs() < 0.05 * sink,
                "foot at {} m, sink {sink}",
                foot[1]
            );
        }
        assert!((z_rigid - t.pos_world_m.z - sink).abs() < 0.1 * sink);
    }

    #[test]
    fn a_foot_pushed_beyond_its_friction_cone_slides_and_a_sticking_one_does_not() {
        let run = |feet: Feet| {
            let p = PlantParams {
                feet,
                friction_coefficient: 0.05,
                ..PlantParams::default()
            };
            let mut plant = Plant::standing(p, 1);
            // A hip torque tilts both legs: their horizontal force exceeds 0.05 of the load.
            plant.set_input(
                [LegInput {
                    hip_torque_nm: 3.0,
                    ..LegInput::default()
                }; 2],
            );
            let before = plant.truth().foot_world_m;
            let push = plant.eval_leg(&plant.s, 0).force_x;
            for _ in 0..100 {
                plant.advance(0.001);
            }
            let after = plant.truth().foot_world_m;
            (push, after[0][0] - before[0][0], after[1][0] - before[1][0])
        };
        let (push, back, front) = run(Feet::Coulomb);
        assert!(back.abs().max(front.abs()) > 0.005, "{back} {front}");
        // The ground cannot hold the leg's push: the foot gives way against it.
        assert!(
            push != 0.0 && back * push < 0.0,
            "push {push} N, slide {back} m"
        );
        let (_, back, front) = run(Feet::Sticking);
        assert!(back.abs().max(front.abs()) < 1e-9, "{back} {front}");
    }

    #[test]
    fn on_a_treadmill_a_stance_foot_moves_with_the_belt_and_the_leg_rates_are_over_it() {
        let p = PlantParams {
            belt_speed_mps: 0.3,
            ..PlantParams::default()
        };
        let mut plant = Plant::standing(p, 1);
        let x0 = plant.truth().foot_world_m;
        for _ in 0..100 {
            plant.advance(0.001);
        }
        let t = plant.truth();
        assert_eq!(t.contact, [true, true]);
        for i in 0..2 {
            let moved = t.foot_world_m[i][0] - x0[i][0];
            assert!(
                (moved + 0.03).abs() < 1e-6,
                "foot {i} moved {moved} m in 0.1 s"
            );
        }
        // The length and angle rates the sensors read are those of the hip over the moving
        // foot: the derivatives of the length and the angle.
        let mut later = plant.clone();
        later.advance(1e-5);
        let u = later.truth();
        for i in 0..2 {
            let dl = (u.leg_length_m[i] - t.leg_length_m[i]) / 1e-5;
            let da = (u.leg_angle_body_rad[i] - t.leg_angle_body_rad[i]) / 1e-5;
            assert!(
                (dl - t.leg_length_rate_mps[i]).abs() < 1e-3,
                "{dl} vs {}",
                t.leg_length_rate_mps[i]
            );
            assert!(
                (da - t.leg_angle_rate_body_radps[i]).abs() < 1e-2,
                "{da} vs {}",
                t.leg_angle_rate_body_radps[i]
            );
        }
    }

    #[test]
    fn on_a_giving_ground_the_leg_rates_are_the_derivatives_of_the_leg_readings() {
        let p = PlantParams {
            ground: Ground::Compliant,
            ..PlantParams::default()
        };
        let mut plant = Plant::in_flight(p, 1, 0.40, 0.3, 0.0, 0.5);
        let mut worst = 0.0f64;
        for _ in 0..600 {
            plant.advance(0.001);
            let t = plant.truth();
            let mut later = plant.clone();
            later.advance(1e-5);
            let u = later.truth();
            for i in 0..2 {
                if t.contact[i] && u.contact[i] {
                    let dl = (u.leg_length_m[i] - t.leg_length_m[i]) / 1e-5;
                    worst = worst.max((dl - t.leg_length_rate_mps[i]).abs());
                }
            }
        }
        assert!(worst < 0.02, "length rate off by {worst} m/s");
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
