//! The ADIS16354 IMU over SPI.
//!
//! Contract:
//! - Every bus access goes through [`SpiTransport`]: 16-bit words, each its own chip-select
//!   frame. [`spidev::SpidevTransport`] is the Linux one (mode 3, the configured clock, the
//!   part's stall time between frames); [`simulated::SimulatedAdis`] is a register-level model
//!   of the part behind the same trait, for tests and for running the set without hardware.
//! - Protocol (ADIS1635x family): a read sends `addr` in the upper byte and gets that
//!   register's word back in the *next* frame; a write sends `0x80 | addr` and one data byte,
//!   so a 16-bit register takes two frames (low byte at `addr`, high byte at `addr + 1`).
//! - [`Adis16354::start`]: clears DIAG_STAT, sets SMPL_PRD (sample period) and SENS_AVG
//!   (range and filter taps) and reads them back, runs the self-test through MSC_CTRL and
//!   checks DIAG_STAT. A bus that answers nothing sensible (read-back mismatch: a stuck MISO
//!   reads all 0s or all 1s) is [`AdisError::NoAnswer`]; a failed self-test
//!   [`AdisError::SelfTest`].
//! - [`Adis16354::read`]: the three gyros, three accelerometers, temperature and supply in one
//!   pipelined message, decoded (14-bit two's complement with the new-data and error/alarm
//!   bits; temperature 12-bit two's complement, 0 = 25 °C; supply 12-bit unsigned) and scaled
//!   by the configured factors. A transport error is retried `retries` times, then
//!   [`AdisError::Spi`]; the process maps every [`AdisError`] to exit code 4.
//! - Register addresses and bit positions are those of the family as the Linux IIO driver
//!   (`adis16400.c`) uses them; check them against the part's datasheet at bring-up.
//!
//! # Example
//!
//! Start the part (here the simulated one, which needs no hardware) and read one sample of
//! the robot at rest:
//!
//! ```
//! use quadstate_adis16354::simulated::SimulatedAdis;
//! use quadstate_adis16354::{reg, Adis16354, Scales, StartConfig};
//!
//! let mut imu = Adis16354::new(SimulatedAdis::new(1), Scales::default(), 3);
//! let config = StartConfig {
//!     rate_hz: 819.2,
//!     gyro_range_dps: 300.0,
//!     filter_taps_log2: 2,
//!     self_test: true,
//! };
//! // On the robot `pause` sleeps between self-test polls; the model needs no wait.
//! let diag_stat = imu.start(&config, || {})?;
//! assert_eq!(diag_stat, 0, "no fault after the self-test");
//! assert_eq!(imu.read_reg(reg::SMPL_PRD)?, 1, "819.2 Hz is SMPL_PRD 1");
//!
//! imu.transport_mut().advance_ns(2_000_000); // let the part take a new sample
//! let r = imu.read()?;
//! assert!(r.new_data && !r.alarm && !r.saturated);
//! assert!((r.accel_mps2[2] - 9.80665).abs() < 0.05, "1 g on +z at rest");
//! assert!(r.gyro_radps.iter().all(|w| w.abs() < 0.02), "no rotation at rest");
//! # Ok::<(), quadstate_adis16354::AdisError>(())
//! ```

pub mod simulated;
#[cfg(target_os = "linux")]
pub mod spidev;

/// Register addresses.
pub mod reg {
    pub const SUPPLY_OUT: u8 = 0x02;
    pub const XGYRO_OUT: u8 = 0x04;
    pub const YGYRO_OUT: u8 = 0x06;
    pub const ZGYRO_OUT: u8 = 0x08;
    pub const XACCL_OUT: u8 = 0x0A;
    pub const YACCL_OUT: u8 = 0x0C;
    pub const ZACCL_OUT: u8 = 0x0E;
    pub const XTEMP_OUT: u8 = 0x10;
    pub const MSC_CTRL: u8 = 0x34;
    pub const SMPL_PRD: u8 = 0x36;
    pub const SENS_AVG: u8 = 0x38;
    pub const DIAG_STAT: u8 = 0x3C;
    pub const GLOB_CMD: u8 = 0x3E;
}

