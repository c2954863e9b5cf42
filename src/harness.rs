//! Entry points that the fuzz targets (`fuzz/`, cargo-fuzz on nightly) and their
//! replay on stable Rust (`tests/it/fuzz_replay.rs`) share: arbitrary bytes through the
//! code that meets untrusted input. Errors are expected; a panic, a hang, an
//! unbounded allocation or a non-finite tensor is a bug.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::OnceLock;

use axum::body::Body;
use axum::http::Request;

use crate::engine::model::ModelSpec;
use crate::image::decode::ImageLimits;
use crate::image::preprocess::Preprocessor;
use crate::pose::TranslationStats;

/// Small enough that one input decodes in milliseconds and memory stays bounded.
const FUZZ_LIMITS: ImageLimits = ImageLimits { max_pixels: 1 << 22, min_side: 8 };

fn spec() -> ModelSpec {
    ModelSpec {
        path: PathBuf::from("fuzz.onnx"),
        name: "fuzz".into(),
        variant: "tiny".into(),
        scene: "fuzz".into(),
        trained: false,
        precision: "fp32".into(),
        input_size: 32,
        resize: 40,
        crop: 32,
        interpolation: "bilinear".into(),
        mean: [0.5; 3],
        std: [0.25; 3],
        translation: TranslationStats { mean: [0.0; 3], std: [1.0; 3] },
        output_layout: String::new(),
        input_name: "image".into(),
        output_name: "pose".into(),
        descriptor: None,
        metadata: BTreeMap::new(),
    }
}

/// Decode and preprocess, exactly, DCT-scaled and with the EXIF orientation applied.
pub fn decode_and_preprocess(data: &[u8]) {
    static PREPROCESSORS: OnceLock<[Preprocessor; 3]> = OnceLock::new();
    let preprocessors = PREPROCESSORS.get_or_init(|| {
        let spec = spec();
        [
            Preprocessor::new(spec.preprocess_spec(), FUZZ_LIMITS),
            Preprocessor::new(spec.preprocess_spec(), FUZZ_LIMITS).with_dct_scaling(true),
            Preprocessor::new(spec.preprocess_spec(), FUZZ_LIMITS).with_exif_orientation(true),
        ]
    });
    for preprocessor in preprocessors {
        let mut out = vec![0f32; preprocessor.output_len()];
        if preprocessor.prepare(data, &mut out).is_ok() {
            assert!(out.iter().all(|v| v.is_finite()), "a preprocessed tensor holds a non-finite value");
        }
    }
}

/// The Content-Types the first input byte picks from: every accepted one, and some
/// that must be refused.
const CONTENT_TYPES: [Option<&str>; 8] = [
    Some("image/jpeg"),
    Some("image/png"),
    Some("application/octet-stream"),
    Some("multipart/form-data; boundary=XYZ"),
    Some("multipart/form-data"),
    Some("multipart/form-data; boundary="),
    Some("text/plain"),
    None,
];

/// An HTTP request body (after the first byte, which picks the Content-Type) through
/// the body and multipart handling of `POST /v1/relocalize`. A refusal must be a 4xx.
pub fn request_body(data: &[u8]) {
    let Some((&pick, body)) = data.split_first() else { return };
    let mut request = Request::builder().method("POST").uri("/v1/relocalize");
    if let Some(content_type) = CONTENT_TYPES[usize::from(pick) % CONTENT_TYPES.len()] {
        request = request.header("content-type", content_type);
    }
    let request = request.body(Body::from(body.to_vec())).expect("a valid request");
    let runtime = tokio::runtime::Builder::new_current_thread().build().expect("a runtime");
    let limit = body.len();
    if let Err(error) = runtime.block_on(crate::api::http::read_image(&(), request, limit)) {
        let status = crate::api::http::ApiError::from(error).status();
        assert!(status.is_client_error(), "a body was refused with {status}");
    }
}

/// A model file's bytes through every parser of what its metadata declares: the
/// protobuf walk, the scene index (`effloc.index*`), the scene map (`effloc.map`) and
/// the calibration beside it. A crafted file must be refused with an error, never
/// abort on an allocation its header sizes.
pub fn model_metadata(data: &[u8]) {
    let _ = crate::confidence::SceneIndex::split_from_model(data);
    if let Ok((_, _, entries)) = crate::geometry::SceneMap::split_from_model(data) {
        for (_, value) in entries {
            let _ = crate::confidence::geometric::GeometricCalibration::from_json(&value);
        }
    }
    let _ = crate::geometry::SceneMap::from_bytes(data);
}
