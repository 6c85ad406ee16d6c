//! The ROS 2 plant (`--plant ros2`): the agent as a native rmw_zenoh node.
//!
//! It reads `sensor_msgs/msg/JointState` on the joint-states topic and publishes the
//! force as `std_msgs/msg/Float64MultiArray` on the command topic (ros2_control's
//! joint_state_broadcaster and forward command controller), with the keys, payloads,
//! attachments and liveliness tokens of rmw_zenoh (`zmpc_ros2`), so that the robot's
//! ROS graph shows the node and its endpoints. The state is, joint by joint in the
//! order given, its position and its velocity: for the cart, [x, ẋ, θ, θ̇].
//!
//! A JointState is taken only if it carries a valid attachment and the type hash of
//! the Jazzy definition, and holds every named joint with finite values in arrays as
//! long as its names; any other is dropped and counted, and each kind of drop is
//! logged once. The newest JointState taken is the sample's reading while its
//! `header.stamp` is at most one period old.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, PoisonError};

use zenoh::Session;
use zenoh::liveliness::LivelinessToken;
use zenoh::pubsub::{Publisher, Subscriber};
use zenoh::sample::Sample;
use zmpc_recording::unix_ns;
use zmpc_ros2::{
    Attachment, EndpointKind, Float64MultiArray, JointState, Node, Qos, RosMessage, TopicName, topic_key,
    topic_key_prefix, type_hash_of_key,
};

use crate::plant::PlantError;

/// Where the ROS 2 plant's topics are, and which joints make the state.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Ros2Options {
    /// The ROS domain (`ROS_DOMAIN_ID`).
    pub domain: u32,
    /// The `sensor_msgs/msg/JointState` topic.
    pub joint_states: TopicName,
    /// The joints, in the order of the state: each gives its position, then its velocity.
    pub joints: Vec<String>,
    /// The `std_msgs/msg/Float64MultiArray` topic the force goes to.
    pub command_topic: TopicName,
    /// A `std_msgs/msg/Float64MultiArray` topic whose newest message is the set-point.
    pub reference_topic: Option<TopicName>,
}

impl Default for Ros2Options {
    /// The names of ros2_control's joint_state_broadcaster and forward_command_controller
    /// for a cart on a slider with a pendulum, in domain 0.
    fn default() -> Self {
        Self {
            domain: 0,
            joint_states: TopicName::new("/joint_states").expect("a valid topic name"),
            joints: vec!["slider_to_cart".to_string(), "pendulum_joint".to_string()],
            command_topic: TopicName::new("/effort_controller/commands").expect("a valid topic name"),
            reference_topic: None,
        }
    }
}

/// Why a JointState (or a set-point) was dropped.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DropKind {
    /// No attachment, or not rmw_zenoh's.
    NoAttachment,
    /// Published with another type hash.
    WrongTypeHash,
    /// Its CDR did not decode.
    Undecodable,
    /// A named joint is not in it.
    MissingJoint,
    /// An array is neither empty nor as long as the names (or a set-point has not one
    /// value per output).
    MismatchedLengths,
    /// A value is NaN or infinite.
    NonFinite,
}

impl DropKind {
    /// Every kind, in the order of the counts.
    pub const ALL: [DropKind; 6] = [
        DropKind::NoAttachment,
        DropKind::WrongTypeHash,
        DropKind::Undecodable,
        DropKind::MissingJoint,
        DropKind::MismatchedLengths,
        DropKind::NonFinite,
    ];

    /// The kind's name in logs and reports.
    pub fn as_str(self) -> &'static str {
        match self {
            DropKind::NoAttachment => "no_attachment",
            DropKind::WrongTypeHash => "wrong_type_hash",
            DropKind::Undecodable => "undecodable",
            DropKind::MissingJoint => "missing_joint",
            DropKind::MismatchedLengths => "mismatched_lengths",
            DropKind::NonFinite => "non_finite",
        }
    }
}

