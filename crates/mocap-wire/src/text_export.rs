//! The camera system's text export: one row per frame, x y z columns per marker, described by
//! a small TOML column map (the export's own layout differs between camera systems and
//! versions, so it is configuration, not code):
//!
//! ```toml
//! delimiter = ","        # "," ";" "\t" or "whitespace"
//! header_lines = 1       # lines to skip
//! frame_column = 0       # frame number
//! time_column = 1        # capture time, s (optional; else frame / rate_hz)
//! rate_hz = 480.0
//! units_per_m = 1000.0   # the export is in mm
//! missing = "0"          # how an occluded coordinate is written (besides an empty field)
//! markers = [[2, 3, 4], [5, 6, 7], [8, 9, 10], [11, 12, 13]]   # x y z columns of marker 0, 1, …
//! ```
//!
//! Every row yields a [`Frame`] with one `Option` per marker (None: occluded). Problems name
//! the file, the line and what is wrong.

use std::path::{Path, PathBuf};

use serde::Deserialize;

#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ColumnMap {
    #[serde(default = "comma")]
    pub delimiter: String,
    #[serde(default)]
    pub header_lines: usize,
    pub frame_column: usize,
    #[serde(default)]
    pub time_column: Option<usize>,
    pub rate_hz: f64,
    #[serde(default = "one")]
    pub units_per_m: f64,
    #[serde(default)]
    pub missing: Option<String>,
    pub markers: Vec<[usize; 3]>,
}

fn comma() -> String {
    ",".into()
}

fn one() -> f64 {
    1.0
}

#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    pub frame: u64,
    pub time_s: f64,
    /// Per marker of the map, camera frame, m; None when occluded.
    pub markers_camera_m: Vec<Option<[f64; 3]>>,
}

#[derive(Debug, thiserror::Error)]
#[error("{file}:{line}: {problem}")]
pub struct ExportError {
    pub file: PathBuf,
    /// 1-based; 0 for the file as a whole.
    pub line: usize,
    pub problem: String,
}

impl ColumnMap {
    pub fn load(path: &Path) -> Result<Self, ExportError> {
        let err = |line, problem: String| ExportError {
            file: path.to_path_buf(),
            line,
            problem,
        };
        let text = std::fs::read_to_string(path).map_err(|e| err(0, e.to_string()))?;
        let map: ColumnMap = toml::from_str(&text).map_err(|e| err(0, e.to_string()))?;
        if map.markers.is_empty() {
            return Err(err(
                0,
                "markers: at least one marker's columns are needed".into(),
            ));
        }
        if !(map.rate_hz > 0.0 && map.units_per_m > 0.0) {
            return Err(err(0, "rate_hz and units_per_m must be positive".into()));
        }
        if !matches!(map.delimiter.as_str(), "," | ";" | "\t" | "whitespace") {
            return Err(err(
                0,
                format!(
                    "delimiter {:?}: one of \",\" \";\" \"\\t\" \"whitespace\"",
                    map.delimiter
                ),
            ));
        }
        Ok(map)
    }

    fn split<'a>(&self, line: &'a str) -> Vec<&'a str> {
        match self.delimiter.as_str() {
            "whitespace" => line.split_whitespace().collect(),
            d => line.split(d).map(str::trim).collect(),
        }
    }
}

