//! The Linux spidev transport: SPI mode 3, the configured clock, 8-bit words sent as pairs
//! (MSB first) with chip select released between 16-bit frames and the part's stall time,
//! each transfer framed by [`framing`] (which the simulated part checks).

use std::io;

use spidev::{SpiModeFlags, Spidev, SpidevOptions, SpidevTransfer};

use super::{framing, SpiError, SpiTransport};

pub struct SpidevTransport {
    dev: Spidev,
}

impl SpidevTransport {
    pub fn open(path: &str, speed_hz: u32) -> io::Result<Self> {
        let mut dev = Spidev::open(path)?;
        let options = SpidevOptions::new()
            .bits_per_word(8)
            .max_speed_hz(speed_hz)
            .mode(SpiModeFlags::SPI_MODE_3)
            .build();
        dev.configure(&options)?;
        Ok(Self { dev })
    }
}

impl SpiTransport for SpidevTransport {
    fn transfer(&mut self, tx: &[u16], rx: &mut [u16]) -> Result<(), SpiError> {
        const MAX: usize = 16;
        if tx.len() > MAX || rx.len() < tx.len() {
            return Err(SpiError(format!(
                "{} words in one message (at most {MAX})",
                tx.len()
            )));
        }
        let mut tx_bytes = [[0u8; 2]; MAX];
        let mut rx_bytes = [[0u8; 2]; MAX];
        for (b, w) in tx_bytes.iter_mut().zip(tx) {
            *b = w.to_be_bytes();
        }
        {
            let n = tx.len();
            let mut transfers: Vec<SpidevTransfer> = tx_bytes[..n]
                .iter()
                .zip(rx_bytes[..n].iter_mut())
                .enumerate()
                .map(|(i, (t, r))| {
                    let f = framing(i, n);
                    let mut x = SpidevTransfer::read_write(t, r);
                    x.cs_change = u8::from(f.cs_change);
                    x.delay_usecs = f.delay_us;
                    x
                })
                .collect();
            self.dev
                .transfer_multiple(&mut transfers)
                .map_err(|e| SpiError(e.to_string()))?;
        }
        for (w, b) in rx.iter_mut().zip(&rx_bytes[..tx.len()]) {
            *w = u16::from_be_bytes(*b);
        }
        Ok(())
    }
}