/// Counts of what the ROS 2 plant received and dropped.
#[derive(Debug, Default)]
pub struct DropCounts {
    taken: AtomicU64,
    dropped: [AtomicU64; DropKind::ALL.len()],
}

impl DropCounts {
    fn count_drop(&self, kind: DropKind, detail: &str) {
        let count = self.dropped[kind as usize].fetch_add(1, Ordering::Relaxed);
        if count == 0 {
            tracing::warn!(
                kind = kind.as_str(),
                detail,
                "dropped a ROS 2 message (logged once per kind)"
            );
        }
    }

    /// The counts now.
    pub fn snapshot(&self) -> Ros2Counts {
        Ros2Counts {
            taken: self.taken.load(Ordering::Relaxed),
            dropped: DropKind::ALL.map(|kind| (kind, self.dropped[kind as usize].load(Ordering::Relaxed))),
            stale_samples: 0,
        }
    }
}

/// What a run's ROS 2 plant received.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Ros2Counts {
    /// JointStates taken.
    pub taken: u64,
    /// Messages dropped, by kind.
    pub dropped: [(DropKind, u64); DropKind::ALL.len()],
    /// Samples without a fresh JointState (none yet, or the newest older than one ts).
    pub stale_samples: u64,
}

impl std::fmt::Display for Ros2Counts {
    fn fmt(&self, formatter: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            formatter,
            "ros2 joint states  {} taken, {} samples without a fresh one; dropped:",
            self.taken, self.stale_samples
        )?;
        for (kind, count) in self.dropped {
            write!(formatter, " {} {count}", kind.as_str())?;
        }
        Ok(())
    }
}

/// The newest JointState taken: the values of the reading and its stamp.
#[derive(Debug, Default)]
struct Newest {
    values: Vec<f64>,
    stamp_ns: u64,
}

/// Which value of which joint each reading value is.
#[derive(Debug, Clone)]
struct ReadingLayout {
    joints: Vec<String>,
    /// (joint index, velocity rather than position) per value of the reading.
    values: Vec<(usize, bool)>,
}

impl ReadingLayout {
    /// The values of `message` in the reading's order, or why it was dropped.
    fn read(&self, message: &JointState) -> Result<Vec<f64>, (DropKind, String)> {
        let joints = message.name.len();
        for (array, length) in [
            ("position", message.position.len()),
            ("velocity", message.velocity.len()),
        ] {
            if length != 0 && length != joints {
                return Err((
                    DropKind::MismatchedLengths,
                    format!("{joints} names, {length} {array}s"),
                ));
            }
        }
        let mut found = Vec::with_capacity(self.joints.len());
        for wanted in &self.joints {
            match message.name.iter().position(|name| name == wanted) {
                Some(index) => found.push(index),
                None => return Err((DropKind::MissingJoint, format!("no joint {wanted:?}"))),
            }
        }
        let mut values = Vec::with_capacity(self.values.len());
        for &(joint, velocity) in &self.values {
            let array = if velocity { &message.velocity } else { &message.position };
            let value = array.get(found[joint]).copied().ok_or_else(|| {
                let array = if velocity { "velocities" } else { "positions" };
                (
                    DropKind::MismatchedLengths,
                    format!("no {array} for {:?}", self.joints[joint]),
                )
            })?;
            if !value.is_finite() {
                return Err((DropKind::NonFinite, format!("{value} for {:?}", self.joints[joint])));
            }
            values.push(value);
        }
        Ok(values)
    }
}

/// The payload and attachment of a sample on a topic of type `M`, or why to drop it.
fn received<M: RosMessage>(sample: &Sample) -> Result<M, (DropKind, String)> {
    let hash = type_hash_of_key(sample.key_expr().as_str());
    if hash != M::TYPE_HASH {
        return Err((DropKind::WrongTypeHash, format!("{hash} on {}", sample.key_expr())));
    }
    let attached = sample.attachment().map(|bytes| bytes.to_bytes());
    if attached.as_deref().and_then(Attachment::decode).is_none() {
        return Err((DropKind::NoAttachment, format!("on {}", sample.key_expr())));
    }
    zmpc_ros2::decode::<M>(&sample.payload().to_bytes()).map_err(|error| (DropKind::Undecodable, error.to_string()))
}

