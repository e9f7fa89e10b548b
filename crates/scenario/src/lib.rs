//! Named scenarios run without processes: the same plant, sensor models, motion-capture
//! pipeline, estimator and gait controller as the live set, stepped in one thread on simulated
//! time (1 ms), so a scenario with a seed is reproducible to the bit and fast.
//!
//! Contract: [`run`] calls `on_step` once per millisecond with every sample of that step
//! (truth, IMU, any delivered motion-capture sample, legs, the estimate); it allocates only
//! for the motion-capture latency queue. The gait controller sees the estimate of the
//! previous step (as the live controller reads the newest estimate on its own tick).
//!
//! # Example
//!
//! Four simulated seconds of the bounding scenario (the robot stands while the estimator
//! aligns, then bounds), checking the estimate against the simulator's truth as it goes:
//!
//! ```
//! use std::path::Path;
//! use quadstate_config::Config;
//! use quadstate_scenario::{run, Scenario};
//!
//! // Defaults for everything but the required keys.
//! let text = "[bus]\nnamespace = \"doc\"\n[estimator]\ncore = 0\n";
//! let base = Config::parse(text, Path::new("doc.toml"))?;
//! let scenario = Scenario::from_name("bound-60s").ok_or("no such scenario")?;
//! let config = scenario.configure(&base);
//!
//! let (mut valid, mut mocap, mut worst_m) = (0u32, 0u32, 0.0f64);
//! let summary = run(scenario, &config, 4.0, |step| {
//!     mocap += u32::from(step.mocap.is_some());
//!     if let Some(e) = step.estimate.filter(|e| e.is_valid()) {
//!         valid += 1;
//!         let (p, truth) = (e.pos_world_m, step.truth.pos_world_m);
//!         let err = (0..3).map(|i| (p[i] - truth[i]).powi(2)).sum::<f64>().sqrt();
//!         worst_m = worst_m.max(err);
//!     }
//! });
//! assert_eq!(summary.steps, 4000); // one call per simulated millisecond
//! assert!(summary.strides > 0 && summary.falls == 0, "{summary:?}");
//! assert!(mocap > 1000, "{mocap} motion-capture samples");
//! assert!(valid > 3000, "{valid} valid estimates");
//! assert!(worst_m < 0.01, "position off by {worst_m} m");
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

pub mod consistency;
pub mod effects;
pub mod log;
pub mod planar;
pub mod smooth;
pub mod stats;

use std::collections::VecDeque;

use quadstate_config::Config;
use quadstate_gait::{Controller, Mode};
use quadstate_messages::{Header, ImuSample, LegState, MocapSample, SimTruth, StateEstimate};
use quadstate_proc_estimator::Estimator;
use quadstate_sim::imu_model::ImuModel;
use quadstate_sim::mocap_model::{MarkerFrame, MocapModel};
use quadstate_sim::{LegInput, Plant};

/// A named scenario.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Scenario {
    /// Standing still for 10 minutes.
    Rest10Min,
    /// Bounding for 60 s with motion capture.
    Bound60s,
    /// Bounding for 60 s, no motion capture (IMU + legs).
    Bound60sNoMocap,
    /// Bounding for 60 s, 30 % of motion-capture frames lost, 20 ms latency.
    Bound60sMocapDropouts,
    /// Four strides, then the controller stops and the robot falls.
    FourStridesFall,
    /// Bounding for 60 s with motion capture, on a robot that is not the filter's model:
    /// every [`effects::Effect`] on.
    Bound60sReal,
    /// The same robot without motion capture.
    Bound60sRealNoMocap,
    /// Bounding for 60 s with motion capture, slipping feet on uneven ground (the other
    /// effects off).
    Bound60sSlip,
    /// The thesis's lab: bounding for 60 s on a treadmill (belt at 0.5 m/s, the robot at
    /// 0.5 m/s over it, so in place), with motion capture. The estimator and the controller
    /// take the belt's speed from the configuration: the true one unless the configuration
    /// gives its own (`estimator.filter.belt_speed_mps`, `gait.controller.belt_speed_mps`).
    Treadmill60s,
    /// The robot held still on a bench for 10 minutes: the body does not move (no sway, no
    /// leg servo's jitter), so the IMU sees gravity and its own errors alone. The record `quadstate assess --static` reads the
    /// filter's noise settings from.
    Bench10Min,
    /// The thesis's other gait: pronking (both pairs together) for 60 s on the ideal robot,
    /// with motion capture.
    Pronk60s,
}

