//! Motion-capture frames on the wire, and from the camera system's text export.
//!
//! Contract:
//! - [`Packet`] is the UDP format, version 2, little-endian, one frame per datagram:
//!
//!   | offset | size | field |
//!   |---|---|---|
//!   | 0 | 4 | magic `QSMC` |
//!   | 4 | 2 | version = 2 |
//!   | 6 | 2 | marker count n (0 ..= [`MAX_MARKERS`]) |
//!   | 8 | 8 | frame number (u64, +1 per camera frame) |
//!   | 16 | 8 | capture time, ns (u64, the camera system's clock) |
//!   | 24 | 4 | rigid body id (u32: which tracked body the markers belong to) |
//!   | 28 | 4 | reserved (0) |
//!   | 32 | 16·n | per marker: id u16, quality u8 (0 ..= 100), reserved u8 (0), x y z f32, m, camera frame |
//!
//!   [`Packet::decode`] checks every field (length, magic, version, count, reserved words,
//!   unique ids below the model's marker count, quality, finite and plausible coordinates)
//!   and names the first problem in a [`PacketError`]; nothing is ever partly accepted.
//!   Version 1 (no rigid body id) is refused: a receiver could not tell whose markers they
//!   are.
//! - [`FrameTracker`] accounts for loss (frame numbers skipped), reordering and duplicates
//!   (a frame not after the newest is dropped and counted) and a sender restart (the frame
//!   number falls back by more than [`RESTART_BACKSTEP`]).
//! - [`text_export`] reads the camera system's text export (one row per frame, x y z columns
//!   per marker) with its column map, naming file, line and problem on error.
//!
//! # Example
//!
//! A sender encodes a frame; the receiver decodes it against its marker model and counts a
//! lost frame:
//!
//! ```
//! use quadstate_mocap_wire::{FrameTracker, FrameVerdict, Marker, Packet, PacketError};
//!
//! let sent = Packet {
//!     frame: 7,
//!     capture_ns: 1_000_000,
//!     rigid_body: 1,
//!     markers: vec![Marker { id: 2, quality: 95, pos_camera_m: [0.25, 0.05, 1.40] }],
//! };
//! let datagram = sent.encode();
//! assert_eq!(datagram.len(), 32 + 16); // header + one marker
//!
//! // The model has 4 markers (ids 0 ..= 3).
//! let received = Packet::decode(&datagram, 4)?;
//! assert_eq!(received, sent);
//! // A model of 2 markers does not know id 2: the whole packet is refused.
//! assert!(matches!(
//!     Packet::decode(&datagram, 2),
//!     Err(PacketError::UnknownId { id: 2, .. })
//! ));
//!
//! let mut tracker = FrameTracker::default();
//! assert_eq!(tracker.accept(received.frame), FrameVerdict::Fresh { lost: 0 });
//! assert_eq!(tracker.accept(9), FrameVerdict::Fresh { lost: 1 }); // frame 8 never came
//! assert_eq!(tracker.accept(8), FrameVerdict::Late); // ...and arrives too late
//! assert_eq!((tracker.accepted, tracker.lost, tracker.late), (2, 1, 1));
//! # Ok::<(), PacketError>(())
//! ```

pub mod text_export;

/// Markers one packet may carry.
pub const MAX_MARKERS: usize = 32;
pub const MAGIC: [u8; 4] = *b"QSMC";
pub const VERSION: u16 = 2;
const HEADER_BYTES: usize = 32;
const MARKER_BYTES: usize = 16;
/// Coordinates beyond this are not a marker in a lab, m.
pub const MAX_COORD_M: f32 = 100.0;
/// A frame number this far below the newest means the sender started again.
pub const RESTART_BACKSTEP: u64 = 1000;

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Marker {
    pub id: u16,
    /// 0 (unusable) ..= 100.
    pub quality: u8,
    pub pos_camera_m: [f32; 3],
}

