//! Reading a recording back: every full-fidelity sample in file order, with its receive
//! time, and the file's metadata. A file whose recorder was killed has no summary and may
//! end in a partial record: it is read up to there, and the damage is reported, not fatal.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use mcap::read::Options;
use mcap::records::Record;

use crate::{Captured, Payload};

/// What a recording holds.
#[derive(Debug, Default)]
pub struct Recording {
    /// Samples of the full-fidelity channels, in file order.
    pub samples: Vec<Captured>,
    /// Metadata records by name (`quadstate`, `quadstate.losses`; a later record of a name
    /// replaces an earlier one).
    pub metadata: BTreeMap<String, BTreeMap<String, String>>,
    /// Messages of the standard views and of channels this version does not know.
    pub other_messages: u64,
    /// Messages whose payload did not decode (counted, skipped).
    pub undecodable: u64,
    /// Why the read stopped before the end of the file (a killed recorder's last record);
    /// `None`: the file is complete.
    pub damage: Option<mcap::McapError>,
}

#[derive(Debug, thiserror::Error)]
pub enum ReadError {
    #[error("cannot read {path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path} is not an MCAP file: {source}")]
    NotMcap {
        path: PathBuf,
        source: mcap::McapError,
    },
}

/// Reads the recording at `path`.
pub fn read(path: &Path) -> Result<Recording, ReadError> {
    let bytes = std::fs::read(path).map_err(|source| ReadError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let not_mcap = |source| ReadError::NotMcap {
        path: path.to_path_buf(),
        source,
    };
    let mut rec = Recording::default();
    let stream = mcap::MessageStream::new_with_options(&bytes, Options::IgnoreEndMagic.into())
        .map_err(not_mcap)?;
    for m in stream {
        let m = match m {
            Ok(m) => m,
            Err(e) => {
                rec.damage = Some(e);
                break;
            }
        };
        match Payload::decode(&m.channel.topic, &m.data) {
            Ok(Some(payload)) => rec.samples.push(Captured {
                rx_ns: m.log_time,
                payload,
            }),
            Ok(None) => rec.other_messages += 1,
            Err(_) => rec.undecodable += 1,
        }
    }
    let records =
        mcap::read::LinearReader::new_with_options(&bytes, Options::IgnoreEndMagic.into())
            .map_err(not_mcap)?;
    for r in records {
        match r {
            Ok(Record::Metadata(m)) => {
                rec.metadata.insert(m.name, m.metadata);
            }
            Ok(_) => {}
            Err(_) => break,
        }
    }
    Ok(rec)
}
