//! The scene index inside an export (`effloc.index*` metadata), parsed once per model
//! version, and the nearest-neighbour search over it.
//!
//! Layout (written by `python -m effloc.index`): `effloc.index` a JSON header (frame
//! count, descriptor width, K, floors, the calibration); `effloc.index.descriptors`
//! base64 of int8 codes [N, D] (each row L2-normalised, then scaled by 127 / max |x|);
//! `effloc.index.poses` base64 of little-endian f32 [N, 7] (x, y, z, qw, qx, qy, qz);
//! `effloc.index.names` the training images' names, one a line.

use base64::Engine as _;
use serde::Deserialize;

use effloc_core::onnx_metadata::{split_off, MetadataError};

/// Keys of the index in the model's metadata (all of them start with this).
pub const KEY_PREFIX: &str = "effloc.index";
const KEY_HEADER: &str = "effloc.index";
const KEY_DESCRIPTORS: &str = "effloc.index.descriptors";
const KEY_POSES: &str = "effloc.index.poses";
const KEY_NAMES: &str = "effloc.index.names";
const FORMAT: &str = "1";

/// Why a model file's scene index cannot be read: the version is refused at load.
#[derive(Debug, thiserror::Error)]
pub enum IndexError {
    /// The file's metadata cannot be read at all.
    #[error("scene index: {0}")]
    Model(#[from] MetadataError),
    /// One of the index's keys is absent (the others are there).
    #[error("scene index: metadata key `{0}` is missing")]
    Missing(&'static str),
    /// A key's value is not what the format says.
    #[error("scene index: `{key}` is not valid: {problem}")]
    Invalid {
        /// The metadata key.
        key: &'static str,
        /// What is wrong with its value.
        problem: String,
    },
    /// A format this build does not read.
    #[error("scene index: format {0:?} is not supported (this server reads format {FORMAT})")]
    Format(String),
}

/// What the score needs beyond the index, fitted on held-out frames at export.
#[derive(Debug, Clone, Deserialize, PartialEq)]
pub struct Calibration {
    /// in_scene: similarity >= threshold.
    pub threshold: f64,
    /// The calibration frames' median similarity (the score's midpoint).
    pub median_similarity: f64,
    /// ln err_m ~ c0 + c1 ln(agreement_m + floor_m) + c2 similarity.
    pub position_coef: [f64; 3],
    /// The same fit for the rotation error (degrees).
    pub rotation_coef: [f64; 3],
    /// The calibration frames' median errors.
    pub typical_error_m: f64,
    /// Their median rotation error, degrees.
    pub typical_error_deg: f64,
    /// How many calibration frames.
    pub frames: usize,
    /// Which frames it was fitted on, in words.
    pub source: String,
}

#[derive(Debug, Deserialize)]
struct Header {
    format: String,
    frames: usize,
    dim: usize,
    k: usize,
    descriptor: String,
    agreement_floor_m: f64,
    agreement_floor_deg: f64,
    gate_steps: f64,
    calibration: Calibration,
}

/// The training frames as the confidence sees them.
#[derive(Debug)]
pub struct SceneIndex {
    dim: usize,
    codes: Vec<i8>,
    /// Exact Euclidean norm of each row's codes.
    norms: Vec<f64>,
    poses: Vec<[f32; 7]>,
    names: Vec<String>,
    /// Nearest frames whose poses the agreement is measured against.
    pub k: usize,
    /// Which output the descriptors are (the export's word for it).
    pub descriptor: String,
    /// Added to the agreement before its log, metres (a pose that agrees exactly).
    pub agreement_floor_m: f64,
    /// The same in degrees.
    pub agreement_floor_deg: f64,
    /// How sharply the score falls below the in-scene threshold.
    pub gate_steps: f64,
    /// The fits made on held-out frames at export.
    pub calibration: Calibration,
}

/// One training frame near a query.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Neighbour {
    /// Its row in the index.
    pub frame: usize,
    /// Cosine of the two descriptors.
    pub similarity: f64,
}

impl SceneIndex {
    /// A model file's bytes -> (the model without its index, for ONNX Runtime, which
    /// would copy the metadata into every session; the index, if it has one).
    pub fn split_from_model(model: &[u8]) -> Result<(Vec<u8>, Option<SceneIndex>), IndexError> {
        let (rest, entries) = split_off(model, KEY_PREFIX)?;
        let index = SceneIndex::from_metadata(entries.iter().map(|(k, v)| (k.as_str(), v.as_str())))?;
        Ok((rest, index))
    }

