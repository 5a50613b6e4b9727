//! The project's JSON result files (`id.json`, `suite.json`, `report.json`, `study.json`,
//! `metrics.jsonl`): each is a serde type in the crate that produces it, and every one is
//! written through [`document`].
//!
//! Going through a `serde_json::Value` sorts every object's keys (serde_json's map is ordered
//! by key), so a file diffs stably whatever the field order of its type, and writes `f32`
//! fields widened to `f64`, as the files did before they had types: the same results give the
//! same bytes. A NaN becomes `null`; the types read such fields as `Option`.

use serde::Serialize;

/// `value` as a JSON document (keys sorted, `f32` widened, NaN as `null`).
pub fn document<T: Serialize>(value: &T) -> serde_json::Value {
    // Serializing plain data (derived `Serialize`, string-keyed maps) into a `Value` cannot
    // fail; a type that could would be a programming error caught by the round-trip tests.
    serde_json::to_value(value).unwrap_or(serde_json::Value::Null)
}

/// `value` as pretty-printed JSON bytes (the result files' layout).
pub fn pretty<T: Serialize>(value: &T) -> Vec<u8> {
    serde_json::to_vec_pretty(&document(value)).unwrap_or_default()
}

/// A finite `x`, `None` otherwise (a mean over no values, a statistic that is not defined).
pub fn finite(x: f64) -> Option<f64> {
    x.is_finite().then_some(x)
}

/// For `#[serde(with = "spec::json::nan_as_null")]` on an `f64` that may be NaN or infinite
/// (an estimate that is not defined on the data): written as `null`, read back as NaN.
pub mod nan_as_null {
    use serde::{Deserialize, Deserializer, Serializer};

    /// Writes `x` (a non-finite value becomes `null` in a JSON document).
    pub fn serialize<S: Serializer>(x: &f64, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_f64(*x)
    }

    /// Reads a number, or `null` as NaN.
    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
        Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::NAN))
    }
}