#[derive(Debug, Clone, PartialEq)]
pub struct Packet {
    pub frame: u64,
    pub capture_ns: u64,
    /// The tracked body these markers belong to (`mocap.rigid_body_id`).
    pub rigid_body: u32,
    pub markers: Vec<Marker>,
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PacketError {
    #[error("{0} bytes is shorter than the 32-byte header")]
    Short(usize),
    #[error("bad magic {0:02x?} (expected \"QSMC\")")]
    Magic([u8; 4]),
    #[error("version {0} (this build reads version 2, which names the rigid body)")]
    Version(u16),
    #[error("header reserved word is {0:#x}, must be 0")]
    HeaderReserved(u32),
    #[error("{0} markers (at most 32)")]
    TooManyMarkers(usize),
    #[error("length {got} bytes for {markers} markers (expected {expected})")]
    Length {
        got: usize,
        markers: usize,
        expected: usize,
    },
    #[error("marker {index}: id {id} is not one of the {known} markers of the model")]
    UnknownId { index: usize, id: u16, known: usize },
    #[error("marker {index}: id {id} appears twice")]
    DuplicateId { index: usize, id: u16 },
    #[error("marker {index}: quality {quality} above 100")]
    Quality { index: usize, quality: u8 },
    #[error("marker {index}: reserved byte is {value}, must be 0")]
    Reserved { index: usize, value: u8 },
    #[error("marker {index}: coordinate {value} is not finite or beyond ±100 m")]
    Coordinate { index: usize, value: f32 },
}

impl Packet {
    pub fn encode(&self) -> Vec<u8> {
        let mut b = Vec::with_capacity(HEADER_BYTES + MARKER_BYTES * self.markers.len());
        b.extend_from_slice(&MAGIC);
        b.extend_from_slice(&VERSION.to_le_bytes());
        b.extend_from_slice(&(self.markers.len() as u16).to_le_bytes());
        b.extend_from_slice(&self.frame.to_le_bytes());
        b.extend_from_slice(&self.capture_ns.to_le_bytes());
        b.extend_from_slice(&self.rigid_body.to_le_bytes());
        b.extend_from_slice(&0u32.to_le_bytes());
        for m in &self.markers {
            b.extend_from_slice(&m.id.to_le_bytes());
            b.push(m.quality);
            b.push(0);
            for c in m.pos_camera_m {
                b.extend_from_slice(&c.to_le_bytes());
            }
        }
        b
    }

    /// Decodes and validates one datagram against a model of `known_markers` markers.
    pub fn decode(b: &[u8], known_markers: usize) -> Result<Self, PacketError> {
        if b.len() < HEADER_BYTES {
            return Err(PacketError::Short(b.len()));
        }
        let magic = [b[0], b[1], b[2], b[3]];
        if magic != MAGIC {
            return Err(PacketError::Magic(magic));
        }
        let u16_at = |i: usize| u16::from_le_bytes([b[i], b[i + 1]]);
        let u64_at = |i: usize| {
            let mut a = [0u8; 8];
            a.copy_from_slice(&b[i..i + 8]);
            u64::from_le_bytes(a)
        };
        let u32_at = |i: usize| u32::from_le_bytes([b[i], b[i + 1], b[i + 2], b[i + 3]]);
        let version = u16_at(4);
        if version != VERSION {
            return Err(PacketError::Version(version));
        }
        let reserved = u32_at(28);
        if reserved != 0 {
            return Err(PacketError::HeaderReserved(reserved));
        }
        let n = usize::from(u16_at(6));
        if n > MAX_MARKERS {
            return Err(PacketError::TooManyMarkers(n));
        }
        let expected = HEADER_BYTES + MARKER_BYTES * n;
        if b.len() != expected {
            return Err(PacketError::Length {
                got: b.len(),
                markers: n,
                expected,
            });
        }
        let mut markers = Vec::with_capacity(n);
        for index in 0..n {
            let o = HEADER_BYTES + MARKER_BYTES * index;
            let id = u16_at(o);
            if usize::from(id) >= known_markers {
                return Err(PacketError::UnknownId {
                    index,
                    id,
                    known: known_markers,
                });
            }
            if markers.iter().any(|m: &Marker| m.id == id) {
                return Err(PacketError::DuplicateId { index, id });
            }
            let quality = b[o + 2];
            if quality > 100 {
                return Err(PacketError::Quality { index, quality });
            }
            if b[o + 3] != 0 {
                return Err(PacketError::Reserved {
                    index,
                    value: b[o + 3],
                });
            }
            let mut pos = [0f32; 3];
            for (k, p) in pos.iter_mut().enumerate() {
                let i = o + 4 + 4 * k;
                let v = f32::from_le_bytes([b[i], b[i + 1], b[i + 2], b[i + 3]]);
                if !v.is_finite() || v.abs() > MAX_COORD_M {
                    return Err(PacketError::Coordinate { index, value: v });
                }
                *p = v;
            }
            markers.push(Marker {
                id,
                quality,
                pos_camera_m: pos,
            });
        }
        Ok(Self {
            frame: u64_at(8),
            capture_ns: u64_at(16),
            rigid_body: u32_at(24),
            markers,
        })
    }
}

/// What [`FrameTracker::accept`] decided about a frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FrameVerdict {
    /// The next frame, or one after a loss of `lost` frames.
    Fresh { lost: u64 },
    /// Not after the newest accepted frame: reordered (late) or a duplicate; dropped.
    Late,
    /// The frame number fell back far: the sender restarted; accepted, counting starts over.
    Restarted,
}

