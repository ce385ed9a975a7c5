//! Olympus LEXT (`.lext`; OLS4000/OLS5000 laser confocal microscopes): a TIFF whose first
//! directory's ImageDescription is the `<TiffTagDescData>` XML with the scales, whose further
//! directories are the images, each titled by its ImageDescription (`HEIGHT`, `INTENSITY`,
//! `COLOR`, `THUMBNAIL`, `INVALID`), and whose first directory's Exif IFD (tag 34665) holds in
//! DeviceSettingDescription (tag 0xA40B) the `<ExifTagDescData>` XML with the calibration.
//! The first directory's own image has no title: as Gwyddion's `lextfile` does, a 16-bit grey
//! image there is the laser intensity, an 8-bit RGB one the colour picture (128 × 128: the
//! thumbnail).
//!
//! Scales, from `TiffTagDescData/{T}Info` for the image titled `T` (`HeightInfo`,
//! `IntensityInfo`): `{T}DataPerPixelX`/`Y`, the pixel pitch in picometres, and
//! `{T}DataPerPixelZ`, for heights the picometres of one count (every reader read agrees the
//! lengths are picometres; the PTB reader cited below attributes this to Olympus' format
//! description). Heights are unsigned counts × `HeightDataPerPixelZ` in pm; the intensity is
//! counts × `IntensityDataPerPixelZ`, without a unit. Sizes are `nx` × the pitch. Rows are the
//! TIFF's, first row on top, as Gwyddion and SurfaceTopography show them.
//!
//! The calibration (`ExifTagDescData/ImageCommonSettingsInfo/MakerCalibrationValueX`/`Y`/`Z`)
//! is applied as a factor `MakerCalibrationValue / 10⁶` on that axis: the value is in
//! millionths, 1 000 000 for an axis needing no correction. The public readers differ here.
//! SurfaceTopography 1.27.1 (`LEXTReader`) multiplies the picometre values by the calibration
//! value and by 1e-12 and reports µm, which is the same factor `value / 10⁶`; the PTB reader
//! (`surfile.measfile_io.read_lextinfo`) and surfalize's two LEXT readers scale by `1e-6 ·
//! value` too; Gwyddion's `lextfile` ignores the calibration, which agrees with the others
//! only for 1 000 000. Four readers against one, and the Exif block being the maker's
//! calibration, decide for applying it; no real file was available to check either reading.
//! When a value is not 1 000 000, [`scale_note`] says so and names Gwyddion's factor, and
//! [`read_bytes`](super::read_bytes) logs it as a warning. Without the Exif block the
//! uncalibrated scale is used (SurfaceTopography refuses such a file).
//!
//! Not read: the colour picture and the thumbnail (camera images of three 8-bit samples, not
//! measurements) and `INVALID`, a 1-bit mask of points not measured, whose bit sense and row
//! packing no document found states (Gwyddion and SurfaceTopography 1.27.1 do not apply it
//! either, so heights under it are the counts the file holds). `HeightDataUnitX`/`Y`/`Z` are
//! not read: every reader takes the lengths as picometres whatever they hold.

use super::bin::{Bytes, Num};
use super::error::{Location, Malformed};
use super::scan::Channel;
use super::tiff::{Entry, Tiff};

const MAGIC: &str = "<TiffTagDescData";
const TAG_DESCRIPTION: u16 = 270;
const TAG_EXIF_IFD: u16 = 34665;
const TAG_DEVICE_SETTING: u16 = 0xA40B;
/// The MakerCalibrationValue of an axis that needs no correction (the value is in millionths).
pub const UNCORRECTED: f64 = 1e6;

/// The text of tag `tag` in directory `ifd`, if present.
fn text(t: &Tiff<'_>, ifd: usize, tag: u16) -> Result<Option<String>, Malformed> {
    t.find(ifd, tag).map(|e| t.text(e)).transpose()
}

