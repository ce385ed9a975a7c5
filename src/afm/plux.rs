//! Sensofar PLUx (`.plux`; SensoSCAN 6 and later): a zip holding `index.xml` (the measurement
//! description), `recipe.txt` and one raw file per layer. `index.xml` gives the grid in
//! `<GENERAL><IMAGE_SIZE_X>`/`<IMAGE_SIZE_Y>` and the pixel size in micrometres in
//! `<FOV_X>`/`<FOV_Y>` (per pixel, as Gwyddion's `sensofarx` module and SurfaceTopography
//! read it); each `<LAYER_k>` names its heights file in `<FILENAME_Z>`: `nx · ny` little-endian
//! f32 heights in micrometres, rows of x, in file order. Points the instrument could not
//! measure are NaN there and stay NaN. Layers are named `Topography` (the first, the surface
//! the instrument measured) and `Layer k`.

use super::bin::{Bytes, Num};
use super::error::{Location, Malformed};
use super::scan::Channel;
use super::x3p::read_member;

/// Whether `bytes` are a zip holding `index.xml` whose text names `IMAGE_SIZE_X`.
pub fn detect(bytes: &[u8]) -> bool {
    if !bytes.starts_with(b"PK\x03\x04") {
        return false;
    }
    let Ok(mut zip) = zip::ZipArchive::new(std::io::Cursor::new(bytes)) else {
        return false;
    };
    let Ok(xml) = read_member(&mut zip, "index.xml") else {
        return false;
    };
    xml.windows(14).any(|w| w == b"<IMAGE_SIZE_X>")
}

/// The trimmed text of `n`'s child element `tag`, if there is one.
fn child(n: roxmltree::Node<'_, '_>, tag: &str) -> Option<String> {
    n.children()
        .find(|c| c.has_tag_name(tag))
        .map(|c| c.text().map(str::trim).unwrap_or("").to_string())
}

fn index(what: impl Into<String>) -> Malformed {
    Malformed::new(Location::Member("index.xml".into()), what)
}

