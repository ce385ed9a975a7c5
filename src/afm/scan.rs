//! The reader-independent result of opening an AFM file: a [`Scan`] of [`Channel`]s, each one
//! regular grid of values with its units and physical size.
//!
//! Grid convention (for 1D profile sets and 2D heightfields alike): `data[j * nx + i]`, `i` along
//! x (fast scan, one line), `j` along y, row `j = 0` the top line as Gwyddion shows it. The
//! spacings are `dx = size_x / nx` and `dy = size_y / ny` in `xy_unit` ([`Channel::dx_um`],
//! [`Channel::dy_um`] in micrometres); values are in `unit` ([`Channel::heights_um`]).
//!
//! Missing points: profilometers mark points they could not measure (no fringe contrast,
//! masked by the instrument, "no data" codes such as a format's invalid sentinel). Every
//! reader stores such a point as NaN and nothing else; [`Stats::non_finite`] counts them and
//! the other statistics leave them out. No conversion passes NaN on to the physics:
//! [`Channel::profile_set`] refuses a line holding one with an error naming the line and
//! point, and the batch step rejects such lines by name.

use super::error::AfmError;
use super::units;
use crate::physics::ProfileSet;
use serde::Serialize;
use std::fmt;

/// The file formats `afm` reads.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize)]
pub enum Format {
    GwyddionSimpleField,
    AsciiMatrix,
    GwyddionXyz,
    NanoScope,
    IgorBinaryWave,
    NanosurfNid,
    ParkTiff,
    GwyddionNative,
    X3p,
    Wsxm,
    NumPy,
    Sdf,
    MolecularImaging,
    DigitalSurf,
    Bcr,
    DektakOpdx,
    SensofarPlu,
    Jpk,
    WykoOpd,
    NtMdt,
    SensofarPlux,
    KeyenceVk4,
    OlympusLext,
}

impl Format {
    /// Every format, in the order detection tries them.
    pub const ALL: [Format; 23] = [
        Format::GwyddionSimpleField,
        Format::GwyddionNative,
        Format::X3p,
        Format::Wsxm,
        Format::NumPy,
        Format::Sdf,
        Format::ParkTiff,
        Format::MolecularImaging,
        Format::NtMdt,
        Format::KeyenceVk4,
        Format::DigitalSurf,
        Format::Bcr,
        Format::DektakOpdx,
        Format::WykoOpd,
        Format::SensofarPlu,
        Format::SensofarPlux,
        Format::Jpk,
        Format::OlympusLext,
        Format::IgorBinaryWave,
        Format::NanoScope,
        Format::NanosurfNid,
        Format::AsciiMatrix,
        Format::GwyddionXyz,
    ];
}

/// What `gonio formats` and the README say about one format: the file names it comes as,
/// how the content is recognised, and what its reader was checked against.
#[derive(Clone, Copy, Debug, Serialize)]
pub struct FormatInfo {
    pub format: Format,
    pub name: &'static str,
    /// Extensions, lower case without the dot (`000` stands for NanoScope's numbered files).
    pub extensions: &'static [&'static str],
    /// What in the content identifies the format (the extension only breaks ties).
    pub detection: &'static str,
    /// The independent reader and the real files whose values the tests compare with.
    pub checked_against: &'static str,
}

