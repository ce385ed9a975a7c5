//! Gwyddion native (`.gwy`, magic `GWYP`): a tree of serialised objects, little-endian. An
//! object is its type name (NUL-terminated), a `u32` byte size, then components: name
//! (NUL-terminated), a type letter and the value (`b`/`c` 1 byte, `i` i32, `q` i64, `d` f64,
//! `s` string, `o` object; upper case is an array with a `u32` count).
//!
//! The top `GwyContainer` holds the images as `/N/data` (`GwyDataField`: `xres`, `yres`,
//! `xreal`, `yreal`, `si_unit_xy`, `si_unit_z` as `GwySIUnit { unitstr }`, `data` as a
//! double array, x fastest, row 0 at the top) and their titles as `/N/data/title`.

use super::bin::Bytes;
use super::error::Malformed;
use super::scan::Channel;
use std::collections::BTreeMap;

/// Whether `bytes` start with the Gwyddion 2 magic.
pub fn detect(bytes: &[u8]) -> bool {
    bytes.starts_with(b"GWYP")
}

/// One deserialised value. Arrays of numbers are kept only for doubles (image data).
#[derive(Debug)]
enum Value {
    Int(i64),
    Double(f64),
    Str(String),
    Object(Object),
    Doubles(Vec<f64>),
    Other,
}

#[derive(Debug)]
struct Object {
    type_name: String,
    components: Vec<(String, Value)>,
}

impl Object {
    fn get(&self, name: &str) -> Option<&Value> {
        self.components
            .iter()
            .find(|(n, _)| n == name)
            .map(|(_, v)| v)
    }
}

/// Nested objects deeper than this are refused (a corrupt file must not exhaust the stack).
const MAX_DEPTH: usize = 32;

struct Reader<'a> {
    b: Bytes<'a>,
    pos: usize,
}

impl Reader<'_> {
    fn cstr(&mut self, end: usize) -> Result<String, Malformed> {
        let rest = self.b.data.get(self.pos..end).unwrap_or(&[]);
        let len = rest
            .iter()
            .position(|&c| c == 0)
            .ok_or_else(|| Malformed::at_offset(self.pos, "unterminated string"))?;
        let s = String::from_utf8_lossy(&rest[..len]).into_owned();
        self.pos += len + 1;
        Ok(s)
    }

    fn take(&mut self, n: usize, end: usize, what: &str) -> Result<usize, Malformed> {
        let at = self.pos;
        match at.checked_add(n) {
            Some(e) if e <= end => {
                self.pos = e;
                Ok(at)
            }
            _ => Err(Malformed::at_offset(
                at,
                format!("{what}: {n} bytes needed, the enclosing object ends at {end}"),
            )),
        }
    }

    fn count(&mut self, end: usize, elem: usize, what: &str) -> Result<usize, Malformed> {
        let at = self.take(4, end, what)?;
        let n = self.b.u32(at)? as usize;
        // Check the declared count against the bytes left before allocating anything.
        if n.checked_mul(elem).is_none_or(|len| len > end - self.pos) {
            return Err(Malformed::at_offset(
                at,
                format!(
                    "{what}: {n} elements do not fit in the {} bytes left",
                    end - self.pos
                ),
            ));
        }
        Ok(n)
    }

    fn object(&mut self, end: usize, depth: usize) -> Result<Object, Malformed> {
        if depth > MAX_DEPTH {
            return Err(Malformed::at_offset(self.pos, "objects nested too deeply"));
        }
        let type_name = self.cstr(end)?;
        let at = self.take(4, end, "object size")?;
        let size = self.b.u32(at)? as usize;
        let obj_end = self
            .pos
            .checked_add(size)
            .filter(|&e| e <= end)
            .ok_or_else(|| {
                Malformed::at_offset(
                    at,
                    format!(
                        "object `{type_name}` declares {size} bytes, only {} are left",
                        end - self.pos
                    ),
                )
            })?;
        let mut components = Vec::new();
        while self.pos < obj_end {
            let name = self.cstr(obj_end)?;
            let t_at = self.take(1, obj_end, "component type")?;
            let t = self.b.u8(t_at)?;
            let value = self.value(t, obj_end, depth, &name)?;
            components.push((name, value));
        }
        Ok(Object {
            type_name,
            components,
        })
    }

    fn value(&mut self, t: u8, end: usize, depth: usize, name: &str) -> Result<Value, Malformed> {
        let b = self.b;
        Ok(match t {
            b'b' | b'c' => Value::Int(b.u8(self.take(1, end, name)?)? as i64),
            b'i' => Value::Int(b.i32(self.take(4, end, name)?)? as i64),
            b'q' => Value::Int(b.u64(self.take(8, end, name)?)? as i64),
            b'd' => Value::Double(b.f64(self.take(8, end, name)?)?),
            b's' => Value::Str(self.cstr(end)?),
            b'o' => Value::Object(self.object(end, depth + 1)?),
            b'C' | b'I' | b'Q' => {
                let size = match t {
                    b'C' => 1,
                    b'I' => 4,
                    _ => 8,
                };
                let n = self.count(end, size, name)?;
                self.take(n * size, end, name)?;
                Value::Other
            }
            b'D' => {
                let n = self.count(end, 8, name)?;
                let at = self.take(n * 8, end, name)?;
                Value::Doubles(super::bin::Num::F64.read_all(b, at, n, name)?)
            }
            b'S' => {
                let n = self.count(end, 1, name)?;
                for _ in 0..n {
                    self.cstr(end)?;
                }
                Value::Other
            }
            b'O' => {
                let n = self.count(end, 6, name)?;
                for _ in 0..n {
                    self.object(end, depth + 1)?;
                }
                Value::Other
            }
            other => {
                return Err(Malformed::at_offset(
                    self.pos - 1,
                    format!("component `{name}` has unknown type `{}`", other as char),
                ));
            }
        })
    }
}

