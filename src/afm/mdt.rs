//! NT-MDT (`.mdt`; NOVA, Solver, NTEGRA): a 33-byte file header, then frames one after the
//! other. Only scanned-image frames (type 0) hold images this reads; the others (spectra,
//! text, palettes, curves) are stepped over by their size. Newer MDA frames (type 106,
//! multidimensional arrays with an XML description) are not read: a file holding only those is
//! refused by name rather than read wrong.
//!
//! Layout (little-endian, byte offsets): file header magic `01 B0 93 FF` at 0, the size of
//! everything after the 33-byte header (u32) at 4, the index of the last frame (u16) at 12.
//! Frame header (22 bytes): size of the whole frame u32, type u16, version (2 bytes), date
//! and time (6 × u16), size of the frame's variables `var_size` u16. A scanned frame's
//! variables start with three axis scales (x, y, z: offset f32, step f32, unit code i16),
//! then channel index, mode, the scan's own grid, …; at `22 + var_size` the frame mode: mode
//! u16, `nx` u16, `ny` u16, `ndots` u16, the dots (when `ndots > 0`, 14 + 16·ndots bytes),
//! `nx·ny` i16 counts (rows of x, bottom line first), then optionally a title (u32 length and
//! cp1251 text). Value = z offset + z step · count in the z unit; the sizes are `nx · x step`
//! and `ny · y step` in the x unit.

use super::bin::{Bytes, Num};
use super::error::Malformed;
use super::scan::Channel;

const MAGIC: [u8; 4] = [0x01, 0xb0, 0x93, 0xff];
const FILE_HEADER: usize = 33;
const FRAME_HEADER: usize = 22;
const AXIS_SCALES: usize = 30;
const FRAME_SCANNED: u16 = 0;
const FRAME_MDA: u16 = 106;

/// Whether `bytes` start with the MDT magic.
pub fn detect(bytes: &[u8]) -> bool {
    bytes.len() >= FILE_HEADER && bytes[..4] == MAGIC
}

/// The unit an MDT unit code stands for (NT-MDT's list; reserved codes have none).
fn unit(code: i16) -> Option<&'static str> {
    Some(match code {
        -5 => "m",
        -4 => "cm",
        -3 => "mm",
        -2 => "\u{b5}m",
        -1 => "nm",
        0 => "\u{c5}",
        1 | 23 => "nA",
        2 | 8 | 25 => "V",
        3 => "",
        4 => "kHz",
        5 => "deg",
        6 => "%",
        7 => "\u{b0}C",
        9 => "s",
        10 => "ms",
        11 => "\u{b5}s",
        12 => "ns",
        13 => "counts",
        14 => "px",
        20 => "A",
        21 => "mA",
        22 => "\u{b5}A",
        24 => "pA",
        26 => "mV",
        27 => "\u{b5}V",
        28 => "nV",
        29 => "pV",
        30 => "N",
        31 => "mN",
        32 => "\u{b5}N",
        33 => "nN",
        34 => "pN",
        _ => return None,
    })
}

/// One axis scale: offset, step and unit.
struct Axis {
    offset: f64,
    step: f64,
    unit: &'static str,
}

fn axis(b: Bytes<'_>, at: usize, name: &str) -> Result<Axis, Malformed> {
    let offset = f32::from_bits(b.u32(at)?) as f64;
    let step = f32::from_bits(b.u32(at + 4)?) as f64;
    let code = b.i16(at + 8)?;
    let unit = unit(code).ok_or_else(|| {
        Malformed::at_offset(at + 8, format!("{name} axis: unknown unit code {code}"))
    })?;
    if !(offset.is_finite() && step.is_finite()) {
        return Err(Malformed::at_offset(
            at,
            format!("{name} axis: offset {offset} or step {step} is not finite"),
        ));
    }
    Ok(Axis { offset, step, unit })
}