/// Output-word flags.
pub const NEW_DATA: u16 = 1 << 15;
pub const ERROR_ALARM: u16 = 1 << 14;
/// MSC_CTRL: internal self-test (set to start, clears when done).
pub const MSC_CTRL_SELF_TEST: u16 = 1 << 10;
/// SMPL_PRD time base 0: 0.61035 ms per step; period = base × (n + 1).
pub const SMPL_PRD_BASE_S: f64 = 0.000_610_35;
/// SENS_AVG range bits (10:8).
pub const SENS_AVG_RANGE_300_DPS: u16 = 0b100 << 8;
pub const SENS_AVG_RANGE_150_DPS: u16 = 0b010 << 8;
pub const SENS_AVG_RANGE_75_DPS: u16 = 0b001 << 8;

/// DIAG_STAT bits and their names.
pub mod diag {
    pub const ZACCL_FAIL: u16 = 1 << 15;
    pub const YACCL_FAIL: u16 = 1 << 14;
    pub const XACCL_FAIL: u16 = 1 << 13;
    pub const XGYRO_FAIL: u16 = 1 << 12;
    pub const YGYRO_FAIL: u16 = 1 << 11;
    pub const ZGYRO_FAIL: u16 = 1 << 10;
    pub const ALARM2: u16 = 1 << 9;
    pub const ALARM1: u16 = 1 << 8;
    pub const SELF_TEST_FAIL: u16 = 1 << 5;
    pub const OVERRANGE: u16 = 1 << 4;
    pub const SPI_FAIL: u16 = 1 << 3;
    pub const FLASH_UPDATE_FAIL: u16 = 1 << 2;
    pub const POWER_HIGH: u16 = 1 << 1;
    pub const POWER_LOW: u16 = 1 << 0;
    pub const NAMES: [(u16, &str); 14] = [
        (ZACCL_FAIL, "z accelerometer self-test failed"),
        (YACCL_FAIL, "y accelerometer self-test failed"),
        (XACCL_FAIL, "x accelerometer self-test failed"),
        (XGYRO_FAIL, "x gyro self-test failed"),
        (YGYRO_FAIL, "y gyro self-test failed"),
        (ZGYRO_FAIL, "z gyro self-test failed"),
        (ALARM2, "alarm 2"),
        (ALARM1, "alarm 1"),
        (SELF_TEST_FAIL, "self-test failed"),
        (OVERRANGE, "sensor over range"),
        (SPI_FAIL, "SPI communication failure"),
        (FLASH_UPDATE_FAIL, "control register update failed"),
        (POWER_HIGH, "supply above 5.25 V"),
        (POWER_LOW, "supply below 4.75 V"),
    ];

    /// The names of the set bits.
    pub fn describe(word: u16) -> Vec<&'static str> {
        NAMES
            .iter()
            .filter(|(b, _)| word & b != 0)
            .map(|(_, n)| *n)
            .collect()
    }

    /// Bits that make the readings untrustworthy (self-test failures, SPI, supply out of
    /// range). Over range is not among them: a landing's impact beyond the part's range is a
    /// saturated reading, flagged and fused with inflated noise, not a broken part.
    pub const FAULTS: u16 = ZACCL_FAIL
        | YACCL_FAIL
        | XACCL_FAIL
        | XGYRO_FAIL
        | YGYRO_FAIL
        | ZGYRO_FAIL
        | SELF_TEST_FAIL
        | SPI_FAIL
        | POWER_HIGH
        | POWER_LOW;
}

#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("SPI transfer failed: {0}")]
pub struct SpiError(pub String);

/// How one transfer of a message is framed, in Linux spidev's terms.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Framing {
    /// Linux's `cs_change`: on a transfer that is not the message's last, chip select is
    /// released after it (a frame boundary); on the last, chip select is *kept* asserted
    /// after the message (so it must be clear there, or the next message's first word joins
    /// this frame).
    pub cs_change: bool,
    /// Wait after the transfer (the part's stall time), µs.
    pub delay_us: u16,
}

