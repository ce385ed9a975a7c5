//! AFM profile files: readers for the formats researchers have, one entry point, and the
//! preprocessing that turns scans into 1D profiles for `physics`.
//!
//! Flow: [`open`] / [`read_bytes`] detect the format from the content (the extension only
//! breaks ties) and hand the bytes to one pure parser per format (`gsf`, `ascii`, …), which
//! returns [`Channel`]s or a [`Malformed`] (where and what). The result is a [`Scan`]; its
//! [`Scan::height_channel`] picks the topography, [`Channel::profile_set`] turns rows into a
//! [`ProfileSet`](crate::physics::ProfileSet) in um, and [`batch::remove_tilt`] removes the one
//! head tilt of a batch (thesis §5.3.3). [`batch::prepare`] does the whole batch step for
//! uploads: screen lines (rejecting non-finite, constant and clipped ones), build the sets,
//! remove the tilt and compute [`batch::BatchStats`].
//!
//! WSxM forward/backward pairs (`NAME.f.top` + `NAME.b.top`) are the one case where [`open`]
//! reads two files: either name gives both scans, forward first.
//!
//! Missing points are NaN in every reader (see [`Scan`]'s module for the grid conventions and
//! how NaN is kept away from the physics); `gonio formats` lists every format with its reference.
//!
//! Parsers check every declared size against the bytes present before allocating, and never
//! index past the end: bad files give an [`AfmError`] naming the file, the format tried and the
//! offset, line or field.

pub mod ascii;
pub mod batch;
pub mod bcr;
mod bin;
mod error;
pub mod gsf;
pub mod gwy;
pub mod ibw;
pub mod jpk;
pub mod lext;
pub mod map;
pub mod mdt;
pub mod mi;
pub mod nanoscope;
pub mod nid;
pub mod npy;
pub mod opd;
pub mod opdx;
pub mod park;
pub mod plu;
pub mod plux;
mod scan;
pub mod sdf;
pub mod sur;
mod tiff;
pub mod units;
pub mod vk4;
pub mod wsxm;
pub mod x3p;
pub mod xyz;

pub use error::{AfmError, Location, Malformed};
pub use scan::{
    AZIMUTH_TOLERANCE_DEG, Azimuth, AzimuthSource, Channel, ChannelChoice, ChannelSelector,
    ChoiceReason, ChoiceSummary, Format, FormatInfo, Scan, Stats,
};

use std::path::Path;

/// Files larger than this are refused before reading: no AFM scan needs 2 GiB.
pub const MAX_FILE_BYTES: u64 = 2 << 30;

/// Reads and parses the AFM file at `path`.
pub fn open(path: impl AsRef<Path>) -> Result<Scan, AfmError> {
    let path = path.as_ref();
    let mut scan = open_one(path)?;
    if scan.format == Format::Wsxm
        && let Some(partner) = wsxm_partner(path).filter(|p| p.is_file())
    {
        // WSxM saves the forward and backward scans of one image as `NAME.f.top` and
        // `NAME.b.top`: opening either reads both, forward first, as one scan.
        let other = open_one(&partner)?;
        if other.format != Format::Wsxm {
            return Err(AfmError::malformed(
                &other.file,
                other.format,
                Malformed::at_offset(0, format!("partner of `{}` is not a WSxM file", scan.file)),
            ));
        }
        let forward_first = path
            .file_name()
            .and_then(|n| n.to_str())
            .is_some_and(|n| n.to_ascii_lowercase().contains(".f."));
        scan.channels = if forward_first {
            [scan.channels, other.channels].concat()
        } else {
            [other.channels, scan.channels].concat()
        };
    }
    Ok(scan)
}

/// Reads and parses one file, without looking for a WSxM partner.
fn open_one(path: &Path) -> Result<Scan, AfmError> {
    let file = path.display().to_string();
    let io = |source| AfmError::Io {
        file: file.clone(),
        source,
    };
    let len = std::fs::metadata(path).map_err(io)?.len();
    if len > MAX_FILE_BYTES {
        return Err(AfmError::UnknownFormat {
            file,
            tried: "none".into(),
            hint: format!(
                "{len} bytes is larger than any AFM scan this reads ({MAX_FILE_BYTES} bytes)"
            ),
        });
    }
    let bytes = std::fs::read(path).map_err(io)?;
    read_bytes(&file, &bytes)
}

