//! Geometric refinement against a real `effloc serve`: the shipped model with its map
//! (models/zoo: `effloc map attach` makes the one file served) and held-out frames of
//! the shipped room with their true poses (.cache/test-room, rendered by
//! `scripts/setup.sh --test`). Refined poses land within centimetres; HTTP, gRPC and
//! `effloc map evaluate` answer the same poses; a request can opt out or bring its own
//! camera, and a malformed camera is a 400; a model without a map answers as before;
//! a corrupt map stops the model from loading with the reason; the front page's example
//! answers as it says; the old in-scene gate, asked for, still refuses before matching;
//! features extracted while the network runs give the poses of features extracted after it;
//! matching spread over the idle cores for a lone request gives the poses of one thread;
//! a map built from depth carries every second frame's view (`EFFMAP02`), one built
//! without them is the format before views (`EFFMAP01`).

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use crate::common;

use common::{openapi_validator, scratch_dir, Server};
use effloc::api::grpc::pb::relocalizer_client::RelocalizerClient;
use effloc::api::grpc::pb::{Intrinsics, RefineMode, RelocalizeRequest};
use serde_json::Value;
use tonic::Code;

fn root() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

/// The held-out frames (test walk 5 of the shipped room) and their true poses.
fn frames() -> Vec<(PathBuf, [f64; 3], [f64; 4])> {
    let folder = root().join(".cache/test-room");
    let views = effloc::geometry::sevenscenes::read_split(&folder, "test")
        .unwrap_or_else(|e| panic!("{e}: run scripts/setup.sh --test, which renders them"));
    views.into_iter().map(|v| (v.colour, v.position, v.orientation)).collect()
}

/// The shipped model with its shipped map, attached once by the command users run.
fn mapped_model() -> &'static Path {
    static MODEL: OnceLock<PathBuf> = OnceLock::new();
    MODEL.get_or_init(|| {
        let out = scratch_dir("refinement-model").join("room.onnx");
        let status = std::process::Command::new(common::binary())
            .args(["map", "attach", "--model", "models/zoo/synthetic-room.onnx"])
            .args(["--map", "models/zoo/synthetic-room.effmap"])
            .args(["--confidence", "models/zoo/synthetic-room.map-confidence.json", "--out"])
            .arg(&out)
            .current_dir(root())
            .status()
            .expect("run effloc map attach");
        assert!(status.success(), "effloc map attach failed");
        out
    })
}

fn serve(model: &Path, extra: &[&str]) -> Server {
    let mut args: Vec<String> = vec!["--model".into(), model.display().to_string()];
    args.extend(extra.iter().map(|s| s.to_string()));
    Server::start_with(&args)
}

async fn post(server: &Server, image: &Path, query: &str) -> (u16, Value) {
    post_bytes(server, std::fs::read(image).unwrap(), query).await
}

async fn post_bytes(server: &Server, png: Vec<u8>, query: &str) -> (u16, Value) {
    let response = reqwest::Client::new()
        .post(server.url(&format!("/v1/relocalize{query}")))
        .header("content-type", "image/png")
        .body(png)
        .send()
        .await
        .expect("request sent");
    (response.status().as_u16(), response.json().await.expect("JSON answer"))
}

fn position(v: &Value) -> [f64; 3] {
    std::array::from_fn(|i| v[i].as_f64().expect("a number"))
}

fn quaternion(v: &Value) -> [f64; 4] {
    ["w", "x", "y", "z"].map(|k| v[k].as_f64().expect("a number"))
}

fn distance(a: [f64; 3], b: [f64; 3]) -> f64 {
    (0..3).map(|i| (a[i] - b[i]).powi(2)).sum::<f64>().sqrt()
}

fn angle_deg(a: [f64; 4], b: [f64; 4]) -> f64 {
    effloc::geometry::rotation::angle_deg(a, b)
}

