//! A register-level model of the ADIS16354 behind [`SpiTransport`]: the pipelined read, byte
//! writes, SMPL_PRD-paced samples with the new-data bit (cleared when read), the
//! error/alarm bit while DIAG_STAT has a bit set (cleared when DIAG_STAT is read), the
//! self-test through MSC_CTRL, SENS_AVG's range. Readings are a robot at rest (1 g on +z)
//! with a configurable rate and specific force and seeded noise. Faults to inject: a failing
//! self-test, a stuck MISO line (from the start or from a given time), failing transfers, DIAG_STAT bits.
//!
//! Chip select is modelled: [`SimulatedAdis::transfer_framed`] takes each transfer with its
//! Linux framing ([`Framing`]) and the part acts on a word only in a frame of its own (16
//! clocks between chip-select edges); a longer frame is misframed: the part shifts out
//! nothing sensible (0x0000) and latches no command, as the real part with chip select held,
//! and it is counted ([`SimulatedAdis::misframed`]). [`SpiTransport`] goes through it with
//! [`framing`], the spidev transport's own, so the model checks the framing the robot uses.
//!
//! Time: [`SimulatedAdis::advance_ns`] (tests), or a clock given with
//! [`SimulatedAdis::with_clock`] (the IMU process without hardware).

use super::{
    framing, reg, Framing, SpiError, SpiTransport, ERROR_ALARM, MSC_CTRL_SELF_TEST, NEW_DATA,
    SMPL_PRD_BASE_S,
};

pub struct SimulatedAdis {
    regs: [u16; 32],
    pending: u16,
    manual_ns: u64,
    clock: Option<Box<dyn Fn() -> u64 + Send>>,
    last_sample_ns: Option<u64>,
    rng: u64,
    rest_rate_dps: [f64; 3],
    rest_accel_g: [f64; 3],
    stick_at_ns: Option<(u64, u16)>,
    self_test_polls_left: u32,
    self_test_result: u16,
    stuck: Option<u16>,
    fail_next: u32,
    /// Chip select is asserted (kept from the previous message when its last transfer had
    /// `cs_change`), and how many words the current frame has had.
    cs_asserted: bool,
    frame_words: u32,
    misframed: u64,
}

impl core::fmt::Debug for SimulatedAdis {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("SimulatedAdis")
            .field("regs", &self.regs)
            .finish()
    }
}

const OUTPUTS: [u8; 8] = [
    reg::SUPPLY_OUT,
    reg::XGYRO_OUT,
    reg::YGYRO_OUT,
    reg::ZGYRO_OUT,
    reg::XACCL_OUT,
    reg::YACCL_OUT,
    reg::ZACCL_OUT,
    reg::XTEMP_OUT,
];

impl SimulatedAdis {
    pub fn new(seed: u64) -> Self {
        let mut regs = [0u16; 32];
        regs[usize::from(reg::SMPL_PRD / 2)] = 0x0001;
        regs[usize::from(reg::SENS_AVG / 2)] = 0x0402;
        Self {
            regs,
            pending: 0,
            manual_ns: 0,
            clock: None,
            last_sample_ns: None,
            rng: seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1,
            rest_rate_dps: [0.0; 3],
            rest_accel_g: [0.0, 0.0, 1.0],
            stick_at_ns: None,
            self_test_polls_left: 0,
            self_test_result: 0,
            stuck: None,
            fail_next: 0,
            cs_asserted: false,
            frame_words: 0,
            misframed: 0,
        }
    }

    /// Words that arrived in a frame not their own (chip select held across them).
    pub fn misframed(&self) -> u64 {
        self.misframed
    }