/// `NAME.b.EXT` for `NAME.f.EXT` and the reverse (any case), the WSxM forward/backward pair.
fn wsxm_partner(path: &Path) -> Option<std::path::PathBuf> {
    let name = path.file_name()?.to_str()?;
    let ext = Path::new(name).extension()?.to_str()?;
    let stem = &name[..name.len() - ext.len() - 1];
    let (base, dir) = stem.rsplit_once('.')?;
    let other = match dir {
        "f" => "b",
        "F" => "B",
        "b" => "f",
        "B" => "F",
        _ => return None,
    };
    Some(path.with_file_name(format!("{base}.{other}.{ext}")))
}

/// Detects the format of `bytes` from their content (`file_name` only for messages and to break
/// ties) and parses them.
pub fn read_bytes(file_name: &str, bytes: &[u8]) -> Result<Scan, AfmError> {
    let Some(format) = detect(file_name, bytes) else {
        let tried: Vec<String> = Format::ALL.iter().map(ToString::to_string).collect();
        return Err(AfmError::UnknownFormat {
            file: file_name.to_string(),
            tried: tried.join(", "),
            hint: not_read(bytes).map(str::to_string).unwrap_or_else(|| {
                format!(
                    "the first bytes are {:?}",
                    String::from_utf8_lossy(&bytes[..bytes.len().min(24)])
                )
            }),
        });
    };
    let channels =
        parse_as(format, bytes).map_err(|m| AfmError::malformed(file_name, format, m))?;
    if channels.is_empty() {
        return Err(AfmError::malformed(
            file_name,
            format,
            Malformed::at_offset(0, "the file holds no image channel"),
        ));
    }
    let scan_angle_deg =
        scan_angle_deg(format, bytes).map_err(|m| AfmError::malformed(file_name, format, m))?;
    if let Some(note) = scale_note(format, bytes) {
        tracing::warn!(file = file_name, %format, "{note}");
    }
    Ok(Scan {
        format,
        file: file_name.to_string(),
        channels,
        scan_angle_deg,
    })
}

/// The scan rotation `bytes` record as `format`, degrees ([`Scan::scan_angle_deg`] says what
/// it means); `None` for formats without one. A present but unreadable value is an error
/// naming the field, not a silent 0.
pub fn scan_angle_deg(format: Format, bytes: &[u8]) -> Result<Option<f64>, Malformed> {
    let deg = match format {
        Format::NanoScope => nanoscope::scan_angle_deg(bytes)?,
        Format::Jpk => jpk::scan_angle_deg(bytes)?,
        Format::IgorBinaryWave => ibw::scan_angle_deg(bytes)?,
        Format::ParkTiff => park::scan_angle_deg(bytes)?,
        Format::NanosurfNid => nid::scan_angle_deg(bytes)?,
        _ => None,
    };
    Ok(deg)
}

/// What the readers of `format` disagree on for these `bytes`, when it matters: for Olympus
/// LEXT a calibration that Gwyddion would not apply ([`lext::scale_note`]). `read_bytes` logs
/// it as a warning and `gonio inspect` prints it.
pub fn scale_note(format: Format, bytes: &[u8]) -> Option<String> {
    match format {
        Format::OlympusLext => lext::scale_note(bytes).ok().flatten(),
        _ => None,
    }
}

