//! rmw_zenoh's conventions on Zenoh: the key of a topic, the liveliness tokens that put
//! a node and its endpoints in the ROS graph, the entity GIDs, and the attachment of
//! every publication (ros2/rmw_zenoh, `docs/design.md`, `liveliness_utils.cpp`,
//! `attachment_helpers.cpp`).

use crate::Ros2Error;
use crate::messages::RosMessage;

/// The key prefix of every liveliness token.
pub const ADMIN_SPACE: &str = "@ros2_lv";

/// What stands for `/` in a token's names, and for an empty name.
const SLASH_REPLACEMENT: char = '%';

/// An absolute ROS topic name: `/`, then `/`-separated tokens of `[A-Za-z0-9_]`, each
/// not starting with a digit, with no empty token and no trailing `/`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TopicName(String);

impl TopicName {
    /// Validates `name`.
    pub fn new(name: &str) -> Result<Self, Ros2Error> {
        let invalid = |reason: &str| Ros2Error::TopicName {
            name: name.chars().take(200).collect(),
            reason: reason.to_string(),
        };
        let relative = name
            .strip_prefix('/')
            .ok_or_else(|| invalid("must be absolute (start with /)"))?;
        if relative.len() > 255 {
            return Err(invalid("longer than 256 characters"));
        }
        for token in relative.split('/') {
            let mut characters = token.chars();
            match characters.next() {
                None => return Err(invalid("has an empty token (// or a trailing /)")),
                Some(first) if first.is_ascii_digit() => return Err(invalid("has a token starting with a digit")),
                Some(_) => {}
            }
            if !token.chars().all(|c| c.is_ascii_alphanumeric() || c == '_') {
                return Err(invalid("may hold only [A-Za-z0-9_/]"));
            }
        }
        Ok(Self(name.to_string()))
    }

    /// The name, with its leading `/`.
    pub fn as_str(&self) -> &str {
        &self.0
    }
}

impl std::fmt::Display for TopicName {
    fn fmt(&self, formatter: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        formatter.write_str(&self.0)
    }
}

/// The DDS name of a type, as rmw_zenoh writes it: `pkg/msg/Type` → `pkg::msg::dds_::Type_`.
pub fn dds_type_name(type_name: &str) -> String {
    match type_name.rsplit_once('/') {
        Some((package, name)) => format!("{}::dds_::{name}_", package.replace('/', "::")),
        None => format!("{type_name}_"),
    }
}

/// The key of a topic of type `M`: `<domain>/<name without leading slash>/<dds type>/<hash>`.
pub fn topic_key<M: RosMessage>(domain: u32, topic: &TopicName) -> String {
    format!("{}/{}", topic_key_prefix::<M>(domain, topic), M::TYPE_HASH)
}

/// A topic's key without its type hash: a subscriber on `<prefix>/*` also receives a
/// publisher of another version of the type, to tell it apart (see [`type_hash_of_key`]).
pub fn topic_key_prefix<M: RosMessage>(domain: u32, topic: &TopicName) -> String {
    format!(
        "{domain}/{}/{}",
        topic.as_str().trim_start_matches('/'),
        dds_type_name(M::TYPE_NAME)
    )
}

/// The type hash a topic key ends with.
pub fn type_hash_of_key(key: &str) -> &str {
    key.rsplit_once('/').map_or(key, |(_, hash)| hash)
}

/// A name as a token holds it: each `/` replaced by `%`, the empty name by `%`.
fn mangled(name: &str) -> String {
    if name.is_empty() {
        return SLASH_REPLACEMENT.to_string();
    }
    name.replace('/', &SLASH_REPLACEMENT.to_string())
}

/// The QoS of an endpoint, as its token writes it: each policy that differs from
/// rmw_zenoh's default (reliable, volatile, keep-last 42, infinite deadline, lifespan
/// and lease, automatic liveliness) is written as its number, the others are empty.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Qos {
    /// Reliable (`true`) or best effort.
    pub reliable: bool,
    /// The keep-last depth.
    pub depth: usize,
}

impl Qos {
    /// `rclcpp`'s default: reliable, volatile, keep-last 10 (what ros2_control's
    /// broadcasters and controllers use).
    pub const DEFAULT: Self = Self {
        reliable: true,
        depth: 10,
    };