/// The ROS 2 node that stands for the plant. Its tokens and subscribers live as long
/// as it does.
#[derive(Debug)]
pub struct Ros2Cart {
    publisher: Publisher<'static>,
    gid: [u8; 16],
    sequence_number: i64,
    newest: Arc<Mutex<Option<Newest>>>,
    set_point: Arc<Mutex<Option<Vec<f64>>>>,
    counts: Arc<DropCounts>,
    stale_samples: u64,
    max_age_ns: u64,
    _tokens: Vec<LivelinessToken>,
    _subscribers: Vec<Subscriber<()>>,
}

impl Ros2Cart {
    /// Declares the node `node_name` on `session`: its subscription to the joint states
    /// (and the set-point topic), its publisher of the force, and their tokens. The
    /// reading holds the state's values `read` (all of them, or an estimator's measured
    /// states), the state being 2 values per joint; `outputs` is the set-point's length.
    pub async fn declare(
        session: &Session,
        node_name: &str,
        options: &Ros2Options,
        n_states: usize,
        read: Option<&[usize]>,
        outputs: usize,
        ts: f64,
    ) -> Result<Self, PlantError> {
        let error = |reason: String| PlantError::Ros2(reason);
        if n_states != 2 * options.joints.len() {
            return Err(error(format!(
                "--joints names {} joints, but the session's plant has {n_states} states (a position and a velocity per joint)",
                options.joints.len()
            )));
        }
        let values = match read {
            Some(indices) => indices.to_vec(),
            None => (0..n_states).collect(),
        };
        let layout = ReadingLayout {
            joints: options.joints.clone(),
            values: values.iter().map(|&index| (index / 2, index % 2 == 1)).collect(),
        };
        let node =
            Node::new(options.domain, session.zid().to_string(), 0, node_name).map_err(|e| error(e.to_string()))?;
        let command_token =
            node.endpoint_token::<Float64MultiArray>(2, EndpointKind::Publisher, &options.command_topic, Qos::DEFAULT);
        let mut tokens = vec![
            node.token(),
            node.endpoint_token::<JointState>(1, EndpointKind::Subscription, &options.joint_states, Qos::DEFAULT),
            command_token.clone(),
        ];
        if let Some(topic) = &options.reference_topic {
            tokens.push(node.endpoint_token::<Float64MultiArray>(3, EndpointKind::Subscription, topic, Qos::DEFAULT));
        }
        let zenoh_error = |what: &str, e: zenoh::Error| error(format!("{what}: {e}"));

        let counts = Arc::new(DropCounts::default());
        let newest = Arc::new(Mutex::new(None));
        let mut subscribers = Vec::new();
        {
            let (counts, newest) = (Arc::clone(&counts), Arc::clone(&newest));
            // Any type hash, so that a publisher of another version is seen and counted.
            let key = format!(
                "{}/*",
                topic_key_prefix::<JointState>(options.domain, &options.joint_states)
            );
            let subscriber = session
                .declare_subscriber(key)
                .callback(move |sample| {
                    let reading = received::<JointState>(&sample)
                        .and_then(|message| Ok((layout.read(&message)?, message.header.stamp)));
                    match reading {
                        Ok((values, stamp)) => {
                            counts.taken.fetch_add(1, Ordering::Relaxed);
                            let stamp_ns = stamp.unix_ns().unwrap_or(0);
                            *newest.lock().unwrap_or_else(PoisonError::into_inner) = Some(Newest { values, stamp_ns });
                        }
                        Err((kind, detail)) => counts.count_drop(kind, &detail),
                    }
                })
                .await
                .map_err(|e| zenoh_error("subscribing to the joint states", e))?;
            subscribers.push(subscriber);
        }
        let set_point = Arc::new(Mutex::new(None));
        if let Some(topic) = &options.reference_topic {
            let (counts, set_point) = (Arc::clone(&counts), Arc::clone(&set_point));
            let key = format!("{}/*", topic_key_prefix::<Float64MultiArray>(options.domain, topic));
            let subscriber = session
                .declare_subscriber(key)
                .callback(move |sample| {
                    let value = received::<Float64MultiArray>(&sample).and_then(|message| {
                        if message.data.len() != outputs {
                            return Err((
                                DropKind::MismatchedLengths,
                                format!("a set-point of {} values for {outputs} outputs", message.data.len()),
                            ));
                        }
                        if message.data.iter().any(|value| !value.is_finite()) {
                            return Err((DropKind::NonFinite, "a non-finite set-point".to_string()));
                        }
                        Ok(message.data)
                    });
                    match value {
                        Ok(value) => *set_point.lock().unwrap_or_else(PoisonError::into_inner) = Some(value),
                        Err((kind, detail)) => counts.count_drop(kind, &detail),
                    }
                })
                .await
                .map_err(|e| zenoh_error("subscribing to the set-point", e))?;
            subscribers.push(subscriber);
        }
        let publisher = session
            .declare_publisher(topic_key::<Float64MultiArray>(options.domain, &options.command_topic))
            .await
            .map_err(|e| zenoh_error("declaring the command publisher", e))?;
        let mut declared = Vec::with_capacity(tokens.len());
        for token in &tokens {
            declared.push(
                session
                    .liveliness()
                    .declare_token(token.as_str())
                    .await
                    .map_err(|e| zenoh_error("declaring a liveliness token", e))?,
            );
        }
        tracing::info!(node = node_name, tokens = ?tokens, "joined the ROS 2 graph");
        Ok(Self {
            publisher,
            gid: zmpc_ros2::gid_of(&command_token),
            sequence_number: 0,
            newest,
            set_point,
            counts,
            stale_samples: 0,
            max_age_ns: (ts * 1e9) as u64,
            _tokens: declared,
            _subscribers: subscribers,
        })
    }