    /// One SPI message as Linux spidev carries it: each word with its [`Framing`].
    pub fn transfer_framed(
        &mut self,
        tx: &[(u16, Framing)],
        rx: &mut [u16],
    ) -> Result<(), SpiError> {
        if rx.len() < tx.len() {
            return Err(SpiError(format!(
                "{} words, room for {}",
                tx.len(),
                rx.len()
            )));
        }
        if self.fail_next > 0 {
            self.fail_next -= 1;
            return Err(SpiError("simulated transfer failure".into()));
        }
        self.sample();
        if let Some((at, word)) = self.stick_at_ns {
            if self.now() >= at {
                self.stuck = Some(word);
            }
        }
        let n = tx.len();
        for (i, ((t, f), r)) in tx.iter().zip(rx.iter_mut()).enumerate() {
            if !self.cs_asserted {
                self.cs_asserted = true;
                self.frame_words = 0;
            }
            self.frame_words += 1;
            if self.frame_words == 1 {
                *r = self.stuck.unwrap_or(self.pending);
                let addr = ((t >> 8) & 0x3F) as u8;
                if t & 0x8000 != 0 {
                    self.write_byte(addr, (t & 0xFF) as u8);
                    self.pending = 0;
                } else {
                    self.pending = self.read_reg(addr);
                }
            } else {
                // Chip select held past 16 clocks: the part latches nothing and its output
                // is not a register's.
                *r = self.stuck.unwrap_or(0);
                self.misframed += 1;
            }
            // Linux: `cs_change` releases chip select between transfers, but on the last
            // one keeps it asserted after the message.
            let last = i + 1 == n;
            self.cs_asserted = if last { f.cs_change } else { !f.cs_change };
        }
        Ok(())
    }

    /// Samples follow this clock (ns) instead of [`SimulatedAdis::advance_ns`].
    pub fn with_clock(seed: u64, clock: Box<dyn Fn() -> u64 + Send>) -> Self {
        let mut s = Self::new(seed);
        s.clock = Some(clock);
        s
    }

    pub fn advance_ns(&mut self, dt: u64) {
        self.manual_ns += dt;
    }

    /// The angular rate the part measures, °/s.
    pub fn set_rest_rate_dps(&mut self, rate: [f64; 3]) {
        self.rest_rate_dps = rate;
    }

    /// The specific force the part measures, g.
    pub fn set_rest_accel_g(&mut self, accel: [f64; 3]) {
        self.rest_accel_g = accel;
    }

    /// From the part's time `at_ns` on, MISO reads `word` whatever is asked (a data line
    /// that sticks mid-run).
    pub fn stick_miso_at(&mut self, at_ns: u64, word: u16) {
        self.stick_at_ns = Some((at_ns, word));
    }

    /// Sets DIAG_STAT bits (the output words carry the error/alarm bit until it is read).
    pub fn raise_diag(&mut self, bits: u16) {
        self.regs[usize::from(reg::DIAG_STAT / 2)] |= bits;
    }

    /// The next self-test sets these DIAG_STAT bits.
    pub fn fail_self_test(&mut self, bits: u16) {
        self.self_test_result = bits;
    }

    /// MISO reads this word whatever is asked.
    pub fn stick_miso(&mut self, word: u16) {
        self.stuck = Some(word);
    }

    /// The next `n` transfers fail.
    pub fn fail_transfers(&mut self, n: u32) {
        self.fail_next = n;
    }

    fn now(&self) -> u64 {
        self.clock.as_ref().map_or(self.manual_ns, |c| c())
    }

    fn gauss(&mut self) -> f64 {
        // Sum of four uniforms: mean 0, variance 1/3; scaled to 1.
        let mut s = 0.0;
        for _ in 0..4 {
            self.rng ^= self.rng << 13;
            self.rng ^= self.rng >> 7;
            self.rng ^= self.rng << 17;
            s += (self.rng >> 11) as f64 / (1u64 << 53) as f64 - 0.5;
        }
        s * 3f64.sqrt()
    }

    fn gyro_lsb_dps(&self) -> f64 {
        match (self.regs[usize::from(reg::SENS_AVG / 2)] >> 8) & 0b111 {
            0b001 => 0.07326 / 4.0,
            0b010 => 0.07326 / 2.0,
            _ => 0.07326,
        }
    }

