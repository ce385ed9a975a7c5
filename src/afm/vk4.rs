//! Keyence VK4 (`.vk4`; VK-X laser confocal microscopes): a fixed little-endian header, an
//! offset table, the measurement conditions, then images wherever the table points.
//!
//! Layout (byte offsets): magic `VK4_` at 0, DLL version at 4, four zero bytes at 8; the
//! offset table at 12 (u32 each: settings, colour peak, colour light, light 1–3, height 1–3,
//! four thumbnails, assembly, line measurement, line thickness, strings, reserved). The
//! measurement conditions at 84 start with their size; pixel pitches along x and y in
//! picometres (u32) sit at 252 and 256, the height of one count in picometres at 260. Each
//! height or light image: width, height, bits per value (8, 16 or 32), compression, byte
//! size, palette range min and max (u32 each), a 768-byte palette, then `width · height`
//! unsigned counts, rows of x in file order.
//!
//! Heights are counts × the height per count, in pm. Light (reflected intensity) images are
//! counts / 2^bits, without a unit. The colour (RGB) images are camera pictures, not read.
//! Sizes are `nx` × the pixel pitch, as SurfaceTopography 1.27.1 gives them (Gwyddion's
//! `keyence` module reports `(nx − 1)` × the pitch, the first-to-last-point distance Keyence's
//! software shows); either way the spacing, which is what the physics uses, is the pitch.

use super::bin::{Bytes, Num};
use super::error::Malformed;
use super::scan::Channel;

const MAGIC: &[u8; 4] = b"VK4_";
const TABLE: usize = 12;
const CONDITIONS: usize = 84;
const IMAGE_HEADER: usize = 28 + 768;

/// Whether `bytes` start with the VK4 magic and the zero file type.
pub fn detect(bytes: &[u8]) -> bool {
    bytes.len() >= CONDITIONS && bytes.starts_with(MAGIC) && bytes[8..12] == [0; 4]
}

