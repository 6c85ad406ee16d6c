//! zmpc-ros2: the ROS 2 wire of rmw_zenoh, so that zmpc's edge agent can be a native
//! ROS 2 node with no ROS install.
//!
//! # Layout
//! - `messages`: the messages zmpc exchanges ([`JointState`], [`Float64MultiArray`] and
//!   the types they hold), their RIHS01 type hashes ([`RosMessage`]), and their CDR
//!   payloads ([`encode`], [`decode`]) through the `cdr-encoding` crate.
//! - `rmw_zenoh`: the key of a topic ([`topic_key`]), the liveliness tokens of a
//!   [`Node`] and its endpoints, GIDs ([`gid_of`]) and the [`Attachment`] of every
//!   publication.
//!
//! Invariants: no IO, no async, no zenoh; every string and byte here is one rmw_zenoh
//! reads or writes. A payload is bounded ([`MAX_PAYLOAD_BYTES`]) before it is decoded.

#![warn(missing_docs)]
mod messages;
mod rmw_zenoh;
#[cfg(test)]
mod type_hash;

pub use messages::{
    CDR_LE_HEADER, Float64MultiArray, Header, JointState, MAX_PAYLOAD_BYTES, MultiArrayDimension, MultiArrayLayout,
    RosMessage, Time, decode, encode,
};
pub use rmw_zenoh::{
    ADMIN_SPACE, Attachment, EndpointKind, Node, Qos, TopicName, dds_type_name, gid_of, topic_key, topic_key_prefix,
    type_hash_of_key,
};

/// Why a ROS 2 name or payload was refused.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum Ros2Error {
    /// Not an absolute ROS topic name.
    #[error("topic name {name:?} {reason}")]
    TopicName {
        /// The name (truncated).
        name: String,
        /// What is wrong with it.
        reason: String,
    },
    /// Not a ROS node name.
    #[error("node name {0:?} must match [A-Za-z_][A-Za-z0-9_]*")]
    NodeName(String),
    /// The payload is longer than [`MAX_PAYLOAD_BYTES`].
    #[error("payload of {0} bytes exceeds the limit of {MAX_PAYLOAD_BYTES}")]
    TooLarge(usize),
    /// The encapsulation is not little-endian plain CDR.
    #[error("encapsulation {0:02x?} is not little-endian CDR (00 01)")]
    Encapsulation([u8; 2]),
    /// The CDR body does not hold the message.
    #[error("CDR: {0}")]
    Cdr(String),
}