/// Loss and reordering by frame number.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct FrameTracker {
    newest: Option<u64>,
    pub accepted: u64,
    pub lost: u64,
    pub late: u64,
    pub restarts: u64,
}

impl FrameTracker {
    pub fn accept(&mut self, frame: u64) -> FrameVerdict {
        let v = match self.newest {
            None => FrameVerdict::Fresh { lost: 0 },
            Some(n) if frame > n => FrameVerdict::Fresh {
                lost: frame - n - 1,
            },
            Some(n) if n - frame > RESTART_BACKSTEP => FrameVerdict::Restarted,
            Some(_) => FrameVerdict::Late,
        };
        match v {
            FrameVerdict::Fresh { lost } => {
                self.lost += lost;
                self.accepted += 1;
                self.newest = Some(frame);
            }
            FrameVerdict::Restarted => {
                self.restarts += 1;
                self.accepted += 1;
                self.newest = Some(frame);
            }
            FrameVerdict::Late => self.late += 1,
        }
        v
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn packet() -> Packet {
        Packet {
            frame: 42,
            capture_ns: 123_456_789,
            rigid_body: 3,
            markers: vec![
                Marker {
                    id: 0,
                    quality: 90,
                    pos_camera_m: [0.25, 0.05, 0.35],
                },
                Marker {
                    id: 3,
                    quality: 100,
                    pos_camera_m: [0.1, -0.0, 0.42],
                },
            ],
        }
    }

    #[test]
    fn a_packet_survives_encoding_and_decoding() {
        let p = packet();
        let b = p.encode();
        assert_eq!(b.len(), 32 + 2 * 16);
        assert_eq!(Packet::decode(&b, 4).unwrap(), p);
    }

    #[test]
    fn every_malformed_field_is_refused_with_its_name() {
        let good = packet().encode();
        let mut cases: Vec<(Vec<u8>, &str)> = vec![
            (good[..10].to_vec(), "shorter"),
            (good[..good.len() - 1].to_vec(), "length"),
            ([good.clone(), vec![0]].concat(), "length"),
        ];
        let mut b = good.clone();
        b[0] = b'X';
        cases.push((b, "magic"));
        let mut b = good.clone();
        b[4] = 1;
        cases.push((b, "version 1"));
        let mut b = good.clone();
        b[6] = 33;
        cases.push((b, "33 markers"));
        let mut b = good.clone();
        b[29] = 1;
        cases.push((b, "header reserved"));
        let m = 32; // the first marker
        let mut b = good.clone();
        b[m] = 9;
        cases.push((b, "id 9"));
        let mut b = good.clone();
        b[m + 16] = 0;
        cases.push((b, "appears twice"));
        let mut b = good.clone();
        b[m + 2] = 101;
        cases.push((b, "quality 101"));
        let mut b = good.clone();
        b[m + 3] = 1;
        cases.push((b, "reserved byte"));
        let mut b = good.clone();
        b[m + 4..m + 8].copy_from_slice(&f32::NAN.to_le_bytes());
        cases.push((b, "coordinate NaN"));
        let mut b = good.clone();
        b[m + 8..m + 12].copy_from_slice(&500.0f32.to_le_bytes());
        cases.push((b, "coordinate 500"));
        for (bytes, needle) in cases {
            let e = Packet::decode(&bytes, 4).unwrap_err().to_string();
            assert!(e.contains(needle), "{needle:?} not in {e:?}");
        }
    }

    #[test]
    fn loss_reordering_duplicates_and_a_restart_are_told_apart() {
        let mut t = FrameTracker::default();
        assert_eq!(t.accept(10), FrameVerdict::Fresh { lost: 0 });
        assert_eq!(t.accept(11), FrameVerdict::Fresh { lost: 0 });
        assert_eq!(t.accept(14), FrameVerdict::Fresh { lost: 2 });
        assert_eq!(t.accept(13), FrameVerdict::Late);
        assert_eq!(t.accept(14), FrameVerdict::Late);
        assert_eq!(t.accept(15), FrameVerdict::Fresh { lost: 0 });
        assert_eq!(t.accept(50_000), FrameVerdict::Fresh { lost: 49_984 });
        assert_eq!(t.accept(1), FrameVerdict::Restarted);
        assert_eq!(t.accept(2), FrameVerdict::Fresh { lost: 0 });
        assert_eq!((t.accepted, t.late, t.restarts), (7, 2, 1));
        assert_eq!(t.lost, 2 + 49_984);
    }
}