/// Parses every layer.
pub fn parse(bytes: &[u8]) -> Result<Vec<Channel>, Malformed> {
    let mut zip = zip::ZipArchive::new(std::io::Cursor::new(bytes))
        .map_err(|e| Malformed::at_offset(0, format!("not a readable zip: {e}")))?;
    let xml = read_member(&mut zip, "index.xml")?;
    let xml = std::str::from_utf8(&xml)
        .map_err(|e| index(format!("not UTF-8 at byte {}", e.valid_up_to())))?;
    let doc = roxmltree::Document::parse(xml.trim_start_matches('\u{feff}'))
        .map_err(|e| index(format!("invalid XML: {e}")))?;
    let root = doc.root_element();
    let general = root
        .children()
        .find(|c| c.has_tag_name("GENERAL"))
        .ok_or_else(|| index("no <GENERAL>"))?;
    let field =
        |tag: &str| child(general, tag).ok_or_else(|| index(format!("GENERAL/{tag} missing")));
    let count = |tag: &str| -> Result<usize, Malformed> {
        let t = field(tag)?;
        t.parse::<usize>()
            .ok()
            .filter(|&n| n > 0)
            .ok_or_else(|| index(format!("GENERAL/{tag}: `{t}` is not a positive count")))
    };
    let pixel = |tag: &str| -> Result<f64, Malformed> {
        let t = field(tag)?;
        t.parse::<f64>()
            .ok()
            .map(f64::abs)
            .filter(|v| v.is_finite() && *v > 0.0)
            .ok_or_else(|| index(format!("GENERAL/{tag}: `{t}` is not a positive pixel size")))
    };
    let (nx, ny) = (count("IMAGE_SIZE_X")?, count("IMAGE_SIZE_Y")?);
    let (dx, dy) = (pixel("FOV_X")?, pixel("FOV_Y")?);
    let n = nx
        .checked_mul(ny)
        .ok_or_else(|| index(format!("grid {nx} × {ny} is too large")))?;
    let mut channels = Vec::new();
    for k in 0..1024 {
        let Some(layer) = root
            .children()
            .find(|c| c.has_tag_name(format!("LAYER_{k}").as_str()))
        else {
            break;
        };
        let Some(file) = child(layer, "FILENAME_Z").filter(|f| !f.is_empty()) else {
            continue;
        };
        let raw = read_member(&mut zip, &file)?;
        if Some(raw.len()) != n.checked_mul(4) {
            return Err(Malformed::new(
                Location::Member(file.clone()),
                format!(
                    "{} bytes; the {nx} × {ny} grid of f32 needs {}",
                    raw.len(),
                    n.saturating_mul(4)
                ),
            ));
        }
        let data = Num::F32
            .read_all(Bytes::le(&raw), 0, n, &file)?
            .into_iter()
            .map(|v| if v.is_finite() { v } else { f64::NAN })
            .collect();
        channels.push(Channel {
            name: if k == 0 {
                "Topography".into()
            } else {
                format!("Layer {k}")
            },
            unit: "\u{b5}m".into(),
            nx,
            ny,
            size_x: dx * nx as f64,
            size_y: dy * ny as f64,
            xy_unit: "\u{b5}m".into(),
            data,
        });
    }
    if channels.is_empty() {
        return Err(index("no <LAYER_k> names a FILENAME_Z"));
    }
    Ok(channels)
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use std::io::Write;

    /// A zip of `index.xml` (3 × 2 grid, 0.5 × 0.25 µm pixels), `recipe.txt` and
    /// `LAYER_0.raw` (one point not measured), the members deflated as SensoSCAN writes them:
    /// the members of `tests/peer/built/built.plux` (two zip writers deflate differently, so
    /// the members, not the zip bytes, are compared), which
    /// `tests/peer/surfacetopography_check.py` builds with its own code and the live peer test
    /// (tests/it/afm.rs) has SurfaceTopography 1.27.1 (`PLUXReader`, which names the layer
    /// `Layer 0`) read as a 3 × 2 grid of
    /// 1.5 × 0.5 µm, heights [[1, 2, 3], [masked, −5, 6]] µm (rows of x): the values asserted
    /// below.
    pub(crate) fn file() -> Vec<u8> {
        let index = "<?xml version=\"1.0\"?><xml><GENERAL><DATE>2024-01-02</DATE>\
                     <IMAGE_SIZE_X>3</IMAGE_SIZE_X><IMAGE_SIZE_Y>2</IMAGE_SIZE_Y>\
                     <FOV_X>0.5</FOV_X><FOV_Y>0.25</FOV_Y></GENERAL>\
                     <INFO><ITEM_0><NAME>Device</NAME><VALUE>S neox</VALUE></ITEM_0></INFO>\
                     <LAYER_0><FILENAME_Z>LAYER_0.raw</FILENAME_Z></LAYER_0></xml>";
        let raw: Vec<u8> = [1.0f32, 2.0, 3.0, f32::NAN, -5.0, 6.0]
            .iter()
            .flat_map(|v| v.to_le_bytes())
            .collect();
        let mut out = std::io::Cursor::new(Vec::new());
        let mut z = zip::ZipWriter::new(&mut out);
        let opts = zip::write::SimpleFileOptions::default()
            .compression_method(zip::CompressionMethod::Deflated);
        for (name, body) in [
            ("index.xml", index.as_bytes()),
            ("recipe.txt", b"<xml></xml>".as_slice()),
            ("LAYER_0.raw", raw.as_slice()),
        ] {
            z.start_file(name, opts).unwrap();
            z.write_all(body).unwrap();
        }
        z.finish().unwrap();
        out.into_inner()
    }

    /// Every member of a zip, by name, with its uncompressed bytes.
    fn members(zip: &[u8]) -> Vec<(String, Vec<u8>)> {
        let mut z = zip::ZipArchive::new(std::io::Cursor::new(zip)).unwrap();
        let mut out = Vec::new();
        for k in 0..z.len() {
            let mut m = z.by_index(k).unwrap();
            let mut body = Vec::new();
            std::io::Read::read_to_end(&mut m, &mut body).unwrap();
            out.push((m.name().unwrap().to_string(), body));
        }
        out
    }

    #[test]
    fn the_builder_writes_the_peer_checked_members() {
        let built = include_bytes!("../../tests/peer/built/built.plux");
        assert_eq!(members(&file()), members(built));
    }

    #[test]
    fn reads_layers_in_micrometres_with_pixel_sizes() {
        let f = file();
        assert!(detect(&f));
        let c = parse(&f).unwrap().remove(0);
        assert_eq!(
            (c.name.as_str(), c.nx, c.ny, c.size_x, c.size_y),
            ("Topography", 3, 2, 1.5, 0.5)
        );
        assert_eq!((c.at(2, 0), c.at(1, 1)), (3.0, -5.0));
        assert!(c.at(0, 1).is_nan());
        assert_eq!(c.stats().non_finite, 1);
    }

    #[test]
    fn fuzzed_files_never_panic() {
        crate::afm::bin::fuzz(&file(), parse, true);
    }
}
