//! The scenario log: every sample a scenario produces, one CSV line each, in the order the
//! estimator would receive them (by delivery time `sent_ns`), so `quadstate estimate` replays
//! exactly what the live system sees.
//!
//! Format (version 1): line 1 `# quadstate log v1 <scenario> seed <n>`, then one record per
//! line, first field the record type:
//! - `imu,sent_ns,stamp_ns,seq,gx,gy,gz,ax,ay,az,flags`
//! - `mocap,sent_ns,stamp_ns,seq,frame,px,py,pz,qw,qx,qy,qz`
//! - `legs,sent_ns,stamp_ns,seq,angle0,angle1,rate0,rate1,len0,len1,lenrate0,lenrate1,contact0,contact1`
//! - `truth,stamp_ns,qw,qx,qy,qz,px,py,pz,vx,vy,vz,fallen`

use std::io::{BufRead, BufReader, BufWriter, Write};
use std::path::{Path, PathBuf};

use quadstate_messages::{Header, ImuSample, LegState, MocapSample, SimTruth};

pub const HEADER_PREFIX: &str = "# quadstate log v1";

/// One record of a log.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Record {
    Imu(ImuSample),
    Mocap(MocapSample),
    Legs(LegState),
    Truth(SimTruth),
}

#[derive(Debug, thiserror::Error)]
#[error("{file}:{line}: {problem}")]
pub struct LogError {
    pub file: PathBuf,
    pub line: usize,
    pub problem: String,
}

/// Writes records as lines.
pub struct LogWriter<W: Write> {
    out: BufWriter<W>,
}

impl<W: Write> LogWriter<W> {
    pub fn new(out: W, scenario: &str, seed: u64) -> std::io::Result<Self> {
        let mut out = BufWriter::new(out);
        writeln!(out, "{HEADER_PREFIX} {scenario} seed {seed}")?;
        Ok(Self { out })
    }

    pub fn write(&mut self, r: &Record) -> std::io::Result<()> {
        match r {
            Record::Imu(s) => writeln!(
                self.out,
                "imu,{},{},{},{},{},{},{},{},{},{}",
                s.header.sent_ns,
                s.header.stamp_ns,
                s.header.seq,
                s.gyro_radps[0],
                s.gyro_radps[1],
                s.gyro_radps[2],
                s.accel_mps2[0],
                s.accel_mps2[1],
                s.accel_mps2[2],
                s.flags
            ),
            Record::Mocap(m) => writeln!(
                self.out,
                "mocap,{},{},{},{},{},{},{},{},{},{},{}",
                m.header.sent_ns,
                m.header.stamp_ns,
                m.header.seq,
                m.frame,
                m.pos_world_m[0],
                m.pos_world_m[1],
                m.pos_world_m[2],
                m.world_from_body[0],
                m.world_from_body[1],
                m.world_from_body[2],
                m.world_from_body[3]
            ),
            Record::Legs(l) => writeln!(
                self.out,
                "legs,{},{},{},{},{},{},{},{},{},{},{},{},{}",
                l.header.sent_ns,
                l.header.stamp_ns,
                l.header.seq,
                l.angle_body_rad[0],
                l.angle_body_rad[1],
                l.angle_rate_body_radps[0],
                l.angle_rate_body_radps[1],
                l.length_m[0],
                l.length_m[1],
                l.length_rate_mps[0],
                l.length_rate_mps[1],
                l.contact[0],
                l.contact[1]
            ),
            Record::Truth(t) => writeln!(
                self.out,
                "truth,{},{},{},{},{},{},{},{},{},{},{},{}",
                t.header.stamp_ns,
                t.world_from_body[0],
                t.world_from_body[1],
                t.world_from_body[2],
                t.world_from_body[3],
                t.pos_world_m[0],
                t.pos_world_m[1],
                t.pos_world_m[2],
                t.vel_world_mps[0],
                t.vel_world_mps[1],
                t.vel_world_mps[2],
                t.fallen
            ),
        }
    }