/// Chip-select-high time the ADIS1635x needs between frames, µs.
pub const STALL_US: u16 = 9;

/// The framing of transfer `i` of an `n`-word message: every word its own frame, chip select
/// released between words and at the end (as Linux's adis library frames the family's
/// reads: `cs_change` on every transfer but the last).
pub const fn framing(i: usize, n: usize) -> Framing {
    Framing {
        cs_change: i + 1 < n,
        delay_us: STALL_US,
    }
}

/// One 16-bit word per chip-select frame; `rx[i]` is what came back during `tx[i]`.
pub trait SpiTransport {
    fn transfer(&mut self, tx: &[u16], rx: &mut [u16]) -> Result<(), SpiError>;
}

impl<T: SpiTransport + ?Sized> SpiTransport for Box<T> {
    fn transfer(&mut self, tx: &[u16], rx: &mut [u16]) -> Result<(), SpiError> {
        (**self).transfer(tx, rx)
    }
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum AdisError {
    #[error("SPI failed {attempts} times in a row: {detail}")]
    Spi { attempts: u32, detail: String },
    #[error("the IMU does not answer: wrote {wrote:#06x} to register {register:#04x}, read back {read:#06x}")]
    NoAnswer { register: u8, wrote: u16, read: u16 },
    #[error("self-test failed: DIAG_STAT {diag:#06x} ({})", diag::describe(*.diag).join(", "))]
    SelfTest { diag: u16 },
    #[error("self-test did not finish (MSC_CTRL {msc_ctrl:#06x})")]
    SelfTestTimeout { msc_ctrl: u16 },
    #[error("configuration: {0}")]
    Config(String),
}

/// Scale factors (defaults: seed-notes.md).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Scales {
    pub gyro_lsb_dps: f64,
    pub accel_lsb_mg: f64,
    pub temp_lsb_c: f64,
    pub supply_lsb_mv: f64,
}

impl Default for Scales {
    fn default() -> Self {
        Self {
            gyro_lsb_dps: 0.07326,
            accel_lsb_mg: 0.4672,
            temp_lsb_c: 0.1453,
            supply_lsb_mv: 2.418,
        }
    }
}

/// Start-up settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StartConfig {
    pub rate_hz: f64,
    /// 75, 150 or 300.
    pub gyro_range_dps: f64,
    /// Filter taps as a power of two (0 ..= 7: 1 … 128 taps).
    pub filter_taps_log2: u8,
    pub self_test: bool,
}

/// 14-bit two's complement with the flags: (value, new data, error/alarm).
pub fn decode14(word: u16) -> (i16, bool, bool) {
    let v = (((word & 0x3FFF) << 2) as i16) >> 2;
    (v, word & NEW_DATA != 0, word & ERROR_ALARM != 0)
}

/// 12-bit two's complement (temperature).
pub fn decode12_signed(word: u16) -> i16 {
    (((word & 0x0FFF) << 4) as i16) >> 4
}

/// 12-bit unsigned (supply).
pub fn decode12_unsigned(word: u16) -> u16 {
    word & 0x0FFF
}

/// The SMPL_PRD word for a sample rate (time base 0): n = round(1 / (rate · base)) − 1.
pub fn smpl_prd_for(rate_hz: f64) -> Result<u16, AdisError> {
    let n = (1.0 / (rate_hz * SMPL_PRD_BASE_S)).round() - 1.0;
    if !(0.0..=127.0).contains(&n) {
        return Err(AdisError::Config(format!(
            "imu.rate_hz {rate_hz} is outside what SMPL_PRD can give ({:.1} … {:.1} Hz)",
            1.0 / (128.0 * SMPL_PRD_BASE_S),
            1.0 / SMPL_PRD_BASE_S
        )));
    }
    Ok(n as u16)
}

