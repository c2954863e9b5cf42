//! Which scene a request is for. HTTP names it in the path, where a balancer can hash
//! on it (`hash $request_uri consistent`); gRPC's path is the method, and the scene is
//! inside the protobuf message, which balancers do not read. So a gRPC client behind a
//! sharding balancer also sends the scene as the `x-effloc-scene` metadata, the
//! balancer hashes on that header (deploy/nginx/scene-sharding.conf), and the front
//! door checks that the two agree: a call routed by one scene and answered for another
//! would load the other scene on a pod that is not its own, silently.

use effloc_scenes::names::echoed;

/// The metadata key balancers hash gRPC calls on.
pub const SCENE_HEADER: &str = "x-effloc-scene";

/// Why a call's scene header cannot be used.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum SceneHeaderError {
    /// Not text a scene name can be.
    #[error("the {SCENE_HEADER} metadata is not printable ASCII")]
    NotText,
    /// Present and empty.
    #[error("the {SCENE_HEADER} metadata is empty; send the scene's name or no such metadata")]
    Empty,
    /// The metadata and the message name different scenes.
    #[error(
        "the {SCENE_HEADER} metadata names scene `{header}`, the request scene `{message}`; \
         a balancer routes by the metadata, so they must agree"
    )]
    Mismatch {
        /// The scene the metadata names.
        header: String,
        /// The scene the message names.
        message: String,
    },
}

/// The scene a frame is for: the message's, or (the message naming none) the header's;
/// `None` is the default scene. A header that names another scene than the message is
/// refused.
pub fn routed_scene<'a>(header: Option<&'a str>, message: &'a str) -> Result<Option<&'a str>, SceneHeaderError> {
    match (header, message) {
        (Some(""), _) => Err(SceneHeaderError::Empty),
        (None, "") => Ok(None),
        (None, message) => Ok(Some(message)),
        (Some(header), "") => Ok(Some(header)),
        (Some(header), message) if header == message => Ok(Some(message)),
        (Some(header), message) => Err(SceneHeaderError::Mismatch { header: echoed(header), message: echoed(message) }),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn without_the_header_the_message_names_the_scene() {
        assert_eq!(routed_scene(None, ""), Ok(None));
        assert_eq!(routed_scene(None, "lobby"), Ok(Some("lobby")));
    }

    #[test]
    fn the_header_names_the_scene_the_message_leaves_out() {
        assert_eq!(routed_scene(Some("lobby"), ""), Ok(Some("lobby")));
        assert_eq!(routed_scene(Some("lobby"), "lobby"), Ok(Some("lobby")));
    }

    #[test]
    fn a_header_that_disagrees_with_the_message_is_refused() {
        let error = routed_scene(Some("lobby"), "garage").unwrap_err();
        assert_eq!(error, SceneHeaderError::Mismatch { header: "lobby".into(), message: "garage".into() });
        assert!(error.to_string().contains("`lobby`") && error.to_string().contains("`garage`"));
        assert_eq!(routed_scene(Some(""), "garage"), Err(SceneHeaderError::Empty));
    }
}
