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
//! Parsers check every declared size against the bytes present before allocating, and never
//! index past the end: bad files give an [`AfmError`] naming the file, the format tried and the
//! offset, line or field.

pub mod ascii;
pub mod batch;
mod bin;
mod error;
pub mod gsf;
pub mod gwy;
pub mod ibw;
pub mod map;
pub mod nanoscope;
pub mod nid;
pub mod park;
mod scan;
pub mod units;
pub mod x3p;
pub mod xyz;

pub use error::{AfmError, Location, Malformed};
pub use scan::{
    Channel, ChannelChoice, ChannelSelector, ChoiceReason, ChoiceSummary, Format, Scan, Stats,
};

use std::path::Path;

/// Files larger than this are refused before reading: no AFM scan needs 2 GiB.
pub const MAX_FILE_BYTES: u64 = 2 << 30;

/// Reads and parses the AFM file at `path`.
pub fn open(path: impl AsRef<Path>) -> Result<Scan, AfmError> {
    let path = path.as_ref();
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

/// Detects the format of `bytes` from their content (`file_name` only for messages and to break
/// ties) and parses them.
pub fn read_bytes(file_name: &str, bytes: &[u8]) -> Result<Scan, AfmError> {
    let Some(format) = detect(file_name, bytes) else {
        let tried: Vec<String> = Format::ALL.iter().map(ToString::to_string).collect();
        return Err(AfmError::UnknownFormat {
            file: file_name.to_string(),
            tried: tried.join(", "),
            hint: format!(
                "the first bytes are {:?}",
                String::from_utf8_lossy(&bytes[..bytes.len().min(24)])
            ),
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
    Ok(Scan {
        format,
        file: file_name.to_string(),
        channels,
    })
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
        (Format::ParkTiff, park::detect),
        (Format::NanoScope, nanoscope::detect),
        (Format::NanosurfNid, nid::detect),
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
