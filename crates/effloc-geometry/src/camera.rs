//! The pinhole camera of an image as sent: focal lengths and principal point in
//! pixels, pixel centres at integer coordinates (OpenCV's convention).

use serde::{Deserialize, Serialize};

/// A pinhole camera without distortion (undistort frames before they are mapped or
/// sent; the synthetic room's camera has none).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Intrinsics {
    /// The image's width these are for, pixels.
    pub width: u32,
    /// Its height, pixels.
    pub height: u32,
    /// Focal length along x, pixels.
    pub fx: f64,
    /// Focal length along y, pixels.
    pub fy: f64,
    /// Principal point, x (pixel centres at integers).
    pub cx: f64,
    /// Principal point, y.
    pub cy: f64,
}

/// Why a camera cannot be used (a 400 `invalid_intrinsics` when a request gave it).
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum IntrinsicsError {
    /// Not four numbers.
    #[error("intrinsics: expected {expected}, got {got:?}")]
    Syntax {
        /// What was expected.
        expected: &'static str,
        /// What was given (shortened).
        got: String,
    },
    /// Numbers no camera has (a focal length not positive, a principal point outside the image).
    #[error("intrinsics: {0}")]
    Invalid(String),
}

impl Intrinsics {
    /// Checks that the camera can image anything: positive finite focal lengths no
    /// larger than 100 x the image, a principal point inside the image.
    pub fn validate(&self) -> Result<(), IntrinsicsError> {
        let side = f64::from(self.width.max(self.height));
        if self.width == 0 || self.height == 0 {
            return Err(IntrinsicsError::Invalid(format!("image size {}x{} is empty", self.width, self.height)));
        }
        for (name, f) in [("fx", self.fx), ("fy", self.fy)] {
            if !f.is_finite() || f <= 0.0 || f > 100.0 * side {
                return Err(IntrinsicsError::Invalid(format!(
                    "{name} = {f} must be a positive number of pixels, at most 100 x the image's longer side"
                )));
            }
        }
        for (name, c, size) in [("cx", self.cx, self.width), ("cy", self.cy, self.height)] {
            if !c.is_finite() || c < 0.0 || c > f64::from(size) {
                return Err(IntrinsicsError::Invalid(format!("{name} = {c} must lie inside the image (0..{size})")));
            }
        }
        Ok(())
    }

    /// `fx,fy,cx,cy` for an image of `width` x `height` (a request's or a flag's).
    pub fn parse_for(text: &str, width: u32, height: u32) -> Result<Intrinsics, IntrinsicsError> {
        let values: Vec<f64> = text
            .split(',')
            .map(|v| v.trim().parse::<f64>())
            .collect::<Result<_, _>>()
            .map_err(|_| IntrinsicsError::Syntax { expected: "four numbers fx,fy,cx,cy", got: text.into() })?;
        let [fx, fy, cx, cy] = values[..] else {
            return Err(IntrinsicsError::Syntax { expected: "four numbers fx,fy,cx,cy", got: text.into() });
        };
        let k = Intrinsics { width, height, fx, fy, cx, cy };
        k.validate()?;
        Ok(k)
    }

    /// The synthetic room's `intrinsics.txt`: `width height fx fy cx cy` on the first
    /// line that is not a comment.
    pub fn parse_file(text: &str) -> Result<Intrinsics, IntrinsicsError> {
        const EXPECTED: &str = "one line `width height fx fy cx cy`";
        let line = text
            .lines()
            .map(str::trim)
            .find(|l| !l.is_empty() && !l.starts_with('#'))
            .ok_or(IntrinsicsError::Syntax { expected: EXPECTED, got: String::new() })?;
        let parts: Vec<&str> = line.split_whitespace().collect();
        let syntax = || IntrinsicsError::Syntax { expected: EXPECTED, got: line.into() };
        let [w, h, fx, fy, cx, cy] = parts[..] else { return Err(syntax()) };
        let num = |s: &str| s.parse::<f64>().map_err(|_| syntax());
        let k = Intrinsics {
            width: w.parse().map_err(|_| syntax())?,
            height: h.parse().map_err(|_| syntax())?,
            fx: num(fx)?,
            fy: num(fy)?,
            cx: num(cx)?,
            cy: num(cy)?,
        };
        k.validate()?;
        Ok(k)
    }

    /// The same camera for the image resized to `width` x `height` (pixel centres
    /// scale about the image's corner: c' = (c + 0.5) s - 0.5).
    pub fn scaled_to(&self, width: u32, height: u32) -> Intrinsics {
        let sx = f64::from(width) / f64::from(self.width);
        let sy = f64::from(height) / f64::from(self.height);
        Intrinsics {
            width,
            height,
            fx: self.fx * sx,
            fy: self.fy * sy,
            cx: (self.cx + 0.5) * sx - 0.5,
            cy: (self.cy + 0.5) * sy - 0.5,
        }
    }

    /// Pixel of a point in camera coordinates (z forward), `None` behind the camera.
    pub fn project(&self, p: [f64; 3]) -> Option<[f64; 2]> {
        (p[2] > 1e-9).then(|| [self.fx * p[0] / p[2] + self.cx, self.fy * p[1] / p[2] + self.cy])
    }

    /// The camera-coordinates point at `depth` (camera z) behind pixel (u, v).
    pub fn back_project(&self, u: f64, v: f64, depth: f64) -> [f64; 3] {
        [(u - self.cx) / self.fx * depth, (v - self.cy) / self.fy * depth, depth]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const ROOM: Intrinsics = Intrinsics { width: 640, height: 480, fx: 525.0, fy: 525.0, cx: 319.5, cy: 239.5 };

    #[test]
    fn parses_the_flag_and_the_file_form() {
        assert_eq!(Intrinsics::parse_for("525, 525,319.5,239.5", 640, 480).unwrap(), ROOM);
        let file = "# width height fx fy cx cy\n640 480 525.000000 525.000000 319.500000 239.500000\n";
        assert_eq!(Intrinsics::parse_file(file).unwrap(), ROOM);
    }

    #[test]
    fn refuses_what_no_camera_has_with_the_reason() {
        for (text, needle) in [
            ("525,525,319.5", "four numbers"),
            ("a,b,c,d", "four numbers"),
            ("0,525,319.5,239.5", "fx = 0"),
            ("525,-1,319.5,239.5", "fy = -1"),
            ("525,525,700,239.5", "cx = 700"),
            ("525,525,319.5,NaN", "cy = NaN"),
            ("1e9,525,319.5,239.5", "fx = 1000000000"),
        ] {
            let error = Intrinsics::parse_for(text, 640, 480).unwrap_err().to_string();
            assert!(error.contains(needle), "{text}: {error}");
        }
        assert!(Intrinsics::parse_file("640 480 525 525 319.5").is_err());
    }

    #[test]
    fn projection_inverts_back_projection_and_scaling_keeps_the_rays() {
        let p = ROOM.back_project(100.25, 400.5, 2.5);
        let uv = ROOM.project(p).unwrap();
        assert!((uv[0] - 100.25).abs() < 1e-9 && (uv[1] - 400.5).abs() < 1e-9);
        assert!(ROOM.project([0.0, 0.0, -1.0]).is_none());
        // The same ray hits pixel centre (u + 0.5) s - 0.5 in an image s times the size.
        let half = ROOM.scaled_to(320, 240);
        let uv = half.project(p).unwrap();
        assert!((uv[0] - ((100.25 + 0.5) * 0.5 - 0.5)).abs() < 1e-9);
        assert!((uv[1] - ((400.5 + 0.5) * 0.5 - 0.5)).abs() < 1e-9);
    }
}
