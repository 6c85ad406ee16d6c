//! Fuzzing the wire: arbitrary bytes and arbitrary JSON documents decoded as every
//! message never panic, and whatever decodes re-encodes to the same value.
//!
//! The default case count keeps CI to seconds. For a long run (10⁵ cases per target):
//! `PROPTEST_CASES=100000 cargo test --release -p zmpc-proto --test fuzz`

use proptest::prelude::*;
use serde::Serialize;
use serde::de::DeserializeOwned;
use serde_json::Value;
use zmpc_proto::bridge::{ForceLine, StateLine};
use zmpc_proto::limits::MAX_PAYLOAD_BYTES;
use zmpc_proto::{
    Command, ErrorReply, Measurement, Scenario, SessionConfig, SessionInfo, SessionList, SessionStatus, decode_json,
};

/// Decodes, and if that succeeds, checks the round trip.
fn check<T: Serialize + DeserializeOwned + PartialEq + std::fmt::Debug>(bytes: &[u8]) -> Result<(), TestCaseError> {
    if let Ok(value) = decode_json::<T>(bytes, MAX_PAYLOAD_BYTES) {
        let encoded = serde_json::to_vec(&value).map_err(|e| TestCaseError::fail(e.to_string()))?;
        let again: T = decode_json(&encoded, MAX_PAYLOAD_BYTES).map_err(|e| TestCaseError::fail(e.to_string()))?;
        prop_assert_eq!(again, value);
    }
    Ok(())
}

fn check_all(bytes: &[u8]) -> Result<(), TestCaseError> {
    check::<SessionConfig>(bytes)?;
    check::<Measurement>(bytes)?;
    check::<Command>(bytes)?;
    check::<SessionInfo>(bytes)?;
    check::<ErrorReply>(bytes)?;
    check::<SessionStatus>(bytes)?;
    check::<SessionList>(bytes)?;
    check::<Scenario>(bytes)?;
    check::<StateLine>(bytes)?;
    check::<ForceLine>(bytes)
}

/// JSON documents built from the wire's own field names, so that many decode partly.
fn json() -> impl Strategy<Value = Value> {
    let key = prop::sample::select(vec![
        "plant",
        "cart_pendulum",
        "state_space",
        "a",
        "b",
        "c",
        "discrete",
        "ts",
        "np",
        "nc",
        "rw",
        "constraints",
        "u",
        "du",
        "states",
        "index",
        "min",
        "max",
        "solver",
        "kind",
        "max_iterations",
        "tolerance",
        "seq",
        "t",
        "state",
        "reference",
        "u_applied",
        "u_plan",
        "cost",
        "status",
        "iterations",
        "active",
        "violation",
        "solve_ns",
        "id",
        "config",
        "gains",
        "ky",
        "kmpc",
        "spectral_radius",
        "warnings",
        "error",
        "code",
        "message",
        "x0",
        "steps",
        "substeps",
        "preview",
        "cart_mass",
        "length",
        "inertia",
        "gravity",
        "lead",
        "stats",
        "errors",
        "last_command",
        "solve_ns_p50",
        "solve_ns_p99",
        "sessions",
    ]);
    let leaf = prop_oneof![
        Just(Value::Null),
        any::<bool>().prop_map(Value::Bool),
        any::<i64>().prop_map(Value::from),
        (-1e3..1e3f64).prop_map(Value::from),
        any::<f64>()
            .prop_filter("JSON numbers are finite", |v| v.is_finite())
            .prop_map(Value::from),
        prop::sample::select(vec!["hildreth", "active_set", "riccati", "optimal", "bad_request", "x"])
            .prop_map(Value::from),
    ];
    leaf.prop_recursive(4, 64, 8, move |inner| {
        prop_oneof![
            prop::collection::vec(inner.clone(), 0..8).prop_map(Value::Array),
            prop::collection::vec((key.clone(), inner), 0..8)
                .prop_map(|pairs| Value::Object(pairs.into_iter().map(|(k, v)| (k.to_string(), v)).collect())),
        ]
    })
}

/// `PROPTEST_CASES` when set (long runs), else `default` (CI).
fn cases(default: u32) -> u32 {
    std::env::var("PROPTEST_CASES")
        .ok()
        .and_then(|value| value.parse().ok())
        .unwrap_or(default)
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(cases(2000)))]

    #[test]
    fn arbitrary_bytes_never_panic(bytes in prop::collection::vec(any::<u8>(), 0..512)) {
        check_all(&bytes)?;
    }

    #[test]
    fn arbitrary_json_never_panics_and_round_trips(document in json()) {
        check_all(document.to_string().as_bytes())?;
    }
}
