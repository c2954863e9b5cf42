//! What a frame looks like, coarsely: the mean colour of each cell of a grid over the
//! image (a [`Sketch`]) and, for a mapped frame, the depth under each cell (a
//! [`FrameView`]). A pose found on one flat picture may be right, or be the same
//! picture hanging in another room: its inliers cannot tell, but the rest of the image
//! can. Seen from the pose, the mapped frame's cells land on the query's image where
//! the scene puts them; where the pose is right, the colours there are the scene's
//! (InLoc's dense pose verification, at a grid's resolution: a few kilobytes a frame,
//! and under a millisecond a check).

use serde::{Deserialize, Serialize};

use super::camera::Intrinsics;
use super::rotation;

/// The grid a sketch is drawn on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct ViewGrid {
    /// Cells across.
    pub columns: u16,
    /// Cells down.
    pub rows: u16,
}

impl ViewGrid {
    /// 40 x 30: cells of 16 pixels on a 640 x 480 image.
    pub const DEFAULT: ViewGrid = ViewGrid { columns: 40, rows: 30 };

    /// Cells in the grid.
    pub fn cells(self) -> usize {
        usize::from(self.columns) * usize::from(self.rows)
    }

    /// Bytes one mapped frame's view takes (3 of colour and 2 of depth a cell).
    pub fn view_bytes(self) -> usize {
        self.cells() * 5
    }

    /// Whether it can be drawn on an image of `width` x `height` (a cell at least a
    /// pixel) and is not empty.
    pub fn fits(self, width: u32, height: u32) -> bool {
        self.columns > 0 && self.rows > 0 && u32::from(self.columns) <= width && u32::from(self.rows) <= height
    }
}

/// Each grid cell's mean colour, row after row, 3 bytes (R, G, B) a cell.
#[derive(Debug, Clone, PartialEq)]
pub struct Sketch {
    /// Its grid.
    pub grid: ViewGrid,
    /// The cells' colours.
    pub rgb: Vec<u8>,
}

/// The cell `c` of `n` over `len` pixels: its first pixel and the one after its last.
fn cell_span(c: usize, n: usize, len: usize) -> (usize, usize) {
    (c * len / n, (c + 1) * len / n)
}

impl Sketch {
    /// The sketch of interleaved RGB pixels of `width` x `height`; `None` when the grid
    /// does not fit the image or the pixels are not its size.
    pub fn from_rgb(width: u32, height: u32, rgb: &[u8], grid: ViewGrid) -> Option<Sketch> {
        let (w, h) = (width as usize, height as usize);
        if !grid.fits(width, height) || w.checked_mul(h).and_then(|n| n.checked_mul(3)) != Some(rgb.len()) {
            return None;
        }
        let (columns, rows) = (usize::from(grid.columns), usize::from(grid.rows));
        let mut out = Vec::with_capacity(grid.cells() * 3);
        for r in 0..rows {
            let (y0, y1) = cell_span(r, rows, h);
            for c in 0..columns {
                let (x0, x1) = cell_span(c, columns, w);
                let mut sum = [0u64; 3];
                for y in y0..y1 {
                    for p in rgb[3 * (y * w + x0)..3 * (y * w + x1)].chunks_exact(3) {
                        for (s, v) in sum.iter_mut().zip(p) {
                            *s += u64::from(*v);
                        }
                    }
                }
                let n = ((y1 - y0) * (x1 - x0)) as u64;
                out.extend(sum.map(|s| ((s + n / 2) / n) as u8));
            }
        }
        Some(Sketch { grid, rgb: out })
    }

    /// The colour at (x, y) in cell units (cell centres at integers), interpolated
    /// between the four cells around it; `None` outside the centres' span.
    fn sample(&self, x: f64, y: f64) -> Option<[f64; 3]> {
        let (columns, rows) = (usize::from(self.grid.columns), usize::from(self.grid.rows));
        if !(x >= 0.0 && y >= 0.0 && x <= (columns - 1) as f64 && y <= (rows - 1) as f64) {
            return None;
        }
        let (x0, y0) = (x.floor() as usize, y.floor() as usize);
        let (x1, y1) = ((x0 + 1).min(columns - 1), (y0 + 1).min(rows - 1));
        let (fx, fy) = (x - x0 as f64, y - y0 as f64);
        let at = |cx: usize, cy: usize, ch: usize| f64::from(self.rgb[3 * (cy * columns + cx) + ch]);
        Some(std::array::from_fn(|ch| {
            at(x0, y0, ch) * (1.0 - fx) * (1.0 - fy)
                + at(x1, y0, ch) * fx * (1.0 - fy)
                + at(x0, y1, ch) * (1.0 - fx) * fy
                + at(x1, y1, ch) * fx * fy
        }))
    }
}

