//! The ROS 2 messages zmpc exchanges, and their CDR payloads.
//!
//! Field names and order are those of the `.msg` definitions, which CDR follows: a
//! struct is its fields in order, a sequence a `u32` length and its elements, a string
//! a `u32` length counting its NUL terminator, each primitive aligned to its size from
//! the start of the body. A payload is the 4-byte encapsulation header of
//! little-endian plain CDR (XCDR1), `00 01 00 00`, then the body.

use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};

use crate::Ros2Error;

/// The encapsulation header of every payload zmpc writes: CDR, little-endian, no options.
pub const CDR_LE_HEADER: [u8; 4] = [0x00, 0x01, 0x00, 0x00];

/// The largest payload decoded; longer ones are refused unread.
pub const MAX_PAYLOAD_BYTES: usize = 64 * 1024;

/// A ROS 2 message type: its name and its RIHS01 type hash (REP 2011).
pub trait RosMessage: Serialize + DeserializeOwned {
    /// The type's name, `package/msg/Type`.
    const TYPE_NAME: &'static str;
    /// The RIHS01 hash of the type's description, as rmw_zenoh puts it in topic keys.
    /// `type_hash::tests` recomputes each from the type's fields.
    const TYPE_HASH: &'static str;
}

/// `builtin_interfaces/msg/Time`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Time {
    /// Whole seconds since the epoch.
    pub sec: i32,
    /// Nanoseconds within the second.
    pub nanosec: u32,
}

impl Time {
    /// The time `unix_ns` nanoseconds after the epoch (seconds saturate at `i32::MAX`).
    pub fn from_unix_ns(unix_ns: u64) -> Self {
        Self {
            sec: i32::try_from(unix_ns / 1_000_000_000).unwrap_or(i32::MAX),
            nanosec: (unix_ns % 1_000_000_000) as u32,
        }
    }

    /// Nanoseconds since the epoch; `None` before it.
    pub fn unix_ns(self) -> Option<u64> {
        u64::try_from(self.sec)
            .ok()
            .map(|sec| sec * 1_000_000_000 + u64::from(self.nanosec))
    }
}

impl RosMessage for Time {
    const TYPE_NAME: &'static str = "builtin_interfaces/msg/Time";
    const TYPE_HASH: &'static str = "RIHS01_b106235e25a4c5ed35098aa0a61a3ee9c9b18d197f398b0e4206cea9acf9c197";
}

/// `std_msgs/msg/Header`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Header {
    /// When the data was taken.
    pub stamp: Time,
    /// The frame the data is in.
    pub frame_id: String,
}

impl RosMessage for Header {
    const TYPE_NAME: &'static str = "std_msgs/msg/Header";
    const TYPE_HASH: &'static str = "RIHS01_f49fb3ae2cf070f793645ff749683ac6b06203e41c891e17701b1cb597ce6a01";
}

/// `sensor_msgs/msg/JointState`: per joint, by name, its position, velocity and effort
/// (each array empty or one entry per name).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct JointState {
    /// The stamp of the reading.
    pub header: Header,
    /// The joints' names.
    pub name: Vec<String>,
    /// Positions (m or rad).
    pub position: Vec<f64>,
    /// Velocities (m/s or rad/s).
    pub velocity: Vec<f64>,
    /// Efforts (N or N·m).
    pub effort: Vec<f64>,
}

impl RosMessage for JointState {
    const TYPE_NAME: &'static str = "sensor_msgs/msg/JointState";
    const TYPE_HASH: &'static str = "RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e";
}

/// `std_msgs/msg/MultiArrayDimension`.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct MultiArrayDimension {
    /// The dimension's label.
    pub label: String,
    /// Its size.
    pub size: u32,
    /// Its stride.
    pub stride: u32,
}

impl RosMessage for MultiArrayDimension {
    const TYPE_NAME: &'static str = "std_msgs/msg/MultiArrayDimension";
    const TYPE_HASH: &'static str = "RIHS01_5e773a60a4c7fc8a54985f307c7837aa2994252a126c301957a24e31282c9cbe";
}

/// `std_msgs/msg/MultiArrayLayout`.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct MultiArrayLayout {
    /// The dimensions, outermost first.
    pub dim: Vec<MultiArrayDimension>,
    /// Padding before the first element.
    pub data_offset: u32,
}

