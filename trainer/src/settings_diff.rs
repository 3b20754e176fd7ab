//! Field-by-field differences between two records of settings.
//!
//! Two refusals need the same comparison: an `--out` trained with other run
//! settings ([`crate::existing`]) and an `--init-from` model of another
//! architecture (the pipeline). Both serialise their structs to JSON objects
//! and name each top-level field that differs with both values, so the user
//! sees what to change instead of only that something differs.

use std::path::Path;

use serde::Serialize;
use serde_json::Value;

/// `field: recorded X, this run Y` for every top-level field of `run` whose
/// value differs from `recorded`'s, skipping the fields named in `ignore`.
/// Strings compare equal when both name the same existing path, so
/// `models/x` and `./models/x` are one setting.
pub fn differing_fields<T: Serialize>(recorded: &T, run: &T, ignore: &[&str]) -> Vec<String> {
    let (Ok(Value::Object(a)), Ok(Value::Object(b))) = (serde_json::to_value(recorded), serde_json::to_value(run)) else {
        // Callers pass plain structs of scalars and paths, which always
        // serialise to objects; say so rather than report "no difference".
        return vec!["the settings could not be compared".into()];
    };
    let mut out = Vec::new();
    for (key, mine) in &b {
        if ignore.contains(&key.as_str()) {
            continue;
        }
        let theirs = a.get(key).unwrap_or(&Value::Null);
        if !same_value(theirs, mine) {
            out.push(format!("{key}: recorded {theirs}, this run {mine}"));
        }
    }
    out
}

/// Equal JSON, or two strings naming the same existing path.
fn same_value(a: &Value, b: &Value) -> bool {
    match (a, b) {
        (Value::String(x), Value::String(y)) => x == y || same_existing_path(Path::new(x), Path::new(y)),
        (Value::Array(x), Value::Array(y)) => x.len() == y.len() && x.iter().zip(y).all(|(x, y)| same_value(x, y)),
        _ => a == b,
    }
}

fn same_existing_path(a: &Path, b: &Path) -> bool {
    matches!((a.canonicalize(), b.canonicalize()), (Ok(x), Ok(y)) if x == y)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Serialize)]
    struct Settings {
        seed: u64,
        out: String,
        data: String,
    }

    #[test]
    fn names_each_differing_field_with_both_values_and_skips_the_ignored() {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path().display().to_string();
        let a = Settings { seed: 1, out: "a".into(), data: d.clone() };
        let b = Settings { seed: 2, out: "b".into(), data: format!("{d}/.") };
        assert_eq!(differing_fields(&a, &b, &["out"]), vec!["seed: recorded 1, this run 2".to_string()]);
        assert_eq!(differing_fields(&a, &a, &[]), Vec::<String>::new());
        let c = Settings { seed: 1, out: "a".into(), data: format!("{d}/missing") };
        assert_eq!(differing_fields(&a, &c, &[]).len(), 1, "a path that does not resolve to the same one differs");
    }
}
