//! The hopping controller, bounding or pronking (pure: no I/O, no clock of its own).
//!
//! `pattern` chooses the gait. Pronking (`"pronk"`): both pairs land, thrust and lift off
//! together, the same three loops acting on each. Two things keep the pairs together: in
//! flight the lower hip's leg is shortened by the hips' height difference, so both feet reach
//! the ground at once, and a pair stops thrusting at a much lower pitch rate
//! (`pronk_pitch_rate_limit_radps`), since a body that leaves the ground pitching lands on one
//! pair first.
//!
//! Event-driven bound (`"bound"`): the two leg pairs take turns. While one pair is in stance the other is
//! retracted (its thrust actuator shortens it) and swung to its touchdown angle; when the
//! stance pair lifts off, the other pair is extended ("armed") and lands. Three loops, after
//! Raibert:
//! - hopping height: the stance pair thrusts during decompression until its hip's predicted
//!   apex reaches a target (a brake above it), and that target is adapted once per stride
//!   (back-pair touchdown to the next) from the stride's CoM apex against `hop_height_m`;
//! - forward speed: the touchdown angle places the foot at `vx·T_s/2 + k_v·(vx − v_des)` with vx the speed over the ground (the world speed plus a treadmill's `belt_speed_mps`);
//! - pitch: the stance pair's hip torque is a PD on pitch and pitch rate.
//!
//! Feedback comes from the estimator's [`BodyFeedback`]; leg readings from the leg encoders.
//! Safe behaviour (stale or invalid estimate): both legs extended at rest length, hip torque
//! holding the legs under the hips — the robot settles standing.

use serde::Deserialize;

const GRAVITY_MPS2: f64 = 9.80665;

/// Pair `i`'s side along the body: −1 the back pair, +1 the front pair.
fn side_of(i: usize) -> f64 {
    if i == 1 {
        1.0
    } else {
        -1.0
    }
}

/// The gait's footfall pattern (`gait.controller.pattern`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, serde::Serialize)]
pub enum GaitPattern {
    /// The pairs take turns: back, then front.
    #[serde(rename = "bound")]
    Bound,
    /// Both pairs together.
    #[serde(rename = "pronk")]
    Pronk,
}

/// Controller gains and targets (config section `[gait]`).
#[derive(Debug, Clone, Copy, PartialEq, Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct GaitParams {
    /// Bounding or pronking.
    pub pattern: GaitPattern,
    /// Forward speed target, m/s.
    pub forward_speed_mps: f64,
    /// CoM apex height target, m.
    pub hop_height_m: f64,
    /// Seconds of standing (estimator alignment) before bounding starts.
    pub stand_time_s: f64,
    /// Foot-placement speed gain, s.
    pub speed_gain_s: f64,
    /// Integral gain of the speed loop (foot offset per m of accumulated position error), 1/s·s.
    pub speed_integral_gain: f64,
    /// Limit of the foot's touchdown offset from under the hip, m.
    pub foot_offset_max_m: f64,
    /// Apex-height integral gain (hip-apex target m per m of the stride's apex error).
    pub height_gain: f64,
    pub thrust_max_m: f64,
    /// Retraction of the waiting pair, m (negative offset).
    pub retract_m: f64,
    /// Differential thrust per rad of mean pitch (front pushes more when the nose is down), m/rad.
    pub pitch_thrust_gain_m_per_rad: f64,
    /// Time constant of the mean-pitch filter, s.
    pub pitch_mean_tau_s: f64,
    /// Stance pitch PD gains, N·m/rad and N·m·s/rad.
    pub pitch_kp_nm_per_rad: f64,
    pub pitch_kd_nms_per_rad: f64,
    /// The thrust stops this far below the hip-apex target (the spring's stored energy
    /// carries the hip the rest of the way), m.
    pub apex_lead_m: f64,
    /// A pair stops thrusting once the pitch rate it drives exceeds this, rad/s.
    pub pitch_rate_limit_radps: f64,
    /// The same limit in the pronk, where a pitch rate at lift-off only unsynchronises the
    /// next landing (0.08–0.15 rad/s all keep the pairs together), rad/s.
    pub pronk_pitch_rate_limit_radps: f64,
    /// Stance attitude servo on the instantaneous pitch and pitch rate, N·m/rad, N·m·s/rad.
    pub attitude_kp_nm_per_rad: f64,
    pub attitude_kd_nms_per_rad: f64,
    /// Thrust of the launch hop, m.
    pub launch_thrust_m: f64,
    /// Above the hip-apex target by more than `brake_band_m`, the stance pair shortens by
    /// `brake_m` while extending (removing energy), m.
    pub brake_band_m: f64,
    pub brake_m: f64,
    /// Stance hip torque per m/s of speed error, N·m·s/m.
    pub speed_torque_gain_nms_per_m: f64,
    /// The ground's own speed along world x, m/s: a treadmill's belt moves at −this (0 on a
    /// floor). Speeds are the body's over the ground: `forward_speed_mps` on a belt of the
    /// same speed keeps the body in place.
    pub belt_speed_mps: f64,
    /// Half the hip separation (d), m.
    pub hip_half_separation_m: f64,
    /// A pitch beyond this, or a CoM below `fall_height_m`, is a fall: the controller goes
    /// back to standing (and relaunches after `stand_time_s`), rad and m.
    pub fall_pitch_rad: f64,
    pub fall_height_m: f64,
    /// Hip torque limit, N·m.
    pub torque_limit_nm: f64,
    /// A bound interrupted by a lost estimate resumes if the estimate is back within this;
    /// after a longer loss the robot stands first (`stand_time_s`), s.
    pub resume_within_s: f64,
    /// Standing leg-angle PD gains (safe posture), N·m/rad and N·m·s/rad.
    pub stand_kp_nm_per_rad: f64,
    pub stand_kd_nms_per_rad: f64,
}

