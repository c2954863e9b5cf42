//! Microsoft 7-Scenes' layout, as the synthetic room writes it: `seq-XX/` folders of
//! `frame-NNNNNN.color.png`, `.pose.txt` (4 x 4 camera-to-world, camera x right, y
//! down, z forward) and `.depth.png` (16-bit millimetres, registered to colour), with
//! `TrainSplit.txt` / `TestSplit.txt` (/ `ValSplit.txt`) listing `sequenceN`. Names
//! are the images' paths relative to the root, as the model's scene index names them.

use std::path::{Path, PathBuf};

use super::build::View;
use super::rotation;

/// Why a dataset's layout cannot be read; the message names the file.
#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    /// A file is missing, unreadable or inconsistent.
    #[error("{path}: {problem}")]
    File {
        /// The file.
        path: PathBuf,
        /// What is wrong with it.
        problem: String,
    },
}

fn error(path: &Path, problem: impl std::fmt::Display) -> DatasetError {
    DatasetError::File { path: path.to_path_buf(), problem: problem.to_string() }
}

/// The split file of `split` (train, test, val).
fn split_file(split: &str) -> Result<&'static str, String> {
    match split {
        "train" => Ok("TrainSplit.txt"),
        "test" => Ok("TestSplit.txt"),
        "val" => Ok("ValSplit.txt"),
        other => Err(format!("no split {other:?}: train, test or val")),
    }
}

/// A 4 x 4 camera-to-world matrix -> (camera centre, w-first quaternion).
pub fn parse_pose(text: &str) -> Result<([f64; 3], [f64; 4]), String> {
    let values: Vec<f64> = text
        .split_whitespace()
        .map(|v| v.parse::<f64>().map_err(|_| format!("{v:?} is not a number")))
        .collect::<Result<_, _>>()?;
    if values.len() != 16 || values.iter().any(|v| !v.is_finite()) {
        return Err(format!("a pose is 16 finite numbers (a 4 x 4 matrix), found {}", values.len()));
    }
    let m: rotation::Matrix = std::array::from_fn(|i| std::array::from_fn(|j| values[4 * i + j]));
    // A rotation's columns are orthonormal: a pose that is not one is a broken file.
    let mtm = std::array::from_fn::<_, 3, _>(|i| {
        std::array::from_fn::<_, 3, _>(|j| (0..3).map(|r| m[r][i] * m[r][j]).sum::<f64>())
    });
    for (i, row) in mtm.iter().enumerate() {
        for (j, v) in row.iter().enumerate() {
            if (v - f64::from(u8::from(i == j))).abs() > 1e-3 {
                return Err("the upper-left 3 x 3 is not a rotation".into());
            }
        }
    }
    Ok(([values[3], values[7], values[11]], rotation::quaternion_from_matrix(&m)))
}

/// The frames of `split` under `root`, in sequence and frame order.
pub fn read_split(root: &Path, split: &str) -> Result<Vec<View>, DatasetError> {
    let file = split_file(split).map_err(|e| error(root, e))?;
    let list = root.join(file);
    let text = std::fs::read_to_string(&list).map_err(|e| error(&list, e))?;
    let mut views = Vec::new();
    for line in text.lines().map(str::trim).filter(|l| !l.is_empty()) {
        let number: u32 = line
            .strip_prefix("sequence")
            .and_then(|n| n.parse().ok())
            .ok_or_else(|| error(&list, format!("{line:?} is not `sequenceN`")))?;
        let sequence = format!("seq-{number:02}");
        let folder = root.join(&sequence);
        let mut colours: Vec<PathBuf> = std::fs::read_dir(&folder)
            .map_err(|e| error(&folder, e))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| {
                p.file_name()
                    .and_then(|n| n.to_str())
                    .is_some_and(|n| n.starts_with("frame-") && n.ends_with(".color.png"))
            })
            .collect();
        colours.sort();
        if colours.is_empty() {
            return Err(error(&folder, "no frame-NNNNNN.color.png images"));
        }
        for colour in colours {
            let file_name = colour.file_name().and_then(|n| n.to_str()).expect("filtered above").to_string();
            let stem = file_name.trim_end_matches(".color.png");
            let pose_path = folder.join(format!("{stem}.pose.txt"));
            let depth = folder.join(format!("{stem}.depth.png"));
            let pose_text = std::fs::read_to_string(&pose_path).map_err(|e| error(&pose_path, e))?;
            let (position, orientation) = parse_pose(&pose_text).map_err(|e| error(&pose_path, e))?;
            views.push(View { name: format!("{sequence}/{file_name}"), colour, depth, position, orientation });
        }
    }
    Ok(views)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_pose_file_gives_the_centre_and_rotation_and_a_broken_one_says_why() {
        let identity = "1 0 0 1.5\n0 1 0 -2\n0 0 1 0.25\n0 0 0 1\n";
        let (c, q) = parse_pose(identity).unwrap();
        assert_eq!(c, [1.5, -2.0, 0.25]);
        assert!(rotation::angle_deg(q, [1.0, 0.0, 0.0, 0.0]) < 1e-9);
        assert!(parse_pose("1 0 0 1\n0 1 0 2\n").unwrap_err().contains("16 finite numbers"));
        assert!(parse_pose("2 0 0 1\n0 1 0 2\n0 0 1 0\n0 0 0 1").unwrap_err().contains("not a rotation"));
        assert!(parse_pose("x 0 0 1\n0 1 0 2\n0 0 1 0\n0 0 0 1").unwrap_err().contains("not a number"));
    }
}
