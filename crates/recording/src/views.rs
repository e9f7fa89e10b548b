//! The standard ROS 2 views of three topics, so tools that know these types draw them
//! without our definitions: `imu` as `sensor_msgs/msg/Imu`, `mocap` as
//! `geometry_msgs/msg/PoseWithCovarianceStamped`, `estimate` as `nav_msgs/msg/Odometry`.
//!
//! Conventions (what each view gives up is in the full-fidelity channel beside it):
//! - `header.stamp` is the sample's time of validity, CLOCK_MONOTONIC (`sec`, `nanosec`);
//!   `frame_id` is `imu` (the IMU frame), `world`; the odometry's `child_frame_id` is `body`.
//! - Quaternions are ROS's `x, y, z, w` (ours are `w, x, y, z`).
//! - Covariances are ROS's row-major 6×6 over position then rotation, both about the axes of
//!   `header.frame_id` (world): our attitude error, `q_true = q ⊗ exp(δθ)`, is about the body
//!   axes, so its block is rotated into the world (`R Σ Rᵀ`) and the cross block with it.
//!   Unknown parts are 0; the IMU's `orientation_covariance[0] = -1` says it carries no
//!   orientation.
//! - The odometry's twist is in the body frame (ROS's convention for `child_frame_id`): the
//!   world velocity rotated into the body, its covariance rotated with it; the angular rate is
//!   the estimate's bias-corrected body rate, its covariance unknown (0).

use nalgebra::{Matrix3, Vector3};
use quadstate_frames::from_wxyz;
use quadstate_messages::{ImuSample, MocapSample, StateEstimate};

use crate::cdr::CdrWriter;
use crate::codec::DEPENDENCY_SEPARATOR;

const TIME: &str = "int32 sec\nuint32 nanosec\n";
const HEADER: &str = "builtin_interfaces/Time stamp\nstring frame_id\n";
const VECTOR3: &str = "float64 x\nfloat64 y\nfloat64 z\n";
const QUATERNION: &str = "float64 x\nfloat64 y\nfloat64 z\nfloat64 w\n";
const POINT: &str = "float64 x\nfloat64 y\nfloat64 z\n";
const POSE: &str = "geometry_msgs/Point position\ngeometry_msgs/Quaternion orientation\n";
const POSE_WITH_COVARIANCE: &str = "geometry_msgs/Pose pose\nfloat64[36] covariance\n";
const TWIST: &str = "geometry_msgs/Vector3 linear\ngeometry_msgs/Vector3 angular\n";
const TWIST_WITH_COVARIANCE: &str = "geometry_msgs/Twist twist\nfloat64[36] covariance\n";

fn with_deps(own: &str, deps: &[(&str, &str)]) -> String {
    let mut text = own.to_string();
    for (name, def) in deps {
        text += &format!("{DEPENDENCY_SEPARATOR}\nMSG: {name}\n{def}");
    }
    text
}

/// A standard view: its ROS 2 type and definition.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum View {
    Imu,
    Pose,
    Odometry,
}

impl View {
    pub const ALL: [View; 3] = [View::Imu, View::Pose, View::Odometry];