impl Default for GaitParams {
    fn default() -> Self {
        Self {
            pattern: GaitPattern::Bound,
            forward_speed_mps: 0.5,
            hop_height_m: 0.38,
            stand_time_s: 1.5,
            speed_gain_s: 0.0,
            speed_integral_gain: 0.0,
            foot_offset_max_m: 0.15,
            height_gain: 0.05,
            thrust_max_m: 0.05,
            retract_m: 0.07,
            pitch_thrust_gain_m_per_rad: 0.0,
            pitch_mean_tau_s: 0.4,
            pitch_kp_nm_per_rad: 0.0,
            pitch_kd_nms_per_rad: 10.0,
            apex_lead_m: 0.0,
            pitch_rate_limit_radps: 0.5,
            pronk_pitch_rate_limit_radps: 0.1,
            attitude_kp_nm_per_rad: 100.0,
            attitude_kd_nms_per_rad: 20.0,
            launch_thrust_m: 0.03,
            speed_torque_gain_nms_per_m: 80.0,
            belt_speed_mps: 0.0,
            brake_band_m: 0.02,
            brake_m: 0.04,
            hip_half_separation_m: 0.27,
            fall_pitch_rad: 0.6,
            fall_height_m: 0.2,
            torque_limit_nm: 80.0,
            resume_within_s: 0.05,
            stand_kp_nm_per_rad: 120.0,
            stand_kd_nms_per_rad: 6.0,
        }
    }
}

/// Body state the controller uses: the estimate's (offline, `--controller-feedback truth`
/// gives the truth's).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct BodyFeedback {
    pub pitch_rad: f64,
    pub pitch_rate_radps: f64,
    pub vel_x_mps: f64,
    pub height_m: f64,
    /// The CoM's vertical speed (world), m/s: the bound's thrust (the pronk reads the legs').
    pub vel_z_mps: f64,
}

/// One leg pair's encoder and contact readings.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct LegReading {
    pub contact: bool,
    pub angle_body_rad: f64,
    pub angle_rate_body_radps: f64,
    pub length_m: f64,
    pub length_rate_mps: f64,
}

/// One leg pair's actuator command.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct LegOutput {
    pub hip_torque_nm: f64,
    pub angle_target_body_rad: f64,
    pub rest_length_offset_m: f64,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mode {
    Stand,
    /// A hop on both pairs that gets the body airborne; in the bound the back pair lands
    /// first, in the pronk both.
    Launch,
    Bound,
    /// Both pairs hopping together.
    Pronk,
    Safe,
}