/// Whether `bytes` are a TIFF whose first ImageDescription is the LEXT `TiffTagDescData` XML.
pub fn detect(bytes: &[u8]) -> bool {
    Tiff::read(bytes).is_ok_and(|t| {
        text(&t, 0, TAG_DESCRIPTION)
            .ok()
            .flatten()
            .is_some_and(|d| d.contains(MAGIC))
    })
}

fn xml_error(member: &str, e: roxmltree::Error) -> Malformed {
    Malformed::new(
        Location::Member(member.to_string()),
        format!("the XML does not parse: {e}"),
    )
}

/// The text of `section/key` in `doc`, trimmed, if present.
fn value<'d>(doc: &'d roxmltree::Document<'_>, section: &str, key: &str) -> Option<&'d str> {
    doc.descendants()
        .find(|n| {
            n.has_tag_name(key) && n.parent_element().is_some_and(|p| p.has_tag_name(section))
        })
        .map(|n| n.text().unwrap_or("").trim())
}

/// `section/key` of the XML rooted at `root` as a positive finite number.
fn positive(
    doc: &roxmltree::Document<'_>,
    root: &str,
    section: &str,
    key: &str,
) -> Result<Option<f64>, Malformed> {
    let Some(v) = value(doc, section, key) else {
        return Ok(None);
    };
    match v.parse::<f64>() {
        Ok(x) if x.is_finite() && x > 0.0 => Ok(Some(x)),
        _ => Err(Malformed::field(
            &format!("{root}/{section}/{key}"),
            format!("`{v}` is not a positive number"),
        )),
    }
}

/// `MakerCalibrationValueX`, `Y`, `Z` from the Exif XML (millionths), `None` without the
/// Exif block.
pub fn calibration(bytes: &[u8]) -> Result<Option<[f64; 3]>, Malformed> {
    calibration_of(&Tiff::read(bytes)?)
}

fn calibration_of(t: &Tiff<'_>) -> Result<Option<[f64; 3]>, Malformed> {
    let Some(exif) = t.sub_directory(0, TAG_EXIF_IFD)? else {
        return Ok(None);
    };
    let Some(e) = exif.iter().find(|e: &&Entry| e.tag == TAG_DEVICE_SETTING) else {
        return Ok(None);
    };
    let xml = t.text(e)?;
    let member = "Exif DeviceSettingDescription (tag 0xa40b)";
    let start = xml.find("<ExifTagDescData").ok_or_else(|| {
        Malformed::new(Location::Member(member.into()), "no `ExifTagDescData` XML")
    })?;
    let doc = roxmltree::Document::parse(&xml[start..]).map_err(|e| xml_error(member, e))?;
    let mut out = [UNCORRECTED; 3];
    for (k, axis) in ["X", "Y", "Z"].iter().enumerate() {
        let key = format!("MakerCalibrationValue{axis}");
        if let Some(v) = positive(&doc, "ExifTagDescData", "ImageCommonSettingsInfo", &key)? {
            out[k] = v;
        }
    }
    Ok(Some(out))
}

/// What a reader of this file should know about its scale: `None` when every calibration value
/// is 1 000 000 (all readers agree), else the values applied and the factors by which
/// Gwyddion's `lextfile` (which ignores them) differs.
pub fn scale_note(bytes: &[u8]) -> Result<Option<String>, Malformed> {
    Ok(match calibration(bytes)? {
        None => Some(
            "no MakerCalibrationValue (Exif DeviceSettingDescription): the uncalibrated \
             scale is used, as Gwyddion's lextfile reads it; SurfaceTopography 1.27.1 refuses \
             such a file"
                .to_string(),
        ),
        Some(c) if c == [UNCORRECTED; 3] => None,
        Some([x, y, z]) => Some(format!(
            "MakerCalibrationValue X, Y, Z = {x}, {y}, {z} (millionths) applied as factors \
             {}, {}, {}, as SurfaceTopography 1.27.1 does; Gwyddion's lextfile ignores them: \
             its heights are {} × these, its pixel sizes {} × {} × these",
            x / UNCORRECTED,
            y / UNCORRECTED,
            z / UNCORRECTED,
            UNCORRECTED / z,
            UNCORRECTED / x,
            UNCORRECTED / y,
        )),
    })
}