/// The SENS_AVG word.
pub fn sens_avg_for(range_dps: f64, taps_log2: u8) -> Result<u16, AdisError> {
    let range = match range_dps as u32 {
        300 => SENS_AVG_RANGE_300_DPS,
        150 => SENS_AVG_RANGE_150_DPS,
        75 => SENS_AVG_RANGE_75_DPS,
        _ => {
            return Err(AdisError::Config(format!(
                "imu.gyro_range_dps {range_dps}: 75, 150 or 300"
            )))
        }
    };
    if taps_log2 > 7 {
        return Err(AdisError::Config(format!(
            "imu.filter_taps_log2 {taps_log2}: 0 ..= 7"
        )));
    }
    Ok(range | u16::from(taps_log2))
}

/// One decoded sample.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Reading {
    pub gyro_radps: [f64; 3],
    pub accel_mps2: [f64; 3],
    pub temperature_c: f64,
    pub supply_v: f64,
    /// The six motion words as read (gyro x y z, accelerometer x y z), for [`Liveness`].
    pub motion_words: [u16; 6],
    /// Every output word had its new-data bit.
    pub new_data: bool,
    /// Some output word had its error/alarm bit (read DIAG_STAT).
    pub alarm: bool,
    /// Some axis outside the part's specified range: a gyro at the end of its SENS_AVG range,
    /// an accelerometer beyond ±[`ACCEL_RANGE_G`] (the 14-bit word goes to ±3.83 g, but the
    /// part measures only to ±1.7 g).
    pub saturated: bool,
}

/// The accelerometers' specified range, g (the ADIS16354 datasheet: ±1.7 g).
pub const ACCEL_RANGE_G: f64 = 1.7;

/// Why [`Liveness`] calls the part stuck.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum Stuck {
    /// Reads kept coming back without the new-data bit (a stuck data-ready or sample clock,
    /// or a MISO line stuck low).
    #[error("no new sample for {for_ms} ms (the part's sample clock or MISO line is stuck)")]
    NoNewData { for_ms: u64 },
    /// New-data reads whose six motion words were identical, bit for bit: a real part's noise
    /// never repeats that long (a MISO line stuck high, a frozen output register).
    #[error("{reads} reads in a row returned the same output words (the data line is stuck)")]
    Frozen { reads: u32 },
}

/// Detects a part that stopped producing fresh data mid-run, from each read's outcome:
/// no new-data bit for `stuck_after_ns`, or the same motion words on every new-data read
/// for that long.
#[derive(Debug, Clone, Copy)]
pub struct Liveness {
    stuck_after_ns: u64,
    frozen_limit: u32,
    last_new_data_ns: Option<u64>,
    last_words: Option<[u16; 6]>,
    identical: u32,
}

impl Liveness {
    /// `period_ns`: the read period, phase-locked to the part's samples (the frozen limit is
    /// `stuck_after_ns` of them).
    pub fn new(stuck_after_ns: u64, period_ns: u64) -> Self {
        Self {
            stuck_after_ns,
            frozen_limit: (stuck_after_ns / period_ns.max(1)).max(2) as u32,
            last_new_data_ns: None,
            last_words: None,
            identical: 0,
        }
    }

    /// One read at `t_ns`.
    pub fn observe(&mut self, t_ns: u64, r: &Reading) -> Result<(), Stuck> {
        if r.new_data {
            self.last_new_data_ns = Some(t_ns);
            if self.last_words == Some(r.motion_words) {
                self.identical += 1;
                if self.identical >= self.frozen_limit {
                    return Err(Stuck::Frozen {
                        reads: self.identical + 1,
                    });
                }
            } else {
                self.identical = 0;
            }
            self.last_words = Some(r.motion_words);
            return Ok(());
        }
        let since = *self.last_new_data_ns.get_or_insert(t_ns);
        let for_ns = t_ns.saturating_sub(since);
        if for_ns > self.stuck_after_ns {
            return Err(Stuck::NoNewData {
                for_ms: for_ns / 1_000_000,
            });
        }
        Ok(())
    }
}

const STANDARD_GRAVITY: f64 = 9.80665;