/// The treadmill's belt speed in `treadmill-60s`, m/s.
pub const TREADMILL_BELT_SPEED_MPS: f64 = 0.5;

impl Scenario {
    pub const ALL: [Scenario; 11] = [
        Scenario::Rest10Min,
        Scenario::Bound60s,
        Scenario::Bound60sNoMocap,
        Scenario::Bound60sMocapDropouts,
        Scenario::FourStridesFall,
        Scenario::Bound60sReal,
        Scenario::Bound60sRealNoMocap,
        Scenario::Bound60sSlip,
        Scenario::Treadmill60s,
        Scenario::Bench10Min,
        Scenario::Pronk60s,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Scenario::Rest10Min => "rest-10min",
            Scenario::Bound60s => "bound-60s",
            Scenario::Bound60sNoMocap => "bound-60s-no-mocap",
            Scenario::Bound60sMocapDropouts => "bound-60s-mocap-dropouts",
            Scenario::FourStridesFall => "four-strides-fall",
            Scenario::Bound60sReal => "bound-60s-real",
            Scenario::Bound60sRealNoMocap => "bound-60s-real-no-mocap",
            Scenario::Bound60sSlip => "bound-60s-slip",
            Scenario::Treadmill60s => "treadmill-60s",
            Scenario::Pronk60s => "pronk-60s",
            Scenario::Bench10Min => "bench-10min",
        }
    }

    pub fn from_name(name: &str) -> Option<Scenario> {
        Scenario::ALL.into_iter().find(|s| s.name() == name)
    }

    pub fn duration_s(self) -> f64 {
        match self {
            Scenario::Rest10Min | Scenario::Bench10Min => 600.0,
            Scenario::FourStridesFall => 8.0,
            _ => 60.0,
        }
    }

    /// The configuration of this scenario, derived from `base`.
    pub fn configure(self, base: &Config) -> Config {
        let mut c = base.clone();
        match self {
            Scenario::Rest10Min => c.scenario.name = "rest".into(),
            Scenario::Bench10Min => c.scenario.name = "rest".into(),
            Scenario::Bound60sMocapDropouts => {
                c.sim.mocap.frame_drop_probability = 0.3;
                c.sim.mocap.latency_s = 0.020;
                c.scenario.name = "bounding".into();
            }
            Scenario::Bound60sReal | Scenario::Bound60sRealNoMocap => {
                for e in effects::Effect::ALL {
                    e.apply(&mut c);
                }
                c.scenario.name = "bounding".into();
            }
            Scenario::Bound60sSlip => {
                effects::Effect::FootSlip.apply(&mut c);
                effects::Effect::UnevenGround.apply(&mut c);
                c.scenario.name = "bounding".into();
            }
            Scenario::Treadmill60s => {
                let belt = TREADMILL_BELT_SPEED_MPS;
                c.sim.plant.belt_speed_mps = belt;
                if c.estimator.filter.belt_speed_mps == 0.0 {
                    c.estimator.filter.belt_speed_mps = belt;
                }
                if c.gait.controller.belt_speed_mps == 0.0 {
                    c.gait.controller.belt_speed_mps = belt;
                }
                c.scenario.name = "bounding".into();
            }
            Scenario::Pronk60s => {
                c.gait.controller.pattern = quadstate_gait::GaitPattern::Pronk;
                c.scenario.name = "bounding".into();
            }
            _ => c.scenario.name = "bounding".into(),
        }
        c
    }

    /// Whether motion capture is part of the scenario.
    pub fn has_mocap(self) -> bool {
        !matches!(
            self,
            Scenario::Bound60sNoMocap | Scenario::Bound60sRealNoMocap
        )
    }
}

/// Everything of one simulated millisecond.
#[derive(Clone, Copy)]
pub struct Step<'a> {
    pub truth: SimTruth,
    pub imu: ImuSample,
    pub mocap: Option<MocapSample>,
    pub legs: LegState,
    pub estimate: Option<StateEstimate>,
    pub gait_mode: Mode,
    /// The filter after this step's updates (state and full covariance), for consistency
    /// checks; `None` while aligning.
    pub filter: Option<&'a quadstate_proc_estimator::Filter>,
    /// The estimator itself (its aiding status, for reports).
    pub estimator: &'a quadstate_proc_estimator::Estimator,
}