/// Parses every scanned-image frame.
pub fn parse(bytes: &[u8]) -> Result<Vec<Channel>, Malformed> {
    if !detect(bytes) {
        return Err(Malformed::at_offset(0, "no MDT magic 01 B0 93 FF"));
    }
    let b = Bytes::le(bytes);
    let declared = b.u32(4)? as usize;
    if declared.checked_add(FILE_HEADER) != Some(bytes.len()) {
        return Err(Malformed::at_offset(
            4,
            format!(
                "the header declares {declared} bytes after its 33, the file has {}",
                bytes.len().saturating_sub(FILE_HEADER)
            ),
        ));
    }
    let frames = b.u16(12)? as usize + 1;
    let mut at = FILE_HEADER;
    let mut channels = Vec::new();
    let mut mda = 0;
    for k in 0..frames {
        let size = b.u32(at)? as usize;
        let end = at
            .checked_add(size)
            .filter(|&e| e <= bytes.len() && size >= FRAME_HEADER)
            .ok_or_else(|| {
                Malformed::at_offset(
                    at,
                    format!(
                        "frame {k}: size {size} does not fit the file ({} bytes)",
                        bytes.len()
                    ),
                )
            })?;
        let kind = b.u16(at + 4)?;
        let frame = Bytes::le(&bytes[..end]);
        match kind {
            FRAME_SCANNED => channels.push(scanned(frame, at, k)?),
            FRAME_MDA => mda += 1,
            _ => {}
        }
        at = end;
    }
    if channels.is_empty() && mda > 0 {
        return Err(Malformed::at_offset(
            FILE_HEADER,
            format!(
                "the file holds {mda} MDA frame(s) and no scanned image; MDA frames are not read"
            ),
        ));
    }
    Ok(channels)
}

/// One scanned frame starting at `at`; `b` ends where the frame ends.
fn scanned(b: Bytes<'_>, at: usize, k: usize) -> Result<Channel, Malformed> {
    let var_size = b.u16(at + 20)? as usize;
    if var_size < AXIS_SCALES {
        return Err(Malformed::at_offset(
            at + 20,
            format!("frame {k}: {var_size} bytes of variables cannot hold the axis scales"),
        ));
    }
    let vars = at + FRAME_HEADER;
    let (x, y, z) = (
        axis(b, vars, "x")?,
        axis(b, vars + 10, "y")?,
        axis(b, vars + 20, "z")?,
    );
    let mode = vars + var_size;
    let nx = b.u16(mode + 2)? as usize;
    let ny = b.u16(mode + 4)? as usize;
    let dots = b.u16(mode + 6)? as usize;
    if nx == 0 || ny == 0 {
        return Err(Malformed::at_offset(
            mode + 2,
            format!("frame {k}: image grid {nx} × {ny}"),
        ));
    }
    let mut image = mode + 8;
    if dots > 0 {
        image += 14 + 16 * dots;
    }
    let n = nx * ny;
    let raw = Num::I16.read_all(b, image, n, &format!("frame {k} image"))?;
    let mut data = vec![0.0; n];
    // Stored bottom line first: row j of the file is row ny - 1 - j of the image.
    for (j, line) in raw.chunks_exact(nx).enumerate() {
        for (o, v) in data[(ny - 1 - j) * nx..(ny - j) * nx].iter_mut().zip(line) {
            *o = z.offset + z.step * v;
        }
    }
    let title_at = image + 2 * n;
    let name = b
        .u32(title_at)
        .ok()
        .map(|len| len as usize)
        .filter(|&len| len > 0)
        .and_then(|len| b.slice(title_at + 4, len, "title").ok())
        .map(cp1251)
        .map(|t| t.trim_end_matches('\0').trim().to_string())
        .filter(|t| !t.is_empty())
        .unwrap_or_else(|| format!("Frame {}", k + 1));
    if x.unit != y.unit {
        return Err(Malformed::at_offset(
            vars + 18,
            format!(
                "frame {k}: x unit `{}` differs from y unit `{}`",
                x.unit, y.unit
            ),
        ));
    }
    Ok(Channel {
        name,
        unit: z.unit.to_string(),
        nx,
        ny,
        size_x: nx as f64 * x.step.abs(),
        size_y: ny as f64 * y.step.abs(),
        xy_unit: x.unit.to_string(),
        data,
    })
}

