//! The images people really send (tests/fixtures/variants: CMYK, progressive and
//! arithmetic-coded JPEGs, trailing bytes, EXIF orientation, RGBA, grey+alpha, grey,
//! paletted and 16-bit PNGs), each against the Pillow + torchvision reference of
//! `python -m effloc.tools.image_fixtures`.

use crate::common;

use common::{angle_deg, Quat, Server};
use reqwest::Client;
use serde::Deserialize;
use serde_json::Value;

#[derive(Debug, Deserialize)]
struct Golden {
    output: [f64; 6],
    position: [f64; 3],
    orientation: Quat,
}

#[derive(Debug, Deserialize)]
struct Variant {
    file: String,
    mode: String,
    #[serde(flatten)]
    golden: Golden,
    exif_applied: Option<Golden>,
}

fn variants() -> Vec<Variant> {
    #[derive(Deserialize)]
    struct Doc {
        frames: Vec<Variant>,
    }
    let text = std::fs::read_to_string(common::fixtures().join("variants/golden.json")).expect("variants/golden.json");
    serde_json::from_str::<Doc>(&text).expect("golden.json parses").frames
}

async fn relocalize(client: &Client, server: &Server, file: &str) -> Value {
    let bytes = std::fs::read(common::fixtures().join("variants").join(file)).unwrap();
    let content_type = if file.ends_with(".png") { "image/png" } else { "image/jpeg" };
    let r = client.post(server.url("/v1/relocalize")).header("content-type", content_type).body(bytes).send();
    let r = r.await.expect("answered");
    let status = r.status();
    let body: Value = r.json().await.unwrap();
    assert_eq!(status, 200, "{file}: {body}");
    body
}

/// (|d position| m, |d log q|, angle deg) between an answer and a golden output.
fn difference(body: &Value, golden: &Golden) -> (f64, f64, f64) {
    let (mut position, mut log_q) = (0f64, 0f64);
    for i in 0..3 {
        position = position.max((body["position"][i].as_f64().unwrap() - golden.position[i]).abs());
        log_q = log_q.max((body["log_quaternion"][i].as_f64().unwrap() - golden.output[3 + i]).abs());
    }
    let orientation: Quat = serde_json::from_value(body["orientation"].clone()).unwrap();
    (position, log_q, angle_deg(orientation, golden.orientation))
}

fn assert_matches(file: &str, (position, log_q, angle): (f64, f64, f64)) {
    println!("{file:<26} |dposition| {position:.1e} m  |dlog q| {log_q:.1e}  angle {angle:.1e} deg");
    // Decoding and preprocessing as Pillow + torchvision do, bit for bit; what is left
    // is ONNX Runtime vs PyTorch float rounding (as for tests/fixtures/golden.json).
    assert!(position <= 1e-4 && log_q <= 1e-5 && angle <= 1e-3, "{file} differs from the reference");
}

#[tokio::test(flavor = "multi_thread")]
async fn every_variant_gets_the_reference_pose() {
    let server = Server::start(&[]);
    server.wait_ready().await;
    let client = Client::new();
    let variants = variants();
    assert!(variants.len() >= 13, "the fixtures are incomplete");
    for variant in &variants {
        let body = relocalize(&client, &server, &variant.file).await;
        println!("{} is Pillow mode {}", variant.file, variant.mode);
        assert_matches(&variant.file, difference(&body, &variant.golden));
    }
}

/// Ignored by default, as the reference ignores it; `--exif-orientation apply`
/// turns the frame upright first, as `ImageOps.exif_transpose` does.
#[tokio::test(flavor = "multi_thread")]
async fn exif_orientation_is_ignored_unless_asked_for() {
    let rotated = variants().into_iter().find(|v| v.file == "exif_rotated.jpg").expect("exif_rotated.jpg");
    let applied = rotated.exif_applied.as_ref().expect("its transposed golden");
    let server = Server::start(&["--exif-orientation", "apply"]);
    server.wait_ready().await;
    let body = relocalize(&Client::new(), &server, &rotated.file).await;
    assert_matches("exif_rotated.jpg, applied", difference(&body, applied));
    let ignored = difference(&body, &rotated.golden);
    assert!(ignored.0 > 1e-3, "applying the orientation changed nothing: the test proves nothing");
}

/// Found by fuzzing (fuzz/corpus/decode): a PNG whose palette is shorter than one
/// entry made the png crate panic, which the service answered 500. It is a bad image.
#[tokio::test(flavor = "multi_thread")]
async fn a_malformed_palette_is_a_400_not_a_500() {
    let server = Server::start(&[]);
    server.wait_ready().await;
    let bytes = std::fs::read(common::fixtures().join("variants/malformed_palette.png")).unwrap();
    let r = Client::new().post(server.url("/v1/relocalize")).header("content-type", "image/png").body(bytes).send();
    let r = r.await.expect("answered");
    let status = r.status();
    let body: Value = r.json().await.unwrap();
    assert_eq!((status.as_u16(), body["error"]["code"].as_str()), (400, Some("undecodable_image")), "{body}");
}

/// A 152 kB progressive JPEG declaring 7000 x 7000 pixels in 100 scans (0.55 s of a
/// core in libjpeg-turbo) is refused 422 `image_too_complex` from its scans and header,
/// at once, and a normal frame after it is served.
#[tokio::test(flavor = "multi_thread")]
async fn a_progressive_jpeg_of_too_many_scans_for_its_size_is_refused_undecoded() {
    let server = Server::start(&[]);
    server.wait_ready().await;
    let client = Client::new();
    let bytes = std::fs::read(common::fixtures().join("hostile/progressive-100-scans-7000x7000.jpg")).unwrap();
    let mut elapsed = Vec::new();
    for _ in 0..4 {
        let started = std::time::Instant::now();
        let r = client.post(server.url("/v1/relocalize")).header("content-type", "image/jpeg").body(bytes.clone());
        let r = r.send().await.expect("answered");
        elapsed.push(started.elapsed());
        let status = r.status().as_u16();
        let body: Value = r.json().await.unwrap();
        assert_eq!((status, body["error"]["code"].as_str()), (422, Some("image_too_complex")), "{body}");
        assert!(body["error"]["message"].as_str().unwrap().contains("100 scans"), "{body}");
    }
    elapsed.sort();
    println!("100-scan 7000 x 7000 progressive JPEG refused in {:?} (median of 4)", elapsed[2]);
    assert!(elapsed[2] < std::time::Duration::from_millis(300), "{elapsed:?}: decoded before it was refused?");
    relocalize(&client, &server, "progressive.jpg").await;
}