pub struct Adis16354<T: SpiTransport> {
    transport: T,
    scales: Scales,
    retries: u32,
    /// Gyro range set at start-up, °/s (readings at its end are saturated).
    gyro_range_dps: f64,
    /// Transfers that failed and were retried.
    pub retried: u64,
}

impl<T: SpiTransport> Adis16354<T> {
    pub fn new(transport: T, scales: Scales, retries: u32) -> Self {
        Self {
            transport,
            scales,
            retries,
            gyro_range_dps: 300.0,
            retried: 0,
        }
    }

    pub fn transport_mut(&mut self) -> &mut T {
        &mut self.transport
    }

    fn transfer(&mut self, tx: &[u16], rx: &mut [u16]) -> Result<(), AdisError> {
        let mut last = String::new();
        for attempt in 0..=self.retries {
            match self.transport.transfer(tx, rx) {
                Ok(()) => return Ok(()),
                Err(e) => {
                    last = e.0;
                    if attempt < self.retries {
                        self.retried += 1;
                    }
                }
            }
        }
        Err(AdisError::Spi {
            attempts: self.retries + 1,
            detail: last,
        })
    }

    /// Reads one register (two frames: the command, then the answer).
    pub fn read_reg(&mut self, addr: u8) -> Result<u16, AdisError> {
        let tx = [u16::from(addr & 0x3F) << 8, 0];
        let mut rx = [0u16; 2];
        self.transfer(&tx, &mut rx)?;
        Ok(rx[1])
    }

    /// Writes a 16-bit register as two byte writes.
    pub fn write_reg(&mut self, addr: u8, value: u16) -> Result<(), AdisError> {
        let lo = (u16::from(0x80 | (addr & 0x3F)) << 8) | (value & 0xFF);
        let hi = (u16::from(0x80 | ((addr + 1) & 0x3F)) << 8) | (value >> 8);
        let mut rx = [0u16; 2];
        self.transfer(&[lo, hi], &mut rx)
    }

    fn write_checked(&mut self, addr: u8, value: u16) -> Result<(), AdisError> {
        self.write_reg(addr, value)?;
        let read = self.read_reg(addr)?;
        if read != value {
            return Err(AdisError::NoAnswer {
                register: addr,
                wrote: value,
                read,
            });
        }
        Ok(())
    }

    /// Start-up: DIAG_STAT cleared, SMPL_PRD and SENS_AVG set and read back, self-test.
    /// `pause` is called between self-test polls (a sleep on the robot). Returns DIAG_STAT
    /// after the self-test.
    pub fn start(&mut self, c: &StartConfig, mut pause: impl FnMut()) -> Result<u16, AdisError> {
        let _ = self.read_reg(reg::DIAG_STAT)?;
        self.write_checked(reg::SMPL_PRD, smpl_prd_for(c.rate_hz)?)?;
        self.write_checked(
            reg::SENS_AVG,
            sens_avg_for(c.gyro_range_dps, c.filter_taps_log2)?,
        )?;
        self.gyro_range_dps = c.gyro_range_dps;
        if c.self_test {
            let msc = self.read_reg(reg::MSC_CTRL)?;
            self.write_reg(reg::MSC_CTRL, msc | MSC_CTRL_SELF_TEST)?;
            let mut done = false;
            let mut last = 0;
            for _ in 0..100 {
                pause();
                last = self.read_reg(reg::MSC_CTRL)?;
                if last & MSC_CTRL_SELF_TEST == 0 {
                    done = true;
                    break;
                }
            }
            if !done {
                return Err(AdisError::SelfTestTimeout { msc_ctrl: last });
            }
        }
        let diag_word = self.read_reg(reg::DIAG_STAT)?;
        if diag_word & diag::FAULTS != 0 {
            return Err(AdisError::SelfTest { diag: diag_word });
        }
        Ok(diag_word)
    }