/// A mapped frame's sketch and the depth under each of its cells.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameView {
    /// Its colours.
    pub sketch: Sketch,
    /// Each cell's median measured depth, millimetres (0: under half the cell measured).
    pub depth_mm: Vec<u16>,
}

impl FrameView {
    /// The view of a frame from its RGB pixels and its registered depth (millimetres,
    /// 0 where none), both `width` x `height`; `None` where the grid does not fit.
    pub fn new(width: u32, height: u32, rgb: &[u8], depth_mm: &[u16], grid: ViewGrid) -> Option<FrameView> {
        let sketch = Sketch::from_rgb(width, height, rgb, grid)?;
        let (w, h) = (width as usize, height as usize);
        if depth_mm.len() != w * h {
            return None;
        }
        let (columns, rows) = (usize::from(grid.columns), usize::from(grid.rows));
        let mut depth = Vec::with_capacity(grid.cells());
        let mut cell = Vec::new();
        for r in 0..rows {
            let (y0, y1) = cell_span(r, rows, h);
            for c in 0..columns {
                let (x0, x1) = cell_span(c, columns, w);
                cell.clear();
                for y in y0..y1 {
                    cell.extend(depth_mm[y * w + x0..y * w + x1].iter().copied().filter(|&d| d > 0));
                }
                // A cell mostly unmeasured (a sensor's hole, a window) says nothing of its depth.
                let measured = 2 * cell.len() >= (y1 - y0) * (x1 - x0);
                depth.push(if measured && !cell.is_empty() {
                    let mid = cell.len() / 2;
                    *cell.select_nth_unstable(mid).1
                } else {
                    0
                });
            }
        }
        Some(FrameView { sketch, depth_mm: depth })
    }
}

/// How alike two sketches on one grid look, as they are (no pose): the normalised
/// cross-correlation of all their cells' colours. A retrieval that needs no network:
/// the mapped frames whose sketches look most like the query's see what it sees.
/// `None` for different grids or a blank sketch.
pub fn likeness(a: &Sketch, b: &Sketch) -> Option<f64> {
    if a.grid != b.grid || a.rgb.len() != b.rgb.len() {
        return None;
    }
    correlation(a.rgb.iter().zip(&b.rgb).map(|(x, y)| (f64::from(*x), f64::from(*y))))
}

/// Fewest of a mapped frame's cells that must land on the query's image for the
/// comparison to say anything (an eighth of the default grid).
pub const MIN_OVERLAP_CELLS: usize = 150;

/// How well a query, seen by camera `query_k` from the pose (`position`, camera-to-world
/// `orientation`), shows what a mapped frame (its view, camera `frame_k`, pose) shows:
/// each of the frame's cells with a depth is lifted into the scene, projected into the
/// query and the query's sketch is read there; the answer is the smallest over R, G and
/// B of the normalised cross-correlation between the frame's colours and those read
/// (1: the same picture, 0: unrelated). `None` when fewer than [`MIN_OVERLAP_CELLS`]
/// land on the query or no channel varies.
#[allow(clippy::too_many_arguments)]
pub fn agreement(
    view: &FrameView,
    frame_k: &Intrinsics,
    frame_position: [f64; 3],
    frame_orientation: [f64; 4],
    query: &Sketch,
    query_k: &Intrinsics,
    position: [f64; 3],
    orientation: [f64; 4],
) -> Option<f64> {
    let grid = view.sketch.grid;
    let (columns, rows) = (usize::from(grid.columns), usize::from(grid.rows));
    let frame_r = rotation::matrix_from_quaternion(frame_orientation);
    let query_rt = rotation::transpose(&rotation::matrix_from_quaternion(orientation));
    let (qcols, qrows) = (f64::from(query.grid.columns), f64::from(query.grid.rows));
    let mut pairs: Vec<([f64; 3], [f64; 3])> = Vec::with_capacity(grid.cells());
    for r in 0..rows {
        for c in 0..columns {
            let cell = r * columns + c;
            let depth = view.depth_mm[cell];
            if depth == 0 {
                continue;
            }
            // The cell's centre in the frame's pixels (pixel centres at integers).
            let u = (c as f64 + 0.5) * f64::from(frame_k.width) / columns as f64 - 0.5;
            let v = (r as f64 + 0.5) * f64::from(frame_k.height) / rows as f64 - 0.5;
            let in_frame = frame_k.back_project(u, v, f64::from(depth) / 1000.0);
            let scene = rotation::apply(&frame_r, in_frame);
            let offset = std::array::from_fn(|i| scene[i] + frame_position[i] - position[i]);
            let in_query = rotation::apply(&query_rt, offset);
            if in_query[2] < 0.05 {
                continue;
            }
            let Some([uq, vq]) = query_k.project(in_query) else { continue };
            // To the query's cells (cell centres at integers).
            let x = (uq + 0.5) * qcols / f64::from(query_k.width) - 0.5;
            let y = (vq + 0.5) * qrows / f64::from(query_k.height) - 0.5;
            if let Some(seen) = query.sample(x, y) {
                let mapped = std::array::from_fn(|ch| f64::from(view.sketch.rgb[3 * cell + ch]));
                pairs.push((mapped, seen));
            }
        }
    }
    if pairs.len() < MIN_OVERLAP_CELLS {
        return None;
    }
    (0..3).filter_map(|ch| correlation(pairs.iter().map(|(a, b)| (a[ch], b[ch])))).reduce(f64::min)
}