    /// Random training frames (codes, poses, names) with a neutral calibration: what
    /// `effloc bench` times the search on at sizes no real scene here has.
    pub fn random(frames: usize, dim: usize, seed: u64) -> SceneIndex {
        let mut state = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        let mut next = move || {
            state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            (state >> 33) as u32
        };
        let codes: Vec<i8> = (0..frames * dim).map(|_| ((next() % 255) as i32 - 127) as i8).collect();
        let poses = (0..frames)
            .map(|_| std::array::from_fn(|i| if i >= 3 { f32::from(i == 3) } else { (next() % 1000) as f32 / 100.0 }))
            .collect();
        SceneIndex {
            dim,
            norms: codes.chunks_exact(dim).map(norm).collect(),
            codes,
            poses,
            names: (0..frames).map(|i| format!("frame-{i:06}.png")).collect(),
            k: 5,
            descriptor: "random".into(),
            agreement_floor_m: 0.05,
            agreement_floor_deg: 1.0,
            gate_steps: 4.0,
            calibration: Calibration {
                threshold: 0.5,
                median_similarity: 0.9,
                position_coef: [0.0, 1.0, 0.0],
                rotation_coef: [0.0, 1.0, 0.0],
                typical_error_m: 0.5,
                typical_error_deg: 10.0,
                frames: 0,
                source: "none (random)".into(),
            },
        }
    }

