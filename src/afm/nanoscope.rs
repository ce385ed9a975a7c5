//! Bruker / Digital Instruments NanoScope (`.spm`, `.000`–`.999`, `.di`): a Latin-1 text header
//! of `\Key: value` lines in sections (`\*File list`, `\*Ciao scan list`, one
//! `\*Ciao image list` per channel, `\*File list end`), then the images as little-endian
//! integers (2 or 4 bytes) at each image's `Data offset`.
//!
//! Scaling (as Gwyddion and SurfaceTopography do it): the image's
//! `@2:Z scale: V [Sens. NAME] (soft V/LSB) HARD UNIT` gives `HARD / 2^(8·bytes)` per count,
//! times the sensitivity `@Sens. NAME: V VALUE NUM/DEN` (e.g. nm/V), so a height in nm is
//! `count · HARD / 2^(8·bytes) · VALUE`. The `Z offset` is not added (it is a display offset).
//! Lines are stored bottom first: row 0 of the file is the last line (largest y).
//!
//! Variants (versions 4.x to 9.x): keys are matched case-insensitively (`Scan size` in 5.x,
//! `Scan Size` later); an image inherits any key it lacks (`Scan Size`, `Samps/line`,
//! `Aspect Ratio`, `Bytes/pixel`, `Z scale`) from the scan list, then the scanner and file
//! lists, as NanoScope itself does. Sensitivities `@Sens. NAME` are looked up in any list.
//! Image lists are `Ciao image list` (and `AFM image list`/`NCAFM image list` of NanoScope E),
//! scan lists `Ciao scan list` (`Afm list`, `NC Afm list`). A one-number `Scan Size` is the
//! fast-axis length; the slow axis follows from `Aspect Ratio` (`fast:slow`) or, without one,
//! from square pixels. The old-style `\Z scale: VALUE UNIT (HARD)` without the `@2:` form is
//! scaled as Gwyddion does (`VALUE · 65536 / HARD` per full range). `Z magnify` is a display
//! factor and is deliberately not applied (neither Gwyddion nor SurfaceTopography apply it).
//! When `Data length` disagrees with the image's own grid but fits the scan list's
//! `Samps/line` × `Lines` (seen in version 5.30 files), the scan list's grid is used.
//! From version 9.2 NanoScope stores every image as 4-byte integers, also those whose
//! `Bytes/pixel` says 2: when `Bytes/pixel` is 2 and `Data length` is 4 bytes per point, the
//! values are read as int32 and scaled by `HARD / 2^16` as `Bytes/pixel` says
//! (SurfaceTopography's `DI.py` does the same from version 9.2; see tests/data/afm/README.md
//! for the evidence in AFMReader's sample_0.spm).

use super::error::Malformed;
use super::scan::Channel;
use super::units;

/// Whether `bytes` start like a NanoScope header.
pub fn detect(bytes: &[u8]) -> bool {
    [
        &b"\\*File list"[..],
        b"\\*EC File list",
        b"?*File list",
        b"\\*Force file list",
    ]
    .iter()
    .any(|m| bytes.starts_with(m))
}

struct Entry {
    key: String,
    value: String,
    line: usize,
}

struct Section {
    name: String,
    entries: Vec<Entry>,
}

impl Section {
    /// The entry named `key`, compared case-insensitively (5.x writes `Scan size`, later
    /// versions `Scan Size`).
    fn get(&self, key: &str) -> Option<&Entry> {
        self.entries
            .iter()
            .find(|e| e.key.eq_ignore_ascii_case(key))
    }
    fn is(&self, names: &[&str]) -> bool {
        names.iter().any(|n| self.name.eq_ignore_ascii_case(n))
    }
}

const IMAGE_LISTS: [&str; 3] = ["Ciao image list", "AFM image list", "NCAFM image list"];
const SCAN_LISTS: [&str; 3] = ["Ciao scan list", "Afm list", "NC Afm list"];
const SCANNER_LISTS: [&str; 2] = ["Scanner list", "Microscope list"];

/// One image list with the lists it inherits from, nearest first.
struct Image<'a> {
    own: &'a Section,
    parents: Vec<&'a Section>,
}

