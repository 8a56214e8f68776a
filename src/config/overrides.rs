//! Overrides of a typed configuration: a TOML document with any subset of its keys, then
//! `key=value` pairs (`--set pretrain.epochs=50`), merged into the configuration's TOML
//! form and read back, so every value is checked by the same deserialisation.

use serde::de::DeserializeOwned;
use serde::Serialize;

use crate::error::{Error, Result};

/// `base` with the TOML document `toml_text` (any subset of its keys) and then each
/// `key=value` of `sets` applied in order. Keys are dotted paths (`pretrain.epochs`); a value
/// is TOML (number, bool, array, quoted string) or else taken as a bare string.
pub fn resolve<T: Serialize + DeserializeOwned>(
    base: &T,
    toml_text: Option<&str>,
    sets: &[String],
) -> Result<T> {
    let mut value =
        toml::Value::try_from(base).map_err(|e| Error::Config(format!("the preset: {e}")))?;
    if let Some(text) = toml_text {
        let file: toml::Table =
            toml::from_str(text).map_err(|e| Error::Config(format!("config file: {e}")))?;
        apply(&mut value, file);
    }
    for s in sets {
        apply(&mut value, parse_set(s)?);
    }
    // Read back from text, so that a bad value's error points at its place, which names
    // the key and its table.
    let text = toml::to_string(&value).map_err(|e| Error::Config(e.to_string()))?;
    toml::from_str(&text).map_err(|e: toml::de::Error| {
        let key = e.span().map(|span| key_at(&text, span.start));
        Error::Config(match key {
            Some(key) if !key.is_empty() => format!("{key}: {}", e.message()),
            _ => e.message().to_string(),
        })
    })
}

/// The dotted key of the value at byte `at` of a TOML document as `toml::to_string`
/// writes it (`key = value` lines under `[table]` headers).
fn key_at(text: &str, at: usize) -> String {
    let before = &text[..at.min(text.len())];
    let line_start = before.rfind('\n').map_or(0, |i| i + 1);
    let line = &text[line_start..];
    let line = line.lines().next().unwrap_or("");
    let table = before[..line_start]
        .lines()
        .rev()
        .find(|l| l.starts_with('['))
        .map(|l| l.trim_matches(|c| c == '[' || c == ']').trim().to_string());
    if line.starts_with('[') {
        return table.unwrap_or_default();
    }
    let key = line
        .split('=')
        .next()
        .unwrap_or("")
        .trim()
        .trim_matches('"');
    match table {
        Some(t) if !key.is_empty() => format!("{t}.{key}"),
        Some(t) => t,
        None => key.to_string(),
    }
}

/// One `key=value` as the TOML table it patches.
pub fn parse_set(s: &str) -> Result<toml::Table> {
    let (key, raw) = s.split_once('=').ok_or_else(|| {
        Error::Config(format!(
            "--set {s}: expected key=value, e.g. pretrain.epochs=50"
        ))
    })?;
    let key = key.trim();
    // A TOML value (number, bool, array); anything else is taken as a string.
    let mut patch = toml::from_str::<toml::Table>(&format!("v = {}", raw.trim()))
        .ok()
        .and_then(|mut t| t.remove("v"))
        .unwrap_or_else(|| toml::Value::String(raw.trim().to_string()));
    for part in key.split('.').rev() {
        if part.is_empty() {
            return Err(Error::Config(format!("--set {s}: empty key")));
        }
        let mut t = toml::Table::new();
        t.insert(part.to_string(), patch);
        patch = toml::Value::Table(t);
    }
    match patch {
        toml::Value::Table(t) => Ok(t),
        _ => Err(Error::Config(format!("--set {s}: empty key"))),
    }
}

/// Applies one override: a patch that sets one of the two sample counts clears the other
/// (they are exclusive), then the patch is merged.
fn apply(value: &mut toml::Value, patch: toml::Table) {
    if let toml::Value::Table(t) = value {
        for (key, other) in [
            ("raw_samples", "accepted_samples"),
            ("accepted_samples", "raw_samples"),
        ] {
            if patch.contains_key(key) && !patch.contains_key(other) {
                t.remove(other);
            }
        }
    }
    merge(value, toml::Value::Table(patch));
}

/// Merges `patch` into `base`: tables key by key, anything else replaced.
fn merge(base: &mut toml::Value, patch: toml::Value) {
    match (base, patch) {
        (toml::Value::Table(b), toml::Value::Table(p)) => {
            for (k, v) in p {
                match b.get_mut(&k) {
                    Some(slot) => merge(slot, v),
                    None => {
                        b.insert(k, v);
                    }
                }
            }
        }
        (slot, v) => *slot = v,
    }
}
