//! The scene map: for each mapped training frame, its pose, its ORB descriptors and
//! the 3D point (scene coordinates, metres) behind each one; with the camera the
//! frames were taken with and the feature settings, so a query is described alike.
//!
//! File layout (`.effmap`, little-endian): the magic `EFFMAP01`; a u32 length and a
//! JSON header (scene, intrinsics, feature settings, frame and point counts); per
//! frame a u16 name length and the name, the pose as 7 f32 (x, y, z of the camera
//! centre, then the camera-to-world quaternion w, x, y, z), a u32 point count, the
//! descriptors (32 bytes each) and the points (3 f32 each); last, the SHA-256 of
//! everything before it. A map that carries the frames' coarse views (`EFFMAP02`, its
//! header naming their grid) follows each frame's points with a byte (1: a view
//! follows, 0: none) and the view: each grid cell's colour (3 bytes) and depth (u16
//! millimetres). A map without views is written as `EFFMAP01`, as before them. Every
//! count is checked against the bytes that are there before anything is allocated from
//! it, and a file whose digest does not match is refused as corrupt.

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use super::camera::Intrinsics;
use super::features::FeatureParams;
use super::rotation;
use super::view::{FrameView, Sketch, ViewGrid};
use effloc_core::onnx_metadata::Entries;

const MAGIC: &[u8; 8] = b"EFFMAP01";
/// The magic of a map whose frames may carry views.
const MAGIC_VIEWS: &[u8; 8] = b"EFFMAP02";
const DIGEST_BYTES: usize = 32;
const POINT_BYTES: usize = 32 + 12;
/// The header is a few hundred bytes; a larger one is not a map.
const MAX_HEADER_BYTES: usize = 1 << 20;