#[tokio::test]
async fn refined_poses_are_within_centimetres_and_http_grpc_and_evaluation_agree() {
    let server = serve(mapped_model(), &[]);
    server.wait_ready().await;
    let schema = openapi_validator("Relocalization");
    let mut grpc = RelocalizerClient::connect(format!("http://{}", server.grpc)).await.unwrap();
    let mut refined = 0;
    let mut answers = Vec::new();
    let mut errors = Vec::new();
    for (image, truth_p, truth_q) in frames() {
        let (status, answer) = post(&server, &image, "").await;
        assert_eq!(status, 200, "{answer}");
        assert!(schema.is_valid(&answer), "{answer}");
        let (p, q) = (position(&answer["position"]), quaternion(&answer["orientation"]));
        let refinement = &answer["refinement"];
        assert!(refinement["frames"].as_array().is_some_and(|f| !f.is_empty()), "{answer}");
        if answer["pose_source"] == "refined" {
            refined += 1;
            assert!(refinement.get("reason").is_none(), "{answer}");
            // Most land within a centimetre; a frame that sees little texture, within a few.
            assert!(distance(p, truth_p) < 0.10 && angle_deg(q, truth_q) < 2.0, "{}: {answer}", image.display());
            errors.push(distance(p, truth_p));
            assert!(refinement["inliers"].as_u64().unwrap() >= 30, "{answer}");
            // The network's pose is metre-level, and said apart.
            let regressed = position(&answer["regressed"]["position"]);
            assert!(distance(regressed, truth_p) > 0.1, "{answer}");
            assert!(answer["timing"]["refine_ms"].as_f64().unwrap() > 0.0);
            // The calibrated map vouches for the pose: centimetres expected, a score
            // above any metre-level pose's (which score about 0.5).
            let c = &answer["confidence"];
            assert_eq!((c["basis"].as_str(), c["in_scene"].as_bool()), (Some("geometry"), Some(true)), "{answer}");
            assert!(c["expected_error"]["position_m"].as_f64().unwrap() < 0.05, "{answer}");
            assert!(c["score"].as_f64().unwrap() > 0.9, "{answer}");
            let deviation = &refinement["uncertainty"];
            assert!(deviation["position_m"].as_f64().unwrap() > 0.0, "{answer}");
            // A view of the room, not of one flat patch: its inliers are off one plane
            // or spread over the image.
            let (plane, coverage) =
                (refinement["plane_share"].as_f64().unwrap(), refinement["coverage"].as_f64().unwrap());
            assert!((0.0..=1.0).contains(&plane) && coverage > 0.0 && coverage <= 1.0, "{answer}");
            assert!(plane < 0.95 || coverage >= 0.26, "{answer}");
            // The shipped map carries its frames' coarse views: the image, seen from the
            // pose, shows what the mapped frames near it show.
            let agreement = refinement["view_agreement"].as_f64().unwrap();
            assert!(agreement > 0.5 && agreement <= 1.0, "{answer}");
            assert!(plane < 0.95 || agreement >= 0.80, "{answer}");
        } else {
            assert_eq!(answer["pose_source"], "regressed");
            assert!(refinement["reason"].is_string() && answer.get("regressed").is_none(), "{answer}");
            assert_eq!(answer["confidence"]["basis"], "descriptor", "{answer}");
        }
        // gRPC: the same pose, the same source.
        let request = RelocalizeRequest { image: std::fs::read(&image).unwrap(), ..Default::default() };
        let g = grpc.relocalize(request).await.unwrap().into_inner();
        let gp = g.position.unwrap();
        assert!(distance([gp.x, gp.y, gp.z], p) < 1e-9, "{}: gRPC {gp:?}, HTTP {p:?}", image.display());
        assert_eq!(g.pose_source, answer["pose_source"].as_str().unwrap());
        let gr = g.refinement.expect("gRPC says what refinement did");
        assert_eq!(u64::from(gr.inliers), refinement["inliers"].as_u64().unwrap());
        assert_eq!(gr.reason, refinement["reason"].as_str().unwrap_or(""));
        // JSON's decimal text parses back to within an ulp.
        assert!((gr.plane_share - refinement["plane_share"].as_f64().unwrap_or(0.0)).abs() < 1e-12);
        assert!((gr.coverage - refinement["coverage"].as_f64().unwrap_or(0.0)).abs() < 1e-12);
        assert_eq!(gr.view_agreement.is_some(), refinement.get("view_agreement").is_some(), "{answer}");
        assert!(
            (gr.view_agreement.unwrap_or(0.0) - refinement["view_agreement"].as_f64().unwrap_or(0.0)).abs() < 1e-12
        );
        let gc = g.confidence.expect("gRPC answers the confidence");
        assert_eq!(gc.basis, answer["confidence"]["basis"].as_str().unwrap());
        assert!((gc.score - answer["confidence"]["score"].as_f64().unwrap()).abs() < 1e-12);
        answers.push((image, p));
    }
    // 11 of these 12 refine (the last sees too little texture): a regression shows here.
    assert!(refined >= 9, "{refined} of 12 refined");
    errors.sort_by(f64::total_cmp);
    assert!(errors[errors.len() / 2] < 0.01, "median refined error {} m", errors[errors.len() / 2]);
    // The evaluation command runs the same pipeline and answers the same poses.
    let csv = scratch_dir("refinement-evaluate").join("rows.csv");
    let out = std::process::Command::new(common::binary())
        .args(["map", "evaluate", "--model"])
        .arg(mapped_model())
        .args(["--data", ".cache/test-room", "--csv"])
        .arg(&csv)
        .current_dir(root())
        .output()
        .expect("run effloc map evaluate");
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let report = String::from_utf8_lossy(&out.stdout);
    assert!(report.contains(&format!("refined {refined} of 12")), "{report}");
    let text = std::fs::read_to_string(&csv).unwrap();
    let header: Vec<&str> = text.lines().next().unwrap().split(',').collect();
    let col = |name: &str| header.iter().position(|h| *h == name).unwrap();
    for (line, (image, p)) in text.lines().skip(1).zip(&answers) {
        let cells: Vec<&str> = line.split(',').collect();
        assert!(image.ends_with(cells[col("name")]), "{} vs {}", image.display(), cells[0]);
        let evaluated = ["ans_tx", "ans_ty", "ans_tz"].map(|c| cells[col(c)].parse::<f64>().unwrap());
        // The CSV keeps 6 decimals.
        assert!(distance(evaluated, *p) < 2e-6, "{}: evaluate {evaluated:?}, served {p:?}", image.display());
    }
    let metrics = reqwest::get(server.url("/metrics")).await.unwrap().text().await.unwrap();
    let counted = common::metric(&metrics, r#"effloc_refinements_total{outcome="refined",scene="synthetic-room"}"#);
    // HTTP and gRPC each refined them.
    assert_eq!(counted, Some(2.0 * refined as f64), "{metrics}");
}

#[tokio::test]
async fn a_request_opts_out_or_brings_its_camera_and_a_malformed_camera_is_400() {
    let server = serve(mapped_model(), &[]);
    server.wait_ready().await;
    let (image, truth, _) = frames().into_iter().next().unwrap();
    let (_, refined) = post(&server, &image, "").await;
    assert_eq!(refined["pose_source"], "refined", "{refined}");
    let (status, plain) = post(&server, &image, "?refine=false").await;
    assert_eq!(status, 200);
    assert_eq!(plain["pose_source"], "regressed");
    assert!(plain.get("refinement").is_none() && plain.get("regressed").is_none(), "{plain}");
    assert_eq!(plain["timing"]["refine_ms"], 0.0);
    assert_eq!(position(&plain["position"]), position(&refined["regressed"]["position"]));
    // The room's own camera, given explicitly (commas encoded, as clients send them).
    let (status, own) = post(&server, &image, "?intrinsics=525%2C525%2C319.5%2C239.5&refine=true").await;
    assert_eq!((status, own["pose_source"].as_str()), (200, Some("refined")), "{own}");
    assert!(distance(position(&own["position"]), truth) < 0.05);
    // A focal length 10 % too long: PnP would move the camera ~0.35 m along its axis
    // with inliers that fit as well; the focal length they ask for gives it away.
    let (status, off) = post(&server, &image, "?intrinsics=577.5,577.5,319.5,239.5").await;
    assert_eq!((status, off["pose_source"].as_str()), (200, Some("regressed")), "{off}");
    assert_eq!(off["refinement"]["reason"], "focal_mismatch", "{off}");
    let asked = off["refinement"]["detail"]["focal_ratio"].as_f64().unwrap();
    assert!((asked - 525.0 / 577.5).abs() < 0.03, "the inliers ask for 525 px: {off}");
    assert!((refined["refinement"]["focal_ratio"].as_f64().unwrap() - 1.0).abs() < 0.05, "{refined}");
    for (query, code) in [
        ("?intrinsics=525,525,319.5", "invalid_intrinsics"),
        ("?intrinsics=525,0,319.5,239.5", "invalid_intrinsics"),
        // A principal point outside this 640 x 480 image: known once it is decoded.
        ("?intrinsics=525,525,900,239.5", "invalid_intrinsics"),
        ("?refine=maybe", "invalid_parameter"),
    ] {
        let (status, error) = post(&server, &image, query).await;
        assert_eq!((status, error["error"]["code"].as_str()), (400, Some(code)), "{query}: {error}");
    }
    // A square crop (columns 80..560) is another camera: without its intrinsics the
    // regressed pose answers; with them (the principal point moved by the crop) it refines.
    let mut square = Vec::new();
    image::open(&image)
        .unwrap()
        .crop_imm(80, 0, 480, 480)
        .write_to(&mut std::io::Cursor::new(&mut square), image::ImageFormat::Png)
        .unwrap();
    let (status, unknown) = post_bytes(&server, square.clone(), "").await;
    assert_eq!((status, unknown["pose_source"].as_str()), (200, Some("regressed")), "{unknown}");
    assert_eq!(unknown["refinement"]["reason"], "unknown_camera", "{unknown}");
    let (status, cropped) = post_bytes(&server, square, "?intrinsics=525,525,239.5,239.5").await;
    assert_eq!((status, cropped["pose_source"].as_str()), (200, Some("refined")), "{cropped}");
    assert!(distance(position(&cropped["position"]), truth) < 0.05, "{cropped}");
    let mut grpc = RelocalizerClient::connect(format!("http://{}", server.grpc)).await.unwrap();
    let bytes = std::fs::read(&image).unwrap();
    let bad = RelocalizeRequest {
        image: bytes.clone(),
        intrinsics: Some(Intrinsics { fx: -1.0, fy: 525.0, cx: 319.5, cy: 239.5 }),
        ..Default::default()
    };
    let status = grpc.relocalize(bad).await.unwrap_err();
    assert_eq!(status.code(), Code::InvalidArgument);
    assert!(status.message().starts_with("invalid_intrinsics"), "{}", status.message());
    let off = RelocalizeRequest { image: bytes, refine: RefineMode::RefineOff.into(), ..Default::default() };
    let answer = grpc.relocalize(off).await.unwrap().into_inner();
    assert_eq!(answer.pose_source, "regressed");
    assert!(answer.refinement.is_none());
}

#[tokio::test]
async fn a_model_without_a_map_answers_as_before() {
    let server = serve(&root().join("models/zoo/synthetic-room.onnx"), &["--refine", "on"]);
    server.wait_ready().await;
    let (image, _, _) = frames().into_iter().next().unwrap();
    let (status, answer) = post(&server, &image, "?refine=true").await;
    assert_eq!(status, 200);
    assert!(openapi_validator("Relocalization").is_valid(&answer), "{answer}");
    assert_eq!(answer["pose_source"], "regressed");
    assert!(answer.get("refinement").is_none() && answer.get("regressed").is_none(), "{answer}");
    assert!(answer["confidence"].is_object());
}

#[test]
fn a_corrupt_map_stops_the_model_from_loading_with_the_reason() {
    let dir = scratch_dir("refinement-corrupt");
    let model = std::fs::read(root().join("models/zoo/synthetic-room.onnx")).unwrap();
    let mut map = std::fs::read(root().join("models/zoo/synthetic-room.effmap")).unwrap();
    let middle = map.len() / 2;
    map[middle] ^= 0x40;
    use base64::Engine as _;
    let value = base64::engine::general_purpose::STANDARD.encode(&map);
    let corrupt = dir.join("corrupt.onnx");
    std::fs::write(&corrupt, effloc::onnx_metadata::with_entry(&model, "effloc.map", &value).unwrap()).unwrap();
    let out = std::process::Command::new(common::binary())
        .args(["serve", "--addr", "127.0.0.1:0", "--grpc-addr", "127.0.0.1:0", "--model"])
        .arg(&corrupt)
        .output()
        .expect("run effloc");
    assert!(!out.status.success(), "a model with a corrupt map served");
    let stderr = String::from_utf8_lossy(&out.stderr);
    let last = stderr.lines().last().unwrap_or_default();
    assert!(last.contains("corrupt.onnx") && last.contains("scene map: corrupt"), "{stderr}");
}

/// The front page's example, as it says: the committed frame of the room (a JPEG of
/// test walk 5's frame 4) is refined to within a centimetre of its true position where
/// the network was metre-level, with a confidence that expects centimetres; a street
/// photo is judged out of the scene and not refined.
#[tokio::test]
async fn the_readmes_example_answers_as_it_says() {
    let server = serve(mapped_model(), &[]);
    server.wait_ready().await;
    let send = |name: &'static str| {
        let url = server.url("/v1/relocalize");
        async move {
            let response = reqwest::Client::new()
                .post(url)
                .header("content-type", "image/jpeg")
                .body(common::fixture(name))
                .send()
                .await
                .expect("request sent");
            assert_eq!(response.status(), 200);
            response.json::<Value>().await.expect("JSON answer")
        }
    };
    let truth = [5.058950, 2.600473, 1.571031]; // seq-05/frame-000004.pose.txt
    let room = send("room_640x480_q90.jpg").await;
    assert_eq!(room["pose_source"], "refined", "{room}");
    assert!(distance(position(&room["position"]), truth) < 0.01, "{room}");
    assert!(distance(position(&room["regressed"]["position"]), truth) > 0.5, "{room}");
    let expected = room["confidence"]["expected_error"]["position_m"].as_f64().unwrap();
    assert!(expected < 0.02 && room["confidence"]["in_scene"] == true, "{room}");
    let street = send("street_640x480_q90.jpg").await;
    assert_eq!(
        (street["pose_source"].as_str(), street["confidence"]["in_scene"].as_bool()),
        (Some("regressed"), Some(false))
    );
    // Judged out of scene, it still reaches PnP (the geometry's checks decide, the
    // network is not asked), and the geometry finds no pose it could trust.
    assert_eq!(street["refinement"]["reason"], "few_inliers", "{street}");
    assert!(street["refinement"]["inliers"].as_u64().unwrap() < 30, "{street}");
}

