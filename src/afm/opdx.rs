//! Bruker Dektak OPDx (`.opdx`, Dektak XT stylus and Vision64 optical profilers): the magic
//! `VCA DATA\x01\x00\x00\x55`, then a tree of named, typed items, little-endian, closed by a
//! terminator item (type `0x7F`).
//!
//! An item is a name (`u32` length + UTF-8), a type byte and its payload: scalars (`0x01` bool,
//! `0x04`–`0x0B` integers, `0x0C` f32, `0x0D` f64), `0x12` a string (variable length), `0x13` a
//! quantity (f64 value, name, unit symbol), `0x15` a 9-byte time stamp, `0x18` a unit, `0x0E`
//! a type id, `0x40` a double array, `0x42` a string list, `0x00` a matrix, `0x7C` position
//! data, and the containers `0x7D`, `0x46`, `0x47` holding further items and two closing bytes.
//! A variable length is one byte saying how many bytes (1, 2 or 4) hold the length.
//!
//! `/MetaData/DataKind` says what the file holds. `Surface Profile` (a line scan): every name
//! in `/MetaData/1D_Channels/Height` is a channel `/1D_Data/NAME` with `NumPoints`, `Extent`
//! (the length, with unit) and `DataScale` (height per stored unit); its `Array` holds the f64
//! values after 5 leading bytes. `Surface Height` (a map): `/MetaData/PrimaryData2D` names
//! `/2D_Data/NAME` with `Dimension2Points`/`Dimension1Points` (x/y), the extents, `DataScale`
//! and a `Matrix` of f32 values, rows of x. Heights are `value · DataScale` in its unit; a
//! line scan is one row (`ny = 1`, `size_y` one spacing). An extent is the distance from the
//! first to the last point, `(n − 1)` spacings, so the physical size is `extent · n / (n − 1)`. Non-finite values are missing points.
//! This follows SurfaceTopography's reading of the format, against whose output it is tested.

use super::bin::{Bytes, Num};
use super::error::{Location, Malformed};
use super::scan::Channel;
use super::units;
use std::collections::HashMap;

const MAGIC: &[u8] = b"VCA DATA\x01\x00\x00\x55";
/// Nesting deeper than this is refused: a crafted file must not exhaust the stack.
const MAX_DEPTH: usize = 32;

/// Whether `bytes` start with the OPDx magic.
pub fn detect(bytes: &[u8]) -> bool {
    bytes.starts_with(MAGIC)
}

#[derive(Clone, Debug)]
enum Value {
    Number(f64),
    Text(String),
    Quantity(f64, String),
    Strings(Vec<String>),
    /// Start and length of a double array's bytes.
    Array(usize, usize),
    /// Start, byte length, x and y points of a matrix.
    Matrix(usize, usize, usize, usize),
}

struct Reader<'a> {
    b: Bytes<'a>,
    at: usize,
    items: HashMap<String, Value>,
}

