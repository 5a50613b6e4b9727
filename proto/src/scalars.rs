//! A metrics line (JSON) as the `Metrics` message's scalars: every numeric leaf by its path.

use std::collections::BTreeMap;

/// Numeric leaves of a JSON value as `a/b/c` keys.
pub fn scalars(prefix: &str, v: &serde_json::Value, out: &mut BTreeMap<String, f64>) {
    match v {
        serde_json::Value::Number(n) => {
            if let Some(x) = n.as_f64() {
                out.insert(prefix.to_string(), x);
            }
        }
        serde_json::Value::Bool(b) => {
            out.insert(prefix.to_string(), f64::from(u8::from(*b)));
        }
        serde_json::Value::Object(m) => {
            for (k, v) in m {
                let key = if prefix.is_empty() {
                    k.clone()
                } else {
                    format!("{prefix}/{k}")
                };
                scalars(&key, v, out);
            }
        }
        _ => {}
    }
}