    /// The ROS 2 type name.
    pub fn type_name(self) -> &'static str {
        match self {
            View::Imu => "sensor_msgs/msg/Imu",
            View::Pose => "geometry_msgs/msg/PoseWithCovarianceStamped",
            View::Odometry => "nav_msgs/msg/Odometry",
        }
    }

    /// The bus topic it views.
    pub fn source_topic(self) -> &'static str {
        match self {
            View::Imu => "imu",
            View::Pose => "mocap",
            View::Odometry => "estimate",
        }
    }

    /// Its channel in a recording.
    pub fn channel_topic(self) -> &'static str {
        match self {
            View::Imu => "/ros/imu",
            View::Pose => "/ros/mocap",
            View::Odometry => "/ros/odometry",
        }
    }

    /// The `ros2msg` schema text, dependencies included.
    pub fn definition(self) -> String {
        let header = ("std_msgs/Header", HEADER);
        let time = ("builtin_interfaces/Time", TIME);
        let pwc = ("geometry_msgs/PoseWithCovariance", POSE_WITH_COVARIANCE);
        let pose = ("geometry_msgs/Pose", POSE);
        let point = ("geometry_msgs/Point", POINT);
        let quat = ("geometry_msgs/Quaternion", QUATERNION);
        let vec3 = ("geometry_msgs/Vector3", VECTOR3);
        match self {
            View::Imu => with_deps(
                "std_msgs/Header header\ngeometry_msgs/Quaternion orientation\nfloat64[9] orientation_covariance\ngeometry_msgs/Vector3 angular_velocity\nfloat64[9] angular_velocity_covariance\ngeometry_msgs/Vector3 linear_acceleration\nfloat64[9] linear_acceleration_covariance\n",
                &[header, time, quat, vec3],
            ),
            View::Pose => with_deps(
                "std_msgs/Header header\ngeometry_msgs/PoseWithCovariance pose\n",
                &[header, time, pwc, pose, point, quat],
            ),
            View::Odometry => with_deps(
                "std_msgs/Header header\nstring child_frame_id\ngeometry_msgs/PoseWithCovariance pose\ngeometry_msgs/TwistWithCovariance twist\n",
                &[
                    header,
                    time,
                    pwc,
                    pose,
                    point,
                    quat,
                    ("geometry_msgs/TwistWithCovariance", TWIST_WITH_COVARIANCE),
                    ("geometry_msgs/Twist", TWIST),
                    vec3,
                ],
            ),
        }
    }
}

fn header(w: &mut CdrWriter, stamp_ns: u64, frame_id: &str) {
    w.i32((stamp_ns / 1_000_000_000).min(i32::MAX as u64) as i32);
    w.u32((stamp_ns % 1_000_000_000) as u32);
    w.string(frame_id);
}

fn quaternion_xyzw(w: &mut CdrWriter, q: [f64; 4]) {
    w.f64s(&[q[1], q[2], q[3], q[0]]);
}

/// ROS's 6×6 (position, rotation about the world axes) from blocks of ours (attitude about
/// the body axes, position in the world), `world_from_body` the rotation between them.
fn ros_covariance(
    att_body: Matrix3<f64>,
    pos: Matrix3<f64>,
    pos_att_body: Matrix3<f64>,
    world_from_body: [f64; 4],
) -> [f64; 36] {
    let r = from_wxyz(world_from_body).to_rotation_matrix();
    let r = r.matrix();
    let att = r * att_body * r.transpose();
    let pos_att = pos_att_body * r.transpose();
    let mut c = [0.0; 36];
    for i in 0..3 {
        for j in 0..3 {
            c[i * 6 + j] = pos[(i, j)];
            c[(i + 3) * 6 + j + 3] = att[(i, j)];
            c[i * 6 + j + 3] = pos_att[(i, j)];
            c[(j + 3) * 6 + i] = pos_att[(i, j)];
        }
    }
    c
}

/// `imu` as `sensor_msgs/msg/Imu`.
pub fn imu(s: &ImuSample, buf: Vec<u8>) -> Vec<u8> {
    let mut w = CdrWriter::with_buffer(buf);
    header(&mut w, s.header.stamp_ns, "imu");
    quaternion_xyzw(&mut w, [1.0, 0.0, 0.0, 0.0]);
    let mut no_orientation = [0.0; 9];
    no_orientation[0] = -1.0;
    w.f64s(&no_orientation);
    w.f64s(&s.gyro_radps);
    w.f64s(&[0.0; 9]);
    w.f64s(&s.accel_mps2);
    w.f64s(&[0.0; 9]);
    w.finish()
}

/// `mocap` as `geometry_msgs/msg/PoseWithCovarianceStamped`.
pub fn pose(m: &MocapSample, buf: Vec<u8>) -> Vec<u8> {
    let mut w = CdrWriter::with_buffer(buf);
    header(&mut w, m.header.stamp_ns, "world");
    w.f64s(&m.pos_world_m);
    quaternion_xyzw(&mut w, m.world_from_body);
    let c = &m.pose_covariance;
    let block = |r0: usize, c0: usize| Matrix3::from_fn(|i, j| c[r0 + i][c0 + j]);
    w.f64s(&ros_covariance(
        block(0, 0),
        block(3, 3),
        block(3, 0),
        m.world_from_body,
    ));
    w.finish()
}