impl Reader<'_> {
    fn u8(&mut self) -> Result<u8, Malformed> {
        let v = self.b.u8(self.at)?;
        self.at += 1;
        Ok(v)
    }
    fn u32(&mut self) -> Result<u32, Malformed> {
        let v = self.b.u32(self.at)?;
        self.at += 4;
        Ok(v)
    }
    fn f64(&mut self) -> Result<f64, Malformed> {
        let v = self.b.f64(self.at)?;
        self.at += 8;
        Ok(v)
    }
    fn skip(&mut self, n: usize, what: &str) -> Result<&[u8], Malformed> {
        let s = self.b.slice(self.at, n, what)?;
        self.at += n;
        Ok(s)
    }
    fn name(&mut self) -> Result<String, Malformed> {
        let n = self.u32()? as usize;
        let s = self.skip(n, "item name")?;
        Ok(String::from_utf8_lossy(s).into_owned())
    }
    fn varlen(&mut self) -> Result<usize, Malformed> {
        let at = self.at;
        Ok(match self.u8()? {
            1 => self.u8()? as usize,
            2 => {
                let v = self.b.u16(self.at)?;
                self.at += 2;
                v as usize
            }
            4 => self.u32()? as usize,
            k => {
                return Err(Malformed::at_offset(
                    at,
                    format!("length of {k} bytes; 1, 2 or 4 are defined"),
                ));
            }
        })
    }
    /// `(value, symbol)` of a unit payload: name, symbol, f64, 12 bytes.
    fn unit_data(&mut self) -> Result<(f64, String), Malformed> {
        self.name()?;
        let symbol = self.name()?;
        let v = self.f64()?;
        self.skip(12, "unit")?;
        Ok((v, symbol))
    }
    fn end_at(&mut self, start: usize, len: usize, what: &str) -> Result<(), Malformed> {
        let end = start
            .checked_add(len)
            .filter(|&e| e <= self.b.data.len())
            .ok_or_else(|| {
                Malformed::at_offset(start, format!("{what} runs past the end of the file"))
            })?;
        if self.at > end {
            return Err(Malformed::at_offset(
                start,
                format!("{what} is longer than its declared {len} bytes"),
            ));
        }
        self.at = end;
        Ok(())
    }

    /// Reads one item under `prefix`; `false` at the terminator.
    fn item(&mut self, prefix: &str, depth: usize) -> Result<bool, Malformed> {
        if depth > MAX_DEPTH {
            return Err(Malformed::at_offset(
                self.at,
                format!("items nested deeper than {MAX_DEPTH}"),
            ));
        }
        let name = self.name()?;
        let path = format!("{prefix}/{name}");
        let type_at = self.at;
        let kind = self.u8()?;
        let scalar = |r: &mut Self, num: Num| -> Result<Value, Malformed> {
            let v = num.read_all(r.b, r.at, 1, &path)?[0];
            r.at += num.size();
            Ok(Value::Number(v))
        };
        let value = match kind {
            0x7F => return Ok(false),
            0x7D | 0x46 | 0x47 => {
                let len = self.varlen()?;
                let start = self.at;
                while self.item(&path, depth + 1)? {}
                self.skip(2, "container end")?;
                self.end_at(start, len, &format!("container `{path}`"))?;
                return Ok(true);
            }
            0x01 => {
                let v = self.u8()?;
                Value::Number(v as f64)
            }
            0x04 => scalar(self, Num::I16)?,
            0x05 => scalar(self, Num::U16)?,
            0x06 => scalar(self, Num::I32)?,
            0x07 => scalar(self, Num::U32)?,
            0x0A | 0x0B => {
                let lo = self.u32()? as f64;
                let hi = self.u32()? as f64;
                Value::Number(hi * 4294967296.0 + lo)
            }
            0x0C => scalar(self, Num::F32)?,
            0x0D => Value::Number(self.f64()?),
            0x0E => {
                self.name()?;
                let len = self.varlen()?;
                self.skip(len, "type id")?;
                return Ok(true);
            }
            0x12 => {
                let len = self.varlen()?;
                Value::Text(String::from_utf8_lossy(self.skip(len, &path)?).into_owned())
            }
            0x13 => {
                let len = self.varlen()?;
                let start = self.at;
                let v = self.f64()?;
                self.name()?;
                let symbol = self.name()?;
                self.end_at(start, len, &path)?;
                Value::Quantity(v, symbol)
            }
            0x15 => {
                self.skip(9, "time stamp")?;
                return Ok(true);
            }
            0x18 => {
                let len = self.varlen()?;
                let start = self.at;
                let (v, symbol) = self.unit_data()?;
                self.end_at(start, len, &path)?;
                Value::Quantity(v, symbol)
            }
            0x40 => {
                self.name()?;
                let len = self.varlen()?;
                let start = self.at;
                self.skip(len, &path)?;
                Value::Array(start, len)
            }
            0x42 => {
                self.name()?;
                let len = self.varlen()?;
                let start = self.at;
                let mut names = Vec::new();
                while self.at < start.saturating_add(len) {
                    names.push(self.name()?);
                }
                self.end_at(start, len, &path)?;
                Value::Strings(names)
            }
            0x00 => {
                self.name()?;
                self.u32()?;
                self.name()?;
                let len = self.varlen()?;
                let ny = self.u32()? as usize;
                let nx = self.u32()? as usize;
                let bytes = len.checked_sub(8).ok_or_else(|| {
                    Malformed::at_offset(
                        type_at,
                        format!("matrix `{path}` is shorter than its size fields"),
                    )
                })?;
                let start = self.at;
                self.skip(bytes, &path)?;
                Value::Matrix(start, bytes, nx, ny)
            }
            0x7C => {
                self.name()?;
                let len = self.varlen()?;
                let start = self.at;
                self.end_at(start, len, &path)?;
                return Ok(true);
            }
            k => {
                return Err(Malformed::at_offset(
                    type_at,
                    format!("item `{path}` has type {k:#04x}, which this reader does not know"),
                ));
            }
        };
        self.items.insert(path, value);
        Ok(true)
    }
}

/// The physical size (`n` spacings) of `n` points whose first and last are `extent` apart.
fn size_from_extent(extent: f64, n: usize) -> f64 {
    if n > 1 {
        extent * n as f64 / (n - 1) as f64
    } else {
        extent
    }
}