    /// Waits until a first JointState is taken, so that the loop starts with a reading;
    /// fails after `timeout`.
    pub async fn wait_for_first_reading(&self, timeout: std::time::Duration) -> Result<(), PlantError> {
        let started = tokio::time::Instant::now();
        while self.newest.lock().unwrap_or_else(PoisonError::into_inner).is_none() {
            if started.elapsed() > timeout {
                return Err(PlantError::Ros2(format!(
                    "no valid JointState within {timeout:?} (dropped so far: {})",
                    self.counts()
                )));
            }
            tokio::time::sleep(std::time::Duration::from_millis(10)).await;
        }
        Ok(())
    }

    /// The newest reading, if its stamp is at most one period old; else the sample is
    /// lost (counted).
    pub fn measure(&mut self) -> Option<Vec<f64>> {
        let now = unix_ns();
        let newest = self.newest.lock().unwrap_or_else(PoisonError::into_inner);
        let fresh = newest
            .as_ref()
            .filter(|newest| now.saturating_sub(newest.stamp_ns) <= self.max_age_ns)
            .map(|newest| newest.values.clone());
        std::mem::drop(newest);
        if fresh.is_none() {
            self.stale_samples += 1;
        }
        fresh
    }

    /// The newest set-point from the reference topic, if any.
    pub fn set_point(&self) -> Option<Vec<f64>> {
        self.set_point.lock().unwrap_or_else(PoisonError::into_inner).clone()
    }

