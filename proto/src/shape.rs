//! Wire shapes that follow a session's dimensions: one number for a single input, a
//! list for several; a flat list of samples for a single input, a list of lists for
//! several. A single-input, single-output session's messages are those of the paper's
//! cart, number for number.

use std::fmt;

use serde::de::{Error as _, SeqAccess, Visitor};
use serde::{Deserialize, Deserializer, Serialize, Serializer};

/// A wire value of numbers: a number, a list of numbers or a list of lists of numbers.
/// It is read by its first token, and a list by its first element, rather than by
/// trying each shape in turn on a buffered copy (an allocation and a second parse) as
/// an untagged enum would.
pub(crate) enum Shape {
    Number(f64),
    /// Numbers; also the empty list.
    List(Vec<f64>),
    Rows(Vec<Vec<f64>>),
}

impl<'de> Deserialize<'de> for Shape {
    fn deserialize<D: Deserializer<'de>>(deserializer: D) -> Result<Self, D::Error> {
        deserializer.deserialize_any(ShapeVisitor)
    }
}

struct ShapeVisitor;

impl<'de> Visitor<'de> for ShapeVisitor {
    type Value = Shape;

    fn expecting(&self, formatter: &mut fmt::Formatter) -> fmt::Result {
        formatter.write_str("a number, a list of numbers or a list of lists of numbers")
    }

    fn visit_f64<E: serde::de::Error>(self, value: f64) -> Result<Shape, E> {
        Ok(Shape::Number(value))
    }

    fn visit_i64<E: serde::de::Error>(self, value: i64) -> Result<Shape, E> {
        Ok(Shape::Number(value as f64))
    }

    fn visit_u64<E: serde::de::Error>(self, value: u64) -> Result<Shape, E> {
        Ok(Shape::Number(value as f64))
    }

    fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<Shape, A::Error> {
        let (mut numbers, mut rows) = (Vec::new(), Vec::new());
        while let Some(element) = seq.next_element::<Shape>()? {
            match element {
                Shape::Number(value) if rows.is_empty() => numbers.push(value),
                Shape::List(row) if numbers.is_empty() => rows.push(row),
                Shape::Rows(_) => return Err(A::Error::custom("lists nested more than two deep")),
                _ => return Err(A::Error::custom("a list mixes numbers and lists")),
            }
        }
        Ok(if rows.is_empty() {
            Shape::List(numbers)
        } else {
            Shape::Rows(rows)
        })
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
    match Shape::deserialize(deserializer)? {
        Shape::Number(value) => Ok(vec![value]),
        Shape::List(values) => Ok(values),
        Shape::Rows(_) => Err(D::Error::custom(
            "a list of lists where a number or a list of numbers belongs",
        )),
    }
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
    match Shape::deserialize(deserializer)? {
        Shape::Number(_) => Err(D::Error::custom("a number where a list belongs")),
        Shape::List(values) => Ok((values, 1)),
        Shape::Rows(rows) => {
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