    pub fn finish(mut self) -> std::io::Result<()> {
        self.out.flush()
    }
}

/// Whether `path` starts like a quadstate log.
pub fn is_log(path: &Path) -> bool {
    std::fs::File::open(path)
        .ok()
        .and_then(|f| BufReader::new(f).lines().next())
        .and_then(Result::ok)
        .is_some_and(|l| l.starts_with(HEADER_PREFIX))
}

/// Reads a whole log.
pub fn read(path: &Path) -> Result<Vec<Record>, LogError> {
    let err = |line: usize, problem: String| LogError {
        file: path.to_path_buf(),
        line,
        problem,
    };
    let file = std::fs::File::open(path).map_err(|e| err(0, format!("cannot open: {e}")))?;
    let mut records = Vec::new();
    for (i, line) in BufReader::new(file).lines().enumerate() {
        let n = i + 1;
        let line = line.map_err(|e| err(n, format!("cannot read: {e}")))?;
        if n == 1 {
            if !line.starts_with(HEADER_PREFIX) {
                return Err(err(
                    1,
                    format!("not a quadstate log (expected {HEADER_PREFIX:?})"),
                ));
            }
            continue;
        }
        let fields: Vec<&str> = line.split(',').collect();
        let want = match fields[0] {
            "imu" => 11,
            "mocap" => 12,
            "legs" => 14,
            "truth" => 13,
            other => return Err(err(n, format!("unknown record type {other:?}"))),
        };
        if fields.len() != want {
            return Err(err(
                n,
                format!(
                    "{} record with {} fields, expected {want}",
                    fields[0],
                    fields.len()
                ),
            ));
        }
        let f = |k: usize| -> Result<f64, LogError> {
            fields[k].parse::<f64>().map_err(|_| {
                err(
                    n,
                    format!("field {}: {:?} is not a number", k + 1, fields[k]),
                )
            })
        };
        let u = |k: usize| -> Result<u64, LogError> {
            fields[k].parse::<u64>().map_err(|_| {
                err(
                    n,
                    format!("field {}: {:?} is not an integer", k + 1, fields[k]),
                )
            })
        };
        let rec = match fields[0] {
            "imu" => Record::Imu(ImuSample {
                header: Header {
                    sent_ns: u(1)?,
                    stamp_ns: u(2)?,
                    seq: u(3)?,
                },
                gyro_radps: [f(4)?, f(5)?, f(6)?],
                accel_mps2: [f(7)?, f(8)?, f(9)?],
                temperature_c: 25.0,
                flags: u(10)? as u32,
                _pad: 0,
            }),
            "mocap" => Record::Mocap(MocapSample {
                header: Header {
                    sent_ns: u(1)?,
                    stamp_ns: u(2)?,
                    seq: u(3)?,
                },
                frame: u(4)?,
                pos_world_m: [f(5)?, f(6)?, f(7)?],
                world_from_body: [f(8)?, f(9)?, f(10)?, f(11)?],
                ..Default::default()
            }),
            "legs" => Record::Legs(LegState {
                header: Header {
                    sent_ns: u(1)?,
                    stamp_ns: u(2)?,
                    seq: u(3)?,
                },
                angle_body_rad: [f(4)?, f(5)?],
                angle_rate_body_radps: [f(6)?, f(7)?],
                length_m: [f(8)?, f(9)?],
                length_rate_mps: [f(10)?, f(11)?],
                contact: [u(12)? as u8, u(13)? as u8],
                ..Default::default()
            }),
            _ => Record::Truth(SimTruth {
                header: Header {
                    stamp_ns: u(1)?,
                    ..Default::default()
                },
                world_from_body: [f(2)?, f(3)?, f(4)?, f(5)?],
                pos_world_m: [f(6)?, f(7)?, f(8)?],
                vel_world_mps: [f(9)?, f(10)?, f(11)?],
                fallen: u(12)? as u8,
                ..Default::default()
            }),
        };
        records.push(rec);
    }
    Ok(records)
}