/// Windows-1251 text: ASCII as is, Cyrillic letters (0xC0–0xFF) mapped, anything else `?`.
fn cp1251(s: &[u8]) -> String {
    s.iter()
        .map(|&c| match c {
            0..=0x7f => c as char,
            0xc0..=0xff => char::from_u32(0x410 + (c as u32 - 0xc0)).unwrap_or('?'),
            0xa8 => '\u{401}',
            0xb8 => '\u{451}',
            _ => '?',
        })
        .collect()
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// One frame's bytes: a 3 × 2 height image in nm (x step 0.5 µm, y step 0.25 µm, z
    /// offset 10 nm, step 0.5 nm), titled `Height`, with `dots` dots. `file()` is the same
    /// bytes as `tests/peer/built/built.mdt`, which `tests/peer/surfacetopography_check.py`
    /// builds with its own code and the live peer test (tests/it/afm.rs) has
    /// SurfaceTopography 1.27.1 read; that reader (`MDTReader`,
    /// which names the channel `Height` from the ADC index 0 rather than the title) reads it
    /// as 3 × 2, 1.5 × 0.5 µm, heights [[0.06, −0.04, 0.0135], [0.01, 0.011, 0.008]] µm (rows
    /// of x, top line first): the nm values asserted below.
    fn frame(kind: u16, title: &str, dots: u16) -> Vec<u8> {
        let var_size: u16 = 77;
        let mut vars = Vec::new();
        for (off, step, unit) in [(0f32, 0.5f32, -2i16), (0.0, 0.25, -2), (10.0, 0.5, -1)] {
            vars.extend_from_slice(&off.to_le_bytes());
            vars.extend_from_slice(&step.to_le_bytes());
            vars.extend_from_slice(&unit.to_le_bytes());
        }
        vars.resize(var_size as usize, 0);
        let mut body = vars;
        for v in [0u16, 3, 2, dots] {
            body.extend_from_slice(&v.to_le_bytes());
        }
        if dots > 0 {
            body.extend(std::iter::repeat_n(0xaa, 14 + 16 * dots as usize));
        }
        // File rows, bottom line first.
        for v in [0i16, 2, -4, 100, -100, 7] {
            body.extend_from_slice(&v.to_le_bytes());
        }
        body.extend_from_slice(&(title.len() as u32).to_le_bytes());
        body.extend_from_slice(title.as_bytes());
        let mut f = Vec::new();
        f.extend_from_slice(&((FRAME_HEADER + body.len()) as u32).to_le_bytes());
        f.extend_from_slice(&kind.to_le_bytes());
        f.extend_from_slice(&[0, 1]);
        for v in [2024u16, 1, 2, 3, 4, 5] {
            f.extend_from_slice(&v.to_le_bytes());
        }
        f.extend_from_slice(&var_size.to_le_bytes());
        f.extend(body);
        f
    }

    fn container(frames: &[Vec<u8>]) -> Vec<u8> {
        let body: Vec<u8> = frames.concat();
        let mut f = vec![0u8; FILE_HEADER];
        f[..4].copy_from_slice(&MAGIC);
        f[4..8].copy_from_slice(&(body.len() as u32).to_le_bytes());
        f[12..14].copy_from_slice(&(frames.len() as u16 - 1).to_le_bytes());
        f.extend(body);
        f
    }

    pub(crate) fn file() -> Vec<u8> {
        // A text frame (type 3) before the image must be stepped over.
        let mut text = frame(3, "", 0);
        text.truncate(FRAME_HEADER + 4);
        text[..4].copy_from_slice(&((FRAME_HEADER + 4) as u32).to_le_bytes());
        text[20..22].copy_from_slice(&0u16.to_le_bytes());
        container(&[text, frame(FRAME_SCANNED, "Height", 1)])
    }

    #[test]
    fn the_builder_writes_the_peer_checked_bytes() {
        assert_eq!(
            file(),
            include_bytes!("../../tests/peer/built/built.mdt").to_vec()
        );
    }

    #[test]
    fn reads_a_scanned_frame_after_a_text_frame() {
        let f = file();
        assert!(detect(&f));
        let c = parse(&f).unwrap().remove(0);
        assert_eq!(
            (c.name.as_str(), c.unit.as_str(), c.xy_unit.as_str()),
            ("Height", "nm", "\u{b5}m")
        );
        assert_eq!((c.nx, c.ny, c.size_x, c.size_y), (3, 2, 1.5, 0.5));
        // The file's second row (100, -100, 7) is the top line: 10 + 0.5 · count.
        assert_eq!(c.data, vec![60.0, -40.0, 13.5, 10.0, 11.0, 8.0]);
    }

    #[test]
    fn an_untitled_frame_is_named_by_its_number() {
        let c = parse(&container(&[frame(FRAME_SCANNED, "", 0)]))
            .unwrap()
            .remove(0);
        assert_eq!(c.name, "Frame 1");
        assert_eq!(c.at(0, 1), 10.0);
    }

    #[test]
    fn a_file_of_mda_frames_only_is_refused_by_name() {
        let e = parse(&container(&[frame(FRAME_MDA, "", 0)])).unwrap_err();
        assert!(e.what.contains("MDA frames are not read"), "{}", e.what);
    }

    #[test]
    fn a_wrong_declared_size_is_located() {
        let mut f = file();
        f.push(0);
        let e = parse(&f).unwrap_err();
        assert_eq!(e.at, crate::afm::Location::Offset(4));
    }

    #[test]
    fn fuzzed_files_never_panic() {
        crate::afm::bin::fuzz(&file(), parse, true);
    }
}