fn unit(field: &Object, name: &str) -> String {
    match field.get(name) {
        Some(Value::Object(u)) => match u.get("unitstr") {
            Some(Value::Str(s)) => s.clone(),
            _ => String::new(),
        },
        _ => String::new(),
    }
}

fn data_field(field: &Object, key: &str) -> Result<Channel, Malformed> {
    let int = |n: &str| match field.get(n) {
        Some(Value::Int(v)) if *v > 0 => Ok(*v as usize),
        _ => Err(Malformed::field(
            &format!("{key}/{n}"),
            "missing or not a positive integer",
        )),
    };
    let real = |n: &str| match field.get(n) {
        Some(Value::Double(v)) if v.is_finite() && *v > 0.0 => Ok(*v),
        None => Ok(1.0),
        _ => Err(Malformed::field(
            &format!("{key}/{n}"),
            "not a positive number",
        )),
    };
    let (nx, ny) = (int("xres")?, int("yres")?);
    let Some(Value::Doubles(data)) = field.get("data") else {
        return Err(Malformed::field(
            &format!("{key}/data"),
            "missing or not a double array",
        ));
    };
    if nx.checked_mul(ny) != Some(data.len()) {
        return Err(Malformed::field(
            &format!("{key}/data"),
            format!("{} values for a {nx} × {ny} field", data.len()),
        ));
    }
    Ok(Channel {
        name: String::new(),
        unit: unit(field, "si_unit_z"),
        nx,
        ny,
        size_x: real("xreal")?,
        size_y: real("yreal")?,
        xy_unit: unit(field, "si_unit_xy"),
        data: data.clone(),
    })
}