impl<'a> Image<'a> {
    fn get(&self, key: &str) -> Option<&'a Entry> {
        self.own
            .get(key)
            .or_else(|| self.parents.iter().find_map(|p| p.get(key)))
    }
    fn get_any(&self, keys: &[&str]) -> Option<&'a Entry> {
        keys.iter().find_map(|k| self.get(k))
    }
    fn req(&self, key: &str) -> Result<&'a Entry, Malformed> {
        self.get(key).ok_or_else(|| {
            Malformed::field(
                key,
                format!(
                    "missing in section `{}` and in the lists it inherits from",
                    self.own.name
                ),
            )
        })
    }
    fn number(&self, key: &str) -> Result<f64, Malformed> {
        let e = self.req(key)?;
        first_number(&e.value).ok_or_else(|| {
            Malformed::at_line(e.line, format!("`{key}`: `{}` is not a number", e.value))
        })
    }
    fn count(&self, key: &str) -> Result<usize, Malformed> {
        let e = self.req(key)?;
        match first_number(&e.value) {
            Some(n) if n >= 1.0 && n.fract() == 0.0 && n < 1e15 => Ok(n as usize),
            _ => Err(Malformed::at_line(
                e.line,
                format!("`{key}`: `{}` is not a positive integer", e.value),
            )),
        }
    }
}

fn first_number(s: &str) -> Option<f64> {
    s.split_whitespace()
        .next()?
        .parse()
        .ok()
        .filter(|v: &f64| v.is_finite())
}

/// Latin-1 decoding, with Bruker's 0xBA as the degree sign.
fn latin1(bytes: &[u8]) -> String {
    bytes
        .iter()
        .map(|&b| if b == 0xba { '\u{b0}' } else { b as char })
        .collect()
}

fn parse_header(bytes: &[u8]) -> Result<(Vec<Section>, usize), Malformed> {
    let end_marker = b"\\*File list end";
    let end = bytes
        .windows(end_marker.len())
        .position(|w| w == end_marker)
        .ok_or_else(|| {
            Malformed::at_offset(
                bytes.len(),
                "no `\\*File list end`: the header is truncated",
            )
        })?;
    let text = latin1(&bytes[..end]);
    let mut sections: Vec<Section> = Vec::new();
    for (k, raw) in text.split('\n').enumerate() {
        let line = raw.trim_end_matches(['\r', '\u{1a}']);
        let Some(body) = line.strip_prefix('\\').or_else(|| line.strip_prefix('?')) else {
            if line.trim().is_empty() {
                continue;
            }
            return Err(Malformed::at_line(
                k + 1,
                format!("header line does not start with `\\`: `{line}`"),
            ));
        };
        if let Some(name) = body.strip_prefix('*') {
            sections.push(Section {
                name: name.trim().to_string(),
                entries: Vec::new(),
            });
            continue;
        }
        let (key, value) = match body.split_once(": ") {
            Some((k, v)) => (k, v),
            None => (body.trim_end_matches(':'), ""),
        };
        let Some(section) = sections.last_mut() else {
            return Err(Malformed::at_line(
                k + 1,
                "header entry before the first section",
            ));
        };
        section.entries.push(Entry {
            key: key.trim().to_string(),
            value: value.trim().to_string(),
            line: k + 1,
        });
    }
    Ok((sections, end))
}

/// `V [Sens. ZsensSens] (0.000375 V/LSB) 24.57563 V` → (`Some("ZsensSens")`, 24.57563, `V`).
fn parse_z_scale(value: &str) -> Option<(Option<String>, f64, String)> {
    let mut rest = value.trim();
    // The leading type letter (V, C, S).
    if rest.len() > 1 && rest.as_bytes()[1] == b' ' {
        rest = rest[2..].trim_start();
    }
    let mut sens = None;
    if let Some(r) = rest.strip_prefix('[') {
        let (name, r) = r.split_once(']')?;
        sens = Some(name.trim().trim_start_matches("Sens.").trim().to_string());
        rest = r.trim_start();
    }
    if let Some(r) = rest.strip_prefix('(') {
        // The soft-scale note may itself hold parentheses (`(0.0000000075 log(Arb)/LSB)` in
        // PeakForce files): skip to the bracket that balances the opening one.
        let mut depth = 1usize;
        let end = r.char_indices().find_map(|(i, ch)| {
            match ch {
                '(' => depth += 1,
                ')' => depth -= 1,
                _ => {}
            }
            (depth == 0).then_some(i)
        })?;
        rest = r[end + 1..].trim_start();
    }
    let mut parts = rest.split_whitespace();
    let hard: f64 = parts.next()?.parse().ok().filter(|v: &f64| v.is_finite())?;
    let unit = parts.collect::<Vec<_>>().join(" ");
    Some((sens, hard, unit))
}

