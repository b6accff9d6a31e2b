//! A reader of CDR (XCDR1), the encoding of every ROS 2 message in a bag or on DDS: a
//! 4-byte encapsulation header (representation id, options), then the fields in order,
//! each aligned to its own size (at most 8) relative to the end of the header.

/// Where a read ran past the end or met something CDR does not allow.
#[derive(Debug, Clone, PartialEq)]
pub struct CdrError(pub String);

impl std::fmt::Display for CdrError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

pub type Result<T> = std::result::Result<T, CdrError>;

/// Longest sequence a message may declare, in elements: a corrupt length fails at
/// once instead of asking for gigabytes.
const MAX_SEQUENCE: usize = 1 << 31;

pub struct Reader<'a> {
    body: &'a [u8],
    at: usize,
    little: bool,
}

impl<'a> Reader<'a> {
    /// Reads the encapsulation header: plain CDR, little- or big-endian (ids 0x0000 and
    /// 0x0001, what rmw implementations write); others are refused by name.
    pub fn new(data: &'a [u8]) -> Result<Self> {
        if data.len() < 4 {
            return Err(CdrError(format!("{} bytes: shorter than the 4-byte CDR header", data.len())));
        }
        let little = match [data[0], data[1]] {
            [0, 0] => false,
            [0, 1] => true,
            [a, b] => {
                let name = match (a, b) {
                    (0, 2) | (0, 3) => "PL_CDR (parameter list)",
                    (0, 6) | (0, 7) | (0, 8) | (0, 9) | (0, 10) | (0, 11) => "XCDR2",
                    _ => "an unknown representation",
                };
                return Err(CdrError(format!("encapsulation 0x{a:02x}{b:02x} is {name}; only plain CDR is read")));
            }
        };
        Ok(Reader { body: &data[4..], at: 0, little })
    }

    fn take(&mut self, align: usize, n: usize) -> Result<&'a [u8]> {
        let start = self.at.next_multiple_of(align);
        let end = start.checked_add(n).filter(|&e| e <= self.body.len()).ok_or_else(|| {
            CdrError(format!("truncated: {n} bytes wanted at offset {start} of a {}-byte body", self.body.len()))
        })?;
        self.at = end;
        Ok(&self.body[start..end])
    }

    fn array<const N: usize>(&mut self) -> Result<[u8; N]> {
        let mut b: [u8; N] = self.take(N, N)?.try_into().expect("take returns N bytes");
        if !self.little {
            b.reverse();
        }
        Ok(b)
    }

    pub fn u8(&mut self) -> Result<u8> {
        Ok(self.take(1, 1)?[0])
    }
    pub fn bool(&mut self) -> Result<bool> {
        Ok(self.u8()? != 0)
    }
    pub fn u32(&mut self) -> Result<u32> {
        self.array().map(u32::from_le_bytes)
    }
    pub fn i32(&mut self) -> Result<i32> {
        self.array().map(i32::from_le_bytes)
    }
    pub fn u64(&mut self) -> Result<u64> {
        self.array().map(u64::from_le_bytes)
    }
    pub fn f64(&mut self) -> Result<f64> {
        self.array().map(f64::from_le_bytes)
    }

    /// A sequence's element count, bounded by what is left to read.
    pub fn count(&mut self, element_bytes: usize) -> Result<usize> {
        let n = self.u32()? as usize;
        let left = self.body.len().saturating_sub(self.at);
        if n > MAX_SEQUENCE || n.saturating_mul(element_bytes.max(1)) > left {
            return Err(CdrError(format!("a sequence of {n} elements does not fit the {left} bytes left")));
        }
        Ok(n)
    }

    /// A string: its length including the NUL, the bytes, the NUL.
    pub fn string(&mut self) -> Result<String> {
        let n = self.count(1)?;
        let raw = self.take(1, n)?;
        let text = raw.strip_suffix(&[0]).unwrap_or(raw);
        String::from_utf8(text.to_vec()).map_err(|_| CdrError("a string is not UTF-8".into()))
    }

    /// `uint8[]`: the bytes, borrowed.
    pub fn bytes(&mut self) -> Result<&'a [u8]> {
        let n = self.count(1)?;
        self.take(1, n)
    }
}

/// A CDR writer (little-endian unless `big`, as the reader reads): what the bridge
/// publishes, and the tests' messages.
pub struct Writer {
    pub body: Vec<u8>,
    big: bool,
}

impl Writer {
    pub fn new(big: bool) -> Self {
        Writer { body: Vec::new(), big }
    }
    fn put(&mut self, mut b: Vec<u8>) {
        let n = b.len();
        while !self.body.len().is_multiple_of(n) {
            self.body.push(0);
        }
        if self.big {
            b.reverse();
        }
        self.body.extend(b);
    }
    pub fn u8(&mut self, v: u8) {
        self.body.push(v);
    }
    pub fn u32(&mut self, v: u32) {
        self.put(v.to_le_bytes().to_vec());
    }
    pub fn i32(&mut self, v: i32) {
        self.put(v.to_le_bytes().to_vec());
    }
    pub fn u64(&mut self, v: u64) {
        self.put(v.to_le_bytes().to_vec());
    }
    pub fn f64(&mut self, v: f64) {
        self.put(v.to_le_bytes().to_vec());
    }
    pub fn string(&mut self, s: &str) {
        self.u32(s.len() as u32 + 1);
        self.body.extend(s.as_bytes());
        self.body.push(0);
    }
    pub fn bytes(&mut self, b: &[u8]) {
        self.u32(b.len() as u32);
        self.body.extend(b);
    }
    /// The message: the encapsulation header, then the body.
    pub fn finish(self) -> Vec<u8> {
        let mut out = vec![0, if self.big { 0 } else { 1 }, 0, 0];
        out.extend(self.body);
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fields_are_aligned_to_their_size_after_the_header_in_either_byte_order() {
        for big in [false, true] {
            let mut w = Writer::new(big);
            w.u8(7);
            w.f64(-2.5);
            w.string("base_link");
            w.u32(3);
            w.bytes(&[1, 2, 3]);
            w.i32(-9);
            let data = w.finish();
            let mut r = Reader::new(&data).unwrap();
            assert_eq!(r.u8().unwrap(), 7);
            assert_eq!(r.f64().unwrap(), -2.5);
            assert_eq!(r.string().unwrap(), "base_link");
            assert_eq!(r.u32().unwrap(), 3);
            assert_eq!(r.bytes().unwrap(), &[1, 2, 3]);
            assert_eq!(r.i32().unwrap(), -9);
            assert!(r.u8().is_err(), "nothing is left");
        }
    }

    #[test]
    fn truncation_corrupt_lengths_and_other_encodings_are_errors() {
        let mut w = Writer::new(false);
        w.string("odom");
        let data = w.finish();
        for cut in 0..data.len() {
            let e = Reader::new(&data[..cut]).and_then(|mut r| r.string());
            assert!(e.is_err(), "cut at {cut}");
        }
        let mut w = Writer::new(false);
        w.u32(u32::MAX);
        let e = Reader::new(&w.finish()).unwrap().bytes().unwrap_err();
        assert!(e.0.contains("does not fit"), "{e}");
        let e = Reader::new(&[0, 7, 0, 0]).err().unwrap();
        assert!(e.0.contains("XCDR2"), "{e}");
    }
}