    /// One sample: the eight output registers in one pipelined message.
    pub fn read(&mut self) -> Result<Reading, AdisError> {
        const ADDRS: [u8; 8] = [
            reg::XGYRO_OUT,
            reg::YGYRO_OUT,
            reg::ZGYRO_OUT,
            reg::XACCL_OUT,
            reg::YACCL_OUT,
            reg::ZACCL_OUT,
            reg::XTEMP_OUT,
            reg::SUPPLY_OUT,
        ];
        let mut tx = [0u16; 9];
        for (t, a) in tx.iter_mut().zip(ADDRS) {
            *t = u16::from(a) << 8;
        }
        let mut rx = [0u16; 9];
        self.transfer(&tx, &mut rx)?;
        let w = &rx[1..];
        let mut new_data = true;
        let mut alarm = false;
        let mut saturated = false;
        // The gyro LSB scales with the range (the configured factor is the ±300 °/s one).
        let gyro_lsb_dps = self.scales.gyro_lsb_dps * self.gyro_range_dps / 300.0;
        let gyro_limit = (self.gyro_range_dps / gyro_lsb_dps).round() - 1.0;
        let mut axis = |word: u16, limit: f64| {
            let (v, nd, ea) = decode14(word);
            new_data &= nd;
            alarm |= ea;
            saturated |= f64::from(v).abs() >= limit;
            f64::from(v)
        };
        let g = gyro_lsb_dps.to_radians();
        let a = self.scales.accel_lsb_mg * 1e-3 * STANDARD_GRAVITY;
        let gyro_radps = [0, 1, 2].map(|i| axis(w[i], gyro_limit) * g);
        let accel_limit = (ACCEL_RANGE_G * 1e3 / self.scales.accel_lsb_mg).floor();
        let accel_mps2 = [3, 4, 5].map(|i| axis(w[i], accel_limit) * a);
        let mut motion_words = [0u16; 6];
        motion_words.copy_from_slice(&w[..6]);
        Ok(Reading {
            gyro_radps,
            accel_mps2,
            temperature_c: 25.0 + f64::from(decode12_signed(w[6])) * self.scales.temp_lsb_c,
            supply_v: f64::from(decode12_unsigned(w[7])) * self.scales.supply_lsb_mv * 1e-3,
            motion_words,
            new_data,
            alarm,
            saturated,
        })
    }

    /// DIAG_STAT (reading it clears it on the part).
    pub fn diag_stat(&mut self) -> Result<u16, AdisError> {
        self.read_reg(reg::DIAG_STAT)
    }
}

#[cfg(test)]
mod tests {
    use super::simulated::SimulatedAdis;
    use super::*;

    #[test]
    fn linux_framing_releases_chip_select_between_words_and_not_after_the_message() {
        let n = 4;
        let f: Vec<bool> = (0..n).map(|i| framing(i, n).cs_change).collect();
        assert_eq!(f, [true, true, true, false]);
        assert!(
            !framing(0, 1).cs_change,
            "a one-word message ends with chip select high"
        );
        assert!((0..n).all(|i| framing(i, n).delay_us == STALL_US));
    }

    #[test]
    fn the_simulated_part_reads_right_with_the_transports_framing_and_wrong_with_chip_select_held()
    {
        let read = |part: &mut SimulatedAdis, addr: u8, last_cs_change: bool| {
            let tx = [
                (u16::from(addr) << 8, framing(0, 2)),
                (
                    0,
                    Framing {
                        cs_change: last_cs_change,
                        ..framing(1, 2)
                    },
                ),
            ];
            let mut rx = [0u16; 2];
            part.transfer_framed(&tx, &mut rx).unwrap();
            rx[1]
        };
        // The transport's framing: SMPL_PRD and SENS_AVG read back as they are, every time.
        let mut part = SimulatedAdis::new(1);
        for _ in 0..3 {
            assert_eq!(read(&mut part, reg::SMPL_PRD, false), 0x0001);
            assert_eq!(read(&mut part, reg::SENS_AVG, false), 0x0402);
        }
        assert_eq!(part.misframed(), 0);
        // `cs_change` on the last transfer too (chip select kept asserted after each
        // message): the next message's command joins the previous frame and is lost.
        let mut part = SimulatedAdis::new(1);
        let first = read(&mut part, reg::SMPL_PRD, true);
        let second = read(&mut part, reg::SENS_AVG, true);
        assert_eq!(
            first, 0x0001,
            "the first message starts with chip select high"
        );
        assert_ne!(second, 0x0402, "a misframed read still answered right");
        assert_eq!(part.misframed(), 1);
        // Through the trait, as the reader uses it, the framing is the transport's.
        let mut imu = Adis16354::new(SimulatedAdis::new(1), Scales::default(), 0);
        for _ in 0..5 {
            assert_eq!(imu.read_reg(reg::SENS_AVG).unwrap(), 0x0402);
        }
        assert_eq!(imu.transport_mut().misframed(), 0);
    }