/// The controller's state.
#[derive(Debug, Clone)]
pub struct Controller {
    p: GaitParams,
    leg_free_length_m: f64,
    mode: Mode,
    stand_since_s: Option<f64>,
    /// When the estimate was lost while bounding (cleared once it is back).
    interrupted_at_s: Option<f64>,
    /// Leg pair allowed to land next.
    armed: usize,
    was_contact: [bool; 2],
    hip_apex_target_m: f64,
    apex_m: f64,
    stance_start_s: [f64; 2],
    stance_duration_s: f64,
    pitch_mean_rad: f64,
    pitch_rate_mean_radps: f64,
    speed_error_integral_m: f64,
    last_t_s: f64,
    pub strides: u64,
    pub falls: u64,
}

impl Controller {
    pub fn new(p: GaitParams, leg_free_length_m: f64) -> Self {
        Self {
            p,
            leg_free_length_m,
            mode: Mode::Stand,
            stand_since_s: None,
            interrupted_at_s: None,
            armed: 0,
            was_contact: [true, true],
            hip_apex_target_m: leg_free_length_m - 0.01,
            apex_m: 0.0,
            stance_start_s: [0.0; 2],
            stance_duration_s: 0.11,
            pitch_mean_rad: 0.0,
            pitch_rate_mean_radps: 0.0,
            speed_error_integral_m: 0.0,
            last_t_s: 0.0,
            strides: 0,
            falls: 0,
        }
    }

    /// The hips' current apex target (the height loop's output), m.
    pub fn hip_apex_target_m(&self) -> f64 {
        self.hip_apex_target_m
    }

    pub fn mode(&self) -> Mode {
        self.mode
    }

    /// One control cycle at time `t_s`. `feedback` is `None` when the estimate is stale or
    /// invalid: the controller then goes to its safe behaviour.
    pub fn step(
        &mut self,
        t_s: f64,
        feedback: Option<&BodyFeedback>,
        legs: &[LegReading; 2],
    ) -> [LegOutput; 2] {
        let Some(fb) = feedback else {
            if matches!(self.mode, Mode::Bound | Mode::Pronk | Mode::Launch) {
                self.interrupted_at_s = Some(t_s);
            }
            if self.interrupted_at_s.is_some() {
                // Moving when the estimate went: standing starts over once the robot has
                // settled. Standing still, a lost estimate does not restart the wait.
                self.stand_since_s = None;
            }
            self.mode = Mode::Safe;
            return self.stand(legs, None);
        };
        if self.mode == Mode::Safe {
            if let Some(at) = self.interrupted_at_s.take() {
                // A short loss mid-bound (a late estimate on a busy machine): the legs took
                // the safe posture meanwhile; the bound goes on. A long one: stand first.
                if t_s - at <= self.p.resume_within_s {
                    self.mode = self.hopping_mode();
                    self.last_t_s = t_s;
                    return self.hop(t_s, fb, legs);
                }
            }
        }
        match self.mode {
            Mode::Safe | Mode::Stand => {
                let since = *self.stand_since_s.get_or_insert(t_s);
                let both_down = legs[0].contact && legs[1].contact;
                self.mode = Mode::Stand;
                if both_down && t_s - since >= self.p.stand_time_s {
                    self.mode = Mode::Launch;
                    self.armed = 0; // the back pair pushes off first
                    self.was_contact = [true, true];
                    self.apex_m = fb.height_m;
                    self.last_t_s = t_s;
                    self.pitch_mean_rad = fb.pitch_rad;
                }
                if self.mode == Mode::Stand {
                    return self.stand(legs, Some(fb));
                }
                self.launch(fb, legs)
            }
            Mode::Launch => self.launch(fb, legs),
            Mode::Bound | Mode::Pronk => self.hop(t_s, fb, legs),
        }
    }

    /// The mode of the gait `pattern` chooses.
    fn hopping_mode(&self) -> Mode {
        match self.p.pattern {
            GaitPattern::Bound => Mode::Bound,
            GaitPattern::Pronk => Mode::Pronk,
        }
    }

    /// Whether pair `i` may land and thrust now: its turn in the bound, always in the pronk.
    fn is_armed(&self, i: usize) -> bool {
        self.p.pattern == GaitPattern::Pronk || i == self.armed
    }