    /// The index in `entries` (the model's `effloc.index*` metadata); `None` when the
    /// model has none.
    pub(crate) fn from_metadata<'a>(
        entries: impl IntoIterator<Item = (&'a str, &'a str)>,
    ) -> Result<Option<SceneIndex>, IndexError> {
        let (mut header, mut descriptors, mut poses, mut names) = (None, None, None, None);
        for (key, value) in entries {
            match key {
                KEY_HEADER => header = Some(value),
                KEY_DESCRIPTORS => descriptors = Some(value),
                KEY_POSES => poses = Some(value),
                KEY_NAMES => names = Some(value),
                _ => {}
            }
        }
        let Some(header) = header else { return Ok(None) };
        let invalid = |key: &'static str, problem: String| IndexError::Invalid { key, problem };
        let header: Header = serde_json::from_str(header).map_err(|e| invalid(KEY_HEADER, e.to_string()))?;
        if header.format != FORMAT {
            return Err(IndexError::Format(header.format));
        }
        let (n, d) = (header.frames, header.dim);
        if n == 0 || d == 0 || header.k == 0 {
            return Err(invalid(KEY_HEADER, format!("frames {n}, dim {d} and k {} must be positive", header.k)));
        }
        // The header is the file's word, not a size to allocate: every length it
        // implies is computed without overflow and held against the entries' own
        // lengths before anything is decoded, and k (a search's capacity) is at most
        // the frames there are.
        if header.k > n {
            return Err(invalid(KEY_HEADER, format!("k {} is more than the {n} frames", header.k)));
        }
        let sized = |what: &str, count: Option<usize>| {
            count.ok_or_else(|| invalid(KEY_HEADER, format!("{n} frames of {what} overflow a length")))
        };
        let code_count = sized("descriptors", n.checked_mul(d))?;
        let pose_byte_count = sized("poses", n.checked_mul(28))?;
        let decode = |key: &'static str, text: Option<&str>, expected: usize| -> Result<Vec<u8>, IndexError> {
            let text = text.ok_or(IndexError::Missing(key))?;
            // Standard base64 with padding: 4 characters per 3 bytes, rounded up.
            let encoded = expected.div_ceil(3).checked_mul(4);
            if encoded != Some(text.len()) {
                return Err(invalid(
                    key,
                    format!(
                        "{} base64 characters where {expected} bytes take {}",
                        text.len(),
                        encoded.map_or_else(|| "more than a length holds".to_string(), |e| e.to_string())
                    ),
                ));
            }
            base64::engine::general_purpose::STANDARD.decode(text).map_err(|e| invalid(key, e.to_string()))
        };
        let codes: Vec<i8> = decode(KEY_DESCRIPTORS, descriptors, code_count)?.into_iter().map(|b| b as i8).collect();
        if codes.len() != code_count {
            return Err(invalid(KEY_DESCRIPTORS, format!("{} codes for {n} frames x {d}", codes.len())));
        }
        let pose_bytes = decode(KEY_POSES, poses, pose_byte_count)?;
        if pose_bytes.len() != pose_byte_count {
            return Err(invalid(KEY_POSES, format!("{} bytes for {n} poses of 7 f32", pose_bytes.len())));
        }
        let poses: Vec<[f32; 7]> = pose_bytes
            .chunks_exact(28)
            .map(|p| std::array::from_fn(|i| f32::from_le_bytes([p[4 * i], p[4 * i + 1], p[4 * i + 2], p[4 * i + 3]])))
            .collect();
        let names: Vec<String> = names.ok_or(IndexError::Missing(KEY_NAMES))?.split('\n').map(str::to_string).collect();
        if names.len() != n {
            return Err(invalid(KEY_NAMES, format!("{} names for {n} frames", names.len())));
        }
        let c = &header.calibration;
        let finite = [c.threshold, c.median_similarity, c.typical_error_m, c.typical_error_deg]
            .iter()
            .chain(&c.position_coef)
            .chain(&c.rotation_coef)
            .all(|x| x.is_finite());
        let floors = [header.agreement_floor_m, header.agreement_floor_deg, header.gate_steps];
        if !floors.iter().all(|x| x.is_finite() && *x >= 0.0) {
            return Err(invalid(KEY_HEADER, "the agreement floors and gate steps must be finite and >= 0".into()));
        }
        if !finite || c.typical_error_m <= 0.0 || c.typical_error_deg <= 0.0 {
            return Err(invalid(KEY_HEADER, "the calibration is not finite and positive".into()));
        }
        let norms = codes.chunks_exact(d).map(norm).collect();
        Ok(Some(SceneIndex {
            dim: d,
            codes,
            norms,
            poses,
            names,
            k: header.k,
            descriptor: header.descriptor,
            agreement_floor_m: header.agreement_floor_m,
            agreement_floor_deg: header.agreement_floor_deg,
            gate_steps: header.gate_steps,
            calibration: header.calibration,
        }))
    }

    /// Training frames indexed.
    pub fn len(&self) -> usize {
        self.names.len()
    }

    /// No frame indexed.
    pub fn is_empty(&self) -> bool {
        self.names.is_empty()
    }

    /// The descriptors' width.
    pub fn dim(&self) -> usize {
        self.dim
    }

    /// The index as `GET /v1/models` describes it.
    pub fn describe(&self) -> serde_json::Value {
        let c = &self.calibration;
        serde_json::json!({
            "frames": self.len(),
            "dim": self.dim,
            "descriptor": self.descriptor,
            "k": self.k,
            "in_scene_threshold": c.threshold,
            "memory_bytes": self.memory_bytes(),
            "calibration": {
                "source": c.source, "frames": c.frames,
                "typical_error_m": c.typical_error_m, "typical_error_deg": c.typical_error_deg,
            },
        })
    }

    /// Bytes the index holds in memory.
    pub fn memory_bytes(&self) -> usize {
        self.codes.len()
            + self.norms.len() * 8
            + self.poses.len() * 28
            + self.names.iter().map(|n| n.len() + 24).sum::<usize>()
    }

    /// The training image of row `frame`.
    pub fn name(&self, frame: usize) -> &str {
        &self.names[frame]
    }

    /// (position [x, y, z], orientation [w, x, y, z]) of a training frame.
    pub fn pose(&self, frame: usize) -> ([f64; 3], [f64; 4]) {
        let p = &self.poses[frame];
        ([p[0], p[1], p[2]].map(f64::from), [p[3], p[4], p[5], p[6]].map(f64::from))
    }

    /// The `k` training frames most similar to `descriptor` (raw, any scale), most
    /// similar first; equal similarities keep the lower frame first, as numpy's
    /// stable sort does in evaluation.
    pub fn nearest(&self, descriptor: &[f32], k: usize) -> Vec<Neighbour> {
        assert_eq!(descriptor.len(), self.dim, "descriptor width");
        let query = quantize(descriptor);
        let query_norm = norm(&query);
        let mut best: Vec<Neighbour> = Vec::with_capacity(k + 1);
        let dot = dot_kernel();
        for (frame, row) in self.codes.chunks_exact(self.dim).enumerate() {
            let denominator = query_norm * self.norms[frame];
            // Clamped as evaluation clips: an identical frame may round to 1 + 1 ulp.
            let similarity =
                (f64::from(dot(&query, row)) / if denominator > 0.0 { denominator } else { 1.0 }).clamp(-1.0, 1.0);
            // Strictly greater: an equal similarity never displaces an earlier frame.
            if best.len() < k || similarity > best[best.len() - 1].similarity {
                let at = best.iter().position(|b| similarity > b.similarity).unwrap_or(best.len());
                best.insert(at, Neighbour { frame, similarity });
                best.truncate(k);
            }
        }
        best
    }
}

