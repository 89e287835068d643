//! What differs between two versions of a settings record, key by key (`train.epochs: 4 → 5`),
//! for the messages that refuse a resume or a rewrite over other settings.

use std::collections::BTreeMap;

use serde::Serialize;
use serde_json::Value;

/// Every leaf of `value` by its dotted key; unset (null) leaves are left out.
fn leaves(value: &Value) -> BTreeMap<String, String> {
    fn walk(prefix: &str, value: &Value, out: &mut BTreeMap<String, String>) {
        match value {
            Value::Object(map) => {
                for (k, v) in map {
                    let key = if prefix.is_empty() {
                        k.clone()
                    } else {
                        format!("{prefix}.{k}")
                    };
                    walk(&key, v, out);
                }
            }
            Value::Null => {}
            other => {
                out.insert(prefix.to_string(), other.to_string());
            }
        }
    }
    let mut out = BTreeMap::new();
    walk("", value, &mut out);
    out
}

/// The keys whose values differ between `before` and `after` (as JSON values), in key order,
/// as `key: before → after`, an unset side shown as `(unset)`; `ignored` keys are left out.
pub fn values(before: &Value, after: &Value, ignored: &[&str]) -> Vec<String> {
    let (a, b) = (leaves(before), leaves(after));
    let mut keys: Vec<&String> = a.keys().chain(b.keys()).collect();
    keys.sort();
    keys.dedup();
    let show = |v: Option<&String>| v.cloned().unwrap_or_else(|| "(unset)".into());
    keys.into_iter()
        .filter(|k| !ignored.contains(&k.as_str()) && a.get(*k) != b.get(*k))
        .map(|k| format!("{k}: {} → {}", show(a.get(k)), show(b.get(k))))
        .collect()
}

/// [`values`] of two serialisable records.
pub fn records<T: Serialize>(before: &T, after: &T, ignored: &[&str]) -> Vec<String> {
    let json = |t: &T| serde_json::to_value(t).unwrap_or_default();
    values(&json(before), &json(after), ignored)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nested_keys_are_dotted_and_unset_sides_named() {
        let a = serde_json::json!({"x": 1, "t": {"y": "a", "z": [1, 2]}, "u": null});
        let b = serde_json::json!({"x": 1, "t": {"y": "b"}, "u": 3});
        assert_eq!(
            values(&a, &b, &[]),
            vec![
                "t.y: \"a\" → \"b\"".to_string(),
                "t.z: [1,2] → (unset)".to_string(),
                "u: (unset) → 3".to_string(),
            ]
        );
        assert_eq!(values(&a, &b, &["t.y", "t.z", "u"]), Vec::<String>::new());
    }
}