fn get<'a>(items: &'a HashMap<String, Value>, key: &str) -> Result<&'a Value, Malformed> {
    items
        .get(key)
        .ok_or_else(|| Malformed::new(Location::Member(key.to_string()), "missing"))
}

fn quantity(items: &HashMap<String, Value>, key: &str) -> Result<(f64, String), Malformed> {
    match get(items, key)? {
        Value::Quantity(v, s) if v.is_finite() => Ok((*v, s.clone())),
        other => Err(Malformed::new(
            Location::Member(key.to_string()),
            format!("is {other:?}, not a finite quantity"),
        )),
    }
}

fn count(items: &HashMap<String, Value>, key: &str) -> Result<usize, Malformed> {
    match get(items, key)? {
        Value::Number(v) if *v >= 1.0 && v.fract() == 0.0 && *v < 1e12 => Ok(*v as usize),
        other => Err(Malformed::new(
            Location::Member(key.to_string()),
            format!("is {other:?}, not a positive count"),
        )),
    }
}

fn text(items: &HashMap<String, Value>, key: &str) -> Result<String, Malformed> {
    match get(items, key)? {
        Value::Text(s) => Ok(s.clone()),
        other => Err(Malformed::new(
            Location::Member(key.to_string()),
            format!("is {other:?}, not text"),
        )),
    }
}

