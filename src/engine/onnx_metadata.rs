//! Rewrites `metadata_props` values of an ONNX model file without an ONNX library:
//! the model repository's tests and benchmark make many scenes out of one trained
//! export this way (the same network under other scene names or statistics).
//!
//! ModelProto is a protobuf message; its field 14 holds `StringStringEntryProto
//! { key = 1; value = 2; }` entries. Every other field is copied byte for byte.

#[derive(Debug, thiserror::Error)]
pub enum MetadataError {
    #[error("not an ONNX model: the protobuf ends inside a field")]
    Truncated,
    #[error("not an ONNX model: protobuf wire type {0}")]
    WireType(u64),
    #[error("metadata key `{0}` is not in the model")]
    MissingKey(String),
    #[error("metadata is not UTF-8")]
    NotUtf8,
}

fn varint(bytes: &[u8], at: &mut usize) -> Result<u64, MetadataError> {
    let mut value = 0u64;
    for shift in (0..64).step_by(7) {
        let byte = *bytes.get(*at).ok_or(MetadataError::Truncated)?;
        *at += 1;
        value |= u64::from(byte & 0x7f) << shift;
        if byte & 0x80 == 0 {
            return Ok(value);
        }
    }
    Err(MetadataError::Truncated)
}

fn put_varint(out: &mut Vec<u8>, mut value: u64) {
    while value >= 0x80 {
        out.push((value as u8) | 0x80);
        value >>= 7;
    }
    out.push(value as u8);
}

fn put_field(out: &mut Vec<u8>, field: u64, bytes: &[u8]) {
    put_varint(out, field << 3 | 2);
    put_varint(out, bytes.len() as u64);
    out.extend_from_slice(bytes);
}

/// Slices `len` bytes at `at`, or says the message is truncated.
fn take<'a>(bytes: &'a [u8], at: &mut usize, len: usize) -> Result<&'a [u8], MetadataError> {
    let end = at.checked_add(len).filter(|end| *end <= bytes.len()).ok_or(MetadataError::Truncated)?;
    let slice = &bytes[*at..end];
    *at = end;
    Ok(slice)
}

/// ModelProto's field number of `metadata_props`.
const METADATA_PROPS: u64 = 14;

/// One top-level field of a protobuf message: the bytes it occupies and, for a
/// metadata entry, its (key, value).
struct Field<'a> {
    bytes: &'a [u8],
    entry: Option<(String, String)>,
}

/// The message's top-level fields in order.
fn fields(model: &[u8]) -> impl Iterator<Item = Result<Field<'_>, MetadataError>> {
    let mut at = 0usize;
    std::iter::from_fn(move || {
        if at >= model.len() {
            return None;
        }
        let start = at;
        let mut field = || -> Result<Field<'_>, MetadataError> {
            let tag = varint(model, &mut at)?;
            let mut entry_body = None;
            match tag & 7 {
                0 => {
                    varint(model, &mut at)?;
                }
                1 => {
                    take(model, &mut at, 8)?;
                }
                5 => {
                    take(model, &mut at, 4)?;
                }
                2 => {
                    let len = varint(model, &mut at)? as usize;
                    let body = take(model, &mut at, len)?;
                    if tag >> 3 == METADATA_PROPS {
                        entry_body = Some(body);
                    }
                }
                other => return Err(MetadataError::WireType(other)),
            }
            Ok(Field { bytes: &model[start..at], entry: entry_body.map(entry).transpose()? })
        };
        let result = field();
        if result.is_err() {
            at = model.len(); // stop after the first error
        }
        Some(result)
    })
}

fn put_entry(out: &mut Vec<u8>, key: &str, value: &str) {
    let mut encoded = Vec::new();
    put_field(&mut encoded, 1, key.as_bytes());
    put_field(&mut encoded, 2, value.as_bytes());
    put_field(out, METADATA_PROPS, &encoded);
}