/// Reads a whole export.
pub fn read(path: &Path, map: &ColumnMap) -> Result<Vec<Frame>, ExportError> {
    let err = |line, problem: String| ExportError {
        file: path.to_path_buf(),
        line,
        problem,
    };
    let text = std::fs::read_to_string(path).map_err(|e| err(0, e.to_string()))?;
    let mut frames = Vec::new();
    let mut last_frame: Option<u64> = None;
    for (i, line) in text.lines().enumerate().skip(map.header_lines) {
        let n = i + 1;
        if line.trim().is_empty() {
            continue;
        }
        let f = map.split(line);
        let field = |c: usize| {
            f.get(c)
                .copied()
                .ok_or_else(|| err(n, format!("no column {c} (the row has {})", f.len())))
        };
        let frame_text = field(map.frame_column)?;
        let frame: u64 = frame_text
            .parse::<u64>()
            .or_else(|_| frame_text.parse::<f64>().map(|v| v as u64))
            .map_err(|_| err(n, format!("frame number {frame_text:?} is not a number")))?;
        if last_frame.is_some_and(|l| frame <= l) {
            return Err(err(
                n,
                format!(
                    "frame {frame} does not follow frame {}",
                    last_frame.unwrap_or(0)
                ),
            ));
        }
        last_frame = Some(frame);
        let time_s = match map.time_column {
            Some(c) => {
                let t = field(c)?;
                let v: f64 = t
                    .parse()
                    .map_err(|_| err(n, format!("time {t:?} is not a number")))?;
                if !v.is_finite() {
                    return Err(err(n, format!("time {t:?} is not finite")));
                }
                v
            }
            None => frame as f64 / map.rate_hz,
        };
        let mut markers = Vec::with_capacity(map.markers.len());
        for (k, cols) in map.markers.iter().enumerate() {
            let mut xyz = [0.0; 3];
            let mut seen = true;
            for (j, c) in cols.iter().enumerate() {
                let t = field(*c)?;
                if t.is_empty() || map.missing.as_deref() == Some(t) {
                    seen = false;
                    continue;
                }
                let v: f64 = t
                    .parse()
                    .map_err(|_| err(n, format!("marker {k}: {:?} is not a number", t)))?;
                if !v.is_finite() {
                    return Err(err(n, format!("marker {k}: {t:?} is not finite")));
                }
                xyz[j] = v / map.units_per_m;
            }
            markers.push(seen.then_some(xyz));
        }
        frames.push(Frame {
            frame,
            time_s,
            markers_camera_m: markers,
        });
    }
    if frames.is_empty() {
        return Err(err(0, "no frames".into()));
    }
    Ok(frames)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write(name: &str, text: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("qs-export-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join(name);
        std::fs::write(&p, text).unwrap();
        p
    }

    const MAP: &str = "delimiter = \",\"\nheader_lines = 1\nframe_column = 0\ntime_column = 1\nrate_hz = 480.0\nunits_per_m = 1000.0\nmissing = \"0\"\nmarkers = [[2, 3, 4], [5, 6, 7]]\n";

    #[test]
    fn an_export_is_read_with_its_column_map_and_occlusions() {
        let map = ColumnMap::load(&write("map.toml", MAP)).unwrap();
        let p = write(
            "ok.csv",
            "frame,t,ax,ay,az,bx,by,bz\n1,0.002,250,50,350,-250,50,350\n2,0.004,251,50,350,0,0,0\n",
        );
        let frames = read(&p, &map).unwrap();
        assert_eq!(frames.len(), 2);
        assert_eq!(frames[0].markers_camera_m[0], Some([0.25, 0.05, 0.35]));
        assert_eq!(frames[1].markers_camera_m[1], None);
        assert!((frames[1].time_s - 0.004).abs() < 1e-12);
    }

    #[test]
    fn a_bad_row_names_the_file_and_the_line() {
        let map = ColumnMap::load(&write("map2.toml", MAP)).unwrap();
        for (text, needle) in [
            ("h\n1,0.002,250,50,350,-250,50\n", ":2: no column 7"),
            (
                "h\n1,0.002,250,50,350,-250,50,350\n3,0.004,x,50,350,-250,50,350\n",
                ":3: marker 0",
            ),
            (
                "h\n2,0.002,250,50,350,-250,50,350\n2,0.004,250,50,350,-250,50,350\n",
                ":3: frame 2 does not follow",
            ),
            ("h\n", ":0: no frames"),
        ] {
            let p = write("bad.csv", text);
            let e = read(&p, &map).unwrap_err().to_string();
            assert!(
                e.contains(needle) && e.contains("bad.csv"),
                "{needle:?} not in {e}"
            );
        }
        let e = ColumnMap::load(&write("map3.toml", "frame_column = 0\n")).unwrap_err();
        assert!(e.to_string().contains("map3.toml"), "{e}");
    }
}