impl Format {
    /// The description of this format.
    pub fn info(self) -> FormatInfo {
        let (name, extensions, detection, checked_against): (_, &'static [&'static str], _, _) =
            match self {
                Format::GwyddionSimpleField => (
                    "Gwyddion Simple Field",
                    &["gsf"],
                    "first line `Gwyddion Simple Field 1.0`",
                    "round trip through gonio's own writer",
                ),
                Format::AsciiMatrix => (
                    "ASCII matrix",
                    &["txt", "asc", "dat"],
                    "rows of equally many numbers, optional `#` header with sizes",
                    "SurfaceTopography 1.27.1 on matrix-3.txt, gwyddion-export-english.txt",
                ),
                Format::GwyddionXyz => (
                    "Gwyddion XYZ text",
                    &["xyz", "txt"],
                    "lines of three numbers on a regular grid",
                    "unit tests against hand-computed grids",
                ),
                Format::NanoScope => (
                    "Bruker/DI NanoScope",
                    &["spm", "000", "di", "001"],
                    "first line `\\*File list` (or `\\*EC File list`, `?*File list`)",
                    "SurfaceTopography 1.27.1 on di-1.di (7.2), di-2.di (5.31), di-3.di (9.1), di-4.di (5.12), di-5.di (10.0) and AFMReader's sample_0.spm (PeakForce QNM); 4.x by unit test",
                ),
                Format::IgorBinaryWave => (
                    "Igor binary wave (Asylum Research)",
                    &["ibw"],
                    "version 5 in the first two bytes and a consistent wave header",
                    "SurfaceTopography 1.27.1 on spot_1-1000nm.ibw and AFMReader's sample_0.ibw",
                ),
                Format::NanosurfNid => (
                    "Nanosurf NID / easyScan EZD",
                    &["nid", "ezd"],
                    "INI header with `[DataSet]` and the `#!` data marker",
                    "SurfaceTopography 1.27.1 on nid-1.nid; EZD (8-bit, `Frame` names): SurfaceTopography 1.27.1 (EZDReader) live in CI on a file built to Gwyddion's ezdfile description (tests/peer/built/built.ezd; `--` comments by unit test only); no redistributable EZD file found",
                ),
                Format::ParkTiff => (
                    "Park Systems TIFF",
                    &["tiff", "tif"],
                    "TIFF with the PSIA magic tag 50432",
                    "SurfaceTopography 1.27.1 on example_ps.tiff",
                ),
                Format::GwyddionNative => (
                    "Gwyddion native",
                    &["gwy"],
                    "magic `GWYP`",
                    "SurfaceTopography 1.27.1 on AFMReader's sample_0.gwy; unit tests on files built to the format description",
                ),
                Format::X3p => (
                    "ISO 25178-72 X3P",
                    &["x3p"],
                    "zip holding `main.xml`",
                    "SurfaceTopography 1.27.1 on x3p-2.x3p",
                ),
                Format::Wsxm => (
                    "WSxM",
                    &["top", "stp", "f.top", "b.top", "ch1", "cur"],
                    "first lines `WSxM file copyright …` and `SxM Image file`",
                    "SurfaceTopography 1.27.1 on top-1.top, stp-1.stp and AFMReader's sample_0.top, sample_0.stp, sample_1_um_scale.top, sample_1_um_scale.stp",
                ),
                Format::NumPy => (
                    "NumPy array",
                    &["npy"],
                    "magic `\\x93NUMPY`",
                    "NumPy 2.4.6 (np.load) on example-2d.npy",
                ),
                Format::Sdf => (
                    "ISO 25178-71 SDF",
                    &["sdf"],
                    "magic `aISO-1.0` (text) or `bISO-1.0` (binary)",
                    "SurfaceTopography 1.27.1 on sdf-1.sdf (text); binary by unit test only",
                ),
                Format::MolecularImaging => (
                    "Molecular Imaging / Keysight PicoView",
                    &["mi"],
                    "first line `fileType      Image`",
                    "SurfaceTopography 1.27.1 on mi-1.mi",
                ),
                Format::DigitalSurf => (
                    "Digital Surf SUR",
                    &["sur"],
                    "magic `DIGITAL SURF`",
                    "SurfaceTopography 1.27.1 on sur-2.sur (117 missing points)",
                ),
                Format::Bcr => (
                    "BCR-STM / BCRF (SPIP)",
                    &["bcr", "bcrf"],
                    "first line `fileformat = bcrstm` or `bcrf` (Latin-1 or UTF-16)",
                    "SurfaceTopography 1.27.1 on bcrf-1.bcrf",
                ),
                Format::DektakOpdx => (
                    "Bruker Dektak OPDx",
                    &["opdx"],
                    "magic `VCA DATA\\x01\\x00\\x00\\x55`",
                    "SurfaceTopography 1.27.1 on opdx-3.opdx (a line scan)",
                ),
                Format::SensofarPlu => (
                    "Sensofar PLu",
                    &["plu", "apx"],
                    "PLu header: printable date, measurement type 1 or 3, first layer's grid equal to the calibration's",
                    "SurfaceTopography 1.27.1 on plu-1.plu",
                ),
                Format::Jpk => (
                    "JPK image scan (TIFF)",
                    &["jpk"],
                    "TIFF whose first directory has JPK tags 0x8000 and 0x8042",
                    "SurfaceTopography 1.27.1 on AFMReader's sample_0.jpk",
                ),
                Format::WykoOpd => (
                    "Wyko / Bruker Vision OPD",
                    &["opd"],
                    "block `Directory` after the two-byte prelude",
                    "SurfaceTopography 1.27.1 on opd-1.opd (116 missing points)",
                ),
                Format::SensofarPlux => (
                    "Sensofar PLUx",
                    &["plux"],
                    "zip holding `index.xml` with `<IMAGE_SIZE_X>`",
                    "SurfaceTopography 1.27.1 (PLUXReader) live in CI on a file built to Gwyddion's sensofarx description (tests/peer/built/built.plux); no redistributable real file found",
                ),
                Format::KeyenceVk4 => (
                    "Keyence VK4",
                    &["vk4"],
                    "magic `VK4_` and a zero file type",
                    "SurfaceTopography 1.27.1 (VKReader) live in CI on a file built to Gwyddion's keyence description (tests/peer/built/built.vk4); no redistributable real file found",
                ),
                Format::OlympusLext => (
                    "Olympus LEXT",
                    &["lext"],
                    "TIFF whose first ImageDescription is the `<TiffTagDescData>` XML",
                    "SurfaceTopography 1.27.1 (LEXTReader) live in CI on a file built to Gwyddion's lextfile description with Exif calibration factors not 1 (tests/peer/built/built.lext); no redistributable real file found; colour, thumbnail and INVALID mask not read",
                ),
                Format::NtMdt => (
                    "NT-MDT MDT (scanned frames)",
                    &["mdt"],
                    "magic `01 B0 93 FF` and a declared size equal to the file's",
                    "SurfaceTopography 1.27.1 (MDTReader) live in CI on a file built to Gwyddion's nt-mdt description (tests/peer/built/built.mdt); no redistributable real file found; MDA frames not read",
                ),
            };
        FormatInfo {
            format: self,
            name,
            extensions,
            detection,
            checked_against,
        }
    }
}