/// Parses the height and light images.
pub fn parse(bytes: &[u8]) -> Result<Vec<Channel>, Malformed> {
    if !detect(bytes) {
        return Err(Malformed::at_offset(
            0,
            "no VK4 magic `VK4_` with a zero file type",
        ));
    }
    let b = Bytes::le(bytes);
    let size = b.u32(CONDITIONS)? as usize;
    if size < 304 {
        return Err(Malformed::at_offset(
            CONDITIONS,
            format!("measurement conditions of {size} bytes; at least 304 expected"),
        ));
    }
    let pitch = |at: usize, what: &str| -> Result<f64, Malformed> {
        match b.u32(at)? {
            0 => Err(Malformed::at_offset(at, format!("{what} is zero"))),
            v => Ok(v as f64),
        }
    };
    let dx = pitch(252, "x pixel pitch (pm)")?;
    let dy = pitch(256, "y pixel pitch (pm)")?;
    let dz = pitch(260, "height per count (pm)")?;
    let mut channels = Vec::new();
    // Heights first: the topography is what the instrument measures.
    let images = [
        (6, "Height"),
        (7, "Height 2"),
        (8, "Height 3"),
        (3, "Light"),
        (4, "Light 2"),
        (5, "Light 3"),
    ];
    for (slot, name) in images {
        let table_at = TABLE + 4 * slot;
        let at = b.u32(table_at)? as usize;
        if at == 0 {
            continue;
        }
        if at < CONDITIONS + 304 || at > bytes.len() {
            return Err(Malformed::at_offset(
                table_at,
                format!("{name} image offset {at} lies outside the file's images"),
            ));
        }
        let nx = b.u32(at)? as usize;
        let ny = b.u32(at + 4)? as usize;
        let bits = b.u32(at + 8)?;
        let byte_size = b.u32(at + 16)? as usize;
        let num = match bits {
            8 => Num::U8,
            16 => Num::U16,
            32 => Num::U32,
            _ => {
                return Err(Malformed::at_offset(
                    at + 8,
                    format!("{name}: {bits} bits per value; 8, 16 or 32 are read"),
                ));
            }
        };
        if nx == 0 || ny == 0 {
            return Err(Malformed::at_offset(
                at,
                format!("{name}: grid {nx} × {ny}"),
            ));
        }
        let n = nx
            .checked_mul(ny)
            .ok_or_else(|| Malformed::at_offset(at, format!("{name}: grid is too large")))?;
        if n.checked_mul(num.size()) != Some(byte_size) {
            return Err(Malformed::at_offset(
                at + 16,
                format!("{name}: byte size {byte_size} does not match {nx} × {ny} × {bits} bits"),
            ));
        }
        let raw = num.read_all(b, at + IMAGE_HEADER, n, name)?;
        let height = slot >= 6;
        let q = if height { dz } else { 0.5f64.powi(bits as i32) };
        channels.push(Channel {
            name: name.to_string(),
            unit: if height { "pm" } else { "" }.to_string(),
            nx,
            ny,
            size_x: dx * nx as f64,
            size_y: dy * ny as f64,
            xy_unit: "pm".into(),
            data: raw.into_iter().map(|v| v * q).collect(),
        });
    }
    Ok(channels)
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// A VK4 with a 3 × 2 height image (16-bit, 2 pm per count, pitches 500 × 250 nm) and an
    /// 8-bit light image: the bytes of `tests/peer/built/built.vk4`, which
    /// `tests/peer/surfacetopography_check.py` builds with its own code and the live peer test
    /// (tests/it/afm.rs) has SurfaceTopography 1.27.1 (`VKReader`; it reads heights only,
    /// naming them `Default`) read as sizes
    /// 1.5e6 × 0.5e6 pm and heights [[0, 2, 4], [2000, 131070, 14]] pm (rows of x): the values
    /// asserted below.
    pub(crate) fn file() -> Vec<u8> {
        let mut b = vec![0u8; CONDITIONS + 304];
        b[..4].copy_from_slice(MAGIC);
        let put = |b: &mut Vec<u8>, o: usize, v: u32| b[o..o + 4].copy_from_slice(&v.to_le_bytes());
        put(&mut b, CONDITIONS, 304);
        put(&mut b, 252, 500_000);
        put(&mut b, 256, 250_000);
        put(&mut b, 260, 2);
        let image = |b: &mut Vec<u8>, bits: u32, values: &[u32]| {
            let at = b.len();
            for v in [3, 2, bits, 0, values.len() as u32 * bits / 8, 0, 0] {
                b.extend_from_slice(&v.to_le_bytes());
            }
            b.extend(std::iter::repeat_n(0, 768));
            for &v in values {
                b.extend_from_slice(&v.to_le_bytes()[..bits as usize / 8]);
            }
            at as u32
        };
        let h = image(&mut b, 16, &[0, 1, 2, 1000, 65535, 7]);
        put(&mut b, TABLE + 4 * 6, h);
        let l = image(&mut b, 8, &[0, 128, 255, 64, 32, 16]);
        put(&mut b, TABLE + 4 * 3, l);
        b
    }

    #[test]
    fn the_builder_writes_the_peer_checked_bytes() {
        assert_eq!(
            file(),
            include_bytes!("../../tests/peer/built/built.vk4").to_vec()
        );
    }

    #[test]
    fn reads_heights_in_picometres_and_light_as_a_fraction() {
        let f = file();
        assert!(detect(&f));
        let chs = parse(&f).unwrap();
        let (h, l) = (&chs[0], &chs[1]);
        assert_eq!(
            (h.name.as_str(), h.unit.as_str(), h.nx, h.ny),
            ("Height", "pm", 3, 2)
        );
        assert_eq!((h.size_x, h.size_y), (1.5e6, 0.5e6));
        assert_eq!(h.data, vec![0.0, 2.0, 4.0, 2000.0, 131070.0, 14.0]);
        assert_eq!((l.name.as_str(), l.unit.as_str()), ("Light", ""));
        assert_eq!(l.at(1, 0), 0.5);
        assert!(!l.is_height());
    }

    #[test]
    fn a_byte_size_that_disagrees_with_the_grid_is_located() {
        let mut f = file();
        let at = u32::from_le_bytes(f[TABLE + 24..TABLE + 28].try_into().unwrap()) as usize;
        f[at + 16] += 1;
        let e = parse(&f).unwrap_err();
        assert_eq!(e.at, crate::afm::Location::Offset(at as u64 + 16));
    }

    #[test]
    fn fuzzed_files_never_panic() {
        crate::afm::bin::fuzz(&file(), parse, false);
    }
}