    /// The token's QoS field: `reliability:durability:history,depth:deadline:lifespan:liveliness`.
    pub fn keyexpr(self) -> String {
        // rmw_qos_reliability_policy_e: RELIABLE = 1, BEST_EFFORT = 2.
        let reliability = if self.reliable { "" } else { "2" };
        let depth = if self.depth == 42 {
            String::new()
        } else {
            self.depth.to_string()
        };
        format!("{reliability}::,{depth}:,:,:,,")
    }
}

/// The kind of an endpoint.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EndpointKind {
    /// A publisher, `MP`.
    Publisher,
    /// A subscription, `MS`.
    Subscription,
}

impl EndpointKind {
    fn as_str(self) -> &'static str {
        match self {
            EndpointKind::Publisher => "MP",
            EndpointKind::Subscription => "MS",
        }
    }
}

/// A ROS node on a Zenoh session.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Node {
    /// The ROS domain.
    pub domain: u32,
    /// The Zenoh session's id, as zenoh writes it.
    pub zid: String,
    /// The node's entity id within the session.
    pub id: u64,
    /// Its namespace, `/` for none.
    pub namespace: String,
    /// Its name, `[A-Za-z_][A-Za-z0-9_]*`.
    pub name: String,
}

impl Node {
    /// `name` in the root namespace; the name must be a valid ROS node name.
    pub fn new(domain: u32, zid: impl Into<String>, id: u64, name: &str) -> Result<Self, Ros2Error> {
        let mut characters = name.chars();
        let valid = characters.next().is_some_and(|c| c.is_ascii_alphabetic() || c == '_')
            && characters.all(|c| c.is_ascii_alphanumeric() || c == '_');
        if !valid || name.len() > 255 {
            return Err(Ros2Error::NodeName(name.chars().take(200).collect()));
        }
        Ok(Self {
            domain,
            zid: zid.into(),
            id,
            namespace: "/".to_string(),
            name: name.to_string(),
        })
    }

    /// `@ros2_lv/<domain>/<zid>/<node id>/<entity id>/<kind>/<enclave>/<namespace>/<name>`,
    /// the enclave `/` (none).
    fn token_prefix(&self, entity_id: u64, kind: &str) -> String {
        format!(
            "{ADMIN_SPACE}/{}/{}/{}/{entity_id}/{kind}/{}/{}/{}",
            self.domain,
            self.zid,
            self.id,
            mangled("/"),
            mangled(&self.namespace),
            mangled(&self.name)
        )
    }

    /// The node's own token (`NN`, its entity id its node id).
    pub fn token(&self) -> String {
        self.token_prefix(self.id, "NN")
    }

    /// The token of an endpoint of this node on a topic of type `M`:
    /// `…/<MP|MS>/…/<topic>/<dds type>/<hash>/<qos>`.
    pub fn endpoint_token<M: RosMessage>(
        &self,
        entity_id: u64,
        kind: EndpointKind,
        topic: &TopicName,
        qos: Qos,
    ) -> String {
        format!(
            "{}/{}/{}/{}/{}",
            self.token_prefix(entity_id, kind.as_str()),
            mangled(topic.as_str()),
            mangled(&dds_type_name(M::TYPE_NAME)),
            M::TYPE_HASH,
            qos.keyexpr()
        )
    }
}

/// An entity's GID: the XXH3 128-bit hash of its liveliness token, the low 64 bits then
/// the high 64 bits, each little-endian.
pub fn gid_of(token: &str) -> [u8; 16] {
    let hash = xxhash_rust::xxh3::xxh3_128(token.as_bytes());
    let mut gid = [0u8; 16];
    gid[..8].copy_from_slice(&(hash as u64).to_le_bytes());
    gid[8..].copy_from_slice(&((hash >> 64) as u64).to_le_bytes());
    gid
}

/// The attachment of every publication, in zenoh-ext's serialisation as zenoh-cpp
/// writes it: the sequence number (i64 LE), the source timestamp (i64 LE, ns since the
/// epoch), then the publisher's GID as a sequence: its length 16 (one LEB128 byte)
/// and its 16 bytes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Attachment {
    /// The publisher's count of messages, from 1.
    pub sequence_number: i64,
    /// When the message was published, ns since the epoch.
    pub source_timestamp: i64,
    /// The publisher's GID.
    pub source_gid: [u8; 16],
}

impl Attachment {
    /// The length of an attachment on the wire.
    pub const LEN: usize = 8 + 8 + 1 + 16;