/// One scale per vector, max |x| / 127 in f32, rounded half to even: what
/// `confidence.quantize` does, bit for bit.
pub(crate) fn quantize(v: &[f32]) -> Vec<i8> {
    let peak = v.iter().fold(0f32, |m, x| m.max(x.abs()));
    let scale = if peak > 0.0 { peak / 127.0 } else { 1.0 };
    v.iter().map(|x| (x / scale).round_ties_even().clamp(-127.0, 127.0) as i8).collect()
}

fn norm(codes: &[i8]) -> f64 {
    (codes.iter().map(|&c| i64::from(c) * i64::from(c)).sum::<i64>() as f64).sqrt()
}

type DotFn = fn(&[i8], &[i8]) -> i32;

fn dot_portable(a: &[i8], b: &[i8]) -> i32 {
    a.iter().zip(b).map(|(&x, &y)| i32::from(x) * i32::from(y)).sum()
}

/// AVX2: 16 codes at a time, sign-extended to i16, multiplied and summed in pairs
/// into eight i32 lanes (vpmaddwd: |code| <= 127, so no pair overflows). Picked at
/// run time, so one binary runs everywhere; exact integers, so it equals the
/// portable loop.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn dot_avx2(a: &[i8], b: &[i8]) -> i32 {
    use std::arch::x86_64::*;
    let n = a.len().min(b.len());
    let mut acc = _mm256_setzero_si256();
    let mut i = 0;
    while i + 16 <= n {
        // SAFETY: i + 16 <= n, so both 16-byte loads are inside the slices.
        let x = _mm256_cvtepi8_epi16(_mm_loadu_si128(a.as_ptr().add(i) as *const __m128i));
        let y = _mm256_cvtepi8_epi16(_mm_loadu_si128(b.as_ptr().add(i) as *const __m128i));
        acc = _mm256_add_epi32(acc, _mm256_madd_epi16(x, y));
        i += 16;
    }
    let mut lanes = [0i32; 8];
    _mm256_storeu_si256(lanes.as_mut_ptr() as *mut __m256i, acc);
    lanes.iter().sum::<i32>() + dot_portable(&a[i..n], &b[i..n])
}

