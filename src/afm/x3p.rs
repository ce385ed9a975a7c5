//! ISO 25178-72 XML3D (`.x3p`): a zip holding `main.xml` (axes, grid size, a link to the
//! binary point data) and the data itself (`bindata/data.bin`, little-endian, x fastest), or
//! the values inline as `<DataList><Datum>` elements. Lateral axes must be incremental
//! (`AxisType I`): `Increment` is the spacing in metres. Heights are `Offset + Increment ·
//! value` with `CZ`'s increment (default 1) and offset (default 0), in metres. Invalid points
//! (NaN, or a missing `<Datum>`) are kept as NaN.

use super::bin::{Bytes, Num};
use super::error::{Location, Malformed};
use super::scan::Channel;
use std::io::Read;

/// Upper bound on any member's uncompressed size, against zip bombs.
const MAX_MEMBER: u64 = 1 << 31;

/// Whether `bytes` are a zip whose first member or directory names `main.xml`.
pub fn detect(bytes: &[u8]) -> bool {
    bytes.starts_with(b"PK\x03\x04") && bytes.windows(8).take(1 << 20).any(|w| w == b"main.xml")
        || bytes.starts_with(b"PK\x03\x04")
            && bytes
                .windows(8)
                .rev()
                .take(1 << 16)
                .any(|w| w == b"main.xml")
}

fn member(at: &str, what: impl Into<String>) -> Malformed {
    Malformed::new(Location::Member(at.to_string()), what)
}

pub(super) fn read_member(
    zip: &mut zip::ZipArchive<std::io::Cursor<&[u8]>>,
    name: &str,
) -> Result<Vec<u8>, Malformed> {
    let mut f = zip
        .by_name(name)
        .map_err(|e| member(name, format!("cannot open zip member: {e}")))?;
    if f.size() > MAX_MEMBER {
        return Err(member(
            name,
            format!(
                "declared size {} bytes is larger than any surface",
                f.size()
            ),
        ));
    }
    // Deflate expands at most ~1032-fold: a larger declared size is a corrupt header, and must
    // not decide how much memory is reserved up front.
    let plausible = f
        .compressed_size()
        .saturating_mul(1032)
        .saturating_add(1024);
    let mut out = Vec::with_capacity(f.size().min(plausible) as usize);
    let limit = f.size().min(MAX_MEMBER);
    f.by_ref()
        .take(limit)
        .read_to_end(&mut out)
        .map_err(|e| member(name, format!("cannot inflate: {e}")))?;
    Ok(out)
}

fn text<'a>(node: roxmltree::Node<'a, 'a>, path: &[&str]) -> Option<&'a str> {
    let mut n = node;
    for p in path {
        n = n.children().find(|c| c.has_tag_name(*p))?;
    }
    n.text().map(str::trim)
}

fn number(node: roxmltree::Node<'_, '_>, path: &[&str]) -> Result<Option<f64>, Malformed> {
    match text(node, path) {
        None => Ok(None),
        Some(t) => t
            .parse::<f64>()
            .ok()
            .filter(|v| v.is_finite())
            .map(Some)
            .ok_or_else(|| {
                member(
                    "main.xml",
                    format!("{}: `{t}` is not a number", path.join("/")),
                )
            }),
    }
}

