//! The RIHS01 type hashes of [`crate::messages`], recomputed from the types' fields.
//!
//! REP 2011: the hash is the SHA-256 of the type description as JSON, in the layout of
//! Python's `json.dumps` (separators `", "` and `": "`, keys in this order, no default
//! values): `{"type_description": T, "referenced_type_descriptions": [R…]}`, where each
//! description is `{"type_name": …, "fields": [{"name": …, "type": {"type_id": …,
//! "capacity": …, "string_capacity": …, "nested_type_name": …}}…]}` and the referenced
//! types, every type reached from T, are sorted by name. The type ids are those of
//! `type_description_interfaces/msg/FieldType`; an unbounded sequence adds 144.

use std::collections::BTreeMap;

use sha2::{Digest, Sha256};

use crate::messages::{Float64MultiArray, Header, JointState, MultiArrayDimension, MultiArrayLayout, RosMessage, Time};

const NESTED: u8 = 1;
const INT32: u8 = 6;
const UINT32: u8 = 7;
const FLOAT64: u8 = 11;
const STRING: u8 = 17;
const UNBOUNDED_SEQUENCE: u8 = 144;

/// A field: its name, type id and, for a nested type, the type's name.
type Field = (&'static str, u8, &'static str);

/// The fields of each type, as its `.msg` file declares them.
fn fields(type_name: &str) -> &'static [Field] {
    match type_name {
        "builtin_interfaces/msg/Time" => &[("sec", INT32, ""), ("nanosec", UINT32, "")],
        "std_msgs/msg/Header" => &[
            ("stamp", NESTED, "builtin_interfaces/msg/Time"),
            ("frame_id", STRING, ""),
        ],
        "sensor_msgs/msg/JointState" => &[
            ("header", NESTED, "std_msgs/msg/Header"),
            ("name", STRING + UNBOUNDED_SEQUENCE, ""),
            ("position", FLOAT64 + UNBOUNDED_SEQUENCE, ""),
            ("velocity", FLOAT64 + UNBOUNDED_SEQUENCE, ""),
            ("effort", FLOAT64 + UNBOUNDED_SEQUENCE, ""),
        ],
        "std_msgs/msg/MultiArrayDimension" => &[("label", STRING, ""), ("size", UINT32, ""), ("stride", UINT32, "")],
        "std_msgs/msg/MultiArrayLayout" => &[
            ("dim", NESTED + UNBOUNDED_SEQUENCE, "std_msgs/msg/MultiArrayDimension"),
            ("data_offset", UINT32, ""),
        ],
        "std_msgs/msg/Float64MultiArray" => &[
            ("layout", NESTED, "std_msgs/msg/MultiArrayLayout"),
            ("data", FLOAT64 + UNBOUNDED_SEQUENCE, ""),
        ],
        other => panic!("no description of {other}"),
    }
}

fn quoted(text: &str) -> String {
    serde_json::to_string(text).expect("a string serialises")
}

fn description(type_name: &str) -> String {
    let fields = fields(type_name)
        .iter()
        .map(|(name, type_id, nested)| {
            format!(
                "{{\"name\": {}, \"type\": {{\"type_id\": {type_id}, \"capacity\": 0, \"string_capacity\": 0, \"nested_type_name\": {}}}}}",
                quoted(name),
                quoted(nested)
            )
        })
        .collect::<Vec<_>>()
        .join(", ");
    format!("{{\"type_name\": {}, \"fields\": [{fields}]}}", quoted(type_name))
}

/// Every type reached from `type_name`, itself excluded, by name.
fn referenced(type_name: &str, found: &mut BTreeMap<&'static str, String>) {
    for (_, _, nested) in fields(type_name) {
        if !nested.is_empty() && !found.contains_key(nested) {
            found.insert(nested, description(nested));
            referenced(nested, found);
        }
    }
}

/// The RIHS01 hash of `type_name`.
fn rihs01(type_name: &str) -> String {
    let mut found = BTreeMap::new();
    referenced(type_name, &mut found);
    let referenced = found.into_values().collect::<Vec<_>>().join(", ");
    let hashable = format!(
        "{{\"type_description\": {}, \"referenced_type_descriptions\": [{referenced}]}}",
        description(type_name)
    );
    let digest = Sha256::digest(hashable.as_bytes());
    let hex: String = digest.iter().map(|byte| format!("{byte:02x}")).collect();
    format!("RIHS01_{hex}")
}

fn check<M: RosMessage>() {
    assert_eq!(rihs01(M::TYPE_NAME), M::TYPE_HASH, "{}", M::TYPE_NAME);
}

#[test]
fn each_type_hash_is_that_of_its_description() {
    check::<Time>();
    check::<Header>();
    check::<JointState>();
    check::<MultiArrayDimension>();
    check::<MultiArrayLayout>();
    check::<Float64MultiArray>();
}
