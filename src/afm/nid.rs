//! Nanosurf NID (`.nid`) and easyScan EZD (`.ezd`, the older easyScan 1/2 files of the same
//! layout): an INI-style Latin-1 header, the marker `#!`, then the images as
//! raw integers in the order the `[DataSet]` section lists them (group by group, channel by
//! channel). Each image's section `[DataSet-G:C]` gives `Points`, `Lines`, the lateral ranges
//! `Dim0Range`/`Dim1Range` with units, and the value scaling `Dim2Min`, `Dim2Range`,
//! `Dim2Unit` over the full integer range of `SaveBits`: value = min + range · u / 2^bits with
//! `u` the count shifted to be unsigned. Lines are stored bottom first.
//!
//! EZD files differ in details Gwyddion's `ezdfile` module handles too: header lines starting
//! with `--` are comments, 8-bit images occur, and a group may have no `Gr{g}-Name`, in which
//! case the image's own `Frame` key (`Scan forward`, `Scan backward`) names it. Content cannot
//! tell EZD from NID (both start `[DataSet]`), so both are one format here.

use super::bin::{Bytes, Num};
use super::error::Malformed;
use super::scan::Channel;
use std::collections::HashMap;

/// Whether `bytes` start like a NID header.
pub fn detect(bytes: &[u8]) -> bool {
    let head = &bytes[..bytes.len().min(64)];
    let head = head.strip_prefix(b"\xef\xbb\xbf").unwrap_or(head);
    head.starts_with(b"[DataSet]")
}

/// `key → (line, value)` of one section.
type Entries = HashMap<String, (usize, String)>;

struct Ini {
    sections: HashMap<String, (usize, Entries)>,
}

impl Ini {
    fn parse(text: &str) -> Result<Ini, Malformed> {
        let mut sections: HashMap<String, (usize, Entries)> = HashMap::new();
        let mut current: Option<String> = None;
        for (k, raw) in text.lines().enumerate() {
            let line = raw.trim();
            if line.is_empty() || line.starts_with("--") {
                continue;
            }
            if let Some(name) = line.strip_prefix('[').and_then(|l| l.strip_suffix(']')) {
                sections
                    .entry(name.to_string())
                    .or_insert((k + 1, HashMap::new()));
                current = Some(name.to_string());
                continue;
            }
            let (Some(sec), Some((key, value))) = (&current, line.split_once('=')) else {
                return Err(Malformed::at_line(
                    k + 1,
                    format!("expected `[Section]` or `Key=Value`, found `{line}`"),
                ));
            };
            if let Some((_, map)) = sections.get_mut(sec) {
                map.insert(key.trim().to_string(), (k + 1, value.trim().to_string()));
            }
        }
        Ok(Ini { sections })
    }

    fn get(&self, sec: &str, key: &str) -> Result<&(usize, String), Malformed> {
        let (_, map) = self
            .sections
            .get(sec)
            .ok_or_else(|| Malformed::field(sec, "section missing"))?;
        map.get(key)
            .ok_or_else(|| Malformed::field(&format!("[{sec}] {key}"), "missing"))
    }

    fn str(&self, sec: &str, key: &str) -> Result<&str, Malformed> {
        Ok(self.get(sec, key)?.1.as_str())
    }

    fn num<T: std::str::FromStr>(&self, sec: &str, key: &str) -> Result<T, Malformed> {
        let (line, v) = self.get(sec, key)?;
        v.parse()
            .map_err(|_| Malformed::at_line(*line, format!("[{sec}] {key}: `{v}` is not a number")))
    }
}

/// The INI header before the `#!` data marker, and the marker's offset.
fn header(bytes: &[u8]) -> Result<(Ini, usize), Malformed> {
    let marker = bytes.windows(2).position(|w| w == b"#!").ok_or_else(|| {
        Malformed::at_offset(
            bytes.len(),
            "no `#!` marker: the header is truncated or the data missing",
        )
    })?;
    let text: String = bytes[..marker].iter().map(|&b| b as char).collect();
    // The header is Latin-1 except that units are UTF-8 (`Âµm`): re-decode when it is valid UTF-8.
    let text = std::str::from_utf8(&bytes[..marker])
        .map(str::to_string)
        .unwrap_or(text);
    Ok((Ini::parse(text.trim_start_matches('\u{feff}'))?, marker))
}

