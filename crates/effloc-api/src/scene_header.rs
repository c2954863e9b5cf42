//! The scene metadata of a gRPC call (`x-effloc-scene`, see `service::routing` for
//! why balancers need it), read from tonic's metadata.

use tonic::metadata::MetadataMap;

use effloc_service::routing::{SceneHeaderError, SCENE_HEADER};

/// The call's `x-effloc-scene` metadata: absent, or the text it holds.
pub(crate) fn scene_header(metadata: &MetadataMap) -> Result<Option<String>, SceneHeaderError> {
    match metadata.get(SCENE_HEADER) {
        None => Ok(None),
        Some(value) => value.to_str().map(|s| Some(s.to_string())).map_err(|_| SceneHeaderError::NotText),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_header_is_read_from_the_metadata() {
        let mut metadata = MetadataMap::new();
        assert_eq!(scene_header(&metadata), Ok(None));
        metadata.insert(SCENE_HEADER, "atrium".parse().unwrap());
        assert_eq!(scene_header(&metadata), Ok(Some("atrium".to_string())));
        metadata.insert(SCENE_HEADER, tonic::metadata::MetadataValue::try_from(&b"caf\xc3\xa9"[..]).unwrap());
        assert_eq!(scene_header(&metadata), Err(SceneHeaderError::NotText));
    }
}