/// The normalised cross-correlation of paired values; `None` when either side is
/// (nearly) constant.
fn correlation(pairs: impl Iterator<Item = (f64, f64)> + Clone) -> Option<f64> {
    let n = pairs.clone().count() as f64;
    let (ma, mb) = pairs.clone().fold((0.0, 0.0), |(sa, sb), (a, b)| (sa + a, sb + b));
    let (ma, mb) = (ma / n, mb / n);
    let (mut ab, mut aa, mut bb) = (0.0, 0.0, 0.0);
    for (a, b) in pairs {
        ab += (a - ma) * (b - mb);
        aa += (a - ma).powi(2);
        bb += (b - mb).powi(2);
    }
    // Under a grey level's spread over the cells: a blank wall correlates with nothing.
    (aa > n && bb > n).then(|| ab / (aa * bb).sqrt())
}

#[cfg(test)]
mod tests {
    use super::*;

    const K: Intrinsics = Intrinsics { width: 160, height: 120, fx: 130.0, fy: 130.0, cx: 79.5, cy: 59.5 };
    const GRID: ViewGrid = ViewGrid { columns: 40, rows: 30 };

    /// A wall 3 m ahead of a camera at the origin looking down z, painted with a
    /// pattern of the scene's x and y, seen from `position` looking the same way.
    fn wall_seen_from(position: [f64; 3], paint: impl Fn(f64, f64) -> [u8; 3]) -> (Vec<u8>, Vec<u16>) {
        let (w, h) = (K.width as usize, K.height as usize);
        let mut rgb = Vec::with_capacity(w * h * 3);
        let mut depth = Vec::with_capacity(w * h);
        for v in 0..h {
            for u in 0..w {
                let z = 3.0 - position[2];
                let ray = K.back_project(u as f64, v as f64, z);
                let (x, y) = (ray[0] + position[0], ray[1] + position[1]);
                rgb.extend(paint(x, y));
                depth.push((z * 1000.0).round() as u16);
            }
        }
        (rgb, depth)
    }

    fn stripes(x: f64, y: f64) -> [u8; 3] {
        let a = (128.0 + 100.0 * (x * 3.0).sin()) as u8;
        let b = (128.0 + 100.0 * (y * 2.0).cos()) as u8;
        [a, b, a / 2 + b / 2]
    }

    #[test]
    fn a_sketch_holds_each_cell_s_mean_colour() {
        let rgb: Vec<u8> = (0..4 * 2).flat_map(|i| [i as u8 * 10, 0, 255]).collect();
        let sketch = Sketch::from_rgb(4, 2, &rgb, ViewGrid { columns: 2, rows: 1 }).unwrap();
        // Cells: pixels 0, 1, 4, 5 and 2, 3, 6, 7.
        assert_eq!(sketch.rgb, vec![25, 0, 255, 45, 0, 255]);
        assert_eq!(Sketch::from_rgb(4, 2, &rgb[..9], GRID), None, "the grid does not fit");
        assert_eq!(Sketch::from_rgb(4, 2, &rgb[..9], ViewGrid { columns: 2, rows: 1 }), None, "not 4 x 2 pixels");
    }