    fn stand(&self, legs: &[LegReading; 2], fb: Option<&BodyFeedback>) -> [LegOutput; 2] {
        let (pitch, rate) = fb.map_or((0.0, 0.0), |f| (f.pitch_rad, f.pitch_rate_radps));
        let mut out = [LegOutput::default(); 2];
        for (o, l) in out.iter_mut().zip(legs) {
            // Keep each leg under its hip in the world: world angle = body angle + pitch.
            let world = l.angle_body_rad + pitch;
            let world_rate = l.angle_rate_body_radps + rate;
            o.hip_torque_nm = if l.contact {
                self.limit(
                    -self.p.stand_kp_nm_per_rad * world - self.p.stand_kd_nms_per_rad * world_rate,
                )
            } else {
                0.0
            };
            o.angle_target_body_rad = -pitch;
        }
        out
    }

    fn launch(&mut self, fb: &BodyFeedback, legs: &[LegReading; 2]) -> [LegOutput; 2] {
        let mut out = self.stand(legs, Some(fb));
        if !legs[0].contact && !legs[1].contact {
            // Airborne: in the bound the back pair lands first and the front retracts; in
            // the pronk both land.
            self.mode = self.hopping_mode();
            self.armed = 0;
            self.was_contact = [false, false];
            self.apex_m = fb.height_m;
            if !self.is_armed(1) {
                out[1].rest_length_offset_m = -self.p.retract_m;
            }
            return out;
        }
        for (o, l) in out.iter_mut().zip(legs) {
            o.rest_length_offset_m = if l.contact {
                self.p.launch_thrust_m
            } else {
                0.0
            };
        }
        out
    }

    fn limit(&self, tau: f64) -> f64 {
        tau.clamp(-self.p.torque_limit_nm, self.p.torque_limit_nm)
    }

