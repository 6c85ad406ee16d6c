//! Wire shapes that follow a session's dimensions: one number for a single input, a
//! list for several; a flat list of samples for a single input, a list of lists for
//! several. A single-input, single-output session's messages are those of the paper's
//! cart, number for number.

use std::fmt;

use serde::de::{Error as _, SeqAccess, Visitor};
use serde::{Deserialize, Deserializer, Serialize, Serializer};

/// A list of numbers or a list of lists, as read from the wire.
#[derive(Deserialize)]
#[serde(untagged)]
enum ListOrRows {
    List(Vec<f64>),
    Rows(Vec<Vec<f64>>),
}

/// A wire number or a list of them, read by what the next token is rather than by
/// trying each shape in turn: an untagged enum would first buffer the value, which
/// costs a step's decode a tenth of its time and an allocation per field.
pub(crate) enum NumberOrList {
    Number(f64),
    List(Vec<f64>),
}

impl<'de> Deserialize<'de> for NumberOrList {
    fn deserialize<D: Deserializer<'de>>(deserializer: D) -> Result<Self, D::Error> {
        deserializer.deserialize_any(NumberOrListVisitor)
    }
}

struct NumberOrListVisitor;

impl<'de> Visitor<'de> for NumberOrListVisitor {
    type Value = NumberOrList;

    fn expecting(&self, formatter: &mut fmt::Formatter) -> fmt::Result {
        formatter.write_str("a number or a list of numbers")
    }

    fn visit_f64<E: serde::de::Error>(self, value: f64) -> Result<NumberOrList, E> {
        Ok(NumberOrList::Number(value))
    }

    fn visit_i64<E: serde::de::Error>(self, value: i64) -> Result<NumberOrList, E> {
        Ok(NumberOrList::Number(value as f64))
    }

    fn visit_u64<E: serde::de::Error>(self, value: u64) -> Result<NumberOrList, E> {
        Ok(NumberOrList::Number(value as f64))
    }

    fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<NumberOrList, A::Error> {
        let mut values = Vec::new();
        while let Some(value) = seq.next_element::<f64>()? {
            values.push(value);
        }
        Ok(NumberOrList::List(values))
    }
}

/// Writes one value as a number, several as a list.
pub(crate) fn serialize_values<S: Serializer>(values: &[f64], serializer: S) -> Result<S::Ok, S::Error> {
    match values {
        [value] => serializer.serialize_f64(*value),
        _ => values.serialize(serializer),
    }
}

/// Reads a number as one value, or a list.
pub(crate) fn deserialize_values<'de, D: Deserializer<'de>>(deserializer: D) -> Result<Vec<f64>, D::Error> {
    Ok(match NumberOrList::deserialize(deserializer)? {
        NumberOrList::Number(value) => vec![value],
        NumberOrList::List(values) => values,
    })
}

/// [`serialize_values`] for an optional field.
pub(crate) fn serialize_optional_values<S: Serializer>(
    values: &Option<Vec<f64>>,
    serializer: S,
) -> Result<S::Ok, S::Error> {
    match values {
        Some(values) => serialize_values(values, serializer),
        None => serializer.serialize_none(),
    }
}

/// [`deserialize_values`] for an optional field.
pub(crate) fn deserialize_optional_values<'de, D: Deserializer<'de>>(
    deserializer: D,
) -> Result<Option<Vec<f64>>, D::Error> {
    deserialize_values(deserializer).map(Some)
}

/// `values` in rows of `width`: a flat list when `width` is 1, else a list of lists.
pub(crate) struct Rows<'a> {
    pub(crate) values: &'a [f64],
    pub(crate) width: usize,
}

impl Serialize for Rows<'_> {
    fn serialize<S: Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        if self.width <= 1 {
            self.values.serialize(serializer)
        } else {
            serializer.collect_seq(self.values.chunks(self.width))
        }
    }
}

/// Reads a flat list (rows of width 1) or a list of equally long lists, flattened.
/// Returns the values and the width.
pub(crate) fn deserialize_rows<'de, D: Deserializer<'de>>(deserializer: D) -> Result<(Vec<f64>, usize), D::Error> {
    match ListOrRows::deserialize(deserializer)? {
        ListOrRows::List(values) => Ok((values, 1)),
        ListOrRows::Rows(rows) => {
            let width = rows.first().map_or(1, Vec::len);
            if rows.iter().any(|row| row.len() != width) {
                return Err(D::Error::custom("rows of different lengths"));
            }
            Ok((rows.concat(), width))
        }
    }
}

#[cfg(feature = "openapi")]
mod schemas {
    use utoipa::openapi::RefOr;
    use utoipa::openapi::schema::{ArrayBuilder, ObjectBuilder, OneOfBuilder, Schema, Type};

    fn number() -> ObjectBuilder {
        ObjectBuilder::new().schema_type(Type::Number)
    }

    fn list() -> ArrayBuilder {
        ArrayBuilder::new().items(number())
    }

    fn rows() -> ArrayBuilder {
        ArrayBuilder::new().items(list())
    }

    /// A number (one input) or a list of numbers (one per input).
    pub(crate) fn number_or_list_schema() -> impl Into<RefOr<Schema>> {
        OneOfBuilder::new().item(number()).item(list())
    }

    /// A list (one input: one number per sample) or a list of lists (one per sample).
    pub(crate) fn list_or_rows_schema() -> impl Into<RefOr<Schema>> {
        OneOfBuilder::new().item(list()).item(rows())
    }

    /// A number (one input and one output) or a list of rows.
    pub(crate) fn number_or_rows_schema() -> impl Into<RefOr<Schema>> {
        OneOfBuilder::new().item(number()).item(rows())
    }
}

#[cfg(feature = "openapi")]
pub(crate) use schemas::{list_or_rows_schema, number_or_list_schema, number_or_rows_schema};
