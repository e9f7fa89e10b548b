//! Plain CDR (OMG CDR v1, little-endian) as ROS 2 writes it: a 4-byte encapsulation header
//! (`00 01 00 00`), then each primitive aligned to its own size counted from the end of that
//! header, strings as a `u32` length (counting the terminating NUL) then the bytes and the NUL, fixed arrays as
//! their elements with no length.
//!
//! Written here rather than taken from a serde-based CDR crate: the quadstate payloads are
//! encoded from their layout tables (`quadstate_messages::schema`), field by field, which
//! a derive-driven serializer cannot follow.

/// The encapsulation header of little-endian plain CDR.
pub const CDR_LE_HEADER: [u8; 4] = [0x00, 0x01, 0x00, 0x00];

/// Writes one CDR message.
#[derive(Debug, Clone)]
pub struct CdrWriter {
    buf: Vec<u8>,
}

impl Default for CdrWriter {
    fn default() -> Self {
        Self::new()
    }
}

impl CdrWriter {
    pub fn new() -> Self {
        Self::with_buffer(Vec::with_capacity(512))
    }

    /// A writer that reuses `buf` (cleared), so a steady stream allocates nothing.
    pub fn with_buffer(mut buf: Vec<u8>) -> Self {
        buf.clear();
        buf.extend_from_slice(&CDR_LE_HEADER);
        Self { buf }
    }

    fn align(&mut self, n: usize) {
        let pos = self.buf.len() - CDR_LE_HEADER.len();
        let pad = (n - pos % n) % n;
        self.buf.resize(self.buf.len() + pad, 0);
    }

    pub fn u8(&mut self, v: u8) {
        self.buf.push(v);
    }
    pub fn i32(&mut self, v: i32) {
        self.align(4);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }
    pub fn u32(&mut self, v: u32) {
        self.align(4);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }
    pub fn u64(&mut self, v: u64) {
        self.align(8);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }
    pub fn f64(&mut self, v: f64) {
        self.align(8);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }
    pub fn f64s(&mut self, v: &[f64]) {
        for x in v {
            self.f64(*x);
        }
    }
    pub fn string(&mut self, s: &str) {
        self.u32(s.len() as u32 + 1);
        self.buf.extend_from_slice(s.as_bytes());
        self.buf.push(0);
    }

    pub fn finish(self) -> Vec<u8> {
        self.buf
    }
}

/// Why a CDR message could not be read.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum CdrError {
    #[error("the message does not start with the little-endian CDR header (found {0:02x?})")]
    BadHeader(Vec<u8>),
    #[error("the message ends at byte {len} where {wanted} more were needed")]
    Truncated { len: usize, wanted: usize },
    #[error("{0} bytes follow the last field")]
    TrailingBytes(usize),
    #[error("a string is not UTF-8")]
    BadString,
}

/// Reads one CDR message.
#[derive(Debug, Clone)]
pub struct CdrReader<'a> {
    buf: &'a [u8],
    pos: usize,
}

impl<'a> CdrReader<'a> {
    pub fn new(buf: &'a [u8]) -> Result<Self, CdrError> {
        match buf.get(..4) {
            Some(h) if h == CDR_LE_HEADER => Ok(Self { buf, pos: 4 }),
            other => Err(CdrError::BadHeader(other.unwrap_or(buf).to_vec())),
        }
    }

    fn take(&mut self, align: usize, n: usize) -> Result<&'a [u8], CdrError> {
        let rel = self.pos - CDR_LE_HEADER.len();
        let start = self.pos + (align - rel % align) % align;
        let end = start + n;
        let s = self.buf.get(start..end).ok_or(CdrError::Truncated {
            len: self.buf.len(),
            wanted: end.saturating_sub(self.buf.len()),
        })?;
        self.pos = end;
        Ok(s)
    }

    fn array<const N: usize>(&mut self, align: usize) -> Result<[u8; N], CdrError> {
        let s = self.take(align, N)?;
        let mut a = [0u8; N];
        a.copy_from_slice(s);
        Ok(a)
    }

    pub fn u8(&mut self) -> Result<u8, CdrError> {
        Ok(self.array::<1>(1)?[0])
    }
    pub fn i32(&mut self) -> Result<i32, CdrError> {
        Ok(i32::from_le_bytes(self.array(4)?))
    }
    pub fn u32(&mut self) -> Result<u32, CdrError> {
        Ok(u32::from_le_bytes(self.array(4)?))
    }
    pub fn u64(&mut self) -> Result<u64, CdrError> {
        Ok(u64::from_le_bytes(self.array(8)?))
    }
    pub fn f64(&mut self) -> Result<f64, CdrError> {
        Ok(f64::from_le_bytes(self.array(8)?))
    }
    pub fn string(&mut self) -> Result<String, CdrError> {
        let n = self.u32()? as usize;
        let s = self.take(1, n)?;
        let text = s.strip_suffix(&[0]).unwrap_or(s);
        String::from_utf8(text.to_vec()).map_err(|_| CdrError::BadString)
    }

    /// Fails if bytes are left (a message of another type, or a newer version of this one).
    pub fn end(self) -> Result<(), CdrError> {
        match self.buf.len() - self.pos {
            0 => Ok(()),
            n => Err(CdrError::TrailingBytes(n)),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn primitives_are_aligned_from_the_end_of_the_encapsulation_header() {
        let mut w = CdrWriter::new();
        w.u8(7);
        w.u64(0x0102_0304_0506_0708);
        w.string("ab");
        w.f64(1.5);
        let b = w.finish();
        // header, u8 at 0, 7 bytes of padding, u64 at 8, u32 length 3 at 16, "ab\0" at 20,
        // padding to 24, f64 at 24.
        assert_eq!(b.len(), 4 + 32);
        assert_eq!(&b[..5], &[0, 1, 0, 0, 7]);
        assert_eq!(&b[12..20], &0x0102_0304_0506_0708u64.to_le_bytes());
        assert_eq!(&b[20..27], &[3, 0, 0, 0, b'a', b'b', 0]);
        let mut r = CdrReader::new(&b).expect("header");
        assert_eq!(r.u8(), Ok(7));
        assert_eq!(r.u64(), Ok(0x0102_0304_0506_0708));
        assert_eq!(r.string().as_deref(), Ok("ab"));
        assert_eq!(r.f64(), Ok(1.5));
        assert_eq!(r.end(), Ok(()));
    }

    #[test]
    fn a_short_or_foreign_message_is_refused_by_name() {
        assert!(matches!(
            CdrReader::new(&[0, 0, 0, 0]),
            Err(CdrError::BadHeader(_))
        ));
        let mut r = CdrReader::new(&[0, 1, 0, 0, 1, 2]).expect("header");
        assert_eq!(r.u32(), Err(CdrError::Truncated { len: 6, wanted: 2 }));
        let r = CdrReader::new(&[0, 1, 0, 0, 1]).expect("header");
        assert_eq!(r.end(), Err(CdrError::TrailingBytes(1)));
    }
}