/// Parses the surface of an X3P file.
pub fn parse(bytes: &[u8]) -> Result<Vec<Channel>, Malformed> {
    let mut zip = zip::ZipArchive::new(std::io::Cursor::new(bytes))
        .map_err(|e| Malformed::at_offset(0, format!("not a readable zip: {e}")))?;
    let xml = read_member(&mut zip, "main.xml")?;
    let xml = std::str::from_utf8(&xml)
        .map_err(|e| member("main.xml", format!("not UTF-8 at byte {}", e.valid_up_to())))?;
    let doc = roxmltree::Document::parse(xml)
        .map_err(|e| member("main.xml", format!("invalid XML: {e}")))?;
    let root = doc.root_element();
    let rec1 = root
        .children()
        .find(|c| c.has_tag_name("Record1"))
        .ok_or_else(|| member("main.xml", "no Record1"))?;
    let rec3 = root
        .children()
        .find(|c| c.has_tag_name("Record3"))
        .ok_or_else(|| member("main.xml", "no Record3"))?;
    let feature = text(rec1, &["FeatureType"]).unwrap_or("SUR");
    if feature != "SUR" {
        return Err(member(
            "main.xml",
            format!("feature type `{feature}` is not an areal surface (SUR)"),
        ));
    }
    let mut inc = [0.0; 2];
    for (k, axis) in ["CX", "CY"].iter().enumerate() {
        let kind = text(rec1, &["Axes", axis, "AxisType"]).unwrap_or("");
        if kind != "I" {
            return Err(member(
                "main.xml",
                format!("axis {axis} has type `{kind}`; only incremental (I) axes form a grid"),
            ));
        }
        inc[k] = number(rec1, &["Axes", axis, "Increment"])?.unwrap_or(1.0);
        if inc[k] <= 0.0 {
            return Err(member(
                "main.xml",
                format!("axis {axis} increment {} is not positive", inc[k]),
            ));
        }
    }
    let z_inc = number(rec1, &["Axes", "CZ", "Increment"])?.unwrap_or(1.0);
    let z_off = number(rec1, &["Axes", "CZ", "Offset"])?.unwrap_or(0.0);
    let dim = |a: &str| -> Result<usize, Malformed> {
        let t = text(rec3, &["MatrixDimension", a])
            .ok_or_else(|| member("main.xml", format!("MatrixDimension/{a} missing")))?;
        t.parse().map_err(|_| {
            member(
                "main.xml",
                format!("MatrixDimension/{a}: `{t}` is not a count"),
            )
        })
    };
    let (nx, ny, nz) = (dim("SizeX")?, dim("SizeY")?, dim("SizeZ")?);
    if nx == 0 || ny == 0 || nz != 1 {
        return Err(member(
            "main.xml",
            format!("matrix {nx} × {ny} × {nz} is not one layer of a surface"),
        ));
    }
    let n = nx
        .checked_mul(ny)
        .ok_or_else(|| member("main.xml", "matrix size overflows"))?;
    let raw: Vec<f64> = if let Some(link) = text(rec3, &["DataLink", "PointDataLink"]) {
        let num = match text(rec1, &["Axes", "CZ", "DataType"]).unwrap_or("D") {
            "I" => Num::I16,
            "L" => Num::I32,
            "F" => Num::F32,
            "D" => Num::F64,
            t => {
                return Err(member(
                    "main.xml",
                    format!("CZ data type `{t}` is not I, L, F or D"),
                ));
            }
        };
        let data = read_member(&mut zip, link)?;
        if data.len() != n * num.size() {
            return Err(member(
                link,
                format!(
                    "{} bytes, {nx} × {ny} values of {} bytes need {}",
                    data.len(),
                    num.size(),
                    n * num.size()
                ),
            ));
        }
        num.read_all(Bytes::le(&data), 0, n, link)
            .map_err(|m| member(link, m.what))?
    } else {
        let list = rec3
            .children()
            .find(|c| c.has_tag_name("DataList"))
            .ok_or_else(|| member("main.xml", "neither DataLink nor DataList"))?;
        let data: Vec<f64> = list
            .children()
            .filter(|c| c.has_tag_name("Datum"))
            .enumerate()
            .map(|(k, d)| match d.text().map(str::trim) {
                None | Some("") => Ok(f64::NAN),
                Some(t) => t
                    .parse()
                    .map_err(|_| member("main.xml", format!("Datum {k}: `{t}` is not a number"))),
            })
            .collect::<Result<_, _>>()?;
        if data.len() != n {
            return Err(member(
                "main.xml",
                format!("{} Datum elements, {nx} × {ny} expected", data.len()),
            ));
        }
        data
    };
    Ok(vec![Channel {
        name: "Default".to_string(),
        unit: "m".to_string(),
        nx,
        ny,
        size_x: inc[0] * nx as f64,
        size_y: inc[1] * ny as f64,
        xy_unit: "m".to_string(),
        data: raw.into_iter().map(|v| z_off + z_inc * v).collect(),
    }])
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::Write;

    fn x3p(body: &str, bin: Option<&[u8]>) -> Vec<u8> {
        let mut buf = std::io::Cursor::new(Vec::new());
        {
            let mut z = zip::ZipWriter::new(&mut buf);
            let opt = zip::write::SimpleFileOptions::default();
            z.start_file("main.xml", opt).unwrap();
            z.write_all(body.as_bytes()).unwrap();
            if let Some(b) = bin {
                z.start_file("bindata/data.bin", opt).unwrap();
                z.write_all(b).unwrap();
            }
            z.finish().unwrap();
        }
        buf.into_inner()
    }

    fn xml(z_axis: &str, record3: &str) -> String {
        format!(
            "<?xml version=\"1.0\"?><p:ISO5436_2 xmlns:p=\"http://www.opengps.eu/2008/ISO5436_2\"><Record1><FeatureType>SUR</FeatureType><Axes>\
             <CX><AxisType>I</AxisType><Increment>1e-6</Increment></CX><CY><AxisType>I</AxisType><Increment>2e-6</Increment></CY>\
             <CZ><AxisType>A</AxisType>{z_axis}</CZ></Axes></Record1><Record3><MatrixDimension><SizeX>2</SizeX><SizeY>3</SizeY>\
             <SizeZ>1</SizeZ></MatrixDimension>{record3}</Record3></p:ISO5436_2>"
        )
    }

    #[test]
    fn binary_and_inline_data_agree() {
        let bin: Vec<u8> = (0..6i32).flat_map(|v| v.to_le_bytes()).collect();
        let f = x3p(
            &xml(
                "<DataType>L</DataType><Increment>1e-9</Increment><Offset>1e-8</Offset>",
                "<DataLink><PointDataLink>bindata/data.bin</PointDataLink></DataLink>",
            ),
            Some(&bin),
        );
        assert!(detect(&f));
        let c = parse(&f).unwrap().remove(0);
        assert_eq!((c.nx, c.ny), (2, 3));
        assert!((c.size_y - 6e-6).abs() < 1e-20);
        assert!((c.at(1, 2) - (1e-8 + 5e-9)).abs() < 1e-22);
        let inline = x3p(
            &xml(
                "<Increment>1e-9</Increment><Offset>1e-8</Offset>",
                "<DataList><Datum>0</Datum><Datum>1</Datum><Datum>2</Datum><Datum>3</Datum><Datum/><Datum>5</Datum></DataList>",
            ),
            None,
        );
        let d = parse(&inline).unwrap().remove(0);
        assert!((d.at(1, 2) - c.at(1, 2)).abs() < 1e-22);
        assert!(d.at(0, 2).is_nan());
    }

    #[test]
    fn short_point_data_is_refused() {
        let f = x3p(
            &xml(
                "<DataType>D</DataType>",
                "<DataLink><PointDataLink>bindata/data.bin</PointDataLink></DataLink>",
            ),
            Some(&[0u8; 40]),
        );
        let e = parse(&f).unwrap_err();
        assert!(e.what.contains("need 48"), "{}", e.what);
    }

    #[test]
    fn fuzzed_files_never_panic() {
        let bin: Vec<u8> = (0..6i32).flat_map(|v| v.to_le_bytes()).collect();
        let link = "<DataLink><PointDataLink>bindata/data.bin</PointDataLink></DataLink>";
        let f = x3p(&xml("<DataType>L</DataType>", link), Some(&bin));
        crate::afm::bin::fuzz(&f, parse, true);
    }
}
