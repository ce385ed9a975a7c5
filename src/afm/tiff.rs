//! A bounds-checked reader of TIFF directories (IFDs), for the TIFF-based formats (JPK, Olympus
//! LEXT): every directory of the chain with its entries, sub-directories such as the Exif IFD,
//! tag values as numbers or text, and the strips of an uncompressed image. Loops in the chain
//! and absurd entry counts are refused.

use super::bin::{Bytes, Num};
use super::error::{Location, Malformed};

/// At most this many directories are followed: a crafted chain must end.
const MAX_IFDS: usize = 4096;

/// One directory entry: tag, field type, count and the 4-byte value-or-offset field's
/// position in the file.
#[derive(Clone, Copy, Debug)]
pub struct Entry {
    pub tag: u16,
    pub kind: u16,
    pub count: u32,
    field: usize,
}

/// A TIFF file's byte order and directories.
pub struct Tiff<'a> {
    pub b: Bytes<'a>,
    pub ifds: Vec<Vec<Entry>>,
}

fn type_size(kind: u16) -> Option<usize> {
    Some(match kind {
        1 | 2 | 6 | 7 => 1,
        3 | 8 => 2,
        4 | 9 | 11 | 13 => 4,
        5 | 10 | 12 | 16 | 17 | 18 => 8,
        _ => return None,
    })
}

/// The entries of the directory at `at` and the offset of the next one (0 at the end).
fn directory(b: Bytes<'_>, at: usize) -> Result<(Vec<Entry>, usize), Malformed> {
    let n = b.u16(at)? as usize;
    // Check the whole directory is present before reading it.
    b.slice(at + 2, 12 * n + 4, "TIFF directory")?;
    let entries = (0..n)
        .map(|k| {
            let e = at + 2 + 12 * k;
            Ok(Entry {
                tag: b.u16(e)?,
                kind: b.u16(e + 2)?,
                count: b.u32(e + 4)?,
                field: e + 8,
            })
        })
        .collect::<Result<Vec<_>, Malformed>>()?;
    Ok((entries, b.u32(at + 2 + 12 * n)? as usize))
}

impl<'a> Tiff<'a> {
    /// Reads the header and the whole chain of directories.
    pub fn read(bytes: &'a [u8]) -> Result<Self, Malformed> {
        let b = match bytes.get(..4) {
            Some(b"II*\0") => Bytes::le(bytes),
            Some(b"MM\0*") => Bytes {
                data: bytes,
                big_endian: true,
            },
            _ => {
                return Err(Malformed::at_offset(
                    0,
                    "not a TIFF file (no `II*` or `MM*` signature)",
                ));
            }
        };
        let mut ifds = Vec::new();
        let mut next = b.u32(4)? as usize;
        let mut seen = std::collections::HashSet::new();
        while next != 0 {
            if !seen.insert(next) || ifds.len() >= MAX_IFDS {
                return Err(Malformed::at_offset(next, "the directory chain loops"));
            }
            let (entries, after) = directory(b, next)?;
            ifds.push(entries);
            next = after;
        }
        Ok(Tiff { b, ifds })
    }

    /// Where an entry's values are: in the field itself when they fit in 4 bytes.
    fn values_at(&self, e: &Entry) -> Result<(usize, usize), Malformed> {
        let size = type_size(e.kind).ok_or_else(|| {
            Malformed::new(
                Location::Member(format!("TIFF tag {:#06x}", e.tag)),
                format!("field type {} is not defined", e.kind),
            )
        })?;
        let len = size
            .checked_mul(e.count as usize)
            .ok_or_else(|| Malformed::at_offset(e.field, "tag value is too large"))?;
        let at = if len <= 4 {
            e.field
        } else {
            self.b.u32(e.field)? as usize
        };
        self.b.slice(at, len, "TIFF tag value")?;
        Ok((at, len))
    }