/// `--refine-require-in-scene always` (the default before `planar` and `never`; `true` still reads as
/// it) refuses a frame the network judges out of scene before any matching, where the
/// default sends it to PnP: the same street photo, nothing spent on it.
#[tokio::test]
async fn the_old_gate_refuses_a_frame_judged_out_of_scene_before_matching() {
    let server = serve(mapped_model(), &["--refine-require-in-scene", "true"]);
    server.wait_ready().await;
    let response = reqwest::Client::new()
        .post(server.url("/v1/relocalize"))
        .header("content-type", "image/jpeg")
        .body(common::fixture("street_640x480_q90.jpg"))
        .send()
        .await
        .expect("request sent");
    assert_eq!(response.status(), 200);
    let street: Value = response.json().await.expect("JSON answer");
    assert_eq!(street["pose_source"], "regressed", "{street}");
    assert_eq!(street["refinement"]["reason"], "out_of_scene", "{street}");
    assert_eq!(
        (street["refinement"]["matches"].as_u64(), street["refinement"]["frames"].as_array().map(Vec::len)),
        (Some(0), Some(0))
    );
}

/// The frame's features are extracted while the network runs (every gate but the old
/// one, which must hear the network first): the same poses as features extracted after
/// it, and less time added after the network's answer than the refinement's work took.
#[tokio::test]
async fn features_extracted_beside_the_network_give_the_same_poses_as_after_it() {
    let beside = serve(mapped_model(), &[]);
    let after = serve(mapped_model(), &["--refine-require-in-scene", "always"]);
    beside.wait_ready().await;
    after.wait_ready().await;
    let (mut compared, mut added, mut work) = (0, Vec::new(), Vec::new());
    for (image, _, _) in frames() {
        let (sa, a) = post(&beside, &image, "").await;
        let (sb, b) = post(&after, &image, "").await;
        assert_eq!((sa, sb), (200, 200), "{a} {b}");
        let (ta, tb) = (&a["timing"]["refine_ms"], &b["timing"]["refine_ms"]);
        // After the network: the time it adds holds all of its work.
        let work_after = b["refinement"]["elapsed_ms"].as_f64().unwrap();
        assert!(tb.as_f64().unwrap() >= work_after, "{b}");
        if a["confidence"]["in_scene"] != true || a["pose_source"] != "refined" {
            continue; // the old gate refuses these before matching
        }
        compared += 1;
        assert_eq!(a["pose_source"], b["pose_source"], "{}: {a} {b}", image.display());
        assert!(distance(position(&a["position"]), position(&b["position"])) < 1e-12, "{a} {b}");
        assert_eq!(a["refinement"]["inliers"], b["refinement"]["inliers"]);
        assert_eq!(a["refinement"]["frames"], b["refinement"]["frames"]);
        added.push(ta.as_f64().unwrap());
        work.push(a["refinement"]["elapsed_ms"].as_f64().unwrap());
    }
    assert!(compared >= 9, "{compared} frames refined by both");
    added.sort_by(f64::total_cmp);
    work.sort_by(f64::total_cmp);
    let (added, work) = (added[added.len() / 2], work[work.len() / 2]);
    assert!(added < work, "median {added} ms added after the network, {work} ms of work: features not overlapped");
}