    fn hop(&mut self, t_s: f64, fb: &BodyFeedback, legs: &[LegReading; 2]) -> [LegOutput; 2] {
        if fb.pitch_rad.abs() > self.p.fall_pitch_rad || fb.height_m < self.p.fall_height_m {
            // A fall: stand up again, then relaunch.
            self.falls += 1;
            self.mode = Mode::Stand;
            self.stand_since_s = None;
            return self.stand(legs, Some(fb));
        }
        self.apex_m = self.apex_m.max(fb.height_m);
        let dt = (t_s - self.last_t_s).clamp(0.0, 0.05);
        self.last_t_s = t_s;
        let alpha = (dt / self.p.pitch_mean_tau_s).min(1.0);
        self.pitch_mean_rad += (fb.pitch_rad - self.pitch_mean_rad) * alpha;
        self.pitch_rate_mean_radps += (fb.pitch_rate_radps - self.pitch_rate_mean_radps) * alpha;
        for i in 0..2 {
            let c = legs[i].contact;
            if c && !self.was_contact[i] {
                self.stance_start_s[i] = t_s;
                if i == 0 {
                    // A back-pair touchdown ends a stride. Outer height loop: move the hips'
                    // apex target by the stride's CoM apex error. (Per stride, not per
                    // touchdown: the pairs often land a few ms apart, and the "apex" between
                    // two such touchdowns is just the landing height.)
                    let err = self.p.hop_height_m - self.apex_m;
                    self.hip_apex_target_m = (self.hip_apex_target_m + self.p.height_gain * err)
                        .clamp(self.leg_free_length_m - 0.1, self.leg_free_length_m + 0.15);
                    self.apex_m = fb.height_m;
                }
            }
            if !c && self.was_contact[i] {
                // Lift-off: the other pair lands next.
                let d = t_s - self.stance_start_s[i];
                if d > 0.02 && d < 0.5 {
                    self.stance_duration_s = 0.8 * self.stance_duration_s + 0.2 * d;
                }
                self.armed = 1 - i;
                if i == 1 {
                    self.strides += 1;
                }
            }
            self.was_contact[i] = c;
        }
        let l0 = self.leg_free_length_m;
        // Over the ground, which on a treadmill moves at −belt.
        let speed_over_ground = fb.vel_x_mps + self.p.belt_speed_mps;
        let speed_err = speed_over_ground - self.p.forward_speed_mps;
        self.speed_error_integral_m =
            (self.speed_error_integral_m + speed_err * dt).clamp(-2.0, 2.0);
        let x_foot = speed_over_ground * self.stance_duration_s / 2.0
            + self.p.speed_gain_s * speed_err
            + self.p.speed_integral_gain * self.speed_error_integral_m;
        let x_foot = x_foot.clamp(-self.p.foot_offset_max_m, self.p.foot_offset_max_m);
        // Touchdown angle: the foot lands `x_foot` ahead of its hip.
        let touchdown_world = -(x_foot / l0).clamp(-0.9, 0.9).asin();
        let mut out = [LegOutput::default(); 2];
        for i in 0..2 {
            let l = &legs[i];
            let o = &mut out[i];
            if l.contact {
                let decompressing = l.length_rate_mps > 0.0;
                o.rest_length_offset_m = if !self.is_armed(i) {
                    // Not this pair's turn (the other has landed, or this one touched down
                    // while retracted): stay short and get out of the way.
                    -self.p.retract_m
                } else if decompressing {
                    // Thrust until this hip's predicted apex reaches its target (a per-hip
                    // hopping-height loop); the front hip aims higher when the nose is down.
                    let side = side_of(i);
                    let d = side * self.p.hip_half_separation_m;
                    let (s_th, c_th) = fb.pitch_rad.sin_cos();
                    let z_hip = fb.height_m - d * s_th;
                    let vz_hip = match self.p.pattern {
                        GaitPattern::Bound => fb.vel_z_mps - d * c_th * fb.pitch_rate_radps,
                        // The hip's rise over its planted foot, from the stance leg's own
                        // kinematics: the ADIS16354's accelerometer clips at 1.7 g at the
                        // pronk's landings, and the estimate's vertical speed is then off by
                        // tens of mm/s (up to 0.1 m/s) just when the thrust decides. The
                        // pronk, which must stay level, fell over on it. (The bound with the
                        // leg's speed: docs/decisions.md, "The bound's thrust", not kept.)
                        GaitPattern::Pronk => {
                            let world_rad = l.angle_body_rad + fb.pitch_rad;
                            let world_rate = l.angle_rate_body_radps + fb.pitch_rate_radps;
                            l.length_rate_mps * world_rad.cos()
                                - l.length_m * world_rad.sin() * world_rate
                        }
                    };
                    let apex = z_hip + vz_hip.max(0.0).powi(2) / (2.0 * GRAVITY_MPS2);
                    let target = self.hip_apex_target_m
                        + side * self.p.pitch_thrust_gain_m_per_rad * self.pitch_mean_rad;
                    // The back pair drives the nose down (positive rate), the front pair up:
                    // no thrust once that rate is already at its limit.
                    let rate_limit = match self.p.pattern {
                        GaitPattern::Bound => self.p.pitch_rate_limit_radps,
                        GaitPattern::Pronk => self.p.pronk_pitch_rate_limit_radps,
                    };
                    let rate_ok = side * fb.pitch_rate_radps > -rate_limit;
                    if rate_ok && apex + self.p.apex_lead_m < target {
                        self.p.thrust_max_m
                    } else if apex > target + self.p.brake_band_m {
                        // Too much energy: shortening under load takes it out.
                        -self.p.brake_m
                    } else {
                        0.0
                    }
                } else {
                    0.0
                };
                // The bound's pitch oscillation is left alone; the stance hip torque acts on
                // its stride-averaged drift (mean pitch and mean pitch rate).
                o.hip_torque_nm = self.limit(
                    self.p.pitch_kp_nm_per_rad * self.pitch_mean_rad
                        + self.p.pitch_kd_nms_per_rad * self.pitch_rate_mean_radps
                        + self.p.attitude_kp_nm_per_rad * fb.pitch_rad
                        + self.p.attitude_kd_nms_per_rad * fb.pitch_rate_radps
                        // The hip torque's ground reaction pushes the body along: use it
                        // for speed too (positive torque pushes forward).
                        - self.p.speed_torque_gain_nms_per_m * speed_err,
                );
                o.angle_target_body_rad = l.angle_body_rad;
            } else {
                o.rest_length_offset_m = if self.p.pattern == GaitPattern::Pronk {
                    // Both feet reach the ground together: the lower hip's leg is shorter by
                    // the hips' height difference.
                    let lower_by_m =
                        2.0 * side_of(i) * self.p.hip_half_separation_m * fb.pitch_rad.sin();
                    -lower_by_m.clamp(0.0, self.p.retract_m)
                } else if self.is_armed(i) {
                    0.0
                } else {
                    -self.p.retract_m
                };
                o.angle_target_body_rad = touchdown_world - fb.pitch_rad;
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use quadstate_sim::{LegInput, Plant, PlantParams};

    struct Run {
        fell_at_s: Option<f64>,
        strides: u64,
        mean_speed_mps: f64,
        mean_apex_m: f64,
        single_stance_fraction: f64,
        /// Of all touchdowns, the fraction made by the other pair than the one before.
        alternation: f64,
        flight_fraction: f64,
        double_stance_fraction: f64,
    }

    /// The truth as the controller's feedback, and the leg readings.
    fn feedback_and_legs(t: &quadstate_sim::plant::Truth) -> (BodyFeedback, [LegReading; 2]) {
        let fb = BodyFeedback {
            pitch_rad: t.pitch_rad,
            pitch_rate_radps: t.gyro_body_radps.y,
            vel_x_mps: t.vel_world_mps.x,
            height_m: t.pos_world_m.z,
            vel_z_mps: t.vel_world_mps.z,
        };
        let legs = [0, 1].map(|i| LegReading {
            contact: t.contact[i],
            angle_body_rad: t.leg_angle_body_rad[i],
            angle_rate_body_radps: t.leg_angle_rate_body_radps[i],
            length_m: t.leg_length_m[i],
            length_rate_mps: t.leg_length_rate_mps[i],
        });
        (fb, legs)
    }

    fn leg_input(o: LegOutput) -> LegInput {
        LegInput {
            hip_torque_nm: o.hip_torque_nm,
            angle_target_body_rad: o.angle_target_body_rad,
            rest_length_offset_m: o.rest_length_offset_m,
        }
    }

    /// Closed loop on the plant with the truth as feedback (the estimator is tested elsewhere).
    fn run(seconds: f64) -> Run {
        run_with(GaitParams::default(), seconds)
    }

    fn run_with(gp: GaitParams, seconds: f64) -> Run {
        let pp = PlantParams::default();
        let mut plant = Plant::standing(pp, 1);
        let mut c = Controller::new(gp, pp.leg_free_length_m);
        let (mut n, mut speed, mut single, mut flight, mut double) = (0.0, 0.0, 0.0, 0.0, 0.0);
        let (mut touchdowns, mut alternating, mut last_pair) = (0u32, 0u32, None::<usize>);
        let mut was = [true, true];
        let (mut apex_sum, mut apexes, mut apex, mut apex_open) = (0.0f64, 0.0f64, 0.0f64, false);
        let steps = (seconds * 1000.0) as usize;
        for k in 0..steps {
            let t = plant.truth();
            if t.fallen {
                return Run {
                    fell_at_s: Some(t.t_s),
                    strides: c.strides,
                    mean_speed_mps: 0.0,
                    mean_apex_m: 0.0,
                    single_stance_fraction: 0.0,
                    alternation: 0.0,
                    flight_fraction: 0.0,
                    double_stance_fraction: 0.0,
                };
            }
            let (fb, legs) = feedback_and_legs(&t);
            let out = c.step(t.t_s, Some(&fb), &legs);
            plant.set_input(out.map(leg_input));
            plant.advance(0.001);
            if k > 5000 {
                n += 1.0;
                speed += t.vel_world_mps.x;
                single += f64::from(u8::from(t.contact[0] ^ t.contact[1]));
                flight += f64::from(u8::from(!t.contact[0] && !t.contact[1]));
                double += f64::from(u8::from(t.contact[0] && t.contact[1]));
                for i in 0..2 {
                    if t.contact[i] && !was[i] {
                        touchdowns += 1;
                        if last_pair.is_some_and(|p| p != i) {
                            alternating += 1;
                        }
                        last_pair = Some(i);
                    }
                }
                // The stride's apex: the highest CoM from one back-pair touchdown to the next.
                apex = apex.max(t.pos_world_m.z);
                if t.contact[0] && !was[0] {
                    if apex_open {
                        apex_sum += apex;
                        apexes += 1.0;
                    }
                    apex_open = true;
                    apex = 0.0;
                }
            }
            was = t.contact;
        }
        Run {
            fell_at_s: None,
            strides: c.strides,
            mean_speed_mps: speed / n,
            mean_apex_m: apex_sum / apexes.max(1.0),
            single_stance_fraction: single / n,
            alternation: f64::from(alternating) / f64::from(touchdowns.max(2) - 1),
            flight_fraction: flight / n,
            double_stance_fraction: double / n,
        }
    }

    #[test]
    fn the_controller_keeps_the_plant_bounding_for_thirty_seconds() {
        let r = run(30.0);
        assert_eq!(r.fell_at_s, None);
        // Bounding: the pairs take turns landing, with flight phases, at about 2 Hz.
        assert!(r.strides > 50, "strides {}", r.strides);
        // Mostly the other pair lands next (measured ≈ 0.95; the rest are re-bounces).
        assert!(r.alternation > 0.6, "alternation {}", r.alternation);
        assert!(
            r.single_stance_fraction > 0.2,
            "single stance {}",
            r.single_stance_fraction
        );
        assert!(r.flight_fraction > 0.1, "flight {}", r.flight_fraction);
        assert_regulated(&r, &GaitParams::default());
    }

    /// Forward speed regulated (the mean speed near its target) and hopping height regulated
    /// (the strides' mean apex at its target).
    fn assert_regulated(r: &Run, gp: &GaitParams) {
        assert!(
            (r.mean_speed_mps - gp.forward_speed_mps).abs() < 0.2,
            "speed {}",
            r.mean_speed_mps
        );
        assert!(
            (r.mean_apex_m - gp.hop_height_m).abs() < 0.01,
            "apex {}",
            r.mean_apex_m
        );
    }

    #[test]
    fn the_controller_keeps_the_plant_pronking_for_thirty_seconds() {
        let gp = GaitParams {
            pattern: GaitPattern::Pronk,
            ..GaitParams::default()
        };
        let r = run_with(gp, 30.0);
        assert_eq!(r.fell_at_s, None);
        assert!(r.strides > 50, "strides {}", r.strides);
        // Pronking: the pairs are in stance together, with flight phases between (measured:
        // double stance 0.271 of the time, single 0.011; the bound's single stance is > 0.2).
        assert!(
            r.double_stance_fraction > 10.0 * r.single_stance_fraction,
            "double stance {} single {}",
            r.double_stance_fraction,
            r.single_stance_fraction
        );
        assert!(r.flight_fraction > 0.1, "flight {}", r.flight_fraction);
        assert_regulated(&r, &gp);
    }

    /// The armed back pair in stance, decompressing, its hip 2 cm below the apex target:
    /// the thrust offset it is given when the estimate's vertical speed is `vel_z_mps` and the
    /// leg's own reading says the hip rises at 0.1 m/s.
    fn thrust_at(pattern: GaitPattern, vel_z_mps: f64) -> f64 {
        let mut c = Controller::new(
            GaitParams {
                pattern,
                ..GaitParams::default()
            },
            0.33,
        );
        c.mode = c.hopping_mode();
        c.armed = 0;
        c.was_contact = [true, false];
        let fb = BodyFeedback {
            height_m: c.hip_apex_target_m() - 0.02,
            vel_z_mps,
            ..BodyFeedback::default()
        };
        let stance = LegReading {
            contact: true,
            length_m: 0.31,
            length_rate_mps: 0.1,
            ..LegReading::default()
        };
        let out = c.step(0.0, Some(&fb), &[stance, LegReading::default()]);
        out[0].rest_length_offset_m
    }

    #[test]
    fn the_bound_thrusts_on_the_estimates_vertical_speed_and_the_pronk_on_the_legs() {
        let gp = GaitParams::default();
        // Still: thrust. Rising at 1 m/s (apex 5 cm higher): a brake. The bound believes
        // the estimate.
        assert_eq!(thrust_at(GaitPattern::Bound, 0.0), gp.thrust_max_m);
        assert_eq!(thrust_at(GaitPattern::Bound, 1.0), -gp.brake_m);
        // The pronk reads the leg's 0.1 m/s whatever the estimate says: thrust both times.
        assert_eq!(thrust_at(GaitPattern::Pronk, 0.0), gp.thrust_max_m);
        assert_eq!(thrust_at(GaitPattern::Pronk, 1.0), gp.thrust_max_m);
    }

    #[test]
    fn the_stride_apex_follows_the_hop_height_target() {
        // Two targets 4 cm apart: each is met within 1 cm (measured: 0.367 and 0.399 m), and
        // the bound goes on at both.
        for hop_height_m in [0.36, 0.40] {
            let r = run_with(
                GaitParams {
                    hop_height_m,
                    ..GaitParams::default()
                },
                30.0,
            );
            assert_eq!(r.fell_at_s, None, "target {hop_height_m}");
            assert!(
                r.strides > 50,
                "target {hop_height_m}: strides {}",
                r.strides
            );
            assert!(
                (r.mean_apex_m - hop_height_m).abs() < 0.01,
                "target {hop_height_m}: apex {}",
                r.mean_apex_m
            );
        }
    }

    /// Bounds on the plant for `seconds`, the estimate lost from `loss_at_s` for `loss_s`;
    /// returns the controller's mode each cycle.
    fn modes_with_a_loss(seconds: f64, loss_at_s: f64, loss_s: f64) -> Vec<(f64, Mode)> {
        let pp = PlantParams::default();
        let mut plant = Plant::standing(pp, 1);
        let mut c = Controller::new(GaitParams::default(), pp.leg_free_length_m);
        let mut modes = Vec::new();
        for _ in 0..(seconds * 1000.0) as usize {
            let t = plant.truth();
            let (fb, legs) = feedback_and_legs(&t);
            let lost = t.t_s >= loss_at_s && t.t_s < loss_at_s + loss_s;
            let out = c.step(t.t_s, (!lost).then_some(&fb), &legs);
            modes.push((t.t_s, c.mode()));
            plant.set_input(out.map(leg_input));
            plant.advance(0.001);
        }
        modes
    }

    #[test]
    fn a_short_loss_of_the_estimate_mid_bound_is_safe_meanwhile_and_the_bound_resumes() {
        let modes = modes_with_a_loss(8.0, 5.0, 0.01);
        let at = |t: f64| modes.iter().find(|(s, _)| *s >= t).map(|m| m.1);
        assert_eq!(at(4.99), Some(Mode::Bound));
        assert_eq!(at(5.005), Some(Mode::Safe));
        assert_eq!(at(5.02), Some(Mode::Bound));
        assert!(modes
            .iter()
            .filter(|(s, _)| *s > 5.02)
            .all(|m| m.1 == Mode::Bound));
    }

    #[test]
    fn a_long_loss_mid_bound_stands_first_and_a_blip_while_standing_keeps_the_wait() {
        // 0.2 s without an estimate while bounding: the robot stands before relaunching.
        let modes = modes_with_a_loss(6.0, 4.0, 0.2);
        let at = |t: f64| modes.iter().find(|(s, _)| *s >= t).map(|m| m.1);
        assert_eq!(at(4.1), Some(Mode::Safe));
        assert_eq!(at(4.25), Some(Mode::Stand));
        // A 5 ms loss at 1 s, while standing before the launch at `stand_time_s` = 1.5 s:
        // the launch is not delayed.
        let modes = modes_with_a_loss(2.0, 1.0, 0.005);
        let launch = modes.iter().find(|m| m.1 == Mode::Launch).map(|m| m.0);
        assert!(launch.is_some_and(|t| (t - 1.5).abs() < 0.01), "{launch:?}");
    }

    #[test]
    fn without_feedback_the_controller_goes_safe_and_holds_the_legs_under_the_hips() {
        let mut c = Controller::new(GaitParams::default(), 0.33);
        let legs = [LegReading {
            contact: true,
            angle_body_rad: 0.1,
            ..Default::default()
        }; 2];
        let out = c.step(0.0, None, &legs);
        assert_eq!(c.mode(), Mode::Safe);
        for o in out {
            assert_eq!(o.rest_length_offset_m, 0.0);
            // The leg is behind the hip (positive angle): the torque pulls it forward.
            assert!(o.hip_torque_nm < 0.0);
        }
    }
}