impl fmt::Display for Format {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.info().name)
    }
}

/// One image of a scan: `nx × ny` values on a regular grid.
#[derive(Clone, Debug, PartialEq)]
pub struct Channel {
    pub name: String,
    /// Unit of the values as the file gives it (`nm`, `m`, `V`, `deg`; empty if unknown).
    pub unit: String,
    /// Points along x, the fast-scan direction (one scan line).
    pub nx: usize,
    /// Points along y (number of scan lines).
    pub ny: usize,
    /// Physical size along x and y, in `xy_unit`; the sample spacing is `size_x / nx`.
    pub size_x: f64,
    pub size_y: f64,
    pub xy_unit: String,
    /// Row-major values, `data[j * nx + i]` with `i` along x and `j` along y; row `j = 0` is
    /// the top line of the image as Gwyddion shows it (readers of bottom-first formats flip).
    pub data: Vec<f64>,
}

/// Summary statistics of a channel, in its own unit. `rms` is about the mean.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Stats {
    pub mean: f64,
    pub rms: f64,
    pub min: f64,
    pub max: f64,
    /// Values that are NaN or infinite (left out of the other figures).
    pub non_finite: usize,
}

impl Channel {
    /// Value at grid point `(i, j)`, `i` along x.
    ///
    /// # Panics
    /// If `i >= nx` or `j >= ny`.
    pub fn at(&self, i: usize, j: usize) -> f64 {
        assert!(
            i < self.nx && j < self.ny,
            "({i}, {j}) outside {}×{}",
            self.nx,
            self.ny
        );
        self.data[j * self.nx + i]
    }

    /// Whether the values are heights (their unit is a length).
    pub fn is_height(&self) -> bool {
        units::um_per(&self.unit).is_some()
    }

    /// The values converted to micrometres; an error if the unit is not a length.
    pub fn heights_um(&self) -> Result<Vec<f64>, AfmError> {
        let f = units::um_per(&self.unit).ok_or_else(|| AfmError::NotALength {
            channel: self.name.clone(),
            unit: self.unit.clone(),
        })?;
        Ok(self.data.iter().map(|v| v * f).collect())
    }

    /// [`Channel::heights_um`] without the copy: the values are scaled to micrometres in
    /// their own buffer (bitwise the same numbers), which is returned.
    pub fn into_heights_um(self) -> Result<Vec<f64>, AfmError> {
        let f = units::um_per(&self.unit).ok_or_else(|| AfmError::NotALength {
            channel: self.name.clone(),
            unit: self.unit.clone(),
        })?;
        let mut data = self.data;
        if f != 1.0 {
            data.iter_mut().for_each(|v| *v *= f);
        }
        Ok(data)
    }