    #[test]
    fn a_cell_s_depth_is_its_median_and_none_where_mostly_unmeasured() {
        let rgb = vec![0u8; 4 * 2 * 3];
        let depth = [1000, 3000, 0, 0, 2000, 9000, 0, 500];
        let view = FrameView::new(4, 2, &rgb, &depth, ViewGrid { columns: 2, rows: 1 }).unwrap();
        assert_eq!(view.depth_mm, vec![3000, 0], "1000, 2000, 3000, 9000: the upper median; 1 of 4 measured: none");
    }

    #[test]
    fn the_right_pose_agrees_and_the_same_picture_elsewhere_does_not() {
        let (rgb, depth) = wall_seen_from([0.0; 3], stripes);
        let view = FrameView::new(K.width, K.height, &rgb, &depth, GRID).unwrap();
        let ahead = [1.0, 0.0, 0.0, 0.0];
        // The query stands 0.5 m to the right: the wall's pattern moves in its image.
        let (query_rgb, _) = wall_seen_from([0.5, 0.0, 0.0], stripes);
        let query = Sketch::from_rgb(K.width, K.height, &query_rgb, GRID).unwrap();
        let right = agreement(&view, &K, [0.0; 3], ahead, &query, &K, [0.5, 0.0, 0.0], ahead).unwrap();
        assert!(right > 0.95, "{right}");
        // The query believed at the frame's own place: the pattern lands 0.5 m off.
        let wrong = agreement(&view, &K, [0.0; 3], ahead, &query, &K, [0.0; 3], ahead).unwrap();
        assert!(wrong < right - 0.2, "{wrong} against {right}");
        // The right place, another room's wall.
        let (other_rgb, _) = wall_seen_from([0.5, 0.0, 0.0], |x, y| stripes(y * 1.7 + 0.4, x * 0.6));
        let other = Sketch::from_rgb(K.width, K.height, &other_rgb, GRID).unwrap();
        let elsewhere = agreement(&view, &K, [0.0; 3], ahead, &other, &K, [0.5, 0.0, 0.0], ahead).unwrap();
        assert!(elsewhere < 0.5, "{elsewhere}");
    }

    #[test]
    fn a_sketch_is_most_like_its_own_view_whatever_the_exposure() {
        let (rgb, _) = wall_seen_from([0.0; 3], stripes);
        let (moved, _) = wall_seen_from([0.5, 0.0, 0.0], stripes);
        let (other, _) = wall_seen_from([0.0; 3], |x, y| stripes(y * 1.7 + 0.4, x * 0.6));
        let sketch = |rgb: &[u8]| Sketch::from_rgb(K.width, K.height, rgb, GRID).unwrap();
        // The same view, darker and with less contrast (a gain and an offset).
        let dim: Vec<u8> = rgb.iter().map(|&v| (f64::from(v) * 0.6 + 20.0) as u8).collect();
        let same = likeness(&sketch(&rgb), &sketch(&dim)).unwrap();
        let near = likeness(&sketch(&rgb), &sketch(&moved)).unwrap();
        let elsewhere = likeness(&sketch(&rgb), &sketch(&other)).unwrap();
        assert!(same > 0.99 && same > near && near > elsewhere, "{same} {near} {elsewhere}");
        let coarse = Sketch::from_rgb(K.width, K.height, &rgb, ViewGrid { columns: 20, rows: 15 }).unwrap();
        assert_eq!(likeness(&sketch(&rgb), &coarse), None, "another grid");
    }

    #[test]
    fn no_answer_without_overlap_or_anything_to_compare() {
        let (rgb, depth) = wall_seen_from([0.0; 3], stripes);
        let view = FrameView::new(K.width, K.height, &rgb, &depth, GRID).unwrap();
        let query = Sketch::from_rgb(K.width, K.height, &rgb, GRID).unwrap();
        let ahead = [1.0, 0.0, 0.0, 0.0];
        let behind = [0.0, 0.0, 1.0, 0.0];
        assert_eq!(agreement(&view, &K, [0.0; 3], ahead, &query, &K, [0.0; 3], behind), None, "looking away");
        let blank = FrameView { depth_mm: view.depth_mm.clone(), sketch: Sketch { grid: GRID, rgb: vec![90; 3600] } };
        assert_eq!(agreement(&blank, &K, [0.0; 3], ahead, &query, &K, [0.0; 3], ahead), None, "a blank wall");
        let unmeasured = FrameView { depth_mm: vec![0; 1200], ..view };
        assert_eq!(agreement(&unmeasured, &K, [0.0; 3], ahead, &query, &K, [0.0; 3], ahead), None);
    }
}