/// Parses the channels of an OPDx file.
pub fn parse(bytes: &[u8]) -> Result<Vec<Channel>, Malformed> {
    if !detect(bytes) {
        return Err(Malformed::at_offset(0, "no `VCA DATA` magic"));
    }
    let mut r = Reader {
        b: Bytes::le(bytes),
        at: MAGIC.len(),
        items: HashMap::new(),
    };
    while r.item("", 0)? {}
    let items = &r.items;
    let b = Bytes::le(bytes);
    let kind = text(items, "/MetaData/DataKind")?;
    let mut channels = Vec::new();
    match kind.as_str() {
        "Surface Profile" => {
            let names = match get(items, "/MetaData/1D_Channels/Height")? {
                Value::Strings(n) => n.clone(),
                other => {
                    return Err(Malformed::new(
                        Location::Member("/MetaData/1D_Channels/Height".into()),
                        format!("is {other:?}, not a list of names"),
                    ));
                }
            };
            for name in names {
                let p = format!("/1D_Data/{name}");
                let n = count(items, &format!("{p}/NumPoints"))?;
                let (extent, xy_unit) = quantity(items, &format!("{p}/Extent"))?;
                let length = size_from_extent(extent, n);
                let (scale, unit) = quantity(items, &format!("{p}/DataScale"))?;
                let key = format!("{p}/Array");
                let Value::Array(start, len) = get(items, &key)? else {
                    return Err(Malformed::new(
                        Location::Member(key),
                        "is not a double array",
                    ));
                };
                if len.checked_sub(5) != n.checked_mul(8) {
                    return Err(Malformed::new(
                        Location::Member(key),
                        format!("{len} bytes do not hold {n} doubles"),
                    ));
                }
                let data = Num::F64.read_all(b, start + 5, n, &key)?;
                let label = text(items, &format!("{p}/DataKind")).unwrap_or(name);
                channels.push(Channel {
                    name: label,
                    unit: units::canonical(&unit),
                    nx: n,
                    ny: 1,
                    size_x: length,
                    size_y: length / n as f64,
                    xy_unit: units::canonical(&xy_unit),
                    data: data
                        .into_iter()
                        .map(|v| if v.is_finite() { v * scale } else { f64::NAN })
                        .collect(),
                });
            }
        }
        "Surface Height" => {
            let name = text(items, "/MetaData/PrimaryData2D")?;
            let p = format!("/2D_Data/{name}");
            let ny = count(items, &format!("{p}/Dimension1Points"))?;
            let nx = count(items, &format!("{p}/Dimension2Points"))?;
            let (size_y, y_unit) = quantity(items, &format!("{p}/Dimension1Extent"))?;
            let (size_x, xy_unit) = quantity(items, &format!("{p}/Dimension2Extent"))?;
            let (scale, unit) = quantity(items, &format!("{p}/DataScale"))?;
            let key = format!("{p}/Matrix");
            let Value::Matrix(start, len, mx, my) = get(items, &key)? else {
                return Err(Malformed::new(Location::Member(key), "is not a matrix"));
            };
            let n = nx.checked_mul(ny).ok_or_else(|| {
                Malformed::new(Location::Member(key.clone()), "grid is too large")
            })?;
            if (*mx, *my) != (nx, ny) || n.checked_mul(4) != Some(*len) {
                return Err(Malformed::new(
                    Location::Member(key),
                    format!("{mx} × {my} matrix of {len} bytes for a {nx} × {ny} map"),
                ));
            }
            let data = Num::F32.read_all(b, *start, n, &key)?;
            let size_x = size_from_extent(size_x, nx);
            let size_y = size_from_extent(size_y, ny)
                * units::length_factor(&y_unit, &xy_unit).unwrap_or(1.0);
            channels.push(Channel {
                name: text(items, &format!("{p}/DataKind")).unwrap_or(name),
                unit: units::canonical(&unit),
                nx,
                ny,
                size_x,
                size_y,
                xy_unit: units::canonical(&xy_unit),
                data: data
                    .into_iter()
                    .map(|v| if v.is_finite() { v * scale } else { f64::NAN })
                    .collect(),
            });
        }
        other => {
            return Err(Malformed::new(
                Location::Member("/MetaData/DataKind".into()),
                format!("`{other}`; readable are `Surface Profile` and `Surface Height`"),
            ));
        }
    }
    Ok(channels)
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    fn name(s: &str) -> Vec<u8> {
        let mut v = (s.len() as u32).to_le_bytes().to_vec();
        v.extend_from_slice(s.as_bytes());
        v
    }
    fn item(n: &str, kind: u8, payload: &[u8]) -> Vec<u8> {
        let mut v = name(n);
        v.push(kind);
        v.extend_from_slice(payload);
        v
    }
    fn varlen(payload: Vec<u8>) -> Vec<u8> {
        let mut v = vec![4];
        v.extend_from_slice(&(payload.len() as u32).to_le_bytes());
        v.extend(payload);
        v
    }
    fn container(n: &str, items: &[Vec<u8>]) -> Vec<u8> {
        let mut body: Vec<u8> = items.concat();
        body.extend_from_slice(&item("", 0x7F, &[]));
        body.extend_from_slice(&[0xff, 0xff]);
        item(n, 0x7D, &varlen(body))
    }
    fn quantity(n: &str, v: f64, symbol: &str) -> Vec<u8> {
        let mut p = v.to_le_bytes().to_vec();
        p.extend(name("Length"));
        p.extend(name(symbol));
        item(n, 0x13, &varlen(p))
    }
    fn string(n: &str, s: &str) -> Vec<u8> {
        item(n, 0x12, &varlen(s.as_bytes().to_vec()))
    }

    /// A 4-point profile of 2 µm whose stored values are in nm (DataScale 1e-3 µm).
    pub(crate) fn profile() -> Vec<u8> {
        let mut list = name("StringList");
        list.extend(varlen(name("Raw")));
        let mut array = name("DoubleArray");
        let mut data = vec![0u8; 5];
        for v in [1.0f64, 2.0, f64::NAN, -4.0] {
            data.extend_from_slice(&v.to_le_bytes());
        }
        array.extend(varlen(data));
        let mut f = MAGIC.to_vec();
        f.extend(container(
            "MetaData",
            &[
                string("DataKind", "Surface Profile"),
                container("1D_Channels", &[item("Height", 0x42, &list)]),
            ],
        ));
        f.extend(container(
            "1D_Data",
            &[container(
                "Raw",
                &[
                    string("DataKind", "Height"),
                    item("NumPoints", 0x07, &4u32.to_le_bytes()),
                    quantity("Extent", 2.0, "\u{b5}m"),
                    quantity("DataScale", 1e-3, "\u{b5}m"),
                    item("Array", 0x40, &array),
                ],
            )],
        ));
        f.extend(item("", 0x7F, &[]));
        f
    }

    #[test]
    fn a_profile_is_one_scaled_line() {
        let c = &parse(&profile()).unwrap()[0];
        // 2 µm from the first to the fourth point: three spacings, four points of 2/3 µm.
        assert_eq!((c.name.as_str(), c.nx, c.ny), ("Height", 4, 1));
        assert!((c.size_x - 8.0 / 3.0).abs() < 1e-12);
        assert_eq!(
            (c.unit.as_str(), c.xy_unit.as_str()),
            ("\u{b5}m", "\u{b5}m")
        );
        assert_eq!((c.at(0, 0), c.at(3, 0)), (1e-3, -4e-3));
        assert!(c.at(2, 0).is_nan());
    }

    #[test]
    fn deep_nesting_is_refused_not_a_stack_overflow() {
        let mut inner = container("x", &[]);
        for _ in 0..100 {
            inner = container("x", &[inner]);
        }
        let mut f = MAGIC.to_vec();
        f.extend(inner);
        let e = parse(&f).unwrap_err();
        assert!(e.what.contains("nested deeper"), "{}", e.what);
    }

    #[test]
    fn fuzzed_files_never_panic() {
        crate::afm::bin::fuzz(&profile(), parse, true);
    }
}