    #[test]
    fn known_words_decode_to_known_values() {
        // 14-bit: +1, −1, max, min, with and without the flag bits.
        assert_eq!(decode14(0x0001), (1, false, false));
        assert_eq!(decode14(0x3FFF), (-1, false, false));
        assert_eq!(decode14(0x8000 | 0x1FFF), (8191, true, false));
        assert_eq!(decode14(0x4000 | 0x2000), (-8192, false, true));
        assert_eq!(decode14(0xC000 | 0x0100), (256, true, true));
        // 12-bit temperature (two's complement) and supply (unsigned).
        assert_eq!(decode12_signed(0x07FF), 2047);
        assert_eq!(decode12_signed(0x0FFF), -1);
        assert_eq!(decode12_signed(0xF800), -2048);
        assert_eq!(decode12_unsigned(0xF814), 0x814);
        // Scales: 100 LSB of gyro = 7.326 °/s.
        let s = Scales::default();
        assert!((100.0 * s.gyro_lsb_dps - 7.326).abs() < 1e-12);
        assert_eq!(smpl_prd_for(819.2).unwrap(), 1);
        assert!(smpl_prd_for(5000.0).is_err());
        assert_eq!(sens_avg_for(300.0, 2).unwrap(), 0x0402);
        assert!(sens_avg_for(200.0, 2).is_err());
    }

    fn device() -> Adis16354<SimulatedAdis> {
        Adis16354::new(SimulatedAdis::new(7), Scales::default(), 3)
    }

    fn start_config() -> StartConfig {
        StartConfig {
            rate_hz: 819.2,
            gyro_range_dps: 300.0,
            filter_taps_log2: 2,
            self_test: true,
        }
    }

    #[test]
    fn start_up_configures_the_part_and_a_reading_is_the_robot_at_rest() {
        let mut d = device();
        let diag_word = d.start(&start_config(), || {}).unwrap();
        assert_eq!(diag_word, 0);
        assert_eq!(d.read_reg(reg::SMPL_PRD).unwrap(), 1);
        assert_eq!(d.read_reg(reg::SENS_AVG).unwrap(), 0x0402);
        d.transport_mut().advance_ns(2_000_000);
        let r = d.read().unwrap();
        assert!(r.new_data && !r.alarm && !r.saturated);
        assert!((r.accel_mps2[2] - 9.80665).abs() < 0.05, "{r:?}");
        assert!(r.gyro_radps.iter().all(|g| g.abs() < 0.02), "{r:?}");
        assert!((r.temperature_c - 25.0).abs() < 5.0);
        assert!((r.supply_v - 5.0).abs() < 0.1);
        // No time passed: the same sample again, without the new-data bit.
        let again = d.read().unwrap();
        assert!(!again.new_data);
    }

    #[test]
    fn flags_and_diag_stat_bits_reach_the_caller() {
        let mut d = device();
        d.start(&start_config(), || {}).unwrap();
        d.transport_mut().raise_diag(diag::POWER_LOW);
        d.transport_mut().advance_ns(2_000_000);
        let r = d.read().unwrap();
        assert!(r.alarm, "the error/alarm bit was not seen");
        let word = d.diag_stat().unwrap();
        assert_eq!(word, diag::POWER_LOW);
        assert_eq!(diag::describe(word), vec!["supply below 4.75 V"]);
        // Reading DIAG_STAT cleared it.
        assert_eq!(d.diag_stat().unwrap(), 0);
        // A saturated axis.
        d.transport_mut().set_rest_rate_dps([400.0, 0.0, 0.0]);
        d.transport_mut().advance_ns(2_000_000);
        assert!(d.read().unwrap().saturated);
    }