impl RosMessage for MultiArrayLayout {
    const TYPE_NAME: &'static str = "std_msgs/msg/MultiArrayLayout";
    const TYPE_HASH: &'static str = "RIHS01_4c66e6f78e740ac103a94cf63259f968e48c617e7699e829b63c21a5cb50dac6";
}

/// `std_msgs/msg/Float64MultiArray`: what ros2_control's forward command controllers
/// take, one number per joint.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Float64MultiArray {
    /// The layout (empty for a flat array).
    pub layout: MultiArrayLayout,
    /// The numbers.
    pub data: Vec<f64>,
}

impl RosMessage for Float64MultiArray {
    const TYPE_NAME: &'static str = "std_msgs/msg/Float64MultiArray";
    const TYPE_HASH: &'static str = "RIHS01_1025ddc6b9552d191f89ef1a8d2f60f3d373e28b283d8891ddcc974e8c55397f";
}

/// The payload of `message`: the little-endian CDR header, then its body.
pub fn encode<M: RosMessage>(message: &M) -> Result<Vec<u8>, Ros2Error> {
    let body = cdr_encoding::to_vec::<M, byteorder::LittleEndian>(message)
        .map_err(|error| Ros2Error::Cdr(error.to_string()))?;
    let mut payload = Vec::with_capacity(CDR_LE_HEADER.len() + body.len());
    payload.extend_from_slice(&CDR_LE_HEADER);
    payload.extend_from_slice(&body);
    Ok(payload)
}

/// The message in `payload`: at most [`MAX_PAYLOAD_BYTES`], little-endian CDR (the
/// options bytes of the header are ignored, trailing padding too).
pub fn decode<M: RosMessage>(payload: &[u8]) -> Result<M, Ros2Error> {
    if payload.len() > MAX_PAYLOAD_BYTES {
        return Err(Ros2Error::TooLarge(payload.len()));
    }
    match payload {
        [0x00, 0x01, _, _, body @ ..] => cdr_encoding::from_bytes::<M, byteorder::LittleEndian>(body)
            .map(|(message, _)| message)
            .map_err(|error| Ros2Error::Cdr(error.to_string())),
        [a, b, _, _, ..] => Err(Ros2Error::Encapsulation([*a, *b])),
        _ => Err(Ros2Error::Cdr(format!(
            "{} bytes: shorter than the CDR header",
            payload.len()
        ))),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_float64_multi_array_is_its_header_an_empty_layout_and_the_data() {
        let message = Float64MultiArray {
            layout: MultiArrayLayout::default(),
            data: vec![1.5],
        };
        let payload = encode(&message).expect("encodes");
        // header | dim: 0 | data_offset: 0 | data: 1 | padding to 8 from the body's start | 1.5
        let mut expected = vec![0, 1, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 1, 0, 0, 0, 0, 0, 0, 0];
        expected.extend_from_slice(&1.5f64.to_le_bytes());
        assert_eq!(payload, expected);
        assert_eq!(decode::<Float64MultiArray>(&payload).expect("decodes"), message);
    }

    #[test]
    fn a_joint_state_round_trips() {
        let message = JointState {
            header: Header {
                stamp: Time::from_unix_ns(1_766_000_000_123_456_789),
                frame_id: "base".to_string(),
            },
            name: vec!["slider_to_cart".to_string(), "pendulum_joint".to_string()],
            position: vec![0.1, -0.02],
            velocity: vec![0.0, 0.3],
            effort: Vec::new(),
        };
        let payload = encode(&message).expect("encodes");
        assert_eq!(decode::<JointState>(&payload).expect("decodes"), message);
        assert_eq!(message.header.stamp.unix_ns(), Some(1_766_000_000_123_456_789));
    }

    #[test]
    fn bad_payloads_are_errors() {
        assert!(matches!(decode::<JointState>(&[0, 1]), Err(Ros2Error::Cdr(_))));
        assert!(matches!(
            decode::<JointState>(&[0, 0, 0, 0, 1, 2, 3, 4]),
            Err(Ros2Error::Encapsulation([0, 0]))
        ));
        // A sequence that claims 2³² − 1 names in a few bytes.
        let huge = [
            0, 1, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 1, 0, 0, 0, 0, 0, 0, 0, 255, 255, 255, 255,
        ];
        assert!(matches!(decode::<JointState>(&huge), Err(Ros2Error::Cdr(_))));
        let long = vec![0u8; MAX_PAYLOAD_BYTES + 1];
        assert!(matches!(decode::<JointState>(&long), Err(Ros2Error::TooLarge(_))));
    }
}
