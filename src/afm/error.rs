//! The one error type of the `afm` layer. Every variant names the file and, for malformed
//! content, the format that was tried and where in the file it went wrong.

use super::scan::Format;
use crate::physics::{HeightfieldError, ProfileError};
use std::fmt;
use thiserror::Error;

/// Where in a file a parser found a problem.
#[derive(Clone, Debug, PartialEq)]
pub enum Location {
    /// Byte offset from the start of the file (binary formats).
    Offset(u64),
    /// 1-based text line.
    Line(usize),
    /// A named header field or XML element.
    Field(String),
    /// A member of a container (zip entry, TIFF tag) and a position inside it.
    Member(String),
}

impl fmt::Display for Location {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Location::Offset(o) => write!(f, "byte offset {o}"),
            Location::Line(l) => write!(f, "line {l}"),
            Location::Field(name) => write!(f, "field `{name}`"),
            Location::Member(m) => write!(f, "{m}"),
        }
    }
}

/// What a format parser reports; `read_bytes` adds the file name and the format tried.
#[derive(Clone, Debug, PartialEq)]
pub struct Malformed {
    pub at: Location,
    pub what: String,
}

impl Malformed {
    pub fn new(at: Location, what: impl Into<String>) -> Self {
        Malformed {
            at,
            what: what.into(),
        }
    }
    pub fn at_offset(offset: usize, what: impl Into<String>) -> Self {
        Malformed::new(Location::Offset(offset as u64), what)
    }
    pub fn at_line(line: usize, what: impl Into<String>) -> Self {
        Malformed::new(Location::Line(line), what)
    }
    pub fn field(name: &str, what: impl Into<String>) -> Self {
        Malformed::new(Location::Field(name.to_string()), what)
    }
}

/// Errors of the `afm` layer.
#[derive(Debug, Error)]
pub enum AfmError {
    #[error("{file}: cannot read: {source}")]
    Io {
        file: String,
        #[source]
        source: std::io::Error,
    },
    #[error("{file}: not a recognised AFM file (tried: {tried}); {hint}")]
    UnknownFormat {
        file: String,
        tried: String,
        hint: String,
    },
    #[error("{file}: {format}: {at}: {what}")]
    Malformed {
        file: String,
        format: Format,
        at: Location,
        what: String,
    },
    #[error("channel `{channel}` has unit `{unit}`, which is not a length")]
    NotALength { channel: String, unit: String },
    #[error("{file}: no channel {wanted}; channels are: {available}")]
    NoSuchChannel {
        file: String,
        wanted: String,
        available: String,
    },
    #[error("{file}: no height channel: no channel has a length unit (channels: {available})")]
    NoHeightChannel { file: String, available: String },
    #[error("channel `{channel}`: lateral unit `{unit}` is not a length")]
    LateralNotALength { channel: String, unit: String },
    #[error(transparent)]
    Profile(#[from] ProfileError),
    #[error(transparent)]
    Heightfield(#[from] HeightfieldError),
}

impl AfmError {
    pub(crate) fn malformed(file: &str, format: Format, m: Malformed) -> Self {
        AfmError::Malformed {
            file: file.to_string(),
            format,
            at: m.at,
            what: m.what,
        }
    }
}