    fn sample(&mut self) {
        let now = self.now();
        let n = u64::from(self.regs[usize::from(reg::SMPL_PRD / 2)] & 0x7F);
        let period_ns = (SMPL_PRD_BASE_S * 1e9) as u64 * (n + 1);
        // The part samples on its own free-running clock: a grid of periods from power-up.
        match self.last_sample_ns {
            Some(t) if now < t + period_ns => return,
            Some(t) => self.last_sample_ns = Some(t + (now - t) / period_ns * period_ns),
            None => self.last_sample_ns = Some(now),
        }
        let word14 = |v: f64| -> u16 { (v.round().clamp(-8191.0, 8191.0) as i16 as u16) & 0x3FFF };
        let alarm = if self.regs[usize::from(reg::DIAG_STAT / 2)] != 0 {
            ERROR_ALARM
        } else {
            0
        };
        let lsb = self.gyro_lsb_dps();
        // The part clamps at its range: ±4095 LSB whatever the range.
        let limit = (300.0 / 0.07326f64).round();
        for i in 0..3 {
            let rate = self.rest_rate_dps[i] + 0.05 * self.gauss();
            let raw = (rate / lsb).clamp(-limit, limit);
            self.regs[usize::from(reg::XGYRO_OUT / 2) + i] = word14(raw) | NEW_DATA | alarm;
            let g = self.rest_accel_g[i];
            let accel_lsb = (g + 0.001 * self.gauss()) / 0.4672e-3;
            self.regs[usize::from(reg::XACCL_OUT / 2) + i] = word14(accel_lsb) | NEW_DATA | alarm;
        }
        self.regs[usize::from(reg::XTEMP_OUT / 2)] = NEW_DATA | alarm;
        self.regs[usize::from(reg::SUPPLY_OUT / 2)] = (5.0 / 2.418e-3) as u16 | NEW_DATA | alarm;
    }

    fn read_reg(&mut self, addr: u8) -> u16 {
        let i = usize::from(addr / 2) % self.regs.len();
        let v = self.regs[i];
        if OUTPUTS.contains(&(addr & !1)) {
            self.regs[i] &= !NEW_DATA;
        } else if addr & !1 == reg::DIAG_STAT {
            self.regs[i] = 0;
        } else if addr & !1 == reg::MSC_CTRL && v & MSC_CTRL_SELF_TEST != 0 {
            if self.self_test_polls_left == 0 {
                self.regs[i] &= !MSC_CTRL_SELF_TEST;
                self.regs[usize::from(reg::DIAG_STAT / 2)] |= self.self_test_result;
            } else {
                self.self_test_polls_left -= 1;
            }
        }
        v
    }

    fn write_byte(&mut self, addr: u8, byte: u8) {
        let i = usize::from(addr / 2) % self.regs.len();
        let w = &mut self.regs[i];
        *w = if addr & 1 == 0 {
            (*w & 0xFF00) | u16::from(byte)
        } else {
            (*w & 0x00FF) | (u16::from(byte) << 8)
        };
        if addr & !1 == reg::MSC_CTRL && *w & MSC_CTRL_SELF_TEST != 0 {
            self.self_test_polls_left = 2;
        }
    }
}

impl SpiTransport for SimulatedAdis {
    fn transfer(&mut self, tx: &[u16], rx: &mut [u16]) -> Result<(), SpiError> {
        const MAX: usize = 16;
        if tx.len() > MAX {
            return Err(SpiError(format!(
                "{} words in one message (at most {MAX})",
                tx.len()
            )));
        }
        let mut framed = [(0u16, framing(0, 1)); MAX];
        for (i, (slot, word)) in framed.iter_mut().zip(tx).enumerate() {
            *slot = (*word, framing(i, tx.len()));
        }
        self.transfer_framed(&framed[..tx.len()], rx)
    }
}
