//! Every parser of outside input takes arbitrary bytes without panicking: the UDP packet
//! decoder, the camera system's text export and its column map, the log reader and the config
//! loader. Each property runs a fixed budget of cases in the normal test run (proptest's
//! default 256, on fresh random inputs each run; a failing case is written to
//! `proptest-regressions/` and replayed first from then on); for a longer run raise it:
//! `PROPTEST_CASES=200000 cargo test --release --test fuzz_parsers`.
//!
//! Inputs are both random bytes and mutations of a valid input (a byte overwritten, a span
//! cut out or repeated): random bytes rarely pass a packet's magic, so the mutations are
//! what reach deep into a parser.

use std::path::{Path, PathBuf};

use proptest::prelude::*;
use quadstate_mocap_wire::{text_export, Marker, Packet};

fn valid_packet() -> Vec<u8> {
    Packet {
        frame: 42,
        capture_ns: 123_456_789,
        rigid_body: 1,
        markers: (0..4)
            .map(|i| Marker {
                id: i,
                quality: 90,
                pos_camera_m: [0.1 * f32::from(i), 0.05, 1.4],
            })
            .collect(),
    }
    .encode()
}

/// A valid input with one mutation: overwrite, cut or repeat a span.
fn mutated(valid: Vec<u8>) -> impl Strategy<Value = Vec<u8>> {
    let n = valid.len();
    (0..3u8, 0..n.max(1), 0..16usize, any::<u8>()).prop_map(move |(kind, at, len, byte)| {
        let mut b = valid.clone();
        let end = (at + len).min(b.len());
        match kind {
            0 => b[at..end].iter_mut().for_each(|x| *x ^= byte | 1),
            1 => {
                b.drain(at..end);
            }
            _ => {
                let span = b[at..end].to_vec();
                b.splice(at..at, span);
            }
        }
        b
    })
}

struct TempFile(PathBuf);

impl TempFile {
    fn with(tag: &str, case: u64, bytes: &[u8]) -> Self {
        let p = std::env::temp_dir().join(format!("qs-fuzz-{tag}-{}-{case}", std::process::id()));
        std::fs::write(&p, bytes).unwrap();
        Self(p)
    }
}

impl Drop for TempFile {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.0);
    }
}

fn case_id() -> u64 {
    use std::sync::atomic::{AtomicU64, Ordering};
    static N: AtomicU64 = AtomicU64::new(0);
    N.fetch_add(1, Ordering::Relaxed)
}

const COLUMN_MAP: &str = "rate_hz = 480.0\nunits_per_m = 1000.0\ndelimiter = \",\"\nheader_lines = 1\nframe_column = 0\nmarkers = [[1, 2, 3], [4, 5, 6], [7, 8, 9]]\n";
const EXPORT: &str = "frame,x0,y0,z0,x1,y1,z1,x2,y2,z2\n1,250,50,1400,-250,50,1400,0,-80,1460\n2,251,50,1400,-249,50,1400,1,-80,1460\n";

fn sim_toml() -> &'static str {
    include_str!("../config/sim.toml")
}

proptest! {
    #[test]
    fn the_packet_decoder_refuses_or_round_trips_random_bytes(b in proptest::collection::vec(any::<u8>(), 0..700)) {
        if let Ok(p) = Packet::decode(&b, 8) {
            prop_assert_eq!(p.encode(), b);
        }
    }

    #[test]
    fn the_packet_decoder_refuses_or_round_trips_a_mutated_packet(b in mutated(valid_packet())) {
        if let Ok(p) = Packet::decode(&b, 4) {
            prop_assert_eq!(p.encode(), b);
        }
    }

    #[test]
    fn the_text_export_reader_takes_a_mutated_export_without_panicking(b in mutated(EXPORT.as_bytes().to_vec())) {
        let map_file = TempFile::with("map", case_id(), COLUMN_MAP.as_bytes());
        let map = text_export::ColumnMap::load(&map_file.0).unwrap();
        let f = TempFile::with("export", case_id(), &b);
        if let Err(e) = text_export::read(&f.0, &map) {
            prop_assert!(e.to_string().contains("qs-fuzz-export"), "{}", e);
        }
    }

    #[test]
    fn the_column_map_loader_takes_a_mutated_map_without_panicking(b in mutated(COLUMN_MAP.as_bytes().to_vec())) {
        let f = TempFile::with("map2", case_id(), &b);
        let _ = text_export::ColumnMap::load(&f.0);
    }

    #[test]
    fn the_log_reader_takes_random_lines_without_panicking(
        lines in proptest::collection::vec("(imu|mocap|legs|truth|x)?(,[-0-9.eEnaif]{0,8}){0,40}", 0..12)
    ) {
        let mut text = format!("{}\n", quadstate_scenario::log::HEADER_PREFIX);
        for l in &lines {
            text.push_str(l);
            text.push('\n');
        }
        let f = TempFile::with("log", case_id(), text.as_bytes());
        if let Err(e) = quadstate_scenario::log::read(&f.0) {
            prop_assert!(e.line <= lines.len() + 1, "{}", e);
        }
    }

    #[test]
    fn the_config_loader_takes_a_mutated_config_without_panicking(b in mutated(sim_toml().as_bytes().to_vec())) {
        let text = String::from_utf8_lossy(&b);
        if let Err(e) = quadstate_config::Config::parse(&text, Path::new("fuzz.toml")) {
            prop_assert!(!e.key.is_empty(), "{}", e);
        }
    }

    #[test]
    fn the_config_loader_takes_random_text_without_panicking(t in "\\PC{0,300}") {
        let _ = quadstate_config::Config::parse(&t, Path::new("fuzz.toml"));
    }
}