/// Why a map cannot be read: a model carrying it is refused at load.
#[derive(Debug, thiserror::Error)]
pub enum MapError {
    /// Not an `.effmap` at all.
    #[error("scene map: not an effloc map (no `EFFMAP01` or `EFFMAP02` at its start)")]
    Magic,
    /// Its digest does not match: changed or cut since it was written.
    #[error("scene map: corrupt (its SHA-256 does not match its contents)")]
    Digest,
    /// Its contents end or contradict themselves.
    #[error("scene map: truncated or corrupt at byte {offset}: {what}")]
    Corrupt {
        /// Where.
        offset: usize,
        /// What was being read.
        what: String,
    },
    /// Its JSON header is not one this build reads.
    #[error("scene map: header: {0}")]
    Header(String),
    /// The file cannot be read.
    #[error("scene map: {0}")]
    Io(#[from] std::io::Error),
}

/// One mapped frame.
#[derive(Debug, Clone, PartialEq)]
pub struct MapFrame {
    /// Its name in the scene index.
    pub name: String,
    /// Camera centre in scene coordinates, metres.
    pub position: [f32; 3],
    /// Camera-to-world rotation, w-first unit quaternion.
    pub orientation: [f32; 4],
    /// The ORB descriptors of its mapped keypoints.
    pub descriptors: Vec<[u8; 32]>,
    /// The scene point behind each descriptor.
    pub points: Vec<[f32; 3]>,
    /// What it looks like, coarsely, with depth (maps built from depth, every few frames).
    pub view: Option<FrameView>,
}

impl MapFrame {
    /// Unit vector of the camera's optical axis (its z) in scene coordinates.
    pub fn viewing_direction(&self) -> [f64; 3] {
        let m = rotation::matrix_from_quaternion(self.orientation.map(f64::from));
        [m[0][2], m[1][2], m[2][2]]
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct Header {
    scene: String,
    intrinsics: Intrinsics,
    features: FeatureParams,
    frames: usize,
    points: usize,
    /// The grid of the frames' views (absent: none carries one).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    views: Option<ViewGrid>,
}

/// A scene's map, as loaded (or built) once per model version.
#[derive(Debug, Clone, PartialEq)]
pub struct SceneMap {
    /// The scene it maps (must be the model's).
    pub scene: String,
    /// The camera of the mapped frames (and of queries that give no intrinsics of their own).
    pub intrinsics: Intrinsics,
    /// How its features were extracted (a query's are extracted the same way).
    pub features: FeatureParams,
    /// The mapped frames.
    pub frames: Vec<MapFrame>,
}

/// The model-file metadata key that carries a scene's map (base64 of the `.effmap`
/// bytes), beside the scene index's `effloc.index*` keys.
pub const METADATA_KEY: &str = "effloc.map";

impl SceneMap {
    /// Mapped points over all frames.
    pub fn points(&self) -> usize {
        self.frames.iter().map(|f| f.points.len()).sum()
    }

    /// What the map holds in memory (its frames' points and descriptors dominate).
    pub fn memory_bytes(&self) -> usize {
        self.frames
            .iter()
            .map(|f| {
                let view = f.view.as_ref().map_or(0, |v| v.sketch.rgb.len() + 2 * v.depth_mm.len());
                f.name.len() + std::mem::size_of::<MapFrame>() + f.points.len() * POINT_BYTES + view
            })
            .sum::<usize>()
            + std::mem::size_of::<SceneMap>()
    }

    /// The grid of the frames' views, where any frame carries one (all share it).
    pub fn view_grid(&self) -> Option<ViewGrid> {
        self.frames.iter().find_map(|f| f.view.as_ref().map(|v| v.sketch.grid))
    }

    /// The `k` frames nearest a pose, by viewpoint: among those whose optical axis is
    /// within `max_angle_deg` of the pose's, the smallest distance between camera
    /// centres plus a metre per `deg_per_m` degrees between the axes (a frame a metre
    /// away that looks the same way sees more of the same scene than one beside the
    /// camera looking elsewhere).
    pub fn nearest_by_pose(
        &self,
        position: [f64; 3],
        orientation: [f64; 4],
        k: usize,
        max_angle_deg: f64,
        deg_per_m: f64,
    ) -> Vec<usize> {
        self.nearest_where(position, orientation, k, max_angle_deg, deg_per_m, |_| true)
    }

    /// The `k` frames with a view nearest a pose, as [`SceneMap::nearest_by_pose`] ranks them.
    pub fn nearest_views(
        &self,
        position: [f64; 3],
        orientation: [f64; 4],
        k: usize,
        max_angle_deg: f64,
        deg_per_m: f64,
    ) -> Vec<usize> {
        self.nearest_where(position, orientation, k, max_angle_deg, deg_per_m, |f| f.view.is_some())
    }

    /// The `k` frames whose views look most like `sketch` ([`crate::view::likeness`]),
    /// most alike first: the scene's own retrieval, needing neither the network nor a
    /// pose.
    pub fn most_alike(&self, sketch: &Sketch, k: usize) -> Vec<usize> {
        let mut alike: Vec<(f64, usize)> = self
            .frames
            .iter()
            .enumerate()
            .filter_map(|(i, f)| Some((crate::view::likeness(&f.view.as_ref()?.sketch, sketch)?, i)))
            .collect();
        alike.sort_by(|a, b| b.0.total_cmp(&a.0).then(a.1.cmp(&b.1)));
        alike.into_iter().take(k).map(|(_, i)| i).collect()
    }

    fn nearest_where(
        &self,
        position: [f64; 3],
        orientation: [f64; 4],
        k: usize,
        max_angle_deg: f64,
        deg_per_m: f64,
        eligible: impl Fn(&MapFrame) -> bool,
    ) -> Vec<usize> {
        let m = rotation::matrix_from_quaternion(orientation);
        let axis = [m[0][2], m[1][2], m[2][2]];
        let mut near: Vec<(f64, usize)> = self
            .frames
            .iter()
            .enumerate()
            .filter(|(_, f)| eligible(f))
            .filter_map(|(i, f)| {
                let d = f.viewing_direction();
                let cos = (d[0] * axis[0] + d[1] * axis[1] + d[2] * axis[2]).clamp(-1.0, 1.0);
                let angle = cos.acos().to_degrees();
                (angle <= max_angle_deg).then(|| {
                    let d2: f64 = (0..3).map(|a| (f64::from(f.position[a]) - position[a]).powi(2)).sum();
                    (d2.sqrt() + angle / deg_per_m, i)
                })
            })
            .collect();
        near.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        near.into_iter().take(k).map(|(_, i)| i).collect()
    }

    /// The frame of that name, if mapped.
    pub fn frame_named(&self, name: &str) -> Option<usize> {
        self.frames.iter().position(|f| f.name == name)
    }

    /// The `.effmap` bytes: magic, JSON header, frames, and the SHA-256 of it all.
    pub fn to_bytes(&self) -> Vec<u8> {
        let header = Header {
            scene: self.scene.clone(),
            intrinsics: self.intrinsics,
            features: self.features,
            frames: self.frames.len(),
            points: self.points(),
            views: self.view_grid(),
        };
        let views = header.views;
        let header = serde_json::to_vec(&header).expect("a map header serialises");
        let mut out = Vec::with_capacity(16 + header.len() + self.points() * POINT_BYTES + DIGEST_BYTES);
        out.extend_from_slice(if views.is_some() { MAGIC_VIEWS } else { MAGIC });
        out.extend_from_slice(&(header.len() as u32).to_le_bytes());
        out.extend_from_slice(&header);
        for f in &self.frames {
            let name = &f.name.as_bytes()[..f.name.len().min(u16::MAX as usize)];
            out.extend_from_slice(&(name.len() as u16).to_le_bytes());
            out.extend_from_slice(name);
            for v in f.position.iter().chain(&f.orientation) {
                out.extend_from_slice(&v.to_le_bytes());
            }
            out.extend_from_slice(&(f.points.len() as u32).to_le_bytes());
            for d in &f.descriptors {
                out.extend_from_slice(d);
            }
            for p in &f.points {
                for v in p {
                    out.extend_from_slice(&v.to_le_bytes());
                }
            }
            if let Some(grid) = views {
                match f.view.as_ref().filter(|v| v.sketch.grid == grid) {
                    Some(view) => {
                        out.push(1);
                        out.extend_from_slice(&view.sketch.rgb);
                        for d in &view.depth_mm {
                            out.extend_from_slice(&d.to_le_bytes());
                        }
                    }
                    None => out.push(0),
                }
            }
        }
        let digest = Sha256::digest(&out);
        out.extend_from_slice(&digest);
        out
    }

    /// A map from its `.effmap` bytes, every length checked against what is there
    /// before it is allocated.
    pub fn from_bytes(bytes: &[u8]) -> Result<SceneMap, MapError> {
        let with_views = match bytes.get(..MAGIC.len()) {
            Some(m) if m == MAGIC => false,
            Some(m) if m == MAGIC_VIEWS => true,
            _ => return Err(MapError::Magic),
        };
        let body_len = bytes
            .len()
            .checked_sub(DIGEST_BYTES)
            .ok_or(MapError::Corrupt { offset: bytes.len(), what: "no digest".into() })?;
        let (body, digest) = bytes.split_at(body_len);
        if Sha256::digest(body).as_slice() != digest {
            return Err(MapError::Digest);
        }
        let mut r = Reader { bytes: body, at: MAGIC.len() };
        let header_len = r.u32("header length")? as usize;
        if header_len > MAX_HEADER_BYTES {
            return Err(r.corrupt(format!("header of {header_len} bytes")));
        }
        let header: Header =
            serde_json::from_slice(r.take(header_len, "header")?).map_err(|e| MapError::Header(e.to_string()))?;
        header.intrinsics.validate().map_err(|e| MapError::Header(e.to_string()))?;
        let grid = match (with_views, header.views) {
            (false, None) => None,
            (true, Some(grid)) if grid.fits(header.intrinsics.width, header.intrinsics.height) => Some(grid),
            (true, Some(grid)) => {
                return Err(MapError::Header(format!(
                    "a view grid of {} x {} cells on {} x {} images",
                    grid.columns, grid.rows, header.intrinsics.width, header.intrinsics.height
                )))
            }
            (true, None) => return Err(MapError::Header("EFFMAP02 without its view grid".into())),
            (false, Some(_)) => return Err(MapError::Header("EFFMAP01 cannot carry views".into())),
        };
        // Each frame takes at least its name length, pose and count: a header that
        // declares more frames than the bytes could hold is refused before allocating.
        let min_frame = 2 + 28 + 4;
        if header.frames.checked_mul(min_frame).is_none_or(|n| n > r.remaining()) {
            return Err(r.corrupt(format!("{} frames declared, the file cannot hold them", header.frames)));
        }
        let mut frames = Vec::with_capacity(header.frames);
        let mut points = 0usize;
        for _ in 0..header.frames {
            let name_len = r.u16("name length")? as usize;
            let name = std::str::from_utf8(r.take(name_len, "frame name")?)
                .map_err(|_| r.corrupt("a frame name is not UTF-8".into()))?
                .to_string();
            let mut pose = [0f32; 7];
            for v in &mut pose {
                *v = r.f32("pose")?;
            }
            if pose.iter().any(|v| !v.is_finite()) {
                return Err(r.corrupt(format!("frame {name}: pose is not finite")));
            }
            let n = r.u32("point count")? as usize;
            let need = n.checked_mul(POINT_BYTES).ok_or_else(|| r.corrupt("point count overflows".into()))?;
            if need > r.remaining() {
                return Err(r.corrupt(format!("frame {name}: {n} points declared, the file cannot hold them")));
            }
            let descriptors =
                r.take(n * 32, "descriptors")?.chunks_exact(32).map(|c| c.try_into().expect("32 bytes")).collect();
            let raw = r.take(n * 12, "points")?;
            let points_of_frame: Vec<[f32; 3]> = raw
                .chunks_exact(12)
                .map(|c| std::array::from_fn(|i| f32::from_le_bytes(c[4 * i..4 * i + 4].try_into().expect("4 bytes"))))
                .collect();
            if points_of_frame.iter().flatten().any(|v| !v.is_finite()) {
                return Err(r.corrupt(format!("frame {name}: a point is not finite")));
            }
            points += n;
            let view = match grid {
                Some(grid) => match r.take(1, "view flag")?[0] {
                    0 => None,
                    1 => {
                        let rgb = r.take(grid.cells() * 3, "view colours")?.to_vec();
                        let depth_mm = r
                            .take(grid.cells() * 2, "view depth")?
                            .chunks_exact(2)
                            .map(|c| u16::from_le_bytes([c[0], c[1]]))
                            .collect();
                        Some(FrameView { sketch: Sketch { grid, rgb }, depth_mm })
                    }
                    other => return Err(r.corrupt(format!("frame {name}: view flag {other}"))),
                },
                None => None,
            };
            frames.push(MapFrame {
                name,
                position: [pose[0], pose[1], pose[2]],
                orientation: [pose[3], pose[4], pose[5], pose[6]],
                descriptors,
                points: points_of_frame,
                view,
            });
        }
        if r.remaining() != 0 {
            return Err(r.corrupt(format!("{} bytes after the last frame", r.remaining())));
        }
        if points != header.points {
            return Err(MapError::Header(format!("{} points declared, {points} present", header.points)));
        }
        Ok(SceneMap { scene: header.scene, intrinsics: header.intrinsics, features: header.features, frames })
    }

    /// A map from an `.effmap` file.
    pub fn read(path: &std::path::Path) -> Result<SceneMap, MapError> {
        SceneMap::from_bytes(&std::fs::read(path)?)
    }

    /// The map as a metadata value.
    pub fn to_metadata(&self) -> String {
        use base64::Engine as _;
        base64::engine::general_purpose::STANDARD.encode(self.to_bytes())
    }

    /// A map from its metadata value.
    pub fn from_metadata(value: &str) -> Result<SceneMap, MapError> {
        use base64::Engine as _;
        let bytes = base64::engine::general_purpose::STANDARD
            .decode(value.trim())
            .map_err(|e| MapError::Corrupt { offset: 0, what: format!("`{METADATA_KEY}` is not base64: {e}") })?;
        SceneMap::from_bytes(&bytes)
    }

    /// A model file's bytes -> the model without its map (ONNX Runtime would copy the
    /// metadata into every session), and the map when it carries one.
    ///
    /// Also returns the other entries under the map's key (`effloc.map.*`: what was
    /// calibrated with this map travels with it).
    pub fn split_from_model(model: &[u8]) -> Result<(Vec<u8>, Option<SceneMap>, Entries), MapError> {
        let (rest, mut entries) = effloc_core::onnx_metadata::split_off(model, METADATA_KEY)
            .map_err(|e| MapError::Corrupt { offset: 0, what: e.to_string() })?;
        let map = match entries.iter().position(|(k, _)| k == METADATA_KEY) {
            Some(at) => Some(SceneMap::from_metadata(&entries.swap_remove(at).1)?),
            None => None,
        };
        Ok((rest, map, entries))
    }
}

struct Reader<'a> {
    bytes: &'a [u8],
    at: usize,
}

impl<'a> Reader<'a> {
    fn remaining(&self) -> usize {
        self.bytes.len() - self.at
    }

