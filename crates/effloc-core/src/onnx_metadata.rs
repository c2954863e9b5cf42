//! Rewrites `metadata_props` values of an ONNX model file without an ONNX library:
//! the model repository's tests and benchmark make many scenes out of one trained
//! export this way (the same network under other scene names or statistics).
//!
//! ModelProto is a protobuf message; its field 14 holds `StringStringEntryProto
//! { key = 1; value = 2; }` entries. Every other field is copied byte for byte.

/// Why a file's metadata cannot be read or rewritten.
#[derive(Debug, thiserror::Error)]
pub enum MetadataError {
    /// The bytes end inside a field: no ONNX model, or a cut one.
    #[error("not an ONNX model: the protobuf ends inside a field")]
    Truncated,
    /// A wire type protobuf does not have (or ONNX does not use).
    #[error("not an ONNX model: protobuf wire type {0}")]
    WireType(u64),
    /// A key asked for is not among the model's metadata.
    #[error("metadata key `{0}` is not in the model")]
    MissingKey(String),
    /// A key or value is not text.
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

/// The model with metadata entry `key` set to `value`: replaced where the model has
/// it, appended where it does not (a repeated protobuf field may follow the others).
pub fn with_entry(model: &[u8], key: &str, value: &str) -> Result<Vec<u8>, MetadataError> {
    let (mut out, _) = split_off_exact(model, key)?;
    put_entry(&mut out, key, value);
    Ok(out)
}

/// The model with every metadata entry whose key starts with `prefix` replaced by
/// `entries` (a map and its calibration are replaced together, never one alone).
pub fn replace_prefixed(model: &[u8], prefix: &str, entries: &[(&str, &str)]) -> Result<Vec<u8>, MetadataError> {
    let (mut out, _) = split_off(model, prefix)?;
    for (key, value) in entries {
        put_entry(&mut out, key, value);
    }
    Ok(out)
}

/// The model without entry `key` (exactly that key), and its value if it had one.
fn split_off_exact(model: &[u8], key: &str) -> Result<(Vec<u8>, Option<String>), MetadataError> {
    let (mut out, mut taken) = (Vec::with_capacity(model.len()), None);
    for field in fields(model) {
        match field? {
            Field { entry: Some((k, value)), .. } if k == key => taken = Some(value),
            Field { bytes, .. } => out.extend_from_slice(bytes),
        }
    }
    Ok((out, taken))
}

/// Metadata entries, (key, value), in the file's order.
pub type Entries = Vec<(String, String)>;

/// The model without the metadata entries whose key starts with `prefix`, and those
/// entries: the scene index is read once this way, and ONNX Runtime, which would copy
/// the metadata into every session, never sees it.
pub fn split_off(model: &[u8], prefix: &str) -> Result<(Vec<u8>, Entries), MetadataError> {
    let (mut out, mut taken) = (Vec::with_capacity(model.len()), Vec::new());
    for field in fields(model) {
        match field? {
            Field { entry: Some((key, value)), .. } if key.starts_with(prefix) => taken.push((key, value)),
            Field { bytes, .. } => out.extend_from_slice(bytes),
        }
    }
    Ok((out, taken))
}

/// The value of the metadata entry `key`, when the model has one.
pub fn metadata_value(model: &[u8], key: &str) -> Result<Option<String>, MetadataError> {
    for field in fields(model) {
        if let Field { entry: Some((k, value)), .. } = field? {
            if k == key {
                return Ok(Some(value));
            }
        }
    }
    Ok(None)
}

/// Largest metadata entry read from a file (a scene index of 100 k frames is ~60 MB).
const MAX_ENTRY_BYTES: u64 = 256 << 20;

/// Longest key read from a file before deciding whether to skip its entry.
const MAX_KEY_BYTES: u64 = 64 << 10;

/// The metadata entries of a model file whose key starts with none of `skipped`, read
/// without reading the rest: every other field (the graph and its weights) and every
/// skipped entry (a scene index, a map: tens of MB) is passed by seeking, so naming
/// the scene of a 90 MB file reads a few KiB. The repository knows every file's scene
/// this way before it loads any. Every length the file declares is held against the
/// file's own length before anything is allocated for it.
///
/// `file` is read from where it is, `len` bytes long (as its check found it: a file
/// that grew since is read to that length only).
pub fn read_file_metadata(file: std::fs::File, len: u64, skipped: &[&str]) -> std::io::Result<Vec<(String, String)>> {
    use std::io::{BufReader, Read, Seek};
    let invalid = |e: MetadataError| std::io::Error::new(std::io::ErrorKind::InvalidData, e.to_string());
    let mut reader = BufReader::with_capacity(16 << 10, file);
    let read_varint = |reader: &mut BufReader<std::fs::File>| -> std::io::Result<Option<u64>> {
        let mut value = 0u64;
        for (i, shift) in (0..64).step_by(7).enumerate() {
            let mut byte = [0u8];
            if reader.read(&mut byte)? == 0 {
                return if i == 0 { Ok(None) } else { Err(invalid(MetadataError::Truncated)) };
            }
            value |= u64::from(byte[0] & 0x7f) << shift;
            if byte[0] & 0x80 == 0 {
                return Ok(Some(value));
            }
        }
        Err(invalid(MetadataError::Truncated))
    };
    let mut entries = Vec::new();
    while let Some(tag) = read_varint(&mut reader)? {
        let skip = match tag & 7 {
            0 => {
                read_varint(&mut reader)?.ok_or_else(|| invalid(MetadataError::Truncated))?;
                0
            }
            1 => 8,
            5 => 4,
            2 => read_varint(&mut reader)?.ok_or_else(|| invalid(MetadataError::Truncated))?,
            other => return Err(invalid(MetadataError::WireType(other))),
        };
        let end = reader.stream_position()?.checked_add(skip).filter(|end| *end <= len);
        let end = end.ok_or_else(|| invalid(MetadataError::Truncated))?;
        if tag & 7 == 2 && tag >> 3 == METADATA_PROPS && skip <= MAX_ENTRY_BYTES {
            // The key first (StringStringEntryProto's field 1, as every writer puts it):
            // an entry to skip is then passed by seeking, its value never read.
            let start = reader.stream_position()?;
            let key = match (read_varint(&mut reader)?, read_varint(&mut reader)?) {
                (Some(0x0A), Some(key_len))
                    if key_len <= MAX_KEY_BYTES && reader.stream_position()? + key_len <= end =>
                {
                    let mut key = vec![0u8; key_len as usize];
                    reader.read_exact(&mut key).map_err(|_| invalid(MetadataError::Truncated))?;
                    Some(String::from_utf8(key).map_err(|_| invalid(MetadataError::NotUtf8))?)
                }
                _ => None,
            };
            if key.as_deref().is_some_and(|key| skipped.iter().any(|prefix| key.starts_with(prefix))) {
                reader.seek(std::io::SeekFrom::Start(end))?;
                continue;
            }
            reader.seek(std::io::SeekFrom::Start(start))?;
            let mut body = vec![0u8; skip as usize];
            reader.read_exact(&mut body).map_err(|_| invalid(MetadataError::Truncated))?;
            let (key, value) = entry(&body).map_err(invalid)?;
            if !skipped.iter().any(|prefix| key.starts_with(prefix)) {
                entries.push((key, value));
            }
        } else {
            let here = reader.stream_position()?;
            reader.seek_relative((end - here) as i64)?;
        }
    }
    Ok(entries)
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

    fn read_path(path: &std::path::Path, skipped: &[&str]) -> std::io::Result<Vec<(String, String)>> {
        let file = std::fs::File::open(path)?;
        let len = file.metadata()?.len();
        read_file_metadata(file, len, skipped)
    }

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
    fn a_file_s_metadata_is_read_past_the_fields_it_skips() {
        let dir = std::env::temp_dir().join(format!("effloc-metadata-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let mut bytes = vec![0x08, 0x07];
        put_field(&mut bytes, 7, &vec![0xAB; 100_000]); // a "graph" to skip
        bytes.extend(model(&[("effloc.scene", "attic"), ("effloc.index", "big")]));
        std::fs::write(dir.join("m.onnx"), &bytes).unwrap();
        let entries = read_path(&dir.join("m.onnx"), &["effloc.index"]).unwrap();
        assert_eq!(entries, vec![("effloc.scene".to_string(), "attic".to_string())]);
        std::fs::write(dir.join("short.onnx"), &bytes[..50_000]).unwrap();
        let error = read_path(&dir.join("short.onnx"), &["effloc.index"]).unwrap_err();
        assert!(error.to_string().contains("ends inside a field"), "{error}");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn declared_lengths_are_checked_against_the_file_before_anything_is_allocated() {
        let dir = std::env::temp_dir().join(format!("effloc-metadata-lengths-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        // A 20-byte file whose metadata entry declares 200 MiB (under the entry cap):
        // refused as truncated from its length, not read into a 200 MiB buffer.
        let mut bytes = vec![0x08, 0x07, (METADATA_PROPS << 3 | 2) as u8];
        put_varint(&mut bytes, 200 << 20);
        bytes.extend_from_slice(b"\x0a\x0beffloc.scene");
        std::fs::write(dir.join("liar.onnx"), &bytes).unwrap();
        let error = read_path(&dir.join("liar.onnx"), &[]).unwrap_err();
        assert!(error.to_string().contains("ends inside a field"), "{error}");
        // An entry whose key is skipped is passed by seeking; one whose key would run
        // past its entry is read whole (and then refused by the entry parser).
        let mut big = vec![0x08, 0x07];
        big.extend(model(&[("effloc.map", &"M".repeat(1 << 20)), ("effloc.scene", "attic")]));
        std::fs::write(dir.join("map.onnx"), &big).unwrap();
        let entries = read_path(&dir.join("map.onnx"), &["effloc.index", "effloc.map"]).unwrap();
        assert_eq!(entries, vec![("effloc.scene".to_string(), "attic".to_string())]);
        let mut bad_key = vec![0x08, 0x07, (METADATA_PROPS << 3 | 2) as u8, 4, 0x0A, 0x7F, b'a', b'b'];
        bad_key.extend_from_slice(&[0; 4]);
        std::fs::write(dir.join("bad-key.onnx"), &bad_key).unwrap();
        assert!(read_path(&dir.join("bad-key.onnx"), &[]).is_err());
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn an_entry_is_replaced_where_it_exists_and_appended_where_it_does_not() {
        let before = model(&[("effloc.scene", "room")]);
        let added = with_entry(&before, "effloc.map", "AAAA").unwrap();
        assert_eq!(metadata_value(&added, "effloc.map").unwrap().as_deref(), Some("AAAA"));
        assert_eq!(metadata_value(&added, "effloc.scene").unwrap().as_deref(), Some("room"));
        let replaced = with_entry(&added, "effloc.map", "BB").unwrap();
        let (rest, taken) = split_off(&replaced, "effloc.map").unwrap();
        assert_eq!(taken, vec![("effloc.map".to_string(), "BB".to_string())]);
        assert_eq!(rest, before);
    }

    #[test]
    fn a_missing_key_or_a_truncated_file_is_an_error() {
        let m = model(&[("effloc.scene", "room")]);
        assert!(matches!(with_metadata(&m, &[("effloc.other", "x")]), Err(MetadataError::MissingKey(_))));
        assert!(matches!(with_metadata(&m[..m.len() - 3], &[]), Err(MetadataError::Truncated)));
    }
}