const PREFIXES: [(&str, f64); 6] = [
    ("p", 1e-12),
    ("n", 1e-9),
    ("u", 1e-6),
    ("\u{b5}", 1e-6),
    ("m", 1e-3),
    ("k", 1e3),
];

/// Combines the hard value's unit with a sensitivity unit `NUM/DEN`: returns the factor to
/// apply and the resulting unit (`V` × `nm/V` → `nm`; `mV` × `nm/V` → 1e-3 `nm`).
fn combine_units(hard_unit: &str, sens_unit: &str) -> (f64, String) {
    let Some((num, den)) = sens_unit.split_once('/') else {
        return if sens_unit.is_empty() {
            (1.0, hard_unit.to_string())
        } else {
            (1.0, format!("{sens_unit}\u{b7}{hard_unit}"))
        };
    };
    if hard_unit == den {
        return (1.0, num.to_string());
    }
    for (p, f) in PREFIXES {
        if hard_unit.strip_prefix(p) == Some(den) {
            return (f, num.to_string());
        }
    }
    (1.0, format!("{num}\u{b7}{hard_unit}/{den}"))
}

/// The `@Sens. NAME` value and unit for a Z scale's soft scale, from any list.
fn sensitivity(
    sections: &[Section],
    name: &str,
    z_line: usize,
) -> Result<(f64, String), Malformed> {
    let key = format!("@Sens. {name}");
    let e = sections.iter().find_map(|s| s.get(&key)).ok_or_else(|| {
        Malformed::at_line(
            z_line,
            format!("Z scale refers to `Sens. {name}`, which the header lacks"),
        )
    })?;
    let mut parts = e.value.split_whitespace();
    // Drop the type letter if present.
    let first = parts.next().unwrap_or("");
    let number = if first.parse::<f64>().is_ok() {
        first
    } else {
        parts.next().unwrap_or("")
    };
    let v: f64 = number
        .parse()
        .ok()
        .filter(|v: &f64| v.is_finite())
        .ok_or_else(|| {
            Malformed::at_line(e.line, format!("sensitivity `{}` is not a number", e.value))
        })?;
    Ok((v, parts.collect::<Vec<_>>().join(" ")))
}

/// The name of an image from its `Image Data` value, `S [ZSensor] "Height Sensor"`: the
/// bracketed internal name, else (PeakForce files write `S [] "Peak Force Error"`) the quoted
/// title, else (4.x writes `Image Data: Height`) the bare value.
fn image_name(value: &str) -> Option<String> {
    let value = value.trim();
    let bracket = value
        .split_once('[')
        .and_then(|(_, r)| r.split_once(']'))
        .map(|(n, _)| n.trim());
    let quoted = value
        .split_once('"')
        .and_then(|(_, r)| r.rsplit_once('"'))
        .map(|(n, _)| n.trim());
    [bracket, quoted]
        .into_iter()
        .flatten()
        .find(|n| !n.is_empty())
        .or(Some(value).filter(|v| !v.contains(['[', '"'])))
        .filter(|n| !n.is_empty())
        .map(str::to_string)
}

/// Counts to physical values for one image: the factor per count and the unit.
fn z_scaling(
    img: &Image<'_>,
    sections: &[Section],
    bpp: usize,
    name: &str,
) -> Result<(f64, String), Malformed> {
    let full_range = 2f64.powi(8 * bpp as i32);
    if let Some(z) = img.get_any(&["@2:Z scale", "@Z scale"]) {
        let (sens_name, hard, hard_unit) = parse_z_scale(&z.value).ok_or_else(|| {
            Malformed::at_line(z.line, format!("cannot read the Z scale `{}`", z.value))
        })?;
        let (sens, sens_unit) = match &sens_name {
            None => (1.0, String::new()),
            Some(n) => sensitivity(sections, n, z.line)?,
        };
        let (prefix, unit) = combine_units(&hard_unit, &sens_unit);
        return Ok((hard / full_range * sens * prefix, unit));
    }
    // Old style (4.x): `\Z scale: VALUE UNIT (HARD)`, VALUE per HARD counts of 65536.
    let z = img
        .get("Z scale")
        .ok_or_else(|| Malformed::field("@2:Z scale", format!("missing for image `{name}`")))?;
    let bad = || Malformed::at_line(z.line, format!("cannot read the Z scale `{}`", z.value));
    let (head, hard) = match z.value.split_once('(') {
        Some((h, r)) => {
            let hard: f64 = r
                .split(|c: char| c == ')' || c.is_whitespace())
                .next()
                .and_then(|w| w.parse().ok())
                .filter(|v: &f64| v.is_finite() && *v != 0.0)
                .ok_or_else(bad)?;
            (h, Some(hard))
        }
        None => (z.value.as_str(), None),
    };
    let mut words = head.split_whitespace();
    let value: f64 = words
        .next()
        .and_then(|w| w.parse().ok())
        .filter(|v: &f64| v.is_finite())
        .ok_or_else(bad)?;
    let unit = words.collect::<Vec<_>>().join(" ");
    let per_range = value * hard.map_or(1.0, |h| 65536.0 / h);
    Ok((per_range / full_range, unit))
}