/// Summary of a run.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Summary {
    pub steps: u64,
    pub strides: u64,
    pub falls: u64,
    pub controller_falls: u64,
    /// Stances whose foot slid more than 1 mm (the plant's count).
    pub slip_events: u64,
    /// Detected stances during which the plant's foot never touched the ground.
    pub false_contacts: u64,
    /// Plant stances the detector never saw.
    pub missed_contacts: u64,
}

/// Detected contact against the plant's: per leg pair, whether the current detected stance
/// has overlapped a true one, and the current true stance a detected one.
#[derive(Debug, Default)]
struct ContactScore {
    detected: [bool; 2],
    truth: [bool; 2],
    detected_saw_truth: [bool; 2],
    truth_saw_detected: [bool; 2],
    false_contacts: u64,
    missed_contacts: u64,
}

impl ContactScore {
    fn add(&mut self, detected: [bool; 2], truth: [bool; 2]) {
        for i in 0..2 {
            // An interval that ended: score it.
            if self.detected[i] && !detected[i] && !self.detected_saw_truth[i] {
                self.false_contacts += 1;
            }
            if self.truth[i] && !truth[i] && !self.truth_saw_detected[i] {
                self.missed_contacts += 1;
            }
            if detected[i] && !self.detected[i] {
                self.detected_saw_truth[i] = false;
            }
            if truth[i] && !self.truth[i] {
                self.truth_saw_detected[i] = false;
            }
            if detected[i] && truth[i] {
                self.detected_saw_truth[i] = true;
                self.truth_saw_detected[i] = true;
            }
            self.detected[i] = detected[i];
            self.truth[i] = truth[i];
        }
    }

    /// Scores the intervals still open at the end.
    fn finish(&mut self) {
        self.add([false; 2], [false; 2]);
    }
}

const STEP_NS: u64 = 1_000_000;
/// Simulated clock origin (CLOCK_MONOTONIC-like, away from zero).
const T0_NS: u64 = 1_000_000_000;

/// What the gait controller acts on in an offline run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum ControllerFeedback {
    /// The estimator's estimate, as on the robot.
    #[default]
    Estimate,
    /// The plant's truth (the estimator still runs, scored, but out of the loop): tells the
    /// controller's own falls from those the estimate causes.
    Truth,
}

/// Runs `scenario` with `config` (already [`Scenario::configure`]d) for `duration_s`.
pub fn run(
    scenario: Scenario,
    config: &Config,
    duration_s: f64,
    on_step: impl FnMut(&Step),
) -> Summary {
    run_with(
        scenario,
        config,
        duration_s,
        ControllerFeedback::Estimate,
        on_step,
    )
}