    /// The attachment's bytes.
    pub fn encode(&self) -> [u8; Self::LEN] {
        let mut bytes = [0u8; Self::LEN];
        bytes[..8].copy_from_slice(&self.sequence_number.to_le_bytes());
        bytes[8..16].copy_from_slice(&self.source_timestamp.to_le_bytes());
        bytes[16] = 16;
        bytes[17..].copy_from_slice(&self.source_gid);
        bytes
    }

    /// The attachment in `bytes`, if they are one: 33 bytes, a GID of length 16, a
    /// positive sequence number.
    pub fn decode(bytes: &[u8]) -> Option<Self> {
        let bytes: &[u8; Self::LEN] = bytes.try_into().ok()?;
        let sequence_number = i64::from_le_bytes(bytes[..8].try_into().ok()?);
        if bytes[16] != 16 || sequence_number < 1 {
            return None;
        }
        Some(Self {
            sequence_number,
            source_timestamp: i64::from_le_bytes(bytes[8..16].try_into().ok()?),
            source_gid: bytes[17..].try_into().ok()?,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::messages::{Float64MultiArray, JointState};

    fn joint_states() -> TopicName {
        TopicName::new("/joint_states").expect("valid")
    }

    #[test]
    fn topic_keys_follow_rmw_zenoh() {
        assert_eq!(
            topic_key::<JointState>(0, &joint_states()),
            "0/joint_states/sensor_msgs::msg::dds_::JointState_/RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e"
        );
        let commands = TopicName::new("/effort_controller/commands").expect("valid");
        assert_eq!(
            topic_key_prefix::<Float64MultiArray>(7, &commands),
            "7/effort_controller/commands/std_msgs::msg::dds_::Float64MultiArray_"
        );
        assert_eq!(type_hash_of_key("0/a/T_/RIHS01_00"), "RIHS01_00");
    }

    #[test]
    fn topic_names_must_be_absolute_ros_names() {
        for bad in ["joint_states", "/", "/a//b", "/a/", "/1a", "/a-b", "/a b", "/a/*"] {
            assert!(TopicName::new(bad).is_err(), "{bad}");
        }
        for good in ["/joint_states", "/robot_1/joint_states", "/_x"] {
            assert!(TopicName::new(good).is_ok(), "{good}");
        }
    }

    #[test]
    fn tokens_name_the_node_and_its_endpoints() {
        let node = Node::new(0, "aabbcc", 0, "zmpc_agent").expect("valid");
        assert_eq!(node.token(), "@ros2_lv/0/aabbcc/0/0/NN/%/%/zmpc_agent");
        assert_eq!(
            node.endpoint_token::<JointState>(1, EndpointKind::Subscription, &joint_states(), Qos::DEFAULT),
            "@ros2_lv/0/aabbcc/0/1/MS/%/%/zmpc_agent/%joint_states/sensor_msgs::msg::dds_::JointState_/\
             RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e/::,10:,:,:,,"
        );
        let best_effort = Qos {
            reliable: false,
            depth: 42,
        };
        assert_eq!(best_effort.keyexpr(), "2::,:,:,:,,");
        assert!(Node::new(0, "z", 0, "cart-1").is_err());
        assert!(Node::new(0, "z", 0, "9cart").is_err());
    }

    #[test]
    fn the_gid_is_the_tokens_xxh3_128_low_half_first() {
        // XXH3-128 of the empty input is 0x99aa06d3014798d86001c324468d497f.
        let gid = gid_of("");
        assert_eq!(gid[..8], 0x6001_c324_468d_497f_u64.to_le_bytes());
        assert_eq!(gid[8..], 0x99aa_06d3_0147_98d8_u64.to_le_bytes());
    }

    #[test]
    fn attachments_round_trip_and_refuse_other_shapes() {
        let attachment = Attachment {
            sequence_number: 3,
            source_timestamp: 1_766_000_000_000_000_000,
            source_gid: [7; 16],
        };
        let bytes = attachment.encode();
        assert_eq!(bytes[..8], [3, 0, 0, 0, 0, 0, 0, 0]);
        assert_eq!(bytes[16], 16);
        assert_eq!(Attachment::decode(&bytes), Some(attachment));
        assert_eq!(Attachment::decode(&bytes[..32]), None);
        let mut wrong_length = bytes;
        wrong_length[16] = 15;
        assert_eq!(Attachment::decode(&wrong_length), None);
        let mut zero = bytes;
        zero[..8].copy_from_slice(&0i64.to_le_bytes());
        assert_eq!(Attachment::decode(&zero), None);
    }
}