    /// Sample spacing along x in micrometres; an error if the lateral unit is not a length.
    pub fn dx_um(&self) -> Result<f64, AfmError> {
        let f = units::um_per(&self.xy_unit).ok_or_else(|| AfmError::LateralNotALength {
            channel: self.name.clone(),
            unit: self.xy_unit.clone(),
        })?;
        Ok(self.size_x * f / self.nx as f64)
    }

    /// Sample spacing along y in micrometres; an error if the lateral unit is not a length.
    pub fn dy_um(&self) -> Result<f64, AfmError> {
        let f = units::um_per(&self.xy_unit).ok_or_else(|| AfmError::LateralNotALength {
            channel: self.name.clone(),
            unit: self.xy_unit.clone(),
        })?;
        Ok(self.size_y * f / self.ny as f64)
    }

    /// Mean, rms about the mean, min and max over the finite values.
    pub fn stats(&self) -> Stats {
        let finite = || self.data.iter().copied().filter(|v| v.is_finite());
        let n = finite().count();
        let mean = finite().sum::<f64>() / n as f64;
        let var = finite().map(|v| (v - mean) * (v - mean)).sum::<f64>() / n as f64;
        Stats {
            mean,
            rms: var.sqrt(),
            min: finite().fold(f64::INFINITY, f64::min),
            max: finite().fold(f64::NEG_INFINITY, f64::max),
            non_finite: self.data.len() - n,
        }
    }

    /// The scan lines (rows, one per y) as profiles in micrometres, spacing `size_x / nx`.
    /// A line with a missing (NaN) point is refused with its line and point number.
    pub fn profile_set(
        &self,
        label: impl Into<String>,
        azimuth_rad: f64,
        batch: impl Into<String>,
    ) -> Result<ProfileSet, AfmError> {
        let heights = self.heights_um()?;
        let dx = self.dx_um()?;
        let lines: Vec<Vec<f64>> = heights
            .chunks_exact(self.nx.max(1))
            .map(<[f64]>::to_vec)
            .collect();
        Ok(ProfileSet::new(label, azimuth_rad, batch, dx, &lines)?)
    }
}

/// How the caller names a channel.
#[derive(Clone, Debug, PartialEq)]
pub enum ChannelSelector {
    /// Exact name (case-insensitive).
    Name(String),
    /// 0-based position in the file.
    Index(usize),
}

impl fmt::Display for ChannelSelector {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            ChannelSelector::Name(n) => write!(f, "named `{n}`"),
            ChannelSelector::Index(i) => write!(f, "at index {i}"),
        }
    }
}

/// Why a channel was taken as the height channel.
#[derive(Clone, Debug, PartialEq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum ChoiceReason {
    /// The caller named it.
    ByName,
    /// The caller gave its index.
    ByIndex,
    /// No selector: its name is a topography name (Height, ZSensor, HeightTrace, Z, …).
    TopographyName,
    /// No selector and no topography name: the first channel whose unit is a length.
    FirstLengthChannel,
}

/// The channel chosen for heights and why, for upload results and reports.
#[derive(Clone, Debug)]
pub struct ChannelChoice<'a> {
    pub index: usize,
    pub channel: &'a Channel,
    pub reason: ChoiceReason,
}

/// What an upload result or report records about the chosen channel.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct ChoiceSummary {
    pub index: usize,
    pub name: String,
    pub unit: String,
    pub reason: ChoiceReason,
    /// The same in words, e.g. "channel 3 `Height` (default: topography channel)".
    pub text: String,
}

impl ChannelChoice<'_> {
    /// An owned, serialisable record of the choice.
    pub fn summary(&self) -> ChoiceSummary {
        ChoiceSummary {
            index: self.index,
            name: self.channel.name.clone(),
            unit: self.channel.unit.clone(),
            reason: self.reason.clone(),
            text: self.to_string(),
        }
    }
}

impl fmt::Display for ChannelChoice<'_> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let why = match self.reason {
            ChoiceReason::ByName => "selected by name",
            ChoiceReason::ByIndex => "selected by index",
            ChoiceReason::TopographyName => "default: topography channel",
            ChoiceReason::FirstLengthChannel => "default: first channel with a length unit",
        };
        write!(f, "channel {} `{}` ({why})", self.index, self.channel.name)
    }
}

