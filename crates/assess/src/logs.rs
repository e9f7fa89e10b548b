//! Separate IMU and motion-capture records, each on its own clock (our CSV schemas):
//!
//! - IMU log: header `t_s,gyr_x,gyr_y,gyr_z,acc_x,acc_y,acc_z` (s, rad/s, m/s²; IMU frame);
//!   every value finite, time never decreasing: a sample stamped like the one before is a
//!   duplicate, dropped and counted ([`Record::imu_duplicates`]); gaps are kept as they are.
//! - Motion-capture log: header `t_s,qw,qx,qy,qz,px,py,pz` (s, world_from_body unit
//!   quaternion w first, position m), optionally a last column `capture_t_s`: the camera's
//!   own capture time of the frame, on the camera's clock (then `t_s` is the receive time on
//!   the host); a frame whose markers were lost is NaN in every orientation (and position)
//!   field; time strictly increasing.
//!
//! Lines starting with `#` are comments; `.gz` files are decompressed. Every problem is a
//! [`crate::broad::ReadError`] naming the file, the line and the problem.

use std::io::{BufRead, BufReader, Read};
use std::path::Path;

use nalgebra::{Quaternion, UnitQuaternion, Vector3};

use crate::analysis::Record;
use crate::broad::ReadError;

pub const IMU_COLUMNS: [&str; 7] = ["t_s", "gyr_x", "gyr_y", "gyr_z", "acc_x", "acc_y", "acc_z"];
pub const MOCAP_COLUMNS: [&str; 8] = ["t_s", "qw", "qx", "qy", "qz", "px", "py", "pz"];
/// The motion-capture log's optional last column.
pub const MOCAP_CAPTURE_COLUMN: &str = "capture_t_s";

/// What a repeated time stamp is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Repeats {
    /// An error (the time must strictly increase).
    Refused,
    /// A duplicate sample: dropped and counted.
    Dropped,
}

/// A CSV's rows, and how many repeated stamps were dropped.
pub(crate) struct Rows {
    pub rows: Vec<Vec<f64>>,
    pub repeats: usize,
    /// Whether the optional last column was there.
    pub has_optional: bool,
}

/// The rows of a CSV with exactly `columns` (header checked), the first `finite_from` of them
/// finite, the first (time) strictly increasing; `#` lines are comments; `.gz` decompressed.
pub(crate) fn rows(
    path: &Path,
    columns: &[&str],
    finite_from: usize,
) -> Result<Vec<Vec<f64>>, ReadError> {
    rows_with(path, columns, None, finite_from, Repeats::Refused).map(|r| r.rows)
}

/// [`rows`], with an optional last column and a policy for repeated stamps.
pub(crate) fn rows_with(
    path: &Path,
    columns: &[&str],
    optional: Option<&str>,
    finite_from: usize,
    repeats: Repeats,
) -> Result<Rows, ReadError> {
    let mut width = columns.len();
    let mut has_optional = false;
    let mut repeated = 0;
    let err = |line: usize, problem: String| ReadError {
        file: path.to_path_buf(),
        line,
        problem,
    };
    let file = std::fs::File::open(path).map_err(|e| err(0, format!("cannot open: {e}")))?;
    let reader: Box<dyn Read> = if path.extension().is_some_and(|e| e == "gz") {
        Box::new(flate2::read::GzDecoder::new(file))
    } else {
        Box::new(file)
    };
    let mut out = Vec::new();
    let mut header = false;
    for (i, line) in BufReader::new(reader).lines().enumerate() {
        let n = i + 1;
        let line =
            line.map_err(|e| err(n, format!("cannot read (truncated or corrupt file?): {e}")))?;
        if line.starts_with('#') || line.trim().is_empty() {
            continue;
        }
        if !header {
            let names: Vec<&str> = line.split(',').map(str::trim).collect();
            for (k, want) in columns.iter().enumerate() {
                if names.get(k) != Some(want) {
                    return Err(err(
                        n,
                        format!(
                            "column {} should be {want:?}, found {:?}",
                            k + 1,
                            names.get(k)
                        ),
                    ));
                }
            }
            if let Some(extra) = optional {
                if names.get(columns.len()) == Some(&extra) {
                    has_optional = true;
                    width += 1;
                }
            }
            header = true;
            continue;
        }
        let f: Vec<f64> = line
            .split(',')
            .enumerate()
            .map(|(k, x)| {
                x.trim().parse().map_err(|_| {
                    err(
                        n,
                        format!(
                            "column {:?}: {x:?} is not a number",
                            columns.get(k).unwrap_or(&"?")
                        ),
                    )
                })
            })
            .collect::<Result<_, _>>()?;
        if f.len() != width {
            return Err(err(n, format!("{} fields, expected {width}", f.len())));
        }
        for (k, v) in f.iter().enumerate().take(finite_from) {
            if !v.is_finite() {
                return Err(err(n, format!("column {:?} is not finite", columns[k])));
            }
        }
        if let Some(p) = out.last() {
            let p: &Vec<f64> = p;
            if f[0] == p[0] && repeats == Repeats::Dropped {
                repeated += 1;
                continue;
            }
            if f[0] <= p[0] {
                return Err(err(n, format!("time {} does not increase", f[0])));
            }
        }
        out.push(f);
    }
    if !header {
        return Err(err(0, "empty file: no header".into()));
    }
    if out.is_empty() {
        return Err(err(0, "no samples".into()));
    }
    Ok(Rows {
        rows: out,
        repeats: repeated,
        has_optional,
    })
}