fn dot_kernel() -> DotFn {
    #[cfg(target_arch = "x86_64")]
    if std::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU has AVX2 (checked just above).
        return |a, b| unsafe { dot_avx2(a, b) };
    }
    dot_portable
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// A valid index's metadata: frames of `codes` (rows of int8) at the given poses.
    pub(crate) fn metadata(codes: &[Vec<i8>], poses: &[[f32; 7]], threshold: f64) -> Vec<(String, String)> {
        let b64 = |bytes: Vec<u8>| base64::engine::general_purpose::STANDARD.encode(bytes);
        let header = serde_json::json!({
            "format": "1", "frames": codes.len(), "dim": codes[0].len(), "k": 2, "descriptor": "test",
            "descriptor_output": "descriptor", "dtype": "int8", "agreement_floor_m": 0.05,
            "agreement_floor_deg": 1.0, "gate_steps": 4.0,
            "calibration": {"threshold": threshold, "median_similarity": 0.9, "position_coef": [0.0, 1.0, 0.0],
                            "rotation_coef": [0.0, 1.0, 0.0], "typical_error_m": 0.5, "typical_error_deg": 10.0,
                            "frames": 10, "source": "test"},
        });
        let names: Vec<String> = (0..codes.len()).map(|i| format!("frame-{i}")).collect();
        vec![
            (KEY_HEADER.into(), header.to_string()),
            (KEY_DESCRIPTORS.into(), b64(codes.iter().flatten().map(|&c| c as u8).collect())),
            (KEY_POSES.into(), b64(poses.iter().flatten().flat_map(|v| v.to_le_bytes()).collect())),
            (KEY_NAMES.into(), names.join("\n")),
        ]
    }

    pub(crate) fn parse(entries: &[(String, String)]) -> Result<Option<SceneIndex>, IndexError> {
        SceneIndex::from_metadata(entries.iter().map(|(k, v)| (k.as_str(), v.as_str())))
    }

    const IDENTITY: [f32; 7] = [0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0];

    #[test]
    fn quantizes_like_numpy_half_to_even() {
        // 127 * 0.5 / 1.0 = 63.5 -> 64 (even); -1.0 -> -127; 0.25 -> 31.75 -> 32.
        assert_eq!(quantize(&[1.0, 0.5, -1.0, 0.25]), vec![127, 64, -127, 32]);
        assert_eq!(quantize(&[0.0, 0.0]), vec![0, 0]);
    }

    #[test]
    fn finds_the_most_similar_frames_in_order_and_breaks_ties_by_frame() {
        let codes = vec![vec![0, 100, 0], vec![100, 0, 0], vec![100, 0, 0], vec![70, 70, 0]];
        let index = parse(&metadata(&codes, &[IDENTITY; 4], 0.5)).unwrap().unwrap();
        let near = index.nearest(&[1.0, 0.1, 0.0], 3);
        assert_eq!(near.iter().map(|n| n.frame).collect::<Vec<_>>(), vec![1, 2, 3]);
        assert!((near[0].similarity - near[1].similarity).abs() < 1e-15);
        assert!(near[0].similarity > 0.99 && near[2].similarity < near[0].similarity);
        // More neighbours asked for than frames: all of them.
        assert_eq!(index.nearest(&[0.0, 1.0, 0.0], 9).len(), 4);
    }

    #[test]
    fn a_model_without_an_index_has_none_and_a_broken_one_is_an_error() {
        assert!(parse(&[("effloc.scene".into(), "room".into())]).unwrap().is_none());
        let good = metadata(&[vec![1, 2], vec![3, 4]], &[IDENTITY; 2], 0.5);
        let mut short = good.clone();
        short[1].1 = base64::engine::general_purpose::STANDARD.encode([1u8, 2, 3]);
        assert!(matches!(parse(&short), Err(IndexError::Invalid { key: KEY_DESCRIPTORS, .. })));
        let mut no_names = good.clone();
        no_names.retain(|(k, _)| k != KEY_NAMES);
        assert!(matches!(parse(&no_names), Err(IndexError::Missing(KEY_NAMES))));
        let mut future = good;
        future[0].1 = future[0].1.replace("\"format\":\"1\"", "\"format\":\"9\"");
        assert!(matches!(parse(&future), Err(IndexError::Format(_))));
    }

    #[test]
    fn a_crafted_header_is_refused_before_anything_is_allocated() {
        let good = metadata(&[vec![1, 2], vec![3, 4]], &[IDENTITY; 2], 0.5);
        let with_header = |from: &str, to: &str| {
            let mut entries = good.clone();
            assert!(entries[0].1.contains(from), "{}", entries[0].1);
            entries[0].1 = entries[0].1.replace(from, to);
            parse(&entries)
        };
        let refused = |result: Result<Option<SceneIndex>, IndexError>| result.expect_err("refused").to_string();
        // A k past the frames would size every search's buffer.
        assert!(refused(with_header("\"k\":2", &format!("\"k\":{}", 1u64 << 62))).contains("more than the 2 frames"));
        // frames x dim past usize, and frames x 28 past it, with dim 1.
        let huge = format!("\"frames\":{}", usize::MAX / 2 + 1);
        let message = refused(with_header("\"frames\":2", &huge));
        assert!(message.contains("overflow"), "{message}");
        let with_both = {
            let mut entries = good.clone();
            entries[0].1 = entries[0]
                .1
                .replace("\"frames\":2", &format!("\"frames\":{}", usize::MAX / 16))
                .replace("\"dim\":2", "\"dim\":1");
            parse(&entries)
        };
        assert!(refused(with_both).contains("overflow"));
        // A header claiming more frames than the entries hold: refused from the lengths.
        let message = refused(with_header("\"frames\":2", "\"frames\":2000000"));
        assert!(message.contains("base64 characters where 4000000 bytes take"), "{message}");
        assert!(refused(with_header("\"gate_steps\":4.0", "\"gate_steps\":-1.0")).contains("gate steps"));
    }

    #[test]
    fn the_avx2_kernel_equals_the_portable_one() {
        let a: Vec<i8> = (0..385).map(|i| ((i * 37) % 255 - 127) as i8).collect();
        let b: Vec<i8> = (0..385).map(|i| ((i * 91) % 251 - 125) as i8).collect();
        let plain: i32 = a.iter().zip(&b).map(|(&x, &y)| i32::from(x) * i32::from(y)).sum();
        assert_eq!(dot_kernel()(&a, &b), plain);
        assert_eq!(dot_portable(&a, &b), plain);
    }
}
