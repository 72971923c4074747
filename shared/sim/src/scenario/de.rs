//! Deserialization helpers: internally tagged tables whose tag may be absent, and the
//! field a serde error is about.
//!
//! Contract: [`Tagged`] reads a table such as `[target]` (`path = "lemniscate"` beside
//! the lemniscate's fields; no `path`: the default variant) and fails with the failing
//! field's path inside the table, which [`located`] joins to the table's own path.
//! serde's `#[serde(tag)]` would refuse a missing tag and lose that inner path.

use serde::Deserialize;
use serde::de::{DeserializeOwned, Deserializer, Error};
use std::marker::PhantomData;

/// Separates a field inside a table from the message in an error raised by [`Tagged`]:
/// serde errors carry only a message, and the outer path ends at the table.
const NESTED: char = '\u{1f}';

/// A table read whole, its tag taken out, waiting to become one variant.
pub(crate) struct Tagged<E> {
    tag: &'static str,
    value: Option<toml::Value>,
    rest: toml::Table,
    error: PhantomData<E>,
}

impl<E: Error> Tagged<E> {
    /// Reads the table `d` holds and takes out its `tag` field.
    pub(crate) fn read<'de, D>(d: D, tag: &'static str) -> Result<Self, E>
    where
        D: Deserializer<'de, Error = E>,
    {
        let mut rest = toml::Table::deserialize(d)?;
        Ok(Tagged {
            tag,
            value: rest.remove(tag),
            rest,
            error: PhantomData,
        })
    }

    /// Whether the table (tag aside) has `key`.
    pub(crate) fn has(&self, key: &str) -> bool {
        self.rest.contains_key(key)
    }

    /// The variant the tag names; `K::default()` when it is absent.
    pub(crate) fn kind<K: DeserializeOwned + Default>(&self) -> Result<K, E> {
        match &self.value {
            None => Ok(K::default()),
            Some(v) => K::deserialize(v.clone()).map_err(|e| nested(self.tag, e.message())),
        }
    }

    /// The rest of the table as the variant `V`.
    pub(crate) fn variant<V: DeserializeOwned>(self) -> Result<V, E> {
        let fields = match &self.value {
            Some(toml::Value::String(s)) => format!("the fields of {} = \"{s}\"", self.tag),
            _ => format!("the fields of the default, as no `{}` is given", self.tag),
        };
        serde_path_to_error::deserialize(toml::Value::Table(self.rest)).map_err(|e| {
            let path = e.path().to_string();
            let (field, message) = located(&path, e.into_inner().message());
            // Which fields are allowed depends on the tag: say which one applied.
            if message.starts_with("unknown field") {
                nested(&field, &format!("{message} ({fields})"))
            } else {
                nested(&field, &message)
            }
        })
    }

    /// The rest of the table as `V`, which has no variants: refuses a tag.
    pub(crate) fn untagged<V: DeserializeOwned>(self, why: &str) -> Result<V, E> {
        if self.value.is_some() {
            return Err(nested(self.tag, why));
        }
        self.variant()
    }

    /// An error about the table's `field` ("" for the table itself).
    pub(crate) fn error(&self, field: &str, message: &str) -> E {
        nested(field, message)
    }
}

fn nested<E: Error>(field: &str, message: &str) -> E {
    E::custom(format!("{field}{NESTED}{message}"))
}

/// The dotted field a serde error at `path` (as `serde_path_to_error` prints it, `.`
/// for the root) is about, "" for the root itself; and the error's message.
pub(crate) fn located(path: &str, message: &str) -> (String, String) {
    let base = if path == "." { "" } else { path };
    if let Some((field, message)) = message.split_once(NESTED) {
        return (join(base, field), message.to_string());
    }
    // serde reports a missing field at its parent: name the field itself.
    let missing = message
        .strip_prefix("missing field `")
        .and_then(|m| m.split('`').next());
    (join(base, missing.unwrap_or("")), message.to_string())
}

fn join(base: &str, field: &str) -> String {
    match (base.is_empty(), field.is_empty()) {
        (true, _) => field.to_string(),
        (_, true) => base.to_string(),
        _ => format!("{base}.{field}"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fields_join_the_tables_path() {
        let inner = format!("peak_speed{NESTED}invalid type");
        assert_eq!(
            located("target", &inner),
            ("target.peak_speed".into(), "invalid type".into())
        );
        assert_eq!(
            located(".", "missing field `agents`").0,
            "agents".to_string()
        );
        assert_eq!(located("faults.kill[0]", "bad").0, "faults.kill[0]");
        assert_eq!(located(".", "bad").0, "");
        assert_eq!(located("agents", &format!("{NESTED}both")).0, "agents");
    }
}