    /// The tag's values as numbers (integers, rationals, floats).
    pub fn numbers(&self, e: &Entry) -> Result<Vec<f64>, Malformed> {
        let (at, _) = self.values_at(e)?;
        let n = e.count as usize;
        let num = match e.kind {
            1 | 7 => Num::U8,
            6 => Num::I8,
            3 => Num::U16,
            8 => Num::I16,
            4 | 13 => Num::U32,
            9 => Num::I32,
            11 => Num::F32,
            12 => Num::F64,
            5 | 10 => {
                let signed = e.kind == 10;
                let raw = Num::U32.read_all(self.b, at, 2 * n, "TIFF rational")?;
                return Ok(raw
                    .chunks_exact(2)
                    .map(|p| {
                        let (a, b) = if signed {
                            (p[0] as u32 as i32 as f64, p[1] as u32 as i32 as f64)
                        } else {
                            (p[0], p[1])
                        };
                        a / b
                    })
                    .collect());
            }
            16..=18 => {
                let raw = self.b.slice(at, 8 * n, "TIFF 64-bit value")?;
                return Ok(raw
                    .chunks_exact(8)
                    .map(|c| {
                        let a: [u8; 8] = c.try_into().expect("8-byte chunk");
                        let v = if self.b.big_endian {
                            u64::from_be_bytes(a)
                        } else {
                            u64::from_le_bytes(a)
                        };
                        if e.kind == 17 {
                            v as i64 as f64
                        } else {
                            v as f64
                        }
                    })
                    .collect());
            }
            k => {
                return Err(Malformed::new(
                    Location::Member(format!("TIFF tag {:#06x}", e.tag)),
                    format!("field type {k} is not numeric"),
                ));
            }
        };
        num.read_all(self.b, at, n, "TIFF tag value")
    }

    /// The tag's value as text (ASCII, or bytes read as Latin-1), without the final NUL.
    pub fn text(&self, e: &Entry) -> Result<String, Malformed> {
        let (at, len) = self.values_at(e)?;
        let s = self.b.slice(at, len, "TIFF text")?;
        let s = s.split(|&c| c == 0).next().unwrap_or(&[]);
        Ok(s.iter().map(|&c| c as char).collect())
    }

    /// The entries of the sub-directory (an Exif IFD, say) whose offset tag `pointer` of
    /// directory `ifd` holds; `None` without that tag.
    pub fn sub_directory(&self, ifd: usize, pointer: u16) -> Result<Option<Vec<Entry>>, Malformed> {
        let Some(e) = self.find(ifd, pointer) else {
            return Ok(None);
        };
        let at = self.numbers(e)?.first().copied().unwrap_or(0.0);
        if !(at >= 8.0 && at < self.b.data.len() as f64) {
            return Err(Malformed::new(
                Location::Member(format!("TIFF tag {pointer}")),
                format!("sub-directory offset {at} lies outside the file"),
            ));
        }
        Ok(Some(directory(self.b, at as usize)?.0))
    }

    /// The entry `tag` of directory `ifd`.
    pub fn find(&self, ifd: usize, tag: u16) -> Option<&Entry> {
        self.ifds.get(ifd)?.iter().find(|e| e.tag == tag)
    }

    /// The bytes of an uncompressed image, its strips concatenated in order.
    pub fn image_bytes(&self, ifd: usize, want: usize) -> Result<Vec<u8>, Malformed> {
        let member = |what: &str| {
            Malformed::new(
                Location::Member(format!("TIFF directory {ifd}")),
                what.to_string(),
            )
        };
        if let Some(c) = self.find(ifd, 259) {
            let c = self.numbers(c)?.first().copied().unwrap_or(1.0);
            if c != 1.0 {
                return Err(member(&format!(
                    "compression {c}; only uncompressed images are read"
                )));
            }
        }
        let offsets = self.numbers(
            self.find(ifd, 273)
                .ok_or_else(|| member("no StripOffsets"))?,
        )?;
        let counts = self.numbers(
            self.find(ifd, 279)
                .ok_or_else(|| member("no StripByteCounts"))?,
        )?;
        if offsets.len() != counts.len() {
            return Err(member("StripOffsets and StripByteCounts differ in length"));
        }
        let mut out = Vec::with_capacity(want.min(self.b.data.len()));
        for (o, c) in offsets.iter().zip(&counts) {
            let s = self.b.slice(*o as usize, *c as usize, "image strip")?;
            out.extend_from_slice(s);
            if out.len() >= want {
                break;
            }
        }
        if out.len() < want {
            return Err(member(&format!(
                "strips hold {} bytes, the image needs {want}",
                out.len()
            )));
        }
        out.truncate(want);
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_looping_chain_is_refused() {
        // Header pointing at a directory with no entries whose next pointer is itself.
        let mut b = b"II*\0\x08\0\0\0".to_vec();
        b.extend_from_slice(&0u16.to_le_bytes());
        b.extend_from_slice(&8u32.to_le_bytes());
        let e = Tiff::read(&b).err().unwrap();
        assert!(e.what.contains("loops"), "{}", e.what);
    }
}