fn member(ifd: usize, what: impl Into<String>) -> Malformed {
    Malformed::new(Location::Member(format!("TIFF directory {ifd}")), what)
}

/// `Height` for `HEIGHT`: the first letter upper case, the rest lower, as Gwyddion titles them.
fn title_case(s: &str) -> String {
    let s = s.trim();
    let mut c = s.chars();
    match c.next() {
        Some(f) => f.to_ascii_uppercase().to_string() + &c.as_str().to_ascii_lowercase(),
        None => String::new(),
    }
}

/// A directory's first numeric value of `tag`, or `default` without the tag.
fn number(t: &Tiff<'_>, ifd: usize, tag: u16, default: f64) -> Result<f64, Malformed> {
    match t.find(ifd, tag) {
        None => Ok(default),
        Some(e) => Ok(t.numbers(e)?.first().copied().unwrap_or(default)),
    }
}

/// Parses the height image and the other measured images (the laser intensity).
pub fn parse(bytes: &[u8]) -> Result<Vec<Channel>, Malformed> {
    let t = Tiff::read(bytes)?;
    let desc = text(&t, 0, TAG_DESCRIPTION)?
        .filter(|d| d.contains(MAGIC))
        .ok_or_else(|| member(0, "no ImageDescription holding the `TiffTagDescData` XML"))?;
    let start = desc.find(MAGIC).unwrap_or(0);
    let root = "TiffTagDescData";
    let doc = roxmltree::Document::parse(&desc[start..])
        .map_err(|e| xml_error("TIFF directory 0 ImageDescription", e))?;
    let [cx, cy, cz] = calibration_of(&t)?.unwrap_or([UNCORRECTED; 3]);
    let titles = (1..t.ifds.len())
        .map(|k| Ok(text(&t, k, TAG_DESCRIPTION)?.map(|s| title_case(&s))))
        .collect::<Result<Vec<_>, Malformed>>()?;
    let mut channels = Vec::new();
    for ifd in 0..t.ifds.len() {
        let spp = number(&t, ifd, 277, 1.0)?;
        let bits = number(&t, ifd, 258, 1.0)?;
        let title = if ifd == 0 {
            // The first image has no title of its own (its description is the XML).
            match (spp as u32, bits as u32) {
                (1, 16) if !titles.iter().flatten().any(|s| s == "Intensity") => {
                    "Intensity".to_string()
                }
                _ => continue,
            }
        } else {
            match &titles[ifd - 1] {
                Some(s) => s.clone(),
                None => continue,
            }
        };
        // Camera pictures and the mask of points not measured: see the module docs.
        if matches!(title.as_str(), "Thumbnail" | "Color" | "Invalid") {
            continue;
        }
        let height = title == "Height";
        let section = format!("{title}Info");
        let per_pixel =
            |axis: &str| positive(&doc, root, &section, &format!("{title}DataPerPixel{axis}"));
        let (Some(px), Some(py), pz) = (per_pixel("X")?, per_pixel("Y")?, per_pixel("Z")?) else {
            if height {
                return Err(Malformed::field(
                    &format!("{root}/HeightInfo"),
                    "no HeightDataPerPixelX and HeightDataPerPixelY (pixel pitch, pm)",
                ));
            }
            // An image without its scales is not a measurement gonio can place.
            continue;
        };
        let pz = match (pz, height) {
            (Some(z), _) => z,
            (None, false) => 1.0,
            (None, true) => {
                return Err(Malformed::field(
                    &format!("{root}/HeightInfo/HeightDataPerPixelZ"),
                    "missing (pm per height count)",
                ));
            }
        };
        if spp != 1.0 {
            return Err(member(
                ifd,
                format!("`{title}` has {spp} samples per pixel; 1 is read"),
            ));
        }
        let num = match bits as u32 {
            8 => Num::U8,
            16 => Num::U16,
            32 => Num::U32,
            b => {
                return Err(member(
                    ifd,
                    format!("`{title}`: {b} bits per sample; 8, 16 or 32 are read"),
                ));
            }
        };
        let nx = number(&t, ifd, 256, 0.0)?;
        let ny = number(&t, ifd, 257, 0.0)?;
        let (nx, ny) = match (nx, ny) {
            (x, y) if x >= 1.0 && y >= 1.0 && x < 1e6 && y < 1e6 => (x as usize, y as usize),
            _ => {
                return Err(member(
                    ifd,
                    format!("`{title}`: image of {nx} × {ny} points"),
                ));
            }
        };
        let n = nx * ny;
        let raw = t.image_bytes(ifd, n * num.size())?;
        let raw = num.read_all(
            Bytes {
                data: &raw,
                big_endian: t.b.big_endian,
            },
            0,
            n,
            "LEXT image",
        )?;
        let q = if height { pz * cz / UNCORRECTED } else { pz };
        channels.push(Channel {
            name: title,
            unit: if height { "pm" } else { "" }.to_string(),
            nx,
            ny,
            size_x: nx as f64 * px * cx / UNCORRECTED,
            size_y: ny as f64 * py * cy / UNCORRECTED,
            xy_unit: "pm".into(),
            data: raw.into_iter().map(|v| v * q).collect(),
        });
    }
    // Heights first: the topography is what the instrument measures.
    channels.sort_by_key(|c| c.name != "Height");
    if !channels.iter().any(|c| c.name == "Height") {
        return Err(member(0, "no directory titled `HEIGHT`"));
    }
    Ok(channels)
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// A tag: number, TIFF field type (2 ASCII, 3 SHORT, 4 LONG) and its value.
    enum V {
        Text(Vec<u8>),
        Short(Vec<u16>),
        Long(Vec<u32>),
    }

    struct Page {
        tags: Vec<(u16, V)>,
        data: Vec<u8>,
        exif: Vec<(u16, V)>,
    }

    /// Writes the values longer than 4 bytes, then the directory; returns its offset and
    /// where its next-directory pointer is.
    fn directory(out: &mut Vec<u8>, mut tags: Vec<(u16, V)>) -> (u32, usize) {
        tags.sort_by_key(|t| t.0);
        let mut entries = Vec::new();
        for (tag, v) in tags {
            let (kind, count, mut raw): (u16, usize, Vec<u8>) = match v {
                V::Text(b) => (2, b.len(), b),
                V::Short(s) => (3, s.len(), s.iter().flat_map(|x| x.to_le_bytes()).collect()),
                V::Long(l) => (4, l.len(), l.iter().flat_map(|x| x.to_le_bytes()).collect()),
            };
            if raw.len() > 4 {
                let at = out.len() as u32;
                let pad = raw.len() % 2;
                out.extend_from_slice(&raw);
                out.extend(std::iter::repeat_n(0, pad));
                raw = at.to_le_bytes().to_vec();
            }
            raw.resize(4, 0);
            let mut e = tag.to_le_bytes().to_vec();
            e.extend_from_slice(&kind.to_le_bytes());
            e.extend_from_slice(&(count as u32).to_le_bytes());
            e.extend_from_slice(&raw);
            entries.push(e);
        }
        let at = out.len() as u32;
        out.extend_from_slice(&(entries.len() as u16).to_le_bytes());
        out.extend(entries.concat());
        out.extend_from_slice(&[0; 4]);
        (at, out.len() - 4)
    }

    /// Each page's strip, its long tag values, then its directory (an Exif directory first
    /// when it has one), chained in order.
    fn tiff(pages: Vec<Page>) -> Vec<u8> {
        let mut out = b"II*\0\0\0\0\0".to_vec();
        let mut link = 4;
        for p in pages {
            let strip = out.len() as u32;
            let pad = p.data.len() % 2;
            out.extend_from_slice(&p.data);
            out.extend(std::iter::repeat_n(0, pad));
            let mut tags = p.tags;
            tags.push((273, V::Long(vec![strip])));
            tags.push((279, V::Long(vec![p.data.len() as u32])));
            if !p.exif.is_empty() {
                let (exif, _) = directory(&mut out, p.exif);
                tags.push((TAG_EXIF_IFD, V::Long(vec![exif])));
            }
            let (at, next) = directory(&mut out, tags);
            out[link..link + 4].copy_from_slice(&at.to_le_bytes());
            link = next;
        }
        out
    }

    fn page(description: &str, bits: u16, samples: u16, values: &[u16]) -> Page {
        let mut d = description.as_bytes().to_vec();
        d.push(0);
        let data = values
            .iter()
            .flat_map(|&v| {
                if bits == 16 {
                    v.to_le_bytes().to_vec()
                } else {
                    vec![v as u8]
                }
            })
            .collect();
        Page {
            tags: vec![
                (256, V::Long(vec![3])),
                (257, V::Long(vec![2])),
                (258, V::Short(vec![bits; samples as usize])),
                (259, V::Short(vec![1])),
                (262, V::Short(vec![if samples == 3 { 2 } else { 1 }])),
                (TAG_DESCRIPTION, V::Text(d)),
                (277, V::Short(vec![samples])),
                (278, V::Long(vec![2])),
            ],
            data,
            exif: Vec::new(),
        }
    }

    pub(crate) const DESC: &str = "<?xml version=\"1.0\" encoding=\"UTF-8\"?>\
        <TiffTagDescData version=\"1.0\"><HeightInfo>\
        <HeightDataPerPixelX>500000</HeightDataPerPixelX>\
        <HeightDataPerPixelY>250000</HeightDataPerPixelY>\
        <HeightDataPerPixelZ>10000</HeightDataPerPixelZ>\
        <HeightDataUnitX>2</HeightDataUnitX><HeightDataUnitY>2</HeightDataUnitY>\
        <HeightDataUnitZ>2</HeightDataUnitZ></HeightInfo>\
        <IntensityInfo><IntensityDataPerPixelX>500000</IntensityDataPerPixelX>\
        <IntensityDataPerPixelY>250000</IntensityDataPerPixelY>\
        <IntensityDataPerPixelZ>1</IntensityDataPerPixelZ></IntensityInfo>\
        </TiffTagDescData>";

    /// The Exif XML with calibration values X, Y, Z.
    fn exif(c: [u32; 3]) -> String {
        format!(
            "<?xml version=\"1.0\" encoding=\"UTF-8\"?><ExifTagDescData version=\"1.0\">\
             <ImageCommonSettingsInfo><MakerCalibrationValueX>{}</MakerCalibrationValueX>\
             <MakerCalibrationValueY>{}</MakerCalibrationValueY>\
             <MakerCalibrationValueZ>{}</MakerCalibrationValueZ>\
             </ImageCommonSettingsInfo></ExifTagDescData>",
            c[0], c[1], c[2]
        )
    }

    /// A LEXT with `desc` as the scales and calibration values `cal` (none: no Exif block).
    fn lext(desc: &str, cal: Option<[u32; 3]>) -> Vec<u8> {
        let mut intensity = page(desc, 16, 1, &[0, 100, 200, 4095, 1000, 2]);
        if let Some(c) = cal {
            let mut x = exif(c).into_bytes();
            x.push(0);
            intensity.exif = vec![(TAG_DEVICE_SETTING, V::Text(x))];
        }
        let height = page("HEIGHT", 16, 1, &[0, 1, 300, 1000, 60000, 65535]);
        let color = page("COLOR", 8, 3, &(0..18).collect::<Vec<u16>>());
        tiff(vec![intensity, height, color])
    }

    /// Page 0 the 16-bit intensity with the scales (pixels 0.5 × 0.25 µm, 10 nm per height
    /// count) and the Exif calibration X, Y, Z = 1000000, 999000, 1010000; page 1 `HEIGHT`;
    /// page 2 `COLOR`: the bytes of `tests/peer/built/built.lext`, which
    /// `tests/peer/surfacetopography_check.py` builds with its own code and the live peer test
    /// (tests/it/afm.rs) has SurfaceTopography 1.27.1 (`LEXTReader`, heights only, named
    /// `default`) read as 3 × 2 points of 1.5 × 0.4995 µm and heights [[0, 0.0101, 3.03],
    /// [10.1, 606, 661.9035]] µm (rows of x): the values asserted below, in pm.
    pub(crate) fn file() -> Vec<u8> {
        lext(DESC, Some([1_000_000, 999_000, 1_010_000]))
    }

    #[test]
    fn the_builder_writes_the_peer_checked_bytes() {
        assert_eq!(
            file(),
            include_bytes!("../../tests/peer/built/built.lext").to_vec()
        );
    }

    #[test]
    fn reads_calibrated_heights_and_the_intensity() {
        let f = file();
        assert!(detect(&f));
        let chs = parse(&f).unwrap();
        assert_eq!(chs.len(), 2, "the colour picture is not a channel");
        let (h, i) = (&chs[0], &chs[1]);
        assert_eq!(
            (
                h.name.as_str(),
                h.unit.as_str(),
                h.nx,
                h.ny,
                h.xy_unit.as_str()
            ),
            ("Height", "pm", 3, 2, "pm")
        );
        // 3 × 500000 pm × 1.0 and 2 × 250000 pm × 0.999.
        assert_eq!((h.size_x, h.size_y), (1.5e6, 499_500.0));
        // counts × 10000 pm × 1.01
        let want = [0.0, 10100.0, 3.03e6, 1.01e7, 6.06e8, 661_903_500.0];
        for (got, want) in h.data.iter().zip(want) {
            assert!((got - want).abs() <= 1e-9 * want, "{got} vs {want}");
        }
        assert_eq!((i.name.as_str(), i.unit.as_str()), ("Intensity", ""));
        assert_eq!(i.data, vec![0.0, 100.0, 200.0, 4095.0, 1000.0, 2.0]);
        assert!(!i.is_height());
    }

    #[test]
    fn the_calibration_note_names_gwyddions_factor() {
        let note = scale_note(&file()).unwrap().unwrap();
        assert!(
            note.contains("1010000") && note.contains("0.9900990099"),
            "{note}"
        );
        // Uncorrected axes: every reader agrees, nothing to say; the scale is the raw one.
        let plain = lext(DESC, Some([1_000_000; 3]));
        assert_eq!(scale_note(&plain).unwrap(), None);
        assert_eq!(parse(&plain).unwrap()[0].at(1, 0), 10000.0);
        // No Exif block: uncalibrated, and said so.
        let bare = lext(DESC, None);
        assert!(scale_note(&bare).unwrap().unwrap().contains("uncalibrated"));
        assert_eq!(parse(&bare).unwrap()[0].size_y, 500_000.0);
    }

    #[test]
    fn a_missing_or_bad_scale_is_located() {
        let no_z = DESC.replace("<HeightDataPerPixelZ>10000</HeightDataPerPixelZ>", "");
        let e = parse(&lext(&no_z, None)).unwrap_err();
        assert_eq!(
            e.at,
            Location::Field("TiffTagDescData/HeightInfo/HeightDataPerPixelZ".into())
        );
        let bad = DESC.replace(">250000</HeightDataPerPixelY>", ">-3</HeightDataPerPixelY>");
        let e = parse(&lext(&bad, None)).unwrap_err();
        assert_eq!(
            e.at,
            Location::Field("TiffTagDescData/HeightInfo/HeightDataPerPixelY".into())
        );
        assert!(e.what.contains("`-3`"), "{}", e.what);
        let broken = DESC.replace("</HeightInfo>", "");
        let e = parse(&lext(&broken, None)).unwrap_err();
        assert!(e.what.contains("XML does not parse"), "{}", e.what);
    }

    #[test]
    fn a_plain_tiff_is_not_lext() {
        let mut p = page("just a picture", 16, 1, &[0; 6]);
        p.exif.clear();
        assert!(!detect(&tiff(vec![p])));
    }

    /// The last bytes are the last directory's: every truncation is an error.
    #[test]
    fn fuzzed_files_never_panic() {
        crate::afm::bin::fuzz(&file(), parse, true);
    }
}