/// Parses every image (`/N/data`) of a Gwyddion file, in channel-number order.
pub fn parse(bytes: &[u8]) -> Result<Vec<Channel>, Malformed> {
    if !detect(bytes) {
        return Err(Malformed::at_offset(0, "missing the `GWYP` magic"));
    }
    let mut r = Reader {
        b: Bytes::le(bytes),
        pos: 4,
    };
    let top = r.object(bytes.len(), 0)?;
    if top.type_name != "GwyContainer" {
        return Err(Malformed::at_offset(
            4,
            format!("top object is `{}`, not GwyContainer", top.type_name),
        ));
    }
    let mut images: BTreeMap<u32, Channel> = BTreeMap::new();
    for (key, value) in &top.components {
        let Some(id) = key
            .strip_prefix('/')
            .and_then(|k| k.strip_suffix("/data"))
            .and_then(|k| k.parse::<u32>().ok())
        else {
            continue;
        };
        let Value::Object(field) = value else {
            continue;
        };
        if field.type_name == "GwyDataField" {
            let mut c = data_field(field, key)?;
            c.name = match top.get(&format!("/{id}/data/title")) {
                Some(Value::Str(t)) => t.clone(),
                _ => format!("Channel {id}"),
            };
            images.insert(id, c);
        }
    }
    Ok(images.into_values().collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Serialises like Gwyddion's `gwy_serialize_*`: name, size, components.
    fn object(type_name: &str, components: &[(&str, u8, Vec<u8>)]) -> Vec<u8> {
        let mut body = Vec::new();
        for (name, t, v) in components {
            body.extend_from_slice(name.as_bytes());
            body.push(0);
            body.push(*t);
            body.extend_from_slice(v);
        }
        let mut out = type_name.as_bytes().to_vec();
        out.push(0);
        out.extend_from_slice(&(body.len() as u32).to_le_bytes());
        out.extend(body);
        out
    }

    fn cstr(s: &str) -> Vec<u8> {
        let mut v = s.as_bytes().to_vec();
        v.push(0);
        v
    }

    fn file(values: &[f64], xres: i32) -> Vec<u8> {
        let unit = |u: &str| object("GwySIUnit", &[("unitstr", b's', cstr(u))]);
        let mut data = (values.len() as u32).to_le_bytes().to_vec();
        values
            .iter()
            .for_each(|v| data.extend_from_slice(&v.to_le_bytes()));
        let field = object(
            "GwyDataField",
            &[
                ("xres", b'i', xres.to_le_bytes().to_vec()),
                (
                    "yres",
                    b'i',
                    (values.len() as i32 / xres).to_le_bytes().to_vec(),
                ),
                ("xreal", b'd', 4e-6f64.to_le_bytes().to_vec()),
                ("yreal", b'd', 2e-6f64.to_le_bytes().to_vec()),
                ("si_unit_xy", b'o', unit("m")),
                ("si_unit_z", b'o', unit("m")),
                ("data", b'D', data),
            ],
        );
        let mut f = b"GWYP".to_vec();
        f.extend(object(
            "GwyContainer",
            &[
                ("/0/data/title", b's', cstr("Height")),
                ("/0/data", b'o', field),
                ("/0/base/palette", b's', cstr("Gray")),
            ],
        ));
        f
    }

    #[test]
    fn reads_fields_titles_and_units() {
        let c = parse(&file(&[1.0, 2.0, 3.0, 4.0, 5.0, 6.0], 3))
            .unwrap()
            .remove(0);
        assert_eq!(
            (c.name.as_str(), c.unit.as_str(), c.xy_unit.as_str()),
            ("Height", "m", "m")
        );
        assert_eq!((c.nx, c.ny, c.size_x, c.size_y), (3, 2, 4e-6, 2e-6));
        assert_eq!(c.at(0, 1), 4.0);
    }

    #[test]
    fn sizes_that_overrun_their_object_are_refused() {
        let mut f = file(&[1.0, 2.0], 2);
        // Inflate the array count of `data`: it must be refused, not allocated.
        let at = f.windows(6).position(|w| w == b"data\0D").unwrap() + 6;
        f[at..at + 4].copy_from_slice(&u32::MAX.to_le_bytes());
        assert!(parse(&f).unwrap_err().what.contains("do not fit"));
    }

    #[test]
    fn fuzzed_files_never_panic() {
        crate::afm::bin::fuzz(&file(&[1.0, 2.0, 3.0, 4.0, 5.0, 6.0], 3), parse, true);
    }
}