    /// Publishes `u` on the command topic, with the next attachment. A non-finite value
    /// (which the edge policy never gives) is not sent, and the robot's controller holds
    /// the last force: stopping the run here would leave it holding that force too.
    pub async fn apply(&mut self, u: &[f64]) -> Result<(), PlantError> {
        if u.iter().any(|value| !value.is_finite()) {
            tracing::error!(?u, "not publishing a non-finite force");
            return Ok(());
        }
        let message = Float64MultiArray {
            layout: Default::default(),
            data: u.to_vec(),
        };
        let payload = zmpc_ros2::encode(&message).map_err(|e| PlantError::Ros2(e.to_string()))?;
        self.sequence_number += 1;
        let attachment = Attachment {
            sequence_number: self.sequence_number,
            source_timestamp: i64::try_from(unix_ns()).unwrap_or(i64::MAX),
            source_gid: self.gid,
        };
        self.publisher
            .put(payload)
            .attachment(attachment.encode().to_vec())
            .await
            .map_err(|e| PlantError::Ros2(format!("publishing the force: {e}")))
    }

    /// What was received and dropped so far.
    pub fn counts(&self) -> Ros2Counts {
        Ros2Counts {
            stale_samples: self.stale_samples,
            ..self.counts.snapshot()
        }
    }
}

/// The node name of the agent driving `session_id`: `zmpc_agent_` and the id, with
/// each `-` (not allowed in ROS names) as `_`.
pub fn node_name(session_id: &str) -> String {
    format!("zmpc_agent_{}", session_id.replace('-', "_"))
}

#[cfg(test)]
mod tests {
    use super::*;
    use zmpc_ros2::Header;

    fn cart() -> ReadingLayout {
        ReadingLayout {
            joints: vec!["slider_to_cart".to_string(), "pendulum_joint".to_string()],
            values: vec![(0, false), (0, true), (1, false), (1, true)],
        }
    }

    fn message(names: &[&str], position: &[f64], velocity: &[f64]) -> JointState {
        JointState {
            header: Header::default(),
            name: names.iter().map(|name| name.to_string()).collect(),
            position: position.to_vec(),
            velocity: velocity.to_vec(),
            effort: Vec::new(),
        }
    }

    #[test]
    fn joints_are_matched_by_name_in_any_order_among_others() {
        let reading = cart().read(&message(
            &["pendulum_joint", "wheel", "slider_to_cart"],
            &[0.1, 9.0, 0.5],
            &[0.2, 9.0, 0.6],
        ));
        assert_eq!(reading, Ok(vec![0.5, 0.6, 0.1, 0.2]));
    }

    #[test]
    fn an_estimating_session_reads_positions_alone() {
        let positions = ReadingLayout {
            values: vec![(0, false), (1, false)],
            ..cart()
        };
        let reading = positions.read(&message(&["slider_to_cart", "pendulum_joint"], &[0.5, 0.1], &[]));
        assert_eq!(reading, Ok(vec![0.5, 0.1]));
    }

    #[test]
    fn bad_joint_states_are_dropped_by_kind() {
        let kind = |message: JointState| cart().read(&message).map_err(|(kind, _)| kind);
        let names = ["slider_to_cart", "pendulum_joint"];
        assert_eq!(kind(message(&names[..1], &[0.0], &[0.0])), Err(DropKind::MissingJoint));
        assert_eq!(
            kind(message(&names, &[0.0], &[0.0, 0.0])),
            Err(DropKind::MismatchedLengths)
        );
        assert_eq!(
            kind(message(&names, &[0.0, 0.0], &[])),
            Err(DropKind::MismatchedLengths)
        );
        assert_eq!(
            kind(message(&names, &[0.0, f64::NAN], &[0.0, 0.0])),
            Err(DropKind::NonFinite)
        );
        assert_eq!(
            kind(message(&names, &[0.0, 0.0], &[f64::INFINITY, 0.0])),
            Err(DropKind::NonFinite)
        );
    }

    #[test]
    fn node_names_replace_dashes() {
        assert_eq!(node_name("cart-1"), "zmpc_agent_cart_1");
        assert!(Node::new(0, "z", 0, &node_name("cart-1")).is_ok());
    }
}