/// Physical size `(x, y, unit)` from `Scan Size` and, for a one-number size, `Aspect Ratio`.
fn scan_size(img: &Image<'_>, nx: usize, ny: usize) -> Result<(f64, f64, String), Malformed> {
    let size = img.req("Scan Size")?;
    let words: Vec<&str> = size.value.split_whitespace().collect();
    let nums: Vec<f64> = words.iter().map_while(|w| w.parse::<f64>().ok()).collect();
    let xy_unit = units::canonical(words.get(nums.len()).copied().unwrap_or(""));
    let aspect = img.get("Aspect Ratio").and_then(|e| {
        let (a, b) = e.value.split_once(':')?;
        let (a, b): (f64, f64) = (a.trim().parse().ok()?, b.trim().parse().ok()?);
        (a > 0.0 && b > 0.0 && a.is_finite() && b.is_finite()).then_some(b / a)
    });
    match nums[..] {
        [x, y, ..] => Ok((x, y, xy_unit)),
        // One number: the fast axis. Aspect 1:1 with a non-square grid means square pixels.
        [x] => {
            let y = match aspect {
                Some(r) if (r - 1.0).abs() > 1e-12 => x * r,
                _ => x * ny as f64 / nx as f64,
            };
            Ok((x, y, xy_unit))
        }
        _ => Err(Malformed::at_line(
            size.line,
            format!("`Scan Size: {}` is not `X Y unit`", size.value),
        )),
    }
}

/// The scan list's `\Rotate Ang.` in degrees (`None` without one). NanoScope writes it in
/// radians, like its other header angles (`\Tip Half Angle: 0.314159` is 18°, `\scan angle
/// offset: 0.010472` is 0.6°): AFMReader's `sample_0.spm` (version 9.3) holds `1.5708`, which
/// only reads as a quarter turn in radians, and gxsm's NanoScope importer (`nanoimport.C`,
/// tested on 4.x files) converts the field with `180/π`.
pub fn scan_angle_deg(bytes: &[u8]) -> Result<Option<f64>, Malformed> {
    let (sections, _) = parse_header(bytes)?;
    let entry = sections
        .iter()
        .filter(|s| s.is(&SCAN_LISTS))
        .chain(sections.iter().filter(|s| !s.is(&SCAN_LISTS)))
        .find_map(|s| s.get("Rotate Ang."));
    let Some(e) = entry else {
        return Ok(None);
    };
    let rad = first_number(&e.value).ok_or_else(|| {
        Malformed::at_line(
            e.line,
            format!("`Rotate Ang.`: `{}` is not an angle in radians", e.value),
        )
    })?;
    Ok(Some(rad.to_degrees()))
}

