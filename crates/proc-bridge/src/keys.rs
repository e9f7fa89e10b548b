//! The key expressions and type names of the bridge (pure: no session).
//!
//! Contract: a bus topic `t` of namespace `ns` is the key `<prefix>/<ns>/<t>` (so
//! `quadstate/robot/estimate`, `quadstate/robot/health/estimator`); its payload is the
//! recorder's full CDR message `quadstate_msgs/msg/<Type>`, named in the sample's encoding
//! (`application/cdr;quadstate_msgs/msg/<Type>`). A standard view `ros/<v>` is the key
//! `<prefix>/<ns>/ros/<v>` with its ROS 2 type (`nav_msgs/msg/Odometry`, …).

use quadstate_bus::topics;
use quadstate_config::BRIDGE_VIEWS;
use quadstate_messages::schema::HasSchema;
use quadstate_messages::{Health, Role};
use quadstate_recording::codec;
use quadstate_recording::views::View;

/// What an outbound key carries.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Carries {
    /// The whole sample, `quadstate_msgs/msg/<Type>`.
    Full,
    /// A standard ROS 2 view of the sample.
    View(View),
}

/// One outbound key: the bus topic it comes from, the key, what it carries and its type.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct OutKey {
    pub bus_topic: &'static str,
    pub key: String,
    pub carries: Carries,
    pub type_name: String,
}

/// The key of bus topic (or view) `topic` in namespace `ns`.
pub fn key(prefix: &str, ns: &str, topic: &str) -> String {
    format!("{prefix}/{ns}/{topic}")
}

/// The key expression the bridge takes motion capture from.
pub fn mocap_in_key(prefix: &str, ns: &str) -> String {
    key(prefix, ns, topics::MOCAP.name())
}

/// The view named `ros/<v>`.
fn view_of(name: &str) -> Option<View> {
    View::ALL
        .into_iter()
        .find(|v| v.channel_topic().trim_start_matches('/') == name)
}

/// Every outbound key of `out_topics` (`health/*` expanded to every role's health), in the
/// order given, each once; a name that is no topic or view is skipped (the config refuses
/// it before this runs).
pub fn out_keys(prefix: &str, ns: &str, out_topics: &[String]) -> Vec<OutKey> {
    let mut v: Vec<OutKey> = Vec::new();
    let mut push = |k: OutKey| {
        if !v.iter().any(|x| x.key == k.key) {
            v.push(k);
        }
    };
    for t in out_topics {
        if t == "health/*" {
            for r in Role::ALL {
                let h = topics::health(r);
                push(full(prefix, ns, h.name(), Health::SCHEMA));
            }
        } else if BRIDGE_VIEWS.contains(&t.as_str()) {
            if let Some(view) = view_of(t) {
                push(OutKey {
                    bus_topic: view.source_topic(),
                    key: key(prefix, ns, t),
                    carries: Carries::View(view),
                    type_name: view.type_name().to_string(),
                });
            }
        } else if let Some(info) = topics::all().iter().find(|x| x.name == t) {
            push(full(prefix, ns, info.name, info.payload));
        }
    }
    v
}

fn full(
    prefix: &str,
    ns: &str,
    topic: &'static str,
    schema: &'static quadstate_messages::schema::TypeSchema,
) -> OutKey {
    OutKey {
        bus_topic: topic,
        key: key(prefix, ns, topic),
        carries: Carries::Full,
        type_name: codec::message_name(schema),
    }
}

/// The encoding string a sample of `type_name` goes with.
pub fn encoding(type_name: &str) -> String {
    format!("application/cdr;{type_name}")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn health_star_expands_to_every_role_and_views_name_their_ros_type() {
        let keys = out_keys(
            "quadstate",
            "robot",
            &[
                "estimate".into(),
                "health/*".into(),
                "ros/odometry".into(),
                "estimate".into(),
            ],
        );
        assert_eq!(keys.len(), 2 + Role::ALL.len());
        assert_eq!(keys[0].key, "quadstate/robot/estimate");
        assert_eq!(keys[0].type_name, "quadstate_msgs/msg/StateEstimate");
        assert!(keys
            .iter()
            .any(|k| k.key == "quadstate/robot/health/bridge" && k.bus_topic == "health/bridge"));
        let odo = keys.last().unwrap();
        assert_eq!(odo.key, "quadstate/robot/ros/odometry");
        assert_eq!(odo.bus_topic, "estimate");
        assert_eq!(odo.type_name, "nav_msgs/msg/Odometry");
        assert_eq!(odo.carries, Carries::View(View::Odometry));
        assert_eq!(mocap_in_key("quadstate", "robot"), "quadstate/robot/mocap");
    }

    #[test]
    fn every_view_the_config_takes_is_one_the_recorder_writes() {
        for name in BRIDGE_VIEWS {
            let keys = out_keys("quadstate", "robot", &[name.to_string()]);
            assert_eq!(keys.len(), 1, "{name} is no view of the recorder");
            assert!(matches!(keys[0].carries, Carries::View(_)), "{name}");
        }
        assert_eq!(BRIDGE_VIEWS.len(), View::ALL.len());
    }
}