/// `estimate` as `nav_msgs/msg/Odometry`.
pub fn odometry(e: &StateEstimate, buf: Vec<u8>) -> Vec<u8> {
    let mut w = CdrWriter::with_buffer(buf);
    header(&mut w, e.header.stamp_ns, "world");
    w.string("body");
    w.f64s(&e.pos_world_m);
    quaternion_xyzw(&mut w, e.world_from_body);
    let d = &e.cov_diag;
    let diag = |k: usize| Matrix3::from_diagonal(&Vector3::new(d[k], d[k + 1], d[k + 2]));
    w.f64s(&ros_covariance(
        diag(0),
        diag(3),
        Matrix3::zeros(),
        e.world_from_body,
    ));
    let body_from_world = from_wxyz(e.world_from_body).inverse();
    let r = body_from_world.to_rotation_matrix();
    let v_body = body_from_world * Vector3::from(e.vel_world_mps);
    w.f64s(v_body.as_slice());
    w.f64s(&e.gyro_body_radps);
    let v_cov = r.matrix() * diag(6) * r.matrix().transpose();
    let mut twist_cov = [0.0; 36];
    for i in 0..3 {
        for j in 0..3 {
            twist_cov[i * 6 + j] = v_cov[(i, j)];
        }
    }
    w.f64s(&twist_cov);
    w.finish()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cdr::CdrReader;

    #[test]
    fn the_odometry_view_has_ros_quaternion_order_and_body_frame_twist() {
        // Yawed 90° left: a world +x velocity is a body −y one.
        let h = core::f64::consts::FRAC_1_SQRT_2;
        let e = StateEstimate {
            world_from_body: [h, 0.0, 0.0, h],
            vel_world_mps: [1.0, 0.0, 0.0],
            pos_world_m: [1.0, 2.0, 3.0],
            cov_diag: [
                1e-4, 2e-4, 3e-4, 1e-6, 2e-6, 3e-6, 0.5, 0.25, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0,
            ],
            header: quadstate_messages::Header {
                stamp_ns: 5_000_000_123,
                ..Default::default()
            },
            ..Default::default()
        };
        let b = odometry(&e, Vec::new());
        let mut r = CdrReader::new(&b).expect("header");
        assert_eq!((r.i32(), r.u32()), (Ok(5), Ok(123)));
        assert_eq!(r.string().as_deref(), Ok("world"));
        assert_eq!(r.string().as_deref(), Ok("body"));
        let f = |r: &mut CdrReader<'_>, n: usize| -> Vec<f64> {
            (0..n).map(|_| r.f64().expect("f64")).collect()
        };
        assert_eq!(f(&mut r, 3), [1.0, 2.0, 3.0]);
        assert_eq!(f(&mut r, 4), [0.0, 0.0, h, h]);
        let pose_cov = f(&mut r, 36);
        assert_eq!((pose_cov[0], pose_cov[7]), (1e-6, 2e-6));
        // The attitude block about the world axes: yawed 90°, the body x variance (1e-4) is
        // about world y, the body y one (2e-4) about world x.
        let near = |a: f64, b: f64| (a - b).abs() < 1e-15;
        assert!(
            near(pose_cov[21], 2e-4) && near(pose_cov[28], 1e-4) && near(pose_cov[35], 3e-4),
            "{pose_cov:?}"
        );
        let v = f(&mut r, 3);
        assert!((v[0]).abs() < 1e-12 && (v[1] + 1.0).abs() < 1e-12, "{v:?}");
        let _ = f(&mut r, 3);
        let twist_cov = f(&mut r, 36);
        // The world x variance (0.5) is the body y one now.
        assert!(
            (twist_cov[7] - 0.5).abs() < 1e-12 && (twist_cov[0] - 0.25).abs() < 1e-12,
            "{twist_cov:?}"
        );
        assert_eq!(r.end(), Ok(()));
    }

    #[test]
    fn every_view_names_each_dependency_it_uses() {
        for v in View::ALL {
            let d = v.definition();
            for used in ["std_msgs/Header", "builtin_interfaces/Time"] {
                assert!(d.contains(&format!("MSG: {used}\n")), "{v:?} lacks {used}");
            }
        }
        assert!(View::Odometry
            .definition()
            .contains("MSG: geometry_msgs/Twist\n"));
    }
}