    fn corrupt(&self, what: String) -> MapError {
        MapError::Corrupt { offset: self.at, what }
    }

    fn take(&mut self, n: usize, what: &str) -> Result<&'a [u8], MapError> {
        if n > self.remaining() {
            return Err(self.corrupt(format!("{what}: {n} bytes needed, {} left", self.remaining())));
        }
        let out = &self.bytes[self.at..self.at + n];
        self.at += n;
        Ok(out)
    }

    fn u16(&mut self, what: &str) -> Result<u16, MapError> {
        Ok(u16::from_le_bytes(self.take(2, what)?.try_into().expect("2 bytes")))
    }

    fn u32(&mut self, what: &str) -> Result<u32, MapError> {
        Ok(u32::from_le_bytes(self.take(4, what)?.try_into().expect("4 bytes")))
    }

    fn f32(&mut self, what: &str) -> Result<f32, MapError> {
        Ok(f32::from_le_bytes(self.take(4, what)?.try_into().expect("4 bytes")))
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    pub(crate) fn small_map() -> SceneMap {
        let frame = |name: &str, x: f32, yaw: f32| MapFrame {
            name: name.into(),
            position: [x, 0.0, 1.5],
            orientation: [(yaw / 2.0).cos(), 0.0, (yaw / 2.0).sin(), 0.0],
            descriptors: vec![[x as u8; 32], [7; 32]],
            points: vec![[x, 1.0, 4.0], [x, -1.0, 4.0]],
            view: None,
        };
        SceneMap {
            scene: "room".into(),
            intrinsics: Intrinsics { width: 640, height: 480, fx: 525.0, fy: 525.0, cx: 319.5, cy: 239.5 },
            features: FeatureParams::default(),
            frames: vec![frame("a", 0.0, 0.0), frame("b", 1.0, 0.0), frame("c", 0.2, std::f32::consts::PI)],
        }
    }

    #[test]
    fn a_map_reads_back_as_written() {
        let map = small_map();
        let bytes = map.to_bytes();
        assert_eq!(SceneMap::from_bytes(&bytes).unwrap(), map);
        assert_eq!(map.points(), 6);
    }

    #[test]
    fn views_travel_in_an_effmap02_and_a_map_without_them_stays_effmap01() {
        let map = small_map();
        assert_eq!(&map.to_bytes()[..8], MAGIC);
        let grid = ViewGrid { columns: 4, rows: 3 };
        let view =
            FrameView { sketch: Sketch { grid, rgb: (0..36).collect() }, depth_mm: (0..12).map(|d| d * 300).collect() };
        let mut viewed = map.clone();
        viewed.frames[1].view = Some(view);
        let bytes = viewed.to_bytes();
        assert_eq!(&bytes[..8], MAGIC_VIEWS);
        assert_eq!(bytes.len(), map.to_bytes().len() + 3 + 60 + br#","views":{"columns":4,"rows":3}"#.len());
        let read = SceneMap::from_bytes(&bytes).unwrap();
        assert_eq!(read, viewed);
        assert_eq!(read.view_grid(), Some(grid));
        assert_eq!(read.nearest_views([0.9, 0.0, 1.5], [1.0, 0.0, 0.0, 0.0], 3, 180.0, 15.0), vec![1]);
        assert_eq!(read.memory_bytes(), map.memory_bytes() + 36 + 24);
    }

    #[test]
    fn the_frames_most_alike_a_sketch_come_first_and_frames_without_views_never() {
        let grid = ViewGrid { columns: 4, rows: 3 };
        let look = |f: fn(u8) -> u8| FrameView {
            sketch: Sketch { grid, rgb: (0..36u8).map(|i| f(i * 7)).collect() },
            depth_mm: vec![2000; 12],
        };
        let mut map = small_map();
        map.frames[0].view = Some(look(|v| v));
        map.frames[2].view = Some(look(|v| 255 - v));
        let query = Sketch { grid, rgb: (0..36u8).map(|i| i * 7 / 2 + 40).collect() };
        assert_eq!(map.most_alike(&query, 3), vec![0, 2], "b has no view");
        assert_eq!(map.most_alike(&query, 1), vec![0]);
        let other_grid = Sketch { grid: ViewGrid { columns: 2, rows: 1 }, rgb: vec![0, 9, 0, 9, 0, 9] };
        assert_eq!(map.most_alike(&other_grid, 3), Vec::<usize>::new());
    }

    #[test]
    fn a_corrupt_truncated_or_foreign_file_is_refused_with_the_reason() {
        let bytes = small_map().to_bytes();
        let mut flipped = bytes.clone();
        flipped[40] ^= 1;
        assert!(matches!(SceneMap::from_bytes(&flipped), Err(MapError::Digest)));
        assert!(matches!(SceneMap::from_bytes(&bytes[..bytes.len() - 5]), Err(MapError::Digest)));
        assert!(matches!(SceneMap::from_bytes(b"PK\x03\x04 a zip file"), Err(MapError::Magic)));
        assert!(matches!(SceneMap::from_bytes(b""), Err(MapError::Magic)));
    }

    #[test]
    fn declared_counts_are_checked_against_the_bytes_before_allocating() {
        // A well-formed digest over a body that declares 4e9 points in its first frame.
        let map = small_map();
        let bytes = map.to_bytes();
        let header_len = u32::from_le_bytes(bytes[8..12].try_into().unwrap()) as usize;
        let count_at = 12 + header_len + 2 + 1 + 28;
        let mut body = bytes[..bytes.len() - DIGEST_BYTES].to_vec();
        body[count_at..count_at + 4].copy_from_slice(&u32::MAX.to_le_bytes());
        let digest = Sha256::digest(&body);
        body.extend_from_slice(&digest);
        let error = SceneMap::from_bytes(&body).unwrap_err().to_string();
        assert!(error.contains("4294967295 points declared"), "{error}");
    }

    #[test]
    fn a_map_travels_in_the_model_metadata_and_is_split_off_for_the_runtime() {
        let plain = vec![0x08, 0x07];
        let map = small_map();
        let model = effloc_core::onnx_metadata::with_entry(&plain, METADATA_KEY, &map.to_metadata()).unwrap();
        let model = effloc_core::onnx_metadata::with_entry(&model, "effloc.map.confidence", "{}").unwrap();
        let (rest, found, beside) = SceneMap::split_from_model(&model).unwrap();
        assert_eq!((rest, found), (plain.clone(), Some(map)));
        assert_eq!(beside, vec![("effloc.map.confidence".to_string(), "{}".to_string())], "what travels with the map");
        assert_eq!(SceneMap::split_from_model(&plain).unwrap(), (plain.clone(), None, vec![]));
        let broken = effloc_core::onnx_metadata::with_entry(&plain, METADATA_KEY, "not base64!").unwrap();
        let error = SceneMap::split_from_model(&broken).unwrap_err().to_string();
        assert!(error.contains("not base64"), "{error}");
    }

    #[test]
    fn nearest_by_pose_keeps_frames_that_look_the_same_way() {
        let map = small_map();
        let ahead = [1.0, 0.0, 0.0, 0.0];
        // Frame c is nearest to x = 0.3 but looks the other way.
        assert_eq!(map.nearest_by_pose([0.3, 0.0, 1.5], ahead, 3, 60.0, 15.0), vec![0, 1]);
        // Any direction: c is nearest (0.1 m) but 180 degrees (12 m at 15 degrees a metre) away.
        assert_eq!(map.nearest_by_pose([0.3, 0.0, 1.5], ahead, 3, 180.0, 15.0), vec![0, 1, 2]);
        assert_eq!(map.nearest_by_pose([0.3, 0.0, 1.5], ahead, 3, 180.0, 1e9), vec![2, 0, 1]);
        assert_eq!(map.frame_named("b"), Some(1));
    }
}
