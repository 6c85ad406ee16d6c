//! Encoding typed values into bytes: the one writer of the wire format, beside
//! [`crate::decode_json`], its one reader.

use serde::Serialize;

/// Encodes `value` as compact JSON. Serialising the protocol's messages cannot fail
/// (string keys, finite or null numbers); should a caller's type fail, the payload is
/// empty, which every peer refuses as undecodable rather than misreading it.
pub fn encode_json<T: Serialize + ?Sized>(value: &T) -> Vec<u8> {
    // A step's Command (a few hundred bytes) is written without growing the buffer.
    let mut bytes = Vec::with_capacity(ENCODE_CAPACITY);
    match serde_json::to_writer(&mut bytes, value) {
        Ok(()) => bytes,
        Err(_) => Vec::new(),
    }
}

/// The buffer an encoding starts with, in bytes.
const ENCODE_CAPACITY: usize = 512;

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{Measurement, decode_json};

    #[test]
    fn what_is_encoded_decodes_to_the_same_message() {
        let measurement = Measurement::new(7, vec![0.1, -0.2, 0.03, 1e-300], 1.0);
        let bytes = encode_json(&measurement);
        assert_eq!(
            decode_json::<Measurement>(&bytes, usize::MAX).expect("decodes"),
            measurement
        );
    }
}
