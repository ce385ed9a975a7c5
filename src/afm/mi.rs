//! Molecular Imaging / Agilent / Keysight PicoView images (`.mi`): a text header of lines with
//! a 14-character key field and the value after it (`fileType      Image`, `xPixels`,
//! `yPixels`, `xLength`/`yLength` in metres, `scanUp`), then one block per channel starting at
//! `bufferLabel` (`bufferRange`, `bufferUnit`, `direction`), then the line `data          BINARY`
//! (i16) or `BINARY_32` (i32), after which the channels follow one another, little-endian, x
//! fastest. A value is `count / 2^(bits − 1) · bufferRange` in `bufferUnit`. With
//! `scanUp TRUE` the first stored line is the bottom one, so rows are flipped (as Gwyddion and
//! SurfaceTopography do). Text data (`data ASCII`/`TEXT`) and spectroscopy files are refused by
//! name.

use super::bin::{Bytes, Num};
use super::error::Malformed;
use super::scan::Channel;
use super::units;

/// Whether `bytes` start like a PicoView image file.
pub fn detect(bytes: &[u8]) -> bool {
    bytes.starts_with(b"fileType      Image")
}

struct Buffer {
    label: String,
    range: f64,
    unit: String,
}

/// Parses every channel of an image file.
pub fn parse(bytes: &[u8]) -> Result<Vec<Channel>, Malformed> {
    if !bytes.starts_with(b"fileType") {
        return Err(Malformed::at_offset(0, "no `fileType` line"));
    }
    let mut global: Vec<(String, String, usize)> = Vec::new();
    let mut buffers: Vec<(Buffer, usize)> = Vec::new();
    let mut pos = 0;
    let mut data_start = None;
    let mut line_no = 0;
    while pos < bytes.len() {
        line_no += 1;
        let end = bytes[pos..]
            .iter()
            .position(|&b| b == b'\n')
            .map_or(bytes.len(), |p| pos + p);
        let raw = &bytes[pos..end];
        let raw = raw.strip_suffix(b"\r").unwrap_or(raw);
        let latin1 = |b: &[u8]| {
            b.iter()
                .map(|&c| c as char)
                .collect::<String>()
                .trim()
                .to_string()
        };
        let next = (end + 1).min(bytes.len());
        // The key field is 14 bytes wide; long keys run straight into their value.
        let (key, value) = if raw.len() > 14 {
            (latin1(&raw[..14]), latin1(&raw[14..]))
        } else {
            (latin1(raw), String::new())
        };
        if key == "data" {
            match value.as_str() {
                "BINARY" => data_start = Some((next, Num::I16)),
                "BINARY_32" => data_start = Some((next, Num::I32)),
                other => {
                    return Err(Malformed::at_line(
                        line_no,
                        format!("data type `{other}`; only BINARY and BINARY_32 are read"),
                    ));
                }
            }
            break;
        }
        if key == "fileType" && value != "Image" {
            return Err(Malformed::at_line(
                line_no,
                format!("file type `{value}`; only images are read"),
            ));
        }
        if key == "bufferLabel" {
            buffers.push((
                Buffer {
                    label: value.clone(),
                    range: f64::NAN,
                    unit: String::new(),
                },
                line_no,
            ));
        } else if let Some((b, _)) = buffers.last_mut() {
            match key.as_str() {
                "bufferRange" => {
                    b.range = value.parse().map_err(|_| {
                        Malformed::at_line(
                            line_no,
                            format!("bufferRange `{value}` is not a number"),
                        )
                    })?;
                }
                "bufferUnit" => b.unit = value.clone(),
                _ => {}
            }
        } else {
            global.push((key, value, line_no));
        }
        pos = next;
    }
    let Some((start, num)) = data_start else {
        return Err(Malformed::at_offset(
            bytes.len(),
            "no `data BINARY` line: the header is truncated",
        ));
    };
    let get = |key: &str| {
        global
            .iter()
            .find(|(k, _, _)| k == key)
            .map(|(_, v, l)| (v.as_str(), *l))
            .ok_or_else(|| Malformed::field(key, "missing in the header"))
    };
    let count = |key: &str| -> Result<usize, Malformed> {
        let (v, l) = get(key)?;
        v.parse::<usize>().ok().filter(|&n| n > 0).ok_or_else(|| {
            Malformed::at_line(l, format!("`{key}` `{v}` is not a positive integer"))
        })
    };
    let length = |key: &str| -> Result<f64, Malformed> {
        let (v, l) = get(key)?;
        v.parse::<f64>()
            .ok()
            .filter(|x| x.is_finite() && *x > 0.0)
            .ok_or_else(|| Malformed::at_line(l, format!("`{key}` `{v}` is not a positive length")))
    };
    let (nx, ny) = (count("xPixels")?, count("yPixels")?);
    let (size_x, size_y) = (length("xLength")?, length("yLength")?);
    let flip = get("scanUp").is_ok_and(|(v, _)| v.eq_ignore_ascii_case("TRUE"));
    if buffers.is_empty() {
        return Err(Malformed::field(
            "bufferLabel",
            "the header lists no channel",
        ));
    }
    let n = nx
        .checked_mul(ny)
        .ok_or_else(|| Malformed::field("yPixels", "grid is too large"))?;
    let per_channel = n
        .checked_mul(num.size())
        .ok_or_else(|| Malformed::field("yPixels", "grid is too large"))?;
    let full = if num == Num::I16 {
        32768.0
    } else {
        2147483648.0
    };
    let mut channels = Vec::with_capacity(buffers.len());
    for (k, (b, line)) in buffers.into_iter().enumerate() {
        if !b.range.is_finite() {
            return Err(Malformed::at_line(
                line,
                format!("channel `{}` has no usable bufferRange", b.label),
            ));
        }
        let offset = per_channel
            .checked_mul(k)
            .and_then(|o| o.checked_add(start))
            .ok_or_else(|| Malformed::field("bufferLabel", "too many channels"))?;
        let raw = num.read_all(
            Bytes::le(bytes),
            offset,
            n,
            &format!("channel `{}`", b.label),
        )?;
        let q = b.range / full;
        let mut data = vec![0.0; n];
        for (row, line) in raw.chunks_exact(nx).enumerate() {
            let j = if flip { ny - 1 - row } else { row };
            for (o, v) in data[j * nx..(j + 1) * nx].iter_mut().zip(line) {
                *o = v * q;
            }
        }
        channels.push(Channel {
            name: b.label,
            unit: units::canonical(&b.unit),
            nx,
            ny,
            size_x,
            size_y,
            xy_unit: "m".into(),
            data,
        });
    }
    Ok(channels)
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    fn line(key: &str, value: &str) -> String {
        format!("{key:<14}{value}\n")
    }

    /// Two 2 × 2 channels: topography in µm and a deflection in volts, scanned upwards.
    pub(crate) fn file() -> Vec<u8> {
        let mut h = line("fileType", "Image");
        for (k, v) in [
            ("xPixels", "2"),
            ("yPixels", "2"),
            ("xLength", "4.0e-006"),
            ("yLength", "2.0e-006"),
            ("scanUp", "TRUE"),
            ("bufferLabel", "Topography"),
            ("bufferRange", "3.2768e+000"),
            ("bufferUnit", "um"),
            ("bufferLabel", "Deflection"),
            ("bufferRange", "1.0e+001"),
            ("bufferUnit", "V"),
            ("data", "BINARY"),
        ] {
            h += &line(k, v);
        }
        let mut b = h.into_bytes();
        for v in [1i16, 2, 3, 4, 16384, 0, 0, -32768] {
            b.extend_from_slice(&v.to_le_bytes());
        }
        b
    }

    #[test]
    fn channels_scale_by_their_range_and_flip_upward_scans() {
        let ch = parse(&file()).unwrap();
        assert_eq!(ch.len(), 2);
        let t = &ch[0];
        assert_eq!(
            (t.name.as_str(), t.unit.as_str()),
            ("Topography", "\u{b5}m")
        );
        assert_eq!((t.size_x, t.size_y, t.xy_unit.as_str()), (4e-6, 2e-6, "m"));
        // 3.2768 µm over 32768 counts: 1e-4 µm per count; stored rows (1, 2), (3, 4), bottom first.
        let want = [3e-4, 4e-4, 1e-4, 2e-4];
        for (a, b) in t.data.iter().zip(want) {
            assert!((a - b).abs() < 1e-15, "{a} vs {b}");
        }
        assert_eq!(ch[1].data, vec![0.0, -10.0, 5.0, 0.0]);
    }

    #[test]
    fn a_missing_channel_block_is_located() {
        let mut f = file();
        f.truncate(f.len() - 1);
        let e = parse(&f).unwrap_err();
        assert!(e.what.contains("channel `Deflection`"), "{}", e.what);
    }

    #[test]
    fn fuzzed_files_never_panic() {
        crate::afm::bin::fuzz(&file(), parse, true);
    }
}