/// [`run`], the controller acting on `feedback`.
pub fn run_with(
    scenario: Scenario,
    config: &Config,
    duration_s: f64,
    feedback: ControllerFeedback,
    mut on_step: impl FnMut(&Step),
) -> Summary {
    let seed = config.scenario.seed;
    let mut plant = Plant::standing(config.sim.plant, seed);
    let mut imu_model = ImuModel::new(config.sim.imu, seed);
    let mut camera = MocapModel::new(config.sim.mocap.clone(), seed);
    let calib = quadstate_proc_mocap::calibration(config);
    let markers = quadstate_proc_mocap::marker_model(config);
    let mut estimator = Estimator::new(config.estimator.clone());
    let mut gait_params = config.gait.controller;
    if config.scenario.name == "rest" {
        gait_params.stand_time_s = f64::INFINITY;
    }
    let mut controller = Controller::new(gait_params, config.sim.plant.leg_free_length_m);
    let mut leg_interface = quadstate_proc_gait::legs::LegInterface::new(config);
    let mut contacts = ContactScore::default();
    let frame_period_ns = (1e9 / config.mocap.rate_hz) as u64;
    let mut next_frame_ns = T0_NS;
    let mut frame_no = 0u64;
    // Frames in flight: (delivery, stamp, frame number, markers).
    let mut queue: VecDeque<(u64, u64, u64, MarkerFrame)> = VecDeque::new();
    let mut last_delivery_ns: Option<u64> = None;
    let mut applied_torque_nm = [0.0f64; 2];
    let mut last_estimate: Option<StateEstimate> = None;
    let mut last_truth: Option<SimTruth> = None;
    let (mut imu_seq, mut mocap_seq, mut legs_seq) = (0u64, 0u64, 0u64);
    let steps = (duration_s * 1000.0).round() as u64;
    let mut falls = 0;
    let mut was_fallen = false;
    let mut controller_stopped = false;
    // On the bench: the standing pose, level, at rest.
    let bench = (scenario == Scenario::Bench10Min).then(|| {
        let mut t = quadstate_proc_sim::truth_sample(&plant, T0_NS);
        t.world_from_body = [1.0, 0.0, 0.0, 0.0];
        t.vel_world_mps = [0.0; 3];
        t.acc_world_mps2 = [0.0; 3];
        t.gyro_body_radps = [0.0; 3];
        t.pitch_rad = 0.0;
        t
    });
    for k in 0..steps {
        let t_ns = T0_NS + k * STEP_NS;
        let truth = match bench {
            // The body held still, whatever the legs do: only the clock moves.
            Some(still) => SimTruth {
                header: Header {
                    stamp_ns: t_ns,
                    ..still.header
                },
                ..still
            },
            None => quadstate_proc_sim::truth_sample(&plant, t_ns),
        };
        if truth.fallen != 0 && !was_fallen {
            falls += 1;
        }
        was_fallen = truth.fallen != 0;
        // IMU.
        imu_seq += 1;
        let mut imu =
            quadstate_proc_imu::sample_from_truth(&mut imu_model, &truth, config.imu.rate_hz);
        imu.header.seq = imu_seq;
        imu.header.sent_ns = t_ns;
        // Motion capture: capture, hold for the latency, solve.
        let mut mocap = None;
        if scenario.has_mocap() && t_ns >= next_frame_ns {
            next_frame_ns += frame_period_ns;
            frame_no += 1;
            let q = quadstate_sim::rotation::from_wxyz(truth.world_from_body);
            if let Some(f) = camera.frame(
                &q,
                &nalgebra::Vector3::from(truth.pos_world_m),
                &markers,
                &calib.world_from_camera,
                &calib.camera_origin_world_m,
            ) {
                let (delivery_ns, stamp_ns) = camera.delivery(t_ns, last_delivery_ns);
                last_delivery_ns = Some(delivery_ns);
                queue.push_back((delivery_ns, stamp_ns, frame_no, f));
            }
        }
        // One frame a step at most (a step carries one `mocap`): with latency jitter two can
        // fall due in one millisecond, and the second then waits for the next step. Without
        // jitter frames are 2 ms apart and none waits.
        let due = queue
            .front()
            .is_some_and(|(delivery, _, _, _)| *delivery <= t_ns);
        if let Some((_, stamp, frame, f)) = due.then(|| queue.pop_front()).flatten() {
            if let Ok(pose) =
                quadstate_proc_mocap::solve_frame(&calib, &markers, &f, config.mocap.max_fit_rms_m)
            {
                mocap_seq += 1;
                let mut m = quadstate_proc_mocap::sample_from_pose(
                    &pose,
                    stamp,
                    frame,
                    config.mocap.marker_sigma_m,
                );
                m.header.seq = mocap_seq;
                m.header.sent_ns = t_ns;
                mocap = Some(m);
                estimator.offer_mocap(m);
            }
        }
        // Legs (the encoders, as the gait controller reads and publishes them).
        let legs = leg_interface.read(&truth);
        contacts.add(legs.map(|l| l.contact), truth.contact.map(|c| c != 0));
        legs_seq += 1;
        let legs_sample = LegState {
            header: Header {
                seq: legs_seq,
                stamp_ns: t_ns,
                sent_ns: t_ns,
            },
            angle_body_rad: legs.map(|l| l.angle_body_rad),
            length_m: legs.map(|l| l.length_m),
            length_rate_mps: legs.map(|l| l.length_rate_mps),
            angle_rate_body_radps: legs.map(|l| l.angle_rate_body_radps),
            // The torque applied over the interval the estimator now predicts with these legs:
            // the last command's. Live, `legs` carry the torque of the command computed from
            // those same readings, and the estimator predicts the next interval (over which
            // it is applied) with them: the same torque for the same interval.
            hip_torque_nm: applied_torque_nm,
            contact: legs.map(|l| u8::from(l.contact)),
            _pad: [0; 6],
        };
        estimator.offer_legs(legs_sample);
        let estimate = estimator.step(&imu);
        // Gait controller on the previous estimate.
        let fb = match feedback {
            ControllerFeedback::Estimate => last_estimate
                .filter(|e| e.is_valid())
                .map(|e| quadstate_proc_gait::feedback_from(&e)),
            // The truth of the step before, as the estimate would be.
            ControllerFeedback::Truth => last_truth.map(|t| quadstate_gait::BodyFeedback {
                pitch_rad: t.pitch_rad,
                pitch_rate_radps: t.gyro_body_radps[1],
                vel_x_mps: t.vel_world_mps[0],
                height_m: t.pos_world_m[2],
                vel_z_mps: t.vel_world_mps[2],
            }),
        };
        last_truth = Some(truth);
        let t_s = (t_ns - T0_NS) as f64 * 1e-9;
        if scenario == Scenario::FourStridesFall && controller.strides >= 4 {
            controller_stopped = true;
        }
        let out = if controller_stopped {
            // The controller gives up: legs limp.
            [quadstate_gait::LegOutput::default(); 2]
        } else {
            controller.step(t_s, fb.as_ref(), &legs)
        };
        leg_interface.commanded(&out);
        applied_torque_nm = out.map(|o| o.hip_torque_nm);
        plant.set_input(out.map(|o| LegInput {
            hip_torque_nm: o.hip_torque_nm,
            angle_target_body_rad: o.angle_target_body_rad,
            rest_length_offset_m: o.rest_length_offset_m,
        }));
        on_step(&Step {
            truth,
            imu,
            mocap,
            legs: legs_sample,
            estimate,
            gait_mode: controller.mode(),
            filter: estimator.filter(),
            estimator: &estimator,
        });
        if estimate.is_some() {
            last_estimate = estimate;
        }
        plant.advance(STEP_NS as f64 * 1e-9);
    }
    contacts.finish();
    Summary {
        steps,
        strides: controller.strides,
        falls,
        controller_falls: controller.falls,
        slip_events: plant.slip_events(),
        false_contacts: contacts.false_contacts,
        missed_contacts: contacts.missed_contacts,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn config() -> Config {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config/sim.toml");
        #[allow(clippy::unwrap_used)]
        Config::load(&path).unwrap()
    }

    /// Worst position and CoM height error (m) of the valid estimates after `settle_s`, and
    /// the feet the filter distrusted, over `seconds` of `scenario` with the stance feet as
    /// states.
    fn foot_position_run(scenario: Scenario, seconds: f64, settle_s: f64) -> (f64, f64, u64) {
        let mut c = scenario.configure(&config());
        c.estimator.filter.stance_model = quadstate_config::StanceModel::FootPosition;
        let (mut worst_pos, mut worst_z, mut slips) = (0.0f64, 0.0f64, 0u64);
        let mut k = 0u64;
        run(scenario, &c, seconds, |s| {
            k += 1;
            if let (Some(e), Some(f)) = (s.estimate.filter(|e| e.is_valid()), s.filter) {
                slips = f.feet.slips;
                if k as f64 * 1e-3 > settle_s {
                    let d = nalgebra::Vector3::from(e.pos_world_m)
                        - nalgebra::Vector3::from(s.truth.pos_world_m);
                    worst_pos = worst_pos.max(d.norm());
                    worst_z = worst_z.max(d.z.abs());
                }
            }
        });
        (worst_pos, worst_z, slips)
    }

    #[test]
    fn with_the_feet_as_states_the_estimate_follows_the_bounding_robot() {
        // With motion capture: as close as the flat-floor model (0.1 mm typical).
        let (pos, _, slips) = foot_position_run(Scenario::Bound60s, 6.0, 1.0);
        assert!(pos < 0.002, "position off by {pos} m");
        assert_eq!(slips, 0, "no foot slides on the ideal plant");
        // Without it the height rests on the feet alone: within 1 cm over 6 s of bounding
        // (the flat-floor prior is one update per touchdown).
        let (_, z, _) = foot_position_run(Scenario::Bound60sNoMocap, 6.0, 1.0);
        assert!(z < 0.01, "height off by {z} m");
    }

    #[test]
    fn on_the_treadmill_the_robot_bounds_in_place_and_the_estimate_follows_it() {
        let scenario = Scenario::Treadmill60s;
        let c = scenario.configure(&config());
        assert_eq!(c.estimator.filter.belt_speed_mps, TREADMILL_BELT_SPEED_MPS);
        let (mut worst_m, mut k, mut x_end, mut x_3s) = (0.0f64, 0u64, 0.0, 0.0);
        let summary = run(scenario, &c, 8.0, |s| {
            k += 1;
            x_end = s.truth.pos_world_m[0];
            if k == 3000 {
                x_3s = x_end;
            }
            if let Some(e) = s.estimate.filter(|e| e.is_valid()) {
                if k > 1000 {
                    let d = nalgebra::Vector3::from(e.pos_world_m)
                        - nalgebra::Vector3::from(s.truth.pos_world_m);
                    worst_m = worst_m.max(d.norm());
                }
            }
        });
        assert!(summary.strides > 10 && summary.falls == 0, "{summary:?}");
        // Bounding at 0.5 m/s over the belt from 3 s to 8 s (2.5 m on a floor), the robot stays
        // within a metre in the world. (Standing before, the belt drags it back.)
        assert!(
            (x_end - x_3s).abs() < 1.0,
            "the robot went {} m",
            x_end - x_3s
        );
        assert!(worst_m < 0.002, "position off by {worst_m} m");
    }

    #[test]
    fn pronking_with_the_estimator_in_the_loop_lands_both_pairs_together() {
        let scenario = Scenario::Pronk60s;
        let c = scenario.configure(&config());
        assert_eq!(
            c.gait.controller.pattern,
            quadstate_gait::GaitPattern::Pronk
        );
        let (mut k, mut worst_m, mut worst_att_rad) = (0u64, 0.0f64, 0.0f64);
        let (mut single, mut double) = (0u64, 0u64);
        let summary = run(scenario, &c, 12.0, |s| {
            k += 1;
            if k <= 4_000 {
                // Standing, the launch and the first strides.
                return;
            }
            match s.truth.contact {
                [1, 1] => double += 1,
                [0, 0] => {}
                _ => single += 1,
            }
            if let Some(e) = s.estimate.filter(|e| e.is_valid()) {
                let d = nalgebra::Vector3::from(e.pos_world_m)
                    - nalgebra::Vector3::from(s.truth.pos_world_m);
                worst_m = worst_m.max(d.norm());
                let q_e = quadstate_sim::rotation::from_wxyz(e.world_from_body);
                let q_t = quadstate_sim::rotation::from_wxyz(s.truth.world_from_body);
                worst_att_rad = worst_att_rad.max(q_e.angle_to(&q_t));
            }
        });
        assert!(summary.strides > 10 && summary.falls == 0, "{summary:?}");
        // Both pairs in stance together, nearly never one alone (seed 1 from 4 s to 12 s:
        // 2159 ms in double stance, 99 ms in single).
        assert!(
            double > 10 * single,
            "double stance {double} ms, single {single} ms"
        );
        assert!(worst_m < 0.002, "position off by {worst_m} m");
        assert!(
            worst_att_rad < 0.1_f64.to_radians(),
            "attitude off by {worst_att_rad} rad"
        );
    }

    #[test]
    fn with_the_truth_in_the_loop_the_robot_does_not_depend_on_the_estimator() {
        let base = Scenario::Bound60s.configure(&config());
        let mut other = base.clone();
        other.estimator.filter.gyro_noise_radps_rthz *= 10.0;
        let truths = |c: &Config, feedback: ControllerFeedback| {
            let mut t = Vec::new();
            run_with(Scenario::Bound60s, c, 4.0, feedback, |s| t.push(s.truth));
            t
        };
        let a = truths(&base, ControllerFeedback::Truth);
        assert!(a == truths(&other, ControllerFeedback::Truth));
        // The robot bounds on it (the launch is at 1.5 s).
        assert!(a.iter().any(|t| t.contact == [0, 0]), "never airborne");
        // With the estimate in the loop the same change moves the robot.
        assert!(
            truths(&base, ControllerFeedback::Estimate)
                != truths(&other, ControllerFeedback::Estimate)
        );
    }

    #[test]
    fn the_same_seed_gives_the_same_run_to_the_bit() {
        let c = Scenario::Bound60s.configure(&config());
        let mut a = Vec::new();
        let mut b = Vec::new();
        run(Scenario::Bound60s, &c, 3.0, |s| {
            a.push((s.truth, s.imu, s.estimate))
        });
        run(Scenario::Bound60s, &c, 3.0, |s| {
            b.push((s.truth, s.imu, s.estimate))
        });
        assert_eq!(a.len(), 3000);
        assert!(a == b);
    }
}