/// Parses `bytes` as `format`, without detection.
pub fn parse_as(format: Format, bytes: &[u8]) -> Result<Vec<Channel>, Malformed> {
    let channels = match format {
        Format::GwyddionSimpleField => gsf::parse(bytes)?,
        Format::AsciiMatrix => ascii::parse(bytes)?,
        Format::NanoScope => nanoscope::parse(bytes)?,
        Format::GwyddionXyz => xyz::parse(bytes)?,
        Format::IgorBinaryWave => ibw::parse(bytes)?,
        Format::NanosurfNid => nid::parse(bytes)?,
        Format::ParkTiff => park::parse(bytes)?,
        Format::GwyddionNative => gwy::parse(bytes)?,
        Format::X3p => x3p::parse(bytes)?,
        Format::Wsxm => wsxm::parse(bytes)?,
        Format::NumPy => npy::parse(bytes)?,
        Format::Sdf => sdf::parse(bytes)?,
        Format::Jpk => jpk::parse(bytes)?,
        Format::SensofarPlu => plu::parse(bytes)?,
        Format::SensofarPlux => plux::parse(bytes)?,
        Format::DektakOpdx => opdx::parse(bytes)?,
        Format::WykoOpd => opd::parse(bytes)?,
        Format::Bcr => bcr::parse(bytes)?,
        Format::DigitalSurf => sur::parse(bytes)?,
        Format::MolecularImaging => mi::parse(bytes)?,
        Format::NtMdt => mdt::parse(bytes)?,
        Format::KeyenceVk4 => vk4::parse(bytes)?,
        Format::OlympusLext => lext::parse(bytes)?,
    };
    for c in &channels {
        check_channel(c)?;
    }
    Ok(channels)
}

/// Invariants every parser must deliver; a violation is reported, not passed on.
fn check_channel(c: &Channel) -> Result<(), Malformed> {
    let field = |what: String| Malformed::new(Location::Field(c.name.clone()), what);
    if c.nx == 0 || c.ny == 0 || c.data.len() != c.nx * c.ny {
        return Err(field(format!(
            "grid {} × {} does not match {} values",
            c.nx,
            c.ny,
            c.data.len()
        )));
    }
    if !(c.size_x.is_finite() && c.size_x > 0.0 && c.size_y.is_finite() && c.size_y > 0.0) {
        return Err(field(format!(
            "physical size {} × {} is not positive",
            c.size_x, c.size_y
        )));
    }
    Ok(())
}

/// The HDF5 signature; an HDF5 superblock sits at byte 0 or at 512, 1024, 2048, … (HDF5
/// File Format Specification, "Format Signature").
const HDF5_SIGNATURE: &[u8; 8] = b"\x89HDF\r\n\x1a\n";

/// Why a file in a format gonio knows but does not read is refused, for the error's hint.
///
/// Zygo `.datx` is HDF5. Reading it needs an HDF5 reader: the `hdf5` and `hdf5-metno` crates
/// bind the libhdf5 C library (a C dependency in every build), and the pure-Rust readers are
/// incomplete for what DATX uses (compound attributes, chunked deflated datasets), with no
/// redistributable `.datx` to check one against. So such a file is recognised and refused.
fn not_read(bytes: &[u8]) -> Option<&'static str> {
    let hdf5 = std::iter::once(0)
        .chain((9..32).map(|k| 1usize << k))
        .take_while(|&at| at < bytes.len())
        .any(|at| bytes[at..].starts_with(HDF5_SIGNATURE));
    hdf5.then_some(
        "this is an HDF5 file (Zygo `.datx` is one), which gonio does not read; export the \
         surface from Zygo Mx as ISO 25178-72 `.x3p` or convert it with SurfaceTopography \
         (which reads `.datx`) to `.gsf`, and open that",
    )
}