/// The scan rotation in degrees: `Rotation` of `[DataSet\DataSetInfos\Scan]` (or of the
/// display copy `[DataSet-Info]`), which Nanosurf writes with its unit, `Rotation=0 °`
/// (nid-1.nid in tests/data/afm); `None` without it (easyScan EZD files).
pub fn scan_angle_deg(bytes: &[u8]) -> Result<Option<f64>, Malformed> {
    let (ini, _) = header(bytes)?;
    let Some((sec, (line, value))) = ["DataSet\\DataSetInfos\\Scan", "DataSet-Info"]
        .iter()
        .find_map(|sec| ini.get(sec, "Rotation").ok().map(|e| (sec, e)))
    else {
        return Ok(None);
    };
    let number = value
        .trim()
        .strip_suffix('\u{b0}')
        .or_else(|| value.trim().strip_suffix("deg"))
        .unwrap_or(value)
        .trim();
    number
        .parse::<f64>()
        .ok()
        .filter(|v| v.is_finite())
        .map(Some)
        .ok_or_else(|| {
            Malformed::at_line(
                *line,
                format!("[{sec}] Rotation: `{value}` is not an angle in degrees"),
            )
        })
}

/// Parses every image of a NID file.
pub fn parse(bytes: &[u8]) -> Result<Vec<Channel>, Malformed> {
    let (ini, marker) = header(bytes)?;
    let groups: usize = ini.num("DataSet", "GroupCount")?;
    let mut offset = marker + 2;
    let b = Bytes::le(bytes);
    let mut channels = Vec::new();
    for g in 0..groups.min(1024) {
        let group_name = ini
            .str("DataSet", &format!("Gr{g}-Name"))
            .unwrap_or("")
            .to_string();
        let count: usize = ini.num("DataSet", &format!("Gr{g}-Count"))?;
        for c in 0..count.min(1024) {
            let Ok(sec) = ini.str("DataSet", &format!("Gr{g}-Ch{c}")) else {
                continue;
            };
            let sec = sec.to_string();
            let nx: usize = ini.num(&sec, "Points")?;
            let ny: usize = ini.num(&sec, "Lines")?;
            let bits: usize = ini.num(&sec, "SaveBits")?;
            let signed = ini.str(&sec, "SaveSign").unwrap_or("Signed") == "Signed";
            let be = match ini.str(&sec, "SaveOrder").unwrap_or("Intel") {
                "Intel" => false,
                "Motorola" => true,
                other => {
                    return Err(Malformed::field(
                        &format!("[{sec}] SaveOrder"),
                        format!("unknown byte order `{other}`"),
                    ));
                }
            };
            let num = match (bits, signed) {
                (8, true) => Num::I8,
                (8, false) => Num::U8,
                (16, true) => Num::I16,
                (16, false) => Num::U16,
                (32, true) => Num::I32,
                (32, false) => Num::U32,
                _ => {
                    return Err(Malformed::field(
                        &format!("[{sec}] SaveBits"),
                        format!("{bits} bits is not 8, 16 or 32"),
                    ));
                }
            };
            if nx == 0 || ny == 0 {
                return Err(Malformed::field(&sec, format!("empty image {nx} × {ny}")));
            }
            let n = nx
                .checked_mul(ny)
                .ok_or_else(|| Malformed::field(&sec, "image size overflows"))?;
            let raw = num.read_all(
                Bytes {
                    big_endian: be,
                    ..b
                },
                offset,
                n,
                &format!("image {sec}"),
            )?;
            offset += n * num.size();
            let zmin: f64 = ini.num(&sec, "Dim2Min")?;
            let zrange: f64 = ini.num(&sec, "Dim2Range")?;
            let shift = if signed {
                2f64.powi(bits as i32 - 1)
            } else {
                0.0
            };
            let scale = zrange / 2f64.powi(bits as i32);
            let mut data = vec![0.0; n];
            for (row, line) in raw.chunks_exact(nx).enumerate() {
                for (o, v) in data[(ny - 1 - row) * nx..(ny - row) * nx]
                    .iter_mut()
                    .zip(line)
                {
                    *o = zmin + (v + shift) * scale;
                }
            }
            let dim2 = ini.str(&sec, "Dim2Name").unwrap_or("").to_string();
            // EZD: no group name, the image's `Frame` says which scan it is.
            let frame = match group_name.as_str() {
                "" => ini.str(&sec, "Frame").unwrap_or(""),
                g => g,
            };
            channels.push(Channel {
                name: if frame.is_empty() {
                    dim2
                } else {
                    format!("{frame} ({dim2})")
                },
                unit: ini.str(&sec, "Dim2Unit").unwrap_or("").to_string(),
                nx,
                ny,
                size_x: ini.num(&sec, "Dim0Range")?,
                size_y: ini.num(&sec, "Dim1Range")?,
                xy_unit: ini.str(&sec, "Dim0Unit").unwrap_or("").to_string(),
                data,
            });
        }
    }
    Ok(channels)
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    fn file(extra: usize) -> Vec<u8> {
        file_with_info(extra, "")
    }

    /// [`file`] with `info` (whole sections) after `[DataSet]`.
    fn file_with_info(extra: usize, info: &str) -> Vec<u8> {
        let mut h = String::from(
            "[DataSet]\r\nVersion=2\r\nGroupCount=1\r\nGr0-Name=Scan forward\r\nGr0-Count=2\r\nGr0-Ch1=DataSet-0:1\r\n\r\n",
        );
        h += info;
        h += "[DataSet-0:1]\r\nPoints=2\r\nLines=2\r\nDim0Range=4e-06\r\nDim0Unit=m\r\nDim1Range=2e-06\r\nDim2Name=Z-Axis\r\nDim2Unit=m\r\n\
              Dim2Min=-1e-06\r\nDim2Range=2e-06\r\nSaveBits=16\r\nSaveSign=Signed\r\nSaveOrder=Intel\r\n\r\n#!";
        let mut b = h.into_bytes();
        for v in [i16::MIN, 0, 16384, i16::MAX] {
            b.extend_from_slice(&v.to_le_bytes());
        }
        b.extend(std::iter::repeat_n(0, extra));
        b
    }

    /// A NID file as Nanosurf writes one forward height image: `rows` (the scan lines, heights
    /// in um, top line first) over `size_um` × (rows · spacing), 16-bit counts stored bottom
    /// line first, and the scan info `Rotation=DEG °` when `rotation_deg` is given.
    pub(crate) fn image(rows: &[Vec<f64>], size_um: f64, rotation_deg: Option<f64>) -> Vec<u8> {
        let (nx, ny) = (rows[0].len(), rows.len());
        let all = rows.iter().flatten();
        let lo = all.clone().copied().fold(f64::INFINITY, f64::min);
        let hi = all.copied().fold(f64::NEG_INFINITY, f64::max);
        let range = (hi - lo).max(1e-12) * 65536.0 / 65535.0;
        let info = rotation_deg.map_or(String::new(), |r| {
            format!(
                "[DataSet\\DataSetInfos\\Scan]\r\nSubSectionCount=0\r\nRotation={r} \u{b0}\r\n\r\n"
            )
        });
        let h = format!(
            "[DataSet]\r\nVersion=2\r\nGroupCount=1\r\nGr0-Name=Scan forward\r\nGr0-Count=1\r\nGr0-Ch0=DataSet-0:0\r\n\r\n\
             {info}[DataSet-0:0]\r\nPoints={nx}\r\nLines={ny}\r\nDim0Range={}\r\nDim0Unit=m\r\nDim1Range={}\r\n\
             Dim2Name=Z-Axis\r\nDim2Unit=m\r\nDim2Min={}\r\nDim2Range={}\r\nSaveBits=16\r\nSaveSign=Signed\r\n\
             SaveOrder=Intel\r\n\r\n#!",
            size_um * 1e-6,
            size_um * ny as f64 / nx as f64 * 1e-6,
            lo * 1e-6,
            range * 1e-6,
        );
        let mut b = h.into_bytes();
        for row in rows.iter().rev() {
            for v in row {
                let count = ((v - lo) / range * 65536.0 - 32768.0).round();
                b.extend_from_slice(&(count.clamp(-32768.0, 32767.0) as i16).to_le_bytes());
            }
        }
        b
    }

    /// `Rotation` of the scan info, with the degree sign as Nanosurf writes it (UTF-8, as in
    /// nid-1.nid) or without it; the scan section wins over the display copy; no section,
    /// no angle; a value that is not a number is refused with its line.
    #[test]
    fn rotation_is_the_scan_angle() {
        let scan =
            "[DataSet\\DataSetInfos\\Scan]\r\nSubSectionCount=0\r\nRotation=30 \u{b0}\r\n\r\n";
        let b = file_with_info(0, scan);
        assert_eq!(scan_angle_deg(&b).unwrap(), Some(30.0));
        assert_eq!(parse(&b).unwrap(), parse(&file(0)).unwrap());
        let both = format!("[DataSet-Info]\r\nRotation=-15\r\n\r\n{scan}");
        assert_eq!(
            scan_angle_deg(&file_with_info(0, &both)).unwrap(),
            Some(30.0)
        );
        let info = "[DataSet-Info]\r\nRotation=-15\r\n\r\n";
        assert_eq!(
            scan_angle_deg(&file_with_info(0, info)).unwrap(),
            Some(-15.0)
        );
        assert_eq!(scan_angle_deg(&file(0)).unwrap(), None);
        assert_eq!(scan_angle_deg(&ezd()).unwrap(), None);
        let bad = "[DataSet-Info]\r\nRotation=thirty \u{b0}\r\n\r\n";
        let e = scan_angle_deg(&file_with_info(0, bad)).unwrap_err();
        let e = format!("{}: {}", e.at, e.what);
        assert!(e.contains("Rotation") && e.contains("line 9"), "{e}");
    }

    #[test]
    fn scales_counts_over_the_full_range_and_flips_rows() {
        let c = parse(&file(0)).unwrap().remove(0);
        assert_eq!(c.name, "Scan forward (Z-Axis)");
        assert_eq!((c.nx, c.ny, c.size_x, c.size_y), (2, 2, 4e-6, 2e-6));
        // Stored row 0 (MIN, 0) is y = 1: -1e-6 + 2e-6·(0 or 2^15)/2^16.
        let want = [
            -1e-6 + 2e-6 * 0.75,
            -1e-6 + 2e-6 * (65535.0 / 65536.0),
            -1e-6,
            0.0,
        ];
        for (a, b) in c.data.iter().zip(want) {
            assert!((a - b).abs() < 1e-18, "{a} vs {b}");
        }
    }

    /// An easyScan EZD header: no group name (the image's `Frame` names it), 8-bit unsigned
    /// counts, a prefixed unit; the same bytes as `tests/peer/built/built.ezd`, which
    /// `tests/peer/surfacetopography_check.py` builds with its own code and the live peer test
    /// (tests/it/afm.rs) has SurfaceTopography 1.27.1 (`EZDReader`) read: `Scan forward
    /// (Topography)`, 6 × 4 µm (it says 6000 × 4000 nm), heights [[0, 127, −64], [−128, −127,
    /// −126]] nm (rows of x), the values asserted below.
    pub(crate) fn ezd() -> Vec<u8> {
        ezd_with("", "")
    }

    /// [`ezd`] with `comment` after the image's section name and `before_data` before `#!`.
    fn ezd_with(comment: &str, before_data: &str) -> Vec<u8> {
        let h = format!(
            "[DataSet]\r\nVersion=1\r\nGroupCount=1\r\nGr0-Count=1\r\nGr0-Ch0=DataSet-0:0\r\n\r\n\
             [DataSet-Info]\r\nDate=02-01-2024\r\nTime=10:00:00\r\n\r\n[DataSet-0:0]\r\n{comment}Frame=Scan forward\r\nPoints=3\r\nLines=2\r\n\
             Dim0Range=6\r\nDim0Unit=um\r\nDim1Range=4\r\nDim1Unit=um\r\nDim2Name=Topography\r\n\
             Dim2Unit=nm\r\nDim2Min=-128\r\nDim2Range=256\r\nSaveMode=Binary\r\nSaveBits=8\r\n\
             SaveSign=Unsigned\r\nSaveOrder=Intel\r\n{before_data}#!"
        );
        let mut b = h.into_bytes();
        b.extend_from_slice(&[0, 1, 2, 128, 255, 64]);
        b
    }

    #[test]
    fn the_ezd_builder_writes_the_peer_checked_bytes() {
        assert_eq!(
            ezd(),
            include_bytes!("../../tests/peer/built/built.ezd").to_vec()
        );
    }

    #[test]
    fn reads_an_easyscan_ezd_with_8_bit_counts() {
        let c = parse(&ezd()).unwrap().remove(0);
        assert_eq!(
            (c.name.as_str(), c.unit.as_str(), c.nx, c.ny, c.size_x),
            ("Scan forward (Topography)", "nm", 3, 2, 6.0)
        );
        // -128 + 256 · u / 256, the file's first row is the bottom line.
        assert_eq!(c.data, vec![0.0, 127.0, -64.0, -128.0, -127.0, -126.0]);
    }

    /// easyScan writes `--` comment lines and may leave a blank line before `#!` (Gwyddion's
    /// `ezdfile` skips both); SurfaceTopography 1.27.1 refuses such a file, so this variant is
    /// checked against the plain one: the same channel.
    #[test]
    fn comment_lines_and_a_blank_line_before_the_data_change_nothing() {
        let plain = parse(&ezd()).unwrap();
        let commented = parse(&ezd_with("-- easyScan 2 export\r\n", "\r\n")).unwrap();
        assert_eq!(commented, plain);
    }

    #[test]
    fn fuzzed_ezd_files_never_panic() {
        crate::afm::bin::fuzz(&ezd(), parse, true);
    }

    #[test]
    fn truncated_data_names_the_image() {
        let mut f = file(0);
        f.pop();
        let e = parse(&f).unwrap_err();
        assert!(e.what.contains("image DataSet-0:1"), "{}", e.what);
    }

    #[test]
    fn fuzzed_files_never_panic() {
        crate::afm::bin::fuzz(&file(0), parse, true);
    }
}