/// The model with each `(key, value)` of `replace` set; every key must exist.
pub fn with_metadata(model: &[u8], replace: &[(&str, &str)]) -> Result<Vec<u8>, MetadataError> {
    let mut out = Vec::with_capacity(model.len());
    let mut found = vec![false; replace.len()];
    for field in fields(model) {
        match field? {
            Field { entry: Some((key, value)), .. } => {
                let value = match replace.iter().position(|(k, _)| *k == key) {
                    Some(i) => {
                        found[i] = true;
                        replace[i].1.to_string()
                    }
                    None => value,
                };
                put_entry(&mut out, &key, &value);
            }
            Field { bytes, .. } => out.extend_from_slice(bytes),
        }
    }
    if let Some(i) = found.iter().position(|f| !f) {
        return Err(MetadataError::MissingKey(replace[i].0.to_string()));
    }
    Ok(out)
}

/// The model without the metadata entries whose key starts with `prefix`, and those
/// entries: the scene index is read once this way, and ONNX Runtime, which would copy
/// the metadata into every session, never sees it.
pub fn split_off(model: &[u8], prefix: &str) -> Result<(Vec<u8>, Vec<(String, String)>), MetadataError> {
    let (mut out, mut taken) = (Vec::with_capacity(model.len()), Vec::new());
    for field in fields(model) {
        match field? {
            Field { entry: Some((key, value)), .. } if key.starts_with(prefix) => taken.push((key, value)),
            Field { bytes, .. } => out.extend_from_slice(bytes),
        }
    }
    Ok((out, taken))
}

/// One StringStringEntryProto: (key, value).
fn entry(body: &[u8]) -> Result<(String, String), MetadataError> {
    let (mut at, mut key, mut value) = (0usize, String::new(), String::new());
    while at < body.len() {
        let tag = varint(body, &mut at)?;
        if tag & 7 != 2 {
            return Err(MetadataError::WireType(tag & 7));
        }
        let len = varint(body, &mut at)? as usize;
        let text = String::from_utf8(take(body, &mut at, len)?.to_vec()).map_err(|_| MetadataError::NotUtf8)?;
        match tag >> 3 {
            1 => key = text,
            _ => value = text,
        }
    }
    Ok((key, value))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn model(entries: &[(&str, &str)]) -> Vec<u8> {
        let mut out = vec![0x08, 0x07]; // ir_version = 7
        for (k, v) in entries {
            let mut e = Vec::new();
            put_field(&mut e, 1, k.as_bytes());
            put_field(&mut e, 2, v.as_bytes());
            put_field(&mut out, 14, &e);
        }
        put_field(&mut out, 2, b"producer");
        out
    }

    #[test]
    fn replaces_only_the_named_values() {
        let before = model(&[("effloc.scene", "room"), ("effloc.name", "n")]);
        let after = with_metadata(&before, &[("effloc.scene", "garage")]).unwrap();
        assert_eq!(after, model(&[("effloc.scene", "garage"), ("effloc.name", "n")]));
    }

    #[test]
    fn splits_off_the_entries_of_a_prefix_and_keeps_the_rest() {
        let before = model(&[("effloc.scene", "room"), ("effloc.index", "{}"), ("effloc.index.names", "a\nb")]);
        let (rest, taken) = split_off(&before, "effloc.index").unwrap();
        assert_eq!(rest, model(&[("effloc.scene", "room")]));
        assert_eq!(taken, vec![("effloc.index".into(), "{}".into()), ("effloc.index.names".into(), "a\nb".into())]);
    }

    #[test]
    fn a_missing_key_or_a_truncated_file_is_an_error() {
        let m = model(&[("effloc.scene", "room")]);
        assert!(matches!(with_metadata(&m, &[("effloc.other", "x")]), Err(MetadataError::MissingKey(_))));
        assert!(matches!(with_metadata(&m[..m.len() - 3], &[]), Err(MetadataError::Truncated)));
    }
}