/// An opened AFM file: its format, every channel in file order, and the scan angle the file
/// records.
#[derive(Clone, Debug, PartialEq)]
pub struct Scan {
    pub format: Format,
    /// File name as given to `open`/`read_bytes`, for messages.
    pub file: String,
    pub channels: Vec<Channel>,
    /// The scan rotation the instrument recorded, degrees; `None` when the format has no
    /// such field or this file lacks it (a recorded 0 is `Some(0.0)`).
    ///
    /// Meaning: the angle of the fast-scan axis (the direction of every row, `i` in the grid
    /// convention above) from the sample's x axis, counter-clockwise positive as seen from
    /// above (+z towards the viewer). That is gonio's profile azimuth β (PHYSICS.md §1: "a
    /// profile's azimuth β is the direction of its scan line on the sample", x being the
    /// fast-scan direction of azimuth-0 profiles), so β = `scan_angle_deg` with no offset or
    /// sign change. The value is kept as the file gives it (330 stays 330; β and β + 180°
    /// are the same line direction for the MPSD, which `physics` handles).
    ///
    /// Where it comes from (each reader's docs give the field and its source):
    /// NanoScope `\Rotate Ang.` (radians), JPK tag 0x8044 `GridTheta` (radians), Asylum
    /// Igor note `ScanAngle` (degrees), Park TIFF header `angle` (degrees), Nanosurf NID
    /// `[DataSet\DataSetInfos\Scan] Rotation` (degrees, with its `°`). The sense of
    /// rotation is not stated by any of these formats' documents found; the counter-clockwise
    /// reading is the common convention of rotation angles in the xy plane (x towards y) and
    /// is assumed, not verified. The other formats record no scan rotation (ISO 25178 X3P/SDF
    /// have no such field) or one gonio does not read yet.
    pub scan_angle_deg: Option<f64>,
}

/// Where a profile set's azimuth β came from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum AzimuthSource {
    /// The user gave it (`FILE@DEG`, an upload's `azimuth_deg`).
    Given,
    /// The file's own scan angle ([`Scan::scan_angle_deg`]).
    ScanAngle,
    /// Neither: 0°, the fast axis taken as the sample's x axis.
    Default,
}

/// Given and recorded azimuths further apart than this (degrees, modulo 180°) are reported.
pub const AZIMUTH_TOLERANCE_DEG: f64 = 0.5;

/// A profile set's azimuth β in degrees, where it came from, and the file's own scan angle.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Azimuth {
    pub deg: f64,
    pub source: AzimuthSource,
    /// The scan angle the file records, if any (equal to `deg` when that is the source).
    pub scan_angle_deg: Option<f64>,
}

impl Azimuth {
    /// β for a file: the `given` angle wins; without one the file's scan angle; without that
    /// 0° (module docs of [`Scan::scan_angle_deg`]: β = scan angle).
    pub fn resolve(given: Option<f64>, scan_angle_deg: Option<f64>) -> Azimuth {
        let (deg, source) = match (given, scan_angle_deg) {
            (Some(g), _) => (g, AzimuthSource::Given),
            (None, Some(a)) => (a, AzimuthSource::ScanAngle),
            (None, None) => (0.0, AzimuthSource::Default),
        };
        Azimuth {
            deg,
            source,
            scan_angle_deg,
        }
    }

    /// When a given azimuth disagrees with the file's scan angle by more than
    /// [`AZIMUTH_TOLERANCE_DEG`]: the file's angle. Lines at β and β + 180° run along the same
    /// direction (the MPSD of a line does not depend on which way it is traversed), so the
    /// difference is taken modulo 180°.
    pub fn disagreement(&self) -> Option<f64> {
        let file = self.scan_angle_deg?;
        if self.source != AzimuthSource::Given {
            return None;
        }
        let d = (self.deg - file).rem_euclid(180.0);
        (d.min(180.0 - d) > AZIMUTH_TOLERANCE_DEG).then_some(file)
    }
}

impl fmt::Display for Azimuth {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self.source {
            AzimuthSource::Given => write!(f, "azimuth {}° given", self.deg),
            AzimuthSource::ScanAngle => {
                write!(f, "azimuth {}° from the file's scan angle", self.deg)
            }
            AzimuthSource::Default => {
                write!(f, "azimuth default 0°, the file records no scan angle")
            }
        }
    }
}

