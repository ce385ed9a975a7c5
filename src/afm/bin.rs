//! Bounds-checked reads of fixed-size numbers from a byte buffer, shared by the binary parsers.
//! Every read past the end is a [`Malformed`] naming the offset, so no parser can panic on a
//! truncated file.

use super::error::Malformed;

/// A byte buffer read with one byte order.
#[derive(Clone, Copy)]
pub struct Bytes<'a> {
    pub data: &'a [u8],
    pub big_endian: bool,
}

macro_rules! read_num {
    ($name:ident, $t:ty, $n:expr) => {
        pub fn $name(&self, offset: usize) -> Result<$t, Malformed> {
            let s: [u8; $n] = self
                .slice(offset, $n, stringify!($name))?
                .try_into()
                .expect("slice has the length asked");
            Ok(if self.big_endian {
                <$t>::from_be_bytes(s)
            } else {
                <$t>::from_le_bytes(s)
            })
        }
    };
}

impl<'a> Bytes<'a> {
    pub fn le(data: &'a [u8]) -> Self {
        Bytes {
            data,
            big_endian: false,
        }
    }

    /// `len` bytes at `offset`, or an error saying what was being read.
    pub fn slice(&self, offset: usize, len: usize, what: &str) -> Result<&'a [u8], Malformed> {
        offset
            .checked_add(len)
            .filter(|&end| end <= self.data.len())
            .map(|end| &self.data[offset..end])
            .ok_or_else(|| {
                Malformed::at_offset(
                    offset,
                    format!(
                        "{what}: {len} bytes needed, the file ends at {}",
                        self.data.len()
                    ),
                )
            })
    }

    read_num!(u8, u8, 1);
    read_num!(i16, i16, 2);
    read_num!(u16, u16, 2);
    read_num!(i32, i32, 4);
    read_num!(u32, u32, 4);
    read_num!(u64, u64, 8);
    read_num!(f64, f64, 8);

    /// A NUL-terminated (or padded) Latin-1/UTF-8 string in a fixed field.
    pub fn fixed_str(&self, offset: usize, len: usize, what: &str) -> Result<String, Malformed> {
        let s = self.slice(offset, len, what)?;
        let end = s.iter().position(|&b| b == 0).unwrap_or(s.len());
        Ok(String::from_utf8_lossy(&s[..end]).trim().to_string())
    }
}

/// Element types of binary images.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Num {
    I8,
    U8,
    I16,
    U16,
    I32,
    U32,
    F32,
    F64,
}

impl Num {
    pub fn size(self) -> usize {
        match self {
            Num::I8 | Num::U8 => 1,
            Num::I16 | Num::U16 => 2,
            Num::I32 | Num::U32 | Num::F32 => 4,
            Num::F64 => 8,
        }
    }

    /// Decodes `count` values at `offset`, after checking they lie inside the buffer.
    pub fn read_all(
        self,
        b: Bytes<'_>,
        offset: usize,
        count: usize,
        what: &str,
    ) -> Result<Vec<f64>, Malformed> {
        let len = count.checked_mul(self.size()).ok_or_else(|| {
            Malformed::at_offset(offset, format!("{what}: {count} values is too many"))
        })?;
        let raw = b.slice(offset, len, what)?;
        let be = b.big_endian;
        macro_rules! conv {
            ($t:ty, $n:expr) => {
                raw.chunks_exact($n)
                    .map(|c| {
                        let a: [u8; $n] = c.try_into().expect("chunk has the element size");
                        (if be {
                            <$t>::from_be_bytes(a)
                        } else {
                            <$t>::from_le_bytes(a)
                        }) as f64
                    })
                    .collect()
            };
        }
        Ok(match self {
            Num::I8 => raw.iter().map(|&v| v as i8 as f64).collect(),
            Num::U8 => raw.iter().map(|&v| v as f64).collect(),
            Num::I16 => conv!(i16, 2),
            Num::U16 => conv!(u16, 2),
            Num::I32 => conv!(i32, 4),
            Num::U32 => conv!(u32, 4),
            Num::F32 => conv!(f32, 4),
            Num::F64 => conv!(f64, 8),
        })
    }
}