    #[test]
    fn an_accelerometer_beyond_the_parts_1_7_g_is_saturated_though_the_word_goes_to_3_8_g() {
        let mut d = device();
        d.start(&start_config(), || {}).unwrap();
        for (g, saturated) in [(1.0, false), (1.65, false), (1.75, true), (-2.5, true)] {
            d.transport_mut().set_rest_accel_g([0.0, 0.0, g]);
            d.transport_mut().advance_ns(2_000_000);
            let r = d.read().unwrap();
            assert_eq!(r.saturated, saturated, "{g} g: {r:?}");
            assert!(
                (r.accel_mps2[2] / STANDARD_GRAVITY - g).abs() < 0.01,
                "{g} g: {r:?}"
            );
        }
    }

    fn run_liveness(d: &mut Adis16354<SimulatedAdis>, reads: u32) -> Result<(), Stuck> {
        // Reads every 1 ms for a part sampling every 1.22 ms (819.2 Hz): some reads come too
        // early, as on the robot.
        let mut live = Liveness::new(20_000_000, 1_220_700);
        let mut t = 0;
        for _ in 0..reads {
            d.transport_mut().advance_ns(1_000_000);
            t += 1_000_000;
            live.observe(t, &d.read().unwrap())?;
        }
        Ok(())
    }

    #[test]
    fn a_healthy_part_is_live_and_a_data_line_stuck_either_way_is_stuck() {
        let mut d = device();
        d.start(&start_config(), || {}).unwrap();
        assert_eq!(run_liveness(&mut d, 2000), Ok(()), "2 s of a healthy part");
        // MISO stuck high: every word 0xFFFF, new-data bit set, the same value each read.
        d.transport_mut().stick_miso(0xFFFF);
        assert!(
            matches!(run_liveness(&mut d, 40), Err(Stuck::Frozen { reads }) if reads >= 16),
            "{:?}",
            run_liveness(&mut d, 40)
        );
        // MISO stuck low: no new-data bit ever again.
        let mut d = device();
        d.start(&start_config(), || {}).unwrap();
        d.transport_mut().stick_miso(0x0000);
        let e = run_liveness(&mut d, 40).unwrap_err();
        assert!(
            matches!(e, Stuck::NoNewData { for_ms } if for_ms > 20),
            "{e}"
        );
        assert!(e.to_string().contains("no new sample"), "{e}");
    }

    #[test]
    fn a_failing_self_test_and_a_stuck_bus_are_refused() {
        let mut d = device();
        d.transport_mut()
            .fail_self_test(diag::XGYRO_FAIL | diag::SELF_TEST_FAIL);
        let e = d.start(&start_config(), || {}).unwrap_err();
        assert!(matches!(e, AdisError::SelfTest { .. }), "{e}");
        assert!(e.to_string().contains("x gyro self-test failed"), "{e}");
        for stuck in [0x0000, 0xFFFF] {
            let mut d = device();
            d.transport_mut().stick_miso(stuck);
            let e = d.start(&start_config(), || {}).unwrap_err();
            assert!(matches!(e, AdisError::NoAnswer { .. }), "{e}");
        }
    }

    #[test]
    fn transport_errors_are_retried_then_fail() {
        let mut d = device();
        d.start(&start_config(), || {}).unwrap();
        d.transport_mut().fail_transfers(2);
        d.transport_mut().advance_ns(2_000_000);
        assert!(d.read().is_ok(), "two failures are within three retries");
        assert_eq!(d.retried, 2);
        d.transport_mut().fail_transfers(100);
        let e = d.read().unwrap_err();
        assert!(matches!(e, AdisError::Spi { attempts: 4, .. }), "{e}");
    }
}