/// Channel names that mean topography, compared lower-case without spaces, `-`, `_`, `()`.
/// Order is preference: the channel instruments label as height (the feedback signal, what
/// users mean by topography) before the Z sensor reading, trace before retrace.
const TOPOGRAPHY_NAMES: [&str; 10] = [
    "height",
    "heighttrace",
    "zsensor",
    "zsensortrace",
    "topography",
    "zheight",
    "z",
    "scanforwardzaxis",
    "forwardtopography",
    "default",
];

fn squash(name: &str) -> String {
    name.chars()
        .filter(|c| c.is_alphanumeric())
        .flat_map(char::to_lowercase)
        .collect()
}

impl Scan {
    /// The height channel: the one selected, or by default the topography channel.
    pub fn height_channel(&self, selector: Option<&ChannelSelector>) -> Result<&Channel, AfmError> {
        Ok(self.choose_height_channel(selector)?.channel)
    }

    /// [`Scan::height_channel`] taken out of the scan, so its values can become the profiles'
    /// buffer without a copy; the other channels are dropped.
    pub fn into_height_channel(
        mut self,
        selector: Option<&ChannelSelector>,
    ) -> Result<Channel, AfmError> {
        let index = self.choose_height_channel(selector)?.index;
        Ok(self.channels.swap_remove(index))
    }