/// A request alone in the service spreads its matching over the idle cores (the default
/// takes the machine's; `--refine-alone-threads 1` never does): the same poses, inliers
/// and frames either way, and the counter of spread matchings says it happened.
#[tokio::test]
async fn matching_spread_over_idle_cores_gives_the_poses_of_one_thread() {
    let spread = serve(mapped_model(), &["--refine-alone-threads", "2"]);
    let alone = serve(mapped_model(), &["--refine-alone-threads", "1"]);
    spread.wait_ready().await;
    alone.wait_ready().await;
    let (mut posted, mut refined) = (0.0, 0);
    for (image, _, _) in frames() {
        let (sa, a) = post(&spread, &image, "").await;
        let (sb, b) = post(&alone, &image, "").await;
        assert_eq!((sa, sb), (200, 200), "{a} {b}");
        assert_eq!(a["pose_source"], b["pose_source"], "{}: {a} {b}", image.display());
        assert_eq!(position(&a["position"]), position(&b["position"]), "{a} {b}");
        assert_eq!(quaternion(&a["orientation"]), quaternion(&b["orientation"]), "{a} {b}");
        for field in ["matches", "inliers", "frames", "reason"] {
            assert_eq!(a["refinement"][field], b["refinement"][field], "{field}: {a} {b}");
        }
        posted += 1.0;
        refined += usize::from(a["pose_source"] == "refined");
    }
    assert!(refined >= 9, "{refined} frames refined");
    let lone = |server: &Server| {
        let server_url = server.admin_url("/metrics");
        async move {
            let text = reqwest::get(server_url).await.expect("metrics").text().await.expect("text");
            common::metric(&text, "effloc_lone_request_matchings_total").expect("the lone-matching counter")
        }
    };
    let spread_matchings = lone(&spread).await;
    assert!(spread_matchings >= refined as f64 && spread_matchings <= posted, "{spread_matchings} of {posted}");
    assert_eq!(lone(&alone).await, 0.0, "switched off");
}