/// Test helper: feeds `cases` mutations of `bytes` to `parse` (fixed seed): a quarter random
/// truncations, half byte flips (1–8 flips, half of them in the first 4 KiB where headers
/// live), a quarter "huge declared sizes" (a 2-, 4- or 8-byte field overwritten with an extreme
/// integer or float in either byte order, or a run of ASCII digits replaced by a huge or
/// negative number). Nothing may panic; with `cut_is_error` every truncation must be an
/// error; any `Ok` must hold grids that match their data (sizes are checked by `parse_as`).
#[cfg(test)]
pub(crate) fn fuzz_cases(
    bytes: &[u8],
    parse: fn(&[u8]) -> Result<Vec<super::Channel>, Malformed>,
    cut_is_error: bool,
    cases: u32,
) {
    use proptest::prelude::*;
    use proptest::test_runner::{Config, RngAlgorithm, TestRng, TestRunner};
    let config = |n: u32| Config {
        cases: n.max(1),
        failure_persistence: None,
        ..Config::default()
    };
    let runner =
        |n| TestRunner::new_with_rng(config(n), TestRng::deterministic_rng(RngAlgorithm::ChaCha));
    let sane = |r: Result<Vec<super::Channel>, Malformed>| match r {
        Ok(chs) => chs.iter().all(|c| c.data.len() == c.nx * c.ny),
        Err(_) => true,
    };
    let len = bytes.len();
    runner(cases / 4)
        .run(&(0..len), |cut| {
            let r = parse(&bytes[..cut]);
            prop_assert!(!cut_is_error || r.is_err(), "cut at {cut} was accepted");
            prop_assert!(sane(r));
            Ok(())
        })
        .unwrap();
    let header = len.min(4096);
    let flips = prop_oneof![(0..header, 1u8..=255), (0..len, 1u8..=255)];
    runner(cases / 2)
        .run(&proptest::collection::vec(flips, 1..8), |flips| {
            let mut b = bytes.to_vec();
            for (at, x) in flips {
                b[at] ^= x;
            }
            prop_assert!(sane(parse(&b)));
            Ok(())
        })
        .unwrap();
    const HUGE: [u64; 8] = [
        u64::MAX,
        0x7fff_ffff_ffff_ffff,
        0xffff_ffff,
        0x7fff_ffff,
        0x8000_0000,
        0xffff,
        0x8000,
        0,
    ];
    const HUGE_TEXT: [&[u8]; 7] = [
        b"99999999999999999999",
        b"4294967296",
        b"2147483647",
        b"-1",
        b"0",
        b"1e308",
        b"nan",
    ];
    let huge = (0..header, 0..HUGE.len() + 3, 0usize..4, any::<bool>());
    runner(cases / 4)
        .run(&huge, |(at, k, width, big_endian)| {
            let mut b = bytes.to_vec();
            if width == 3 {
                // Text headers: replace the digit run at or after `at` by a huge number.
                if let Some(start) = b[at..].iter().position(u8::is_ascii_digit).map(|p| p + at) {
                    let end = b[start..]
                        .iter()
                        .position(|c| !c.is_ascii_digit())
                        .map_or(b.len(), |p| p + start);
                    let text = HUGE_TEXT[k % HUGE_TEXT.len()];
                    b.splice(start..end, text.iter().copied());
                }
            } else {
                let n = [2usize, 4, 8][width];
                let raw: [u8; 8] = match k {
                    k if k < HUGE.len() => HUGE[k].to_le_bytes(),
                    k if k == HUGE.len() => f64::NAN.to_le_bytes(),
                    k if k == HUGE.len() + 1 => f64::INFINITY.to_le_bytes(),
                    _ => (-1e300f64).to_le_bytes(),
                };
                let mut v = raw[..n].to_vec();
                if n == 4 && k >= HUGE.len() {
                    v = (f64::from_le_bytes(raw) as f32).to_le_bytes().to_vec();
                }
                if big_endian {
                    v.reverse();
                }
                let end = (at + n).min(b.len());
                b[at..end].copy_from_slice(&v[..end - at]);
            }
            prop_assert!(sane(parse(&b)));
            Ok(())
        })
        .unwrap();
}

/// [`fuzz_cases`] with the default budget of 4000 cases per format.
#[cfg(test)]
pub(crate) fn fuzz(
    bytes: &[u8],
    parse: fn(&[u8]) -> Result<Vec<super::Channel>, Malformed>,
    cut_is_error: bool,
) {
    fuzz_cases(bytes, parse, cut_is_error, FUZZ_CASES);
}

/// Mutated files tried per format by the unit-level fuzz.
#[cfg(test)]
pub(crate) const FUZZ_CASES: u32 = 4000;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reads_both_orders_and_refuses_past_the_end() {
        let d = [1u8, 0, 0, 2];
        assert_eq!(Bytes::le(&d).u16(0).unwrap(), 1);
        assert_eq!(
            Bytes {
                data: &d,
                big_endian: true
            }
            .u16(2)
            .unwrap(),
            2
        );
        let e = Bytes::le(&d).u32(1).unwrap_err();
        assert!(e.what.contains("4 bytes needed, the file ends at 4"));
        assert!(
            Num::F64
                .read_all(Bytes::le(&d), 0, usize::MAX, "x")
                .is_err()
        );
    }
}