/// Reads an IMU log alone (a static record for the Allan deviation).
pub fn read_imu(imu: &Path) -> Result<Record, ReadError> {
    let i = rows_with(imu, &IMU_COLUMNS, None, IMU_COLUMNS.len(), Repeats::Dropped)?;
    let mut r = Record {
        imu_duplicates: i.repeats,
        ..Record::default()
    };
    for f in &i.rows {
        r.imu_t_s.push(f[0]);
        r.gyro_radps.push(Vector3::new(f[1], f[2], f[3]));
        r.accel_mps2.push(Vector3::new(f[4], f[5], f[6]));
    }
    Ok(r)
}

/// Reads an IMU log and a motion-capture log into a [`Record`].
pub fn read_pair(imu: &Path, mocap: &Path) -> Result<Record, ReadError> {
    let i = rows_with(imu, &IMU_COLUMNS, None, IMU_COLUMNS.len(), Repeats::Dropped)?;
    let m = rows_with(
        mocap,
        &MOCAP_COLUMNS,
        Some(MOCAP_CAPTURE_COLUMN),
        1,
        Repeats::Refused,
    )?;
    let mut r = Record {
        imu_duplicates: i.repeats,
        ref_capture_t_s: m.has_optional.then(Vec::new),
        name: format!(
            "{} + {}",
            imu.file_name()
                .map(|n| n.to_string_lossy().to_string())
                .unwrap_or_default(),
            mocap
                .file_name()
                .map(|n| n.to_string_lossy().to_string())
                .unwrap_or_default()
        ),
        ..Record::default()
    };
    for f in &i.rows {
        r.imu_t_s.push(f[0]);
        r.gyro_radps.push(Vector3::new(f[1], f[2], f[3]));
        r.accel_mps2.push(Vector3::new(f[4], f[5], f[6]));
    }
    for f in &m.rows {
        r.ref_t_s.push(f[0]);
        if let (Some(c), Some(t)) = (r.ref_capture_t_s.as_mut(), f.get(8)) {
            if !t.is_finite() {
                return Err(ReadError {
                    file: mocap.to_path_buf(),
                    line: 0,
                    problem: format!("frame at t_s = {}: capture_t_s is not finite", f[0]),
                });
            }
            c.push(*t);
        }
        let q = Quaternion::new(f[1], f[2], f[3], f[4]);
        r.ref_q.push(
            (q.coords.iter().all(|v| v.is_finite()) && q.norm() > 0.5)
                .then(|| UnitQuaternion::from_quaternion(q)),
        );
        let p = Vector3::new(f[5], f[6], f[7]);
        r.ref_pos_m
            .push(p.iter().all(|v| v.is_finite()).then_some(p));
    }
    Ok(r)
}

/// Writes an IMU log (the inverse of the reader; for tools and tests).
pub fn write_imu(
    path: &Path,
    t_s: &[f64],
    gyro: &[Vector3<f64>],
    accel: &[Vector3<f64>],
) -> std::io::Result<()> {
    use std::fmt::Write;
    let mut s = String::with_capacity(t_s.len() * 100);
    s += &IMU_COLUMNS.join(",");
    s.push('\n');
    for k in 0..t_s.len() {
        let (g, a) = (gyro[k], accel[k]);
        let _ = writeln!(
            s,
            "{:.9},{:e},{:e},{:e},{:e},{:e},{:e}",
            t_s[k], g.x, g.y, g.z, a.x, a.y, a.z
        );
    }
    std::fs::write(path, s)
}

/// Writes a motion-capture log.
pub fn write_mocap(
    path: &Path,
    t_s: &[f64],
    q: &[Option<UnitQuaternion<f64>>],
    p: &[Option<Vector3<f64>>],
) -> std::io::Result<()> {
    use std::fmt::Write;
    let mut s = String::with_capacity(t_s.len() * 100);
    s += &MOCAP_COLUMNS.join(",");
    s.push('\n');
    for k in 0..t_s.len() {
        let qs = q[k].map_or("NaN,NaN,NaN,NaN".to_string(), |q| {
            format!("{:e},{:e},{:e},{:e}", q.w, q.i, q.j, q.k)
        });
        let ps = p[k].map_or("NaN,NaN,NaN".to_string(), |p| {
            format!("{:e},{:e},{:e}", p.x, p.y, p.z)
        });
        let _ = writeln!(s, "{:.9},{qs},{ps}", t_s[k]);
    }
    std::fs::write(path, s)
}