/// The format of `bytes`: magic numbers first, text structure last. The extension decides only
/// between formats the content cannot tell apart (an Igor wave has no magic beyond its
/// version number, so it needs `.ibw` or a sane header).
pub fn detect(file_name: &str, bytes: &[u8]) -> Option<Format> {
    let ext = Path::new(file_name)
        .extension()
        .and_then(|e| e.to_str())
        .map(str::to_ascii_lowercase);
    let by_magic = [
        (
            Format::GwyddionSimpleField,
            gsf::detect as fn(&[u8]) -> bool,
        ),
        (Format::GwyddionNative, gwy::detect),
        (Format::X3p, x3p::detect),
        (Format::SensofarPlux, plux::detect),
        (Format::ParkTiff, park::detect),
        (Format::NanoScope, nanoscope::detect),
        (Format::NanosurfNid, nid::detect),
        (Format::Wsxm, wsxm::detect),
        (Format::NumPy, npy::detect),
        (Format::Sdf, sdf::detect),
        (Format::MolecularImaging, mi::detect),
        (Format::NtMdt, mdt::detect),
        (Format::KeyenceVk4, vk4::detect),
        (Format::DigitalSurf, sur::detect),
        (Format::Bcr, bcr::detect),
        (Format::DektakOpdx, opdx::detect),
        (Format::WykoOpd, opd::detect),
        (Format::Jpk, jpk::detect),
        (Format::OlympusLext, lext::detect),
        // A header without a magic number: tried after every format that has one.
        (Format::SensofarPlu, plu::detect),
    ];
    if let Some((f, _)) = by_magic.iter().find(|(_, d)| d(bytes)) {
        return Some(*f);
    }
    if ibw::detect(bytes) && (ext.as_deref() == Some("ibw") || ibw::parse(bytes).is_ok()) {
        return Some(Format::IgorBinaryWave);
    }
    if ascii::detect(bytes) {
        return Some(Format::AsciiMatrix);
    }
    if xyz::detect(bytes) {
        return Some(Format::GwyddionXyz);
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Each new format is recognised from its content under a misleading name, and no other
    /// detector claims it.
    #[test]
    fn content_decides_the_format_not_the_name() {
        let data: Vec<u8> = (0..12).flat_map(|v| (v as f64).to_le_bytes()).collect();
        let cases: Vec<(Vec<u8>, Format)> = vec![
            (wsxm::tests::file(), Format::Wsxm),
            (
                npy::tests::file("<f8", "(4, 3)", false, &data),
                Format::NumPy,
            ),
            (sdf::tests::TEXT.as_bytes().to_vec(), Format::Sdf),
            (sdf::tests::binary(), Format::Sdf),
            (mi::tests::file(), Format::MolecularImaging),
            (mdt::tests::file(), Format::NtMdt),
            (nid::tests::ezd(), Format::NanosurfNid),
            (vk4::tests::file(), Format::KeyenceVk4),
            (sur::tests::file(), Format::DigitalSurf),
            (bcr::tests::bcrf_unicode(), Format::Bcr),
            (opdx::tests::profile(), Format::DektakOpdx),
            (opd::tests::file(), Format::WykoOpd),
            (plu::tests::file(), Format::SensofarPlu),
            (plux::tests::file(), Format::SensofarPlux),
            (jpk::tests::file(), Format::Jpk),
            (lext::tests::file(), Format::OlympusLext),
        ];
        for (bytes, format) in cases {
            assert_eq!(detect("scan.txt", &bytes), Some(format), "{format}");
            let scan = read_bytes("scan.dat", &bytes).unwrap_or_else(|e| panic!("{e}"));
            assert_eq!(scan.format, format);
        }
    }

    /// A Zygo `.datx` is HDF5: recognised by its signature (at 0 or after a 512-byte user
    /// block) and refused with a message naming the format and what to convert it to.
    #[test]
    fn an_hdf5_file_is_refused_by_name() {
        for pad in [0usize, 512] {
            let mut b = vec![0u8; pad];
            b.extend_from_slice(HDF5_SIGNATURE);
            b.extend_from_slice(&[0; 64]);
            let e = read_bytes("scan.datx", &b).unwrap_err().to_string();
            assert!(e.starts_with("scan.datx: not a recognised AFM file"), "{e}");
            assert!(
                e.contains("HDF5") && e.contains(".datx") && e.contains(".x3p"),
                "{e}"
            );
        }
        // Not at a superblock position: no such hint.
        let mut b = vec![0u8; 100];
        b.extend_from_slice(HDF5_SIGNATURE);
        let e = read_bytes("scan.datx", &b).unwrap_err().to_string();
        assert!(!e.contains("HDF5"), "{e}");
    }
}