/// `effloc map build` from registered depth: every second frame carries its coarse view
/// (the default), the report counts them and the file is an `EFFMAP02`; with
/// `--view-every 0` none does and the file is the format before views, point for point
/// the same map.
#[test]
fn a_map_built_from_depth_carries_every_second_frame_s_view() {
    let dir = scratch_dir("refinement-views");
    let build = |out: &Path, extra: &[&str]| -> Value {
        let run = std::process::Command::new(common::binary())
            .args(["map", "build", "--data"])
            .arg(root().join(".cache/test-room"))
            .args(["--split", "train", "--scene", "room", "--out"])
            .arg(out)
            .args(extra)
            .output()
            .expect("run effloc map build");
        assert!(run.status.success(), "{}", String::from_utf8_lossy(&run.stderr));
        serde_json::from_slice(&run.stdout).expect("the build's JSON report")
    };
    let (viewed, plain) = (dir.join("viewed.effmap"), dir.join("plain.effmap"));
    let with_views = build(&viewed, &[]);
    let without = build(&plain, &["--view-every", "0"]);
    let frames = with_views["frames"].as_u64().unwrap();
    assert!(frames >= 4, "{with_views}");
    assert_eq!(with_views["views"].as_u64(), Some(frames.div_ceil(2)), "{with_views}");
    assert_eq!(without["views"].as_u64(), Some(0), "{without}");
    assert_eq!(with_views["points"], without["points"], "the views change no point");
    let (viewed, plain) = (std::fs::read(&viewed).unwrap(), std::fs::read(&plain).unwrap());
    assert_eq!((&viewed[..8], &plain[..8]), (&b"EFFMAP02"[..], &b"EFFMAP01"[..]));
    // 40 x 30 cells, 5 bytes each, and a byte a frame saying whether a view follows.
    let grid = br#","views":{"columns":40,"rows":30}"#.len() as u64;
    assert_eq!(viewed.len() as u64, plain.len() as u64 + grid + frames + frames.div_ceil(2) * 6000);
    let read = effloc::geometry::SceneMap::from_bytes(&viewed).unwrap();
    assert_eq!(read.view_grid(), Some(effloc::geometry::view::ViewGrid::DEFAULT));
}