/// Parses every image of a NanoScope file.
pub fn parse(bytes: &[u8]) -> Result<Vec<Channel>, Malformed> {
    let (sections, header_end) = parse_header(bytes)?;
    let mut channels = Vec::new();
    // An image inherits from the scan list before it, then the scanner and file lists.
    let mut scan_list: Option<&Section> = None;
    for s in &sections {
        if s.is(&SCAN_LISTS) {
            scan_list = Some(s);
        }
        if !s.is(&IMAGE_LISTS) {
            continue;
        }
        let mut parents: Vec<&Section> = scan_list.into_iter().collect();
        parents.extend(sections.iter().filter(|p| p.is(&SCANNER_LISTS)));
        parents.extend(
            sections
                .iter()
                .filter(|p| p.is(&["File list", "Equipment list"])),
        );
        let img = Image { own: s, parents };
        let offset = img.count("Data offset").or_else(|e| {
            // An offset of 0 is not a positive count but is a valid number.
            img.number("Data offset")
                .ok()
                .filter(|v| *v >= 0.0 && v.fract() == 0.0)
                .map(|v| v as usize)
                .ok_or(e)
        })?;
        let bpp = if img.get("Bytes/pixel").is_some() {
            img.count("Bytes/pixel")?
        } else {
            2
        };
        if bpp != 2 && bpp != 4 {
            let e = img.req("Bytes/pixel")?;
            return Err(Malformed::at_line(
                e.line,
                format!("{bpp} bytes per pixel; only 2 and 4 are defined"),
            ));
        }
        let (mut nx, mut ny) = (img.count("Samps/line")?, img.count("Number of lines")?);
        let (size_x, size_y, xy_unit) = scan_size(&img, nx, ny)?;
        let (mut size_x, mut size_y) = (size_x, size_y);
        // Version 5.30 files can carry a bogus grid in the image list; the scan list's grid
        // is right when it, and not the image's, fits `Data length` (as Gwyddion does).
        if let (Some(len), Some(scan)) = (
            s.get("Data length").and_then(|e| first_number(&e.value)),
            scan_list,
        ) {
            let global = |k: &str| {
                scan.get(k)
                    .and_then(|e| first_number(&e.value))
                    .filter(|v| *v >= 1.0 && v.fract() == 0.0 && *v < 1e9)
                    .map(|v| v as usize)
            };
            let fits = |a: usize, b: usize| {
                a.checked_mul(b)
                    .and_then(|n| n.checked_mul(bpp))
                    .is_some_and(|n| n as f64 == len)
            };
            if !fits(nx, ny)
                && let (Some(gx), Some(gy)) = (global("Samps/line"), global("Lines"))
                && fits(gx, gy)
            {
                size_x *= gx as f64 / nx as f64;
                size_y *= gy as f64 / ny as f64;
                (nx, ny) = (gx, gy);
            }
        }
        // NanoScope 9.x PeakForce files store every image as 4-byte integers, also those
        // whose `Bytes/pixel` says 2 (AFMReader's sample_0.spm: `Data length` 4194304 for a
        // 1024 × 1024 image, and the upper two bytes of every value are the sign extension
        // of the lower two). `Bytes/pixel` then still sets the scale (`HARD / 2^16` per
        // count, the `V/LSB` the header prints); only the storage width follows
        // `Data length`, as SurfaceTopography reads it.
        let stored = match s.get("Data length").and_then(|e| first_number(&e.value)) {
            Some(len)
                if bpp == 2
                    && nx
                        .checked_mul(ny)
                        .and_then(|n| n.checked_mul(4))
                        .is_some_and(|n| n as f64 == len) =>
            {
                4
            }
            _ => bpp,
        };
        let need = nx.checked_mul(ny).and_then(|n| n.checked_mul(stored));
        let Some(need) =
            need.filter(|&n| offset.checked_add(n).is_some_and(|end| end <= bytes.len()))
        else {
            return Err(Malformed::at_offset(
                offset,
                format!(
                    "image of {nx} × {ny} × {stored} bytes at offset {offset} runs past the end of the file ({} bytes)",
                    bytes.len()
                ),
            ));
        };
        if offset < header_end {
            return Err(Malformed::at_offset(
                offset,
                "image data offset lies inside the text header",
            ));
        }
        let name_entry = s
            .get("@2:Image Data")
            .or_else(|| s.get("@Image Data"))
            .or_else(|| s.get("Image Data"));
        let name = name_entry
            .and_then(|e| image_name(&e.value))
            .unwrap_or_else(|| format!("Image {}", channels.len()));
        let (per_count, unit) = z_scaling(&img, &sections, bpp, &name)?;
        let raw = &bytes[offset..offset + need];
        let mut data = vec![0.0; nx * ny];
        for (row, line) in raw.chunks_exact(nx * stored).enumerate() {
            // Stored bottom line first.
            let out = &mut data[(ny - 1 - row) * nx..(ny - row) * nx];
            for (o, c) in out.iter_mut().zip(line.chunks_exact(stored)) {
                let count = if stored == 2 {
                    i16::from_le_bytes([c[0], c[1]]) as f64
                } else {
                    i32::from_le_bytes([c[0], c[1], c[2], c[3]]) as f64
                };
                *o = count * per_count;
            }
        }
        channels.push(Channel {
            name,
            unit,
            nx,
            ny,
            size_x,
            size_y,
            xy_unit,
            data,
        });
    }
    if channels.is_empty() {
        return Err(Malformed::field(
            "Ciao image list",
            "the header lists no image",
        ));
    }
    Ok(channels)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A two-image file built by hand: a height in nm (via a sensitivity) and a phase in degrees.
    fn file() -> Vec<u8> {
        file_with("")
    }

    /// [`file`] with `scan_extra` (whole `\\Key: value\r\n` lines) added to the scan list.
    fn file_with(scan_extra: &str) -> Vec<u8> {
        let header_len = 2048;
        let img = |off: usize, name: &str, scale: &str| {
            format!(
                "\\*Ciao image list\r\n\\Data offset: {off}\r\n\\Data length: 12\r\n\\Bytes/pixel: 2\r\n\\Samps/line: 3\r\n\
                 \\Number of lines: 2\r\n\\Scan Size: 6 3 ~m\r\n\\@2:Image Data: S [{name}] \"{name}\"\r\n\\@2:Z scale: {scale}\r\n"
            )
        };
        let mut h = format!(
            "\\*File list\r\n\\Version: 0x09010201\r\n\\Data length: {header_len}\r\n\\*Ciao scan list\r\n{scan_extra}\\@Sens. Zsens: V 10.0 nm/V\r\n"
        );
        h += &img(
            header_len,
            "Height",
            "V [Sens. Zsens] (0.001 V/LSB) 65.536 V",
        );
        h += &img(
            header_len + 12,
            "Phase",
            "V (0.001 \u{b0}/LSB) 655.36 \u{b0}",
        );
        h += "\\*File list end\r\n\u{1a}";
        let mut b: Vec<u8> = h
            .chars()
            .map(|c| if c == '\u{b0}' { 0xba } else { c as u8 })
            .collect();
        b.resize(header_len, 0);
        for v in [1i16, 2, 3, 4, 5, -6, 7, 8, 9, 10, 11, 12] {
            b.extend_from_slice(&v.to_le_bytes());
        }
        b
    }

    /// `\Rotate Ang.` is radians in the file (see [`scan_angle_deg`]): π/6 written with the
    /// 17 digits NanoScope could write is 30° to rounding; no field is `None`, and a field
    /// that is not a number is refused with its line.
    #[test]
    fn the_scan_rotation_is_read_in_radians() {
        let b = file_with("\\Rotate Ang.: 0.52359877559829882\r\n");
        let deg = scan_angle_deg(&b).unwrap().unwrap();
        assert!((deg - 30.0).abs() < 1e-12, "{deg}");
        assert_eq!(parse(&b).unwrap(), parse(&file()).unwrap());
        assert_eq!(scan_angle_deg(&file()).unwrap(), None);
        let e = scan_angle_deg(&file_with("\\Rotate Ang.: thirty\r\n")).unwrap_err();
        assert!(
            format!("{}: {}", e.at, e.what).contains("Rotate Ang."),
            "{e:?}"
        );
        assert!(format!("{}: {}", e.at, e.what).contains("line 5"), "{e:?}");
    }

    #[test]
    fn image_names_come_from_brackets_then_quotes_then_the_value() {
        assert_eq!(
            image_name("S [ZSensor] \"Height Sensor\"").unwrap(),
            "ZSensor"
        );
        assert_eq!(
            image_name("S [] \"Peak Force Error\"").unwrap(),
            "Peak Force Error"
        );
        assert_eq!(image_name("Height").unwrap(), "Height");
        assert_eq!(image_name("S [] \"\""), None);
    }

    #[test]
    fn z_scale_note_may_hold_parentheses() {
        // As PeakForce QNM writes its log-stiffness channel.
        let (sens, hard, unit) = parse_z_scale(
            "V [Sens. LogStiffnessSens] (0.00000000745058 log(Arb)/LSB) 32.00000 log(Arb)",
        )
        .unwrap();
        assert_eq!(sens.as_deref(), Some("LogStiffnessSens"));
        assert_eq!(hard, 32.0);
        assert_eq!(unit, "log(Arb)");
        assert!(parse_z_scale("V [Sens. X] (0.1 log(Arb/LSB) 32.0 V").is_none());
    }

    #[test]
    fn applies_hard_value_and_sensitivity_and_flips_rows() {
        let ch = parse(&file()).unwrap();
        assert_eq!(ch.len(), 2);
        let h = &ch[0];
        assert_eq!(
            (
                h.name.as_str(),
                h.unit.as_str(),
                h.nx,
                h.ny,
                h.size_x,
                h.size_y
            ),
            ("Height", "nm", 3, 2, 6.0, 3.0)
        );
        // 65.536 V / 2^16 = 1 mV per count, × 10 nm/V = 0.01 nm per count; first stored row is y = 1.
        let want = [4.0, 5.0, -6.0, 1.0, 2.0, 3.0].map(|c| c * 0.01);
        for (a, b) in h.data.iter().zip(want) {
            assert!((a - b).abs() < 1e-15, "{a} vs {b}");
        }
        assert_eq!(ch[1].unit, "\u{b0}");
        // Stored rows (7, 8, 9), (10, 11, 12): y = 0 is the second.
        assert!((ch[1].at(0, 0) - 10.0 * 0.01).abs() < 1e-12);
        assert_eq!(ch[0].xy_unit, "\u{b5}m");
    }

    /// A header of `lines` (`\r\n` added), padded to 2048 bytes, then `data`.
    fn build(lines: &[&str], data: &[u8]) -> Vec<u8> {
        let mut h: String = lines.iter().map(|l| format!("{l}\r\n")).collect();
        h += "\\*File list end\r\n";
        let mut b = h.into_bytes();
        assert!(b.len() <= 2048);
        b.resize(2048, 0);
        b.extend_from_slice(data);
        b
    }

    #[test]
    fn an_image_inherits_scan_size_and_grid_from_the_scan_list() {
        // 4.x style: lower-case keys, `Scan size` with one number only in the scan list,
        // aspect 2:1 (slow axis half the fast one), 32-bit counts.
        let data: Vec<u8> = (0..8i32).flat_map(|v| (v - 3).to_le_bytes()).collect();
        let b = build(
            &[
                "\\*File list",
                "\\Version: 0x04300000",
                "\\*Scanner list",
                "\\@Sens. Zscan: V 20.0 nm/V",
                "\\*Ciao scan list",
                "\\Scan size: 4 ~m",
                "\\Aspect ratio: 2:1",
                "\\Samps/line: 4",
                "\\*Ciao image list",
                "\\Data offset: 2048",
                "\\Data length: 32",
                "\\Bytes/pixel: 4",
                "\\Number of lines: 2",
                "\\@2:Image Data: S [Height] \"Height\"",
                "\\@Z magnify: C [2:Z scale] 7.5",
                "\\@2:Z scale: V [Sens. Zscan] (0.006713867 V/LSB) 429.4967296 V",
            ],
            &data,
        );
        let ch = parse(&b).unwrap();
        let h = &ch[0];
        assert_eq!((h.nx, h.ny, h.size_x, h.size_y), (4, 2, 4.0, 2.0));
        assert_eq!((h.unit.as_str(), h.xy_unit.as_str()), ("nm", "\u{b5}m"));
        // 429.4967296 V / 2^32 = 1e-7 V per count, × 20 nm/V; Z magnify is not applied.
        // Stored counts −3..4, bottom line first: the top line holds the second stored row.
        let want = [1, 2, 3, 4, -3, -2, -1, 0].map(|c| c as f64 * 2e-6);
        for (a, b) in h.data.iter().zip(want) {
            assert!((a - b).abs() < 1e-18, "{a} vs {b}");
        }
    }

    /// NanoScope 9.x PeakForce: `Bytes/pixel: 2` but `Data length` of 4 bytes per point,
    /// as in AFMReader's sample_0.spm (whose `Peak Force Error` and `Height` store int32
    /// values that fit in 16 bits). The values are 4-byte integers; the scale per count is
    /// still the 16-bit one, `HARD / 2^16` (the header's `V/LSB`).
    #[test]
    fn a_two_byte_image_stored_in_four_bytes_is_read_as_int32_at_the_16_bit_scale() {
        let counts = [-372i32, 860, 4, -31, 70000, -1];
        let data: Vec<u8> = counts.iter().flat_map(|v| v.to_le_bytes()).collect();
        let b = build(
            &[
                "\\*File list",
                "\\Version: 0x09300201",
                "\\*Ciao scan list",
                "\\@Sens. ForceDeflSens: V 2.000000 nm/V",
                "\\*Ciao image list",
                "\\Data offset: 2048",
                "\\Data length: 24",
                "\\Bytes/pixel: 2",
                "\\Samps/line: 3",
                "\\Number of lines: 2",
                "\\Scan Size: 3 2 nm",
                "\\@2:Image Data: S [] \"Peak Force Error\"",
                "\\@Z magnify: C [2:Z scale] 0.006591797",
                "\\@2:Z scale: V [Sens. ForceDeflSens] (0.00006250000 V/LSB) 4.096000 V",
            ],
            &data,
        );
        let h = &parse(&b).unwrap()[0];
        assert_eq!(
            (h.name.as_str(), h.unit.as_str()),
            ("Peak Force Error", "nm")
        );
        // 4.096 V / 2^16 = 6.25e-5 V per count, × 2 nm/V; bottom line stored first.
        let want = [-31, 70000, -1, -372, 860, 4].map(|c| c as f64 * 6.25e-5 * 2.0);
        for (a, b) in h.data.iter().zip(want) {
            assert!((a - b).abs() < 1e-12, "{a} vs {b}");
        }
        // Declared 2 bytes with a `Data length` of 2 bytes per point stays 16-bit.
        let short: Vec<u8> = [1i16, 2, 3, 4, 5, 6]
            .iter()
            .flat_map(|v| v.to_le_bytes())
            .collect();
        let b = build(
            &[
                "\\*File list",
                "\\*Ciao image list",
                "\\Data offset: 2048",
                "\\Data length: 12",
                "\\Bytes/pixel: 2",
                "\\Samps/line: 3",
                "\\Number of lines: 2",
                "\\Scan Size: 3 2 nm",
                "\\@2:Image Data: S [Height] \"Height\"",
                "\\@2:Z scale: V (0.00006250000 V/LSB) 4.096000 V",
            ],
            &short,
        );
        assert_eq!(parse(&b).unwrap()[0].at(0, 0), 4.0 * 6.25e-5);
    }

    #[test]
    fn one_number_scan_size_without_aspect_keeps_pixels_square() {
        let data: Vec<u8> = (0..6i16).flat_map(|v| v.to_le_bytes()).collect();
        let b = build(
            &[
                "\\*File list",
                "\\*Ciao image list",
                "\\Data offset: 2048",
                "\\Samps/line: 3",
                "\\Number of lines: 2",
                "\\Scan Size: 600 nm",
                "\\Image Data: Height",
                "\\Z scale: 2.5 nm (32768)",
            ],
            &data,
        );
        let h = &parse(&b).unwrap()[0];
        assert_eq!(
            (h.name.as_str(), h.size_x, h.size_y),
            ("Height", 600.0, 400.0)
        );
        // Old style: 2.5 nm per 32768 counts of the 65536 range, i.e. 2.5/32768 nm per count.
        assert!((h.at(1, 1) - 2.5 / 32768.0).abs() < 1e-15);
        assert_eq!(h.unit, "nm");
    }

    #[test]
    fn a_grid_that_only_the_scan_list_fits_is_taken_from_it() {
        let data: Vec<u8> = (0..8i16).flat_map(|v| v.to_le_bytes()).collect();
        let b = build(
            &[
                "\\*File list",
                "\\Version: 0x05300001",
                "\\*Ciao scan list",
                "\\Samps/line: 4",
                "\\Lines: 2",
                "\\*Ciao image list",
                "\\Data offset: 2048",
                "\\Data length: 16",
                "\\Samps/line: 2",
                "\\Number of lines: 2",
                "\\Scan Size: 1 1 ~m",
                "\\@2:Image Data: S [Height] \"Height\"",
                "\\@2:Z scale: V (0.1 V/LSB) 65.536 nm",
            ],
            &data,
        );
        let h = &parse(&b).unwrap()[0];
        assert_eq!((h.nx, h.ny, h.size_x, h.size_y), (4, 2, 2.0, 1.0));
    }

    #[test]
    fn data_past_the_end_is_refused() {
        let mut f = file();
        f.truncate(f.len() - 1);
        let e = parse(&f).unwrap_err();
        assert!(e.what.contains("runs past the end"), "{}", e.what);
    }

    #[test]
    fn missing_sensitivity_is_named() {
        let mut f = file();
        let at = f.windows(12).position(|w| w == b"Sens. Zsens:").unwrap();
        f[at + 6..at + 11].copy_from_slice(b"Other");
        let e = parse(&f).unwrap_err();
        assert!(e.what.contains("Sens. Zsens"), "{}", e.what);
    }

    #[test]
    fn units_combine_with_prefixes() {
        assert_eq!(combine_units("V", "nm/V"), (1.0, "nm".to_string()));
        assert_eq!(combine_units("mV", "nm/V"), (1e-3, "nm".to_string()));
        assert_eq!(combine_units("mV", ""), (1.0, "mV".to_string()));
    }

    #[test]
    fn fuzzed_files_never_panic() {
        crate::afm::bin::fuzz(&file(), parse, true);
    }
}