    /// Like [`Scan::height_channel`], also saying which channel and why.
    pub fn choose_height_channel(
        &self,
        selector: Option<&ChannelSelector>,
    ) -> Result<ChannelChoice<'_>, AfmError> {
        let choice = |index: usize, reason| ChannelChoice {
            index,
            channel: &self.channels[index],
            reason,
        };
        let found = match selector {
            Some(ChannelSelector::Name(name)) => self
                .channels
                .iter()
                .position(|c| c.name.eq_ignore_ascii_case(name.trim()))
                .map(|i| choice(i, ChoiceReason::ByName)),
            Some(ChannelSelector::Index(i)) => {
                (*i < self.channels.len()).then(|| choice(*i, ChoiceReason::ByIndex))
            }
            None => {
                let heights: Vec<usize> = (0..self.channels.len())
                    .filter(|&i| self.channels[i].is_height())
                    .collect();
                let by_name = TOPOGRAPHY_NAMES.iter().find_map(|t| {
                    heights
                        .iter()
                        .copied()
                        .find(|&i| squash(&self.channels[i].name) == *t)
                });
                let loose = || {
                    heights.iter().copied().find(|&i| {
                        let n = squash(&self.channels[i].name);
                        (n.contains("height")
                            || n.contains("topograph")
                            || n.contains("zaxis")
                            || n.contains("zsensor"))
                            && !n.contains("retrace")
                            && !n.contains("backward")
                    })
                };
                match by_name.or_else(loose) {
                    Some(i) => Some(choice(i, ChoiceReason::TopographyName)),
                    None => match heights.first() {
                        Some(&i) => Some(choice(i, ChoiceReason::FirstLengthChannel)),
                        None => {
                            return Err(AfmError::NoHeightChannel {
                                file: self.file.clone(),
                                available: self.channel_list(),
                            });
                        }
                    },
                }
            }
        };
        let Some(chosen) = found else {
            return Err(AfmError::NoSuchChannel {
                file: self.file.clone(),
                wanted: selector.map(ToString::to_string).unwrap_or_default(),
                available: self.channel_list(),
            });
        };
        if !chosen.channel.is_height() {
            return Err(AfmError::NotALength {
                channel: chosen.channel.name.clone(),
                unit: chosen.channel.unit.clone(),
            });
        }
        Ok(chosen)
    }

    fn channel_list(&self) -> String {
        let names: Vec<String> = self
            .channels
            .iter()
            .enumerate()
            .map(|(i, c)| format!("{i}: `{}` [{}]", c.name, c.unit))
            .collect();
        names.join(", ")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn chan(name: &str, unit: &str) -> Channel {
        Channel {
            name: name.into(),
            unit: unit.into(),
            nx: 4,
            ny: 2,
            size_x: 2.0,
            size_y: 1.0,
            xy_unit: "um".into(),
            data: vec![0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0],
        }
    }

    fn scan(chs: Vec<Channel>) -> Scan {
        Scan {
            format: Format::GwyddionSimpleField,
            file: "t.gsf".into(),
            channels: chs,
            scan_angle_deg: None,
        }
    }

    #[test]
    fn stats_use_rms_about_the_mean() {
        let s = chan("Height", "nm").stats();
        assert_eq!(s.mean, 3.5);
        // Population variance of 0..8 is (8² − 1)/12 = 5.25.
        assert!((s.rms - 5.25f64.sqrt()).abs() < 1e-12);
        assert_eq!((s.min, s.max, s.non_finite), (0.0, 7.0, 0));
    }

    #[test]
    fn profile_set_takes_rows_as_lines_in_um() {
        let p = chan("Height", "nm").profile_set("t", 0.0, "b").unwrap();
        assert_eq!(p.len(), 2);
        assert_eq!(p.dx(), 0.5);
        assert!((p.line(1)[2] - 6e-3).abs() < 1e-15);
    }

    #[test]
    fn default_prefers_topography_and_skips_non_lengths() {
        let s = scan(vec![
            chan("Phase", "deg"),
            chan("Amplitude", "V"),
            chan("ZSensor", "nm"),
            chan("Height", "nm"),
        ]);
        let c = s.choose_height_channel(None).unwrap();
        assert_eq!(
            (c.index, c.reason.clone()),
            (3, ChoiceReason::TopographyName)
        );
        let c = s
            .choose_height_channel(Some(&ChannelSelector::Name("zsensor".into())))
            .unwrap();
        assert_eq!((c.index, c.reason), (2, ChoiceReason::ByName));
        let e = s
            .height_channel(Some(&ChannelSelector::Index(0)))
            .unwrap_err();
        assert!(e.to_string().contains("not a length"), "{e}");
        let e = s
            .height_channel(Some(&ChannelSelector::Index(9)))
            .unwrap_err();
        assert!(e.to_string().contains("no channel at index 9"), "{e}");
        assert!(
            scan(vec![chan("Phase", "deg")])
                .height_channel(None)
                .is_err()
        );
    }

    #[test]
    fn a_missing_point_stops_the_profile_set_with_its_place() {
        let mut c = chan("Height", "nm");
        c.data[6] = f64::NAN;
        let s = c.stats();
        assert_eq!((s.non_finite, s.max), (1, 7.0));
        let e = c.profile_set("t", 0.0, "b").unwrap_err().to_string();
        assert!(e.contains("line 1, point 2 is NaN"), "{e}");
        assert!((c.dy_um().unwrap() - 0.5).abs() < 1e-15);
    }

    /// A given azimuth wins over the file's angle, the file's angle over the default; the
    /// disagreement is reported beyond half a degree, modulo 180° (β and β + 180° are one
    /// line direction), and never when there is nothing to disagree with.
    #[test]
    fn the_azimuth_resolves_given_then_file_then_zero() {
        let a = Azimuth::resolve(None, Some(30.0));
        assert_eq!(
            (a.deg, a.source, a.disagreement()),
            (30.0, AzimuthSource::ScanAngle, None)
        );
        let a = Azimuth::resolve(None, None);
        assert_eq!(
            (a.deg, a.source, a.disagreement()),
            (0.0, AzimuthSource::Default, None)
        );
        let a = Azimuth::resolve(Some(90.0), None);
        assert_eq!(
            (a.deg, a.source, a.disagreement()),
            (90.0, AzimuthSource::Given, None)
        );
        let a = Azimuth::resolve(Some(90.0), Some(30.0));
        assert_eq!(
            (a.deg, a.source, a.disagreement()),
            (90.0, AzimuthSource::Given, Some(30.0))
        );
        for (given, file) in [(30.4, 30.0), (210.0, 30.0), (-150.0, 30.0), (-30.0, 330.0)] {
            assert_eq!(
                Azimuth::resolve(Some(given), Some(file)).disagreement(),
                None,
                "{given}"
            );
        }
        assert_eq!(
            Azimuth::resolve(Some(30.6), Some(30.0)).disagreement(),
            Some(30.0)
        );
        assert_eq!(
            Azimuth::resolve(Some(-30.0), Some(30.0)).disagreement(),
            Some(30.0)
        );
        assert_eq!(
            Azimuth::resolve(None, Some(30.0)).to_string(),
            "azimuth 30° from the file's scan angle"
        );
    }

    #[test]
    fn heights_in_volts_are_refused() {
        assert!(matches!(
            chan("Amp", "V").heights_um(),
            Err(AfmError::NotALength { .. })
        ));
    }
}
