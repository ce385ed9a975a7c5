//! Integration tests: afm. Every sample file and every channel in it is compared with
//! `tests/data/afm/EXPECTED.json`, written by an independent reader (named per file under
//! `reader`; SurfaceTopography for most).
//!
//! Files marked `external` in EXPECTED are real instrument files from public repositories that
//! this repository may not carry (see `tests/data/afm/README.md`): their tests run when the
//! directory `$GONIO_AFM_EXTERNAL` holds them (checked by size before use) and are skipped,
//! saying so, otherwise.

use gonio::afm::{self, Channel, Format, units};
use serde_json::Value;
use std::path::PathBuf;

fn data_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/data/afm")
}

/// The sample file of an EXPECTED entry: committed here, or found in one of the folders that
/// `$GONIO_AFM_EXTERNAL` lists (a path list, `:`-separated on Unix, so the files of several
/// sources can sit in their own folders; CI points it at the resources of a pinned PyPI
/// package). `None` (with a message) when an external file is not available.
fn sample(e: &Value) -> Option<PathBuf> {
    let file = e["file"].as_str().unwrap();
    let Some(ext) = e.get("external") else {
        return Some(data_dir().join(file));
    };
    let from = match ext.get("package").and_then(Value::as_str) {
        Some(package) => format!("{}, or {package}", source(ext)),
        None => source(ext),
    };
    let Some(dirs) = std::env::var_os("GONIO_AFM_EXTERNAL") else {
        eprintln!("skipped {file}: set GONIO_AFM_EXTERNAL to a folder holding it ({from})");
        return None;
    };
    let found = std::env::split_paths(&dirs)
        .map(|dir| dir.join(file))
        .find(|path| std::fs::metadata(path).map(|m| m.len()).ok() == ext["bytes"].as_u64());
    if found.is_none() {
        eprintln!(
            "skipped {file}: not in GONIO_AFM_EXTERNAL with {} bytes ({from})",
            ext["bytes"]
        );
    }
    found
}

/// Where an external file comes from: repository, path and, when recorded, commit.
fn source(ext: &Value) -> String {
    let mut s = format!(
        "{} {}",
        ext["repository"].as_str().unwrap(),
        ext["path"].as_str().unwrap()
    );
    if let Some(commit) = ext.get("commit").and_then(Value::as_str) {
        s += &format!(" at {commit}");
    }
    s
}

/// Every EXPECTED entry whose file is available, with its path.
fn available() -> Vec<(Value, PathBuf)> {
    expected()
        .into_iter()
        .filter_map(|e| sample(&e).map(|p| (e, p)))
        .collect()
}

fn expected() -> Vec<Value> {
    let text = std::fs::read_to_string(data_dir().join("EXPECTED.json")).expect("EXPECTED.json");
    serde_json::from_str::<Value>(&text)
        .expect("EXPECTED.json is JSON")
        .as_array()
        .unwrap()
        .clone()
}

fn close(got: f64, want: f64, what: &str) {
    let tol = 1e-6 * want.abs().max(1e-300);
    assert!(
        (got - want).abs() <= tol,
        "{what}: got {got}, expected {want}"
    );
}

/// The name this reader gives a channel: the independent reader's, except where EXPECTED
/// records `gonio_name` because that reader uses a generic one (`Default`, `layer0`) and the
/// file names the channel (`Acquisition channel`, the data name).
fn our_name(e: &Value) -> &str {
    e["gonio_name"]
        .as_str()
        .unwrap_or_else(|| e["name"].as_str().unwrap())
}

/// Compares one channel with its EXPECTED entry.
///
/// EXPECTED gives heights and sizes in one unit `U` when the channel is a height; then ours
/// are converted from the channel's unit to `U`. For other channels its unit is the pair
/// `[lateral unit, null]` (or `[lateral unit, value unit]`) and the values are as the file
/// stores them, which for NanoScope
/// means raw counts: ours carry the file's scale to physical units (V, deg). Those are compared
/// up to one positive factor fitted from `h[0,0]`, so grid, orientation and every value still
/// have to agree.
fn check_channel(file: &str, c: &Channel, e: &Value) {
    let what = |s: &str| format!("{file} `{}`: {s}", c.name);
    assert_eq!(c.name, our_name(e), "{file}: channel {} name", e["index"]);
    // A line scan has one grid size and one physical size: ours is one row.
    let line_scan = e["nb_grid_pts"].as_array().unwrap().len() == 1;
    let grid = [
        e["nb_grid_pts"][0].as_u64().unwrap() as usize,
        e["nb_grid_pts"][1].as_u64().unwrap_or(1) as usize,
    ];
    assert_eq!([c.nx, c.ny], grid, "{}", what("grid"));
    let sizes = [
        e["physical_sizes"][0].as_f64().unwrap(),
        e["physical_sizes"][1].as_f64().unwrap_or(f64::NAN),
    ];
    let (size_unit, k) = match &e["unit"] {
        Value::String(u) if c.is_height() => (
            u.clone(),
            units::length_factor(&c.unit, u).unwrap_or_else(|| panic!("{}", what("unit"))),
        ),
        Value::String(u) => {
            // The independent reader labels a non-length channel with the lateral unit.
            assert_eq!(
                units::length_factor(&c.xy_unit, u),
                Some(1.0),
                "{}",
                what("lateral unit")
            );
            (u.clone(), 1.0)
        }
        Value::Array(pair) => {
            // `[lateral, null]`, or `[lateral, unit]` when the reader names the value unit
            // but still gives raw counts (NanoScope `Adhesion` in V): then ours is that unit.
            assert!(
                !c.is_height() && (pair[1].is_null() || pair[1].as_str() == Some(c.unit.as_str())),
                "{}: unit {} against the independent reader's {}",
                what("non-height channel"),
                c.unit,
                pair[1]
            );
            (
                pair[0].as_str().unwrap().to_string(),
                e["h[0,0]"].as_f64().unwrap() / c.at(0, 0),
            )
        }
        other => panic!("{}: unexpected unit {other}", what("unit")),
    };
    assert!(k > 0.0 && k.is_finite(), "{}: scale {k}", what("values"));
    // NumPy arrays carry no unit at all: both readers count in pixels.
    let f = if size_unit.is_empty() && c.xy_unit.is_empty() {
        1.0
    } else {
        units::length_factor(&c.xy_unit, &size_unit)
            .unwrap_or_else(|| panic!("{}", what("lateral unit")))
    };
    close(c.size_x * f, sizes[0], &what("physical size x"));
    if line_scan {
        // One row: its height is one sample spacing.
        close(c.size_y, c.size_x / c.nx as f64, &what("line height"));
    } else {
        close(c.size_y * f, sizes[1], &what("physical size y"));
    }
    let s = c.stats();
    let masked = e["masked"].as_u64().unwrap_or(0) as usize;
    assert_eq!(s.non_finite, masked, "{}", what("missing (NaN) points"));
    close(s.max * k, e["max"].as_f64().unwrap(), &what("max"));
    close(s.min * k, e["min"].as_f64().unwrap(), &what("min"));
    close(s.rms * k, e["rms"].as_f64().unwrap(), &what("rms"));
    // The mean can sit near zero (Park TIFF): compare it on the scale of the rms.
    let mean = e["mean"].as_f64().unwrap();
    assert!(
        (s.mean * k - mean).abs() <= 1e-6 * (mean.abs() + s.rms * k),
        "{}: {} vs {mean}",
        what("mean"),
        s.mean * k
    );
    for (key, i, j) in [("h[0,0]", 0, 0), ("h[1,0]", 1, 0), ("h[0,1]", 0, 1)] {
        if e.get(key).is_none() {
            continue; // a line scan has no h[0,1]
        }
        match e[key].as_f64() {
            Some(want) => close(c.at(i, j) * k, want, &what(key)),
            // The independent reader masks this point: ours must be missing too.
            None => assert!(c.at(i, j).is_nan(), "{}", what(key)),
        }
    }
}

/// Every channel EXPECTED lists must be read, by name, and agree. The independent reader drops
/// some non-height channels (Nanosurf deflection and friction); any extra channel of ours must
/// therefore not be a height, so no topography can be missed or invented.
fn check_file(file: &str) {
    let all = expected();
    let entry = all
        .iter()
        .find(|e| e["file"] == file)
        .unwrap_or_else(|| panic!("{file} not in EXPECTED.json"));
    let Some(path) = sample(entry) else {
        return;
    };
    let scan = afm::open(path).unwrap_or_else(|e| panic!("{e}"));
    let chans = entry["channels"].as_array().unwrap();
    let mut matched = vec![false; scan.channels.len()];
    for e in chans {
        let name = our_name(e);
        // Files may hold one name twice (trace and retrace both `Height`): take them in order.
        let k = (0..scan.channels.len())
            .find(|&k| !matched[k] && scan.channels[k].name == name)
            .unwrap_or_else(|| {
                let names: Vec<_> = scan.channels.iter().map(|c| c.name.as_str()).collect();
                panic!("{file}: no channel `{name}` among {names:?}")
            });
        check_channel(file, &scan.channels[k], e);
        matched[k] = true;
    }
    for (c, m) in scan.channels.iter().zip(matched) {
        assert!(
            m || !c.is_height(),
            "{file}: height channel `{}` [{}] is not in EXPECTED",
            c.name,
            c.unit
        );
    }
}

#[test]
fn expected_matrix_3() {
    check_file("matrix-3.txt");
}

#[test]
fn expected_gwyddion_export_english() {
    check_file("gwyddion-export-english.txt");
}

#[test]
fn expected_nanoscope_di_1_version_7_two_heights_mv_units() {
    check_file("di-1.di");
}

#[test]
fn expected_nanoscope_di_2_version_5_31_lower_case_scan_size() {
    check_file("di-2.di");
}

#[test]
fn expected_nanoscope_di_4_version_5_12_zsensor() {
    check_file("di-4.di");
}

#[test]
fn expected_nanoscope_di_3() {
    check_file("di-3.di");
}

#[test]
fn expected_nanoscope_di_5() {
    check_file("di-5.di");
}

#[test]
fn expected_park_tiff() {
    check_file("example_ps.tiff");
}

#[test]
fn expected_nanosurf_nid() {
    check_file("nid-1.nid");
}

#[test]
fn expected_igor_ibw() {
    check_file("spot_1-1000nm.ibw");
}

#[test]
fn expected_x3p() {
    check_file("x3p-2.x3p");
}

#[test]
fn expected_wsxm_top_short_data() {
    check_file("top-1.top");
}

#[test]
fn expected_wsxm_stp_double_data() {
    check_file("stp-1.stp");
}

#[test]
fn expected_wsxm_top_from_afmreader() {
    check_file("sample_0.top");
}

#[test]
fn expected_iso_25178_71_sdf_text() {
    check_file("sdf-1.sdf");
}

#[test]
fn expected_numpy_npy() {
    check_file("example-2d.npy");
}

#[test]
fn expected_molecular_imaging_mi_four_channels() {
    check_file("mi-1.mi");
}

#[test]
fn expected_digital_surf_sur_with_missing_points() {
    check_file("sur-2.sur");
}

#[test]
fn expected_bcrf_unicode_float() {
    check_file("bcrf-1.bcrf");
}

#[test]
fn expected_wyko_opd_with_missing_points() {
    check_file("opd-1.opd");
}

#[test]
fn expected_dektak_opdx_line_scan() {
    check_file("opdx-3.opdx");
}

#[test]
fn expected_sensofar_plu() {
    check_file("plu-1.plu");
}

#[test]
fn expected_jpk_image_scan() {
    check_file("sample_0.jpk");
}

/// NanoScope 9.3 PeakForce: every image is stored as 4-byte integers, also the two whose
/// `Bytes/pixel` says 2 (`Peak Force Error`, `Height`); see `src/afm/nanoscope.rs`.
#[test]
fn expected_nanoscope_spm_peakforce_eight_channels_from_afmreader() {
    check_file("sample_0.spm");
}

#[test]
fn expected_gwyddion_gwy_from_afmreader() {
    check_file("sample_0.gwy");
}

#[test]
fn expected_igor_ibw_from_afmreader() {
    check_file("sample_0.ibw");
}

#[test]
fn expected_wsxm_stp_from_afmreader() {
    check_file("sample_0.stp");
}

#[test]
fn expected_wsxm_um_scale_pair_from_afmreader() {
    check_file("sample_1_um_scale.top");
    check_file("sample_1_um_scale.stp");
}

#[test]
fn every_shared_file_is_checked() {
    let tested = [
        "di-1.di",
        "di-2.di",
        "di-4.di",
        "di-3.di",
        "di-5.di",
        "example_ps.tiff",
        "gwyddion-export-english.txt",
        "matrix-3.txt",
        "nid-1.nid",
        "spot_1-1000nm.ibw",
        "x3p-2.x3p",
        "top-1.top",
        "stp-1.stp",
        "sample_0.top",
        "sdf-1.sdf",
        "example-2d.npy",
        "mi-1.mi",
        "sur-2.sur",
        "bcrf-1.bcrf",
        "opd-1.opd",
        "opdx-3.opdx",
        "plu-1.plu",
        "sample_0.jpk",
        "sample_0.spm",
        "sample_0.gwy",
        "sample_0.ibw",
        "sample_0.stp",
        "sample_1_um_scale.top",
        "sample_1_um_scale.stp",
    ];
    for e in expected() {
        assert!(
            tested.contains(&e["file"].as_str().unwrap()),
            "{} has no test",
            e["file"]
        );
    }
}

#[test]
fn gsf_round_trip_of_a_shared_file() {
    let scan = afm::open(data_dir().join("matrix-3.txt")).unwrap();
    let c = &scan.channels[0];
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("m.gsf");
    afm::gsf::save(&path, c).unwrap();
    let back = afm::open(&path).unwrap();
    assert_eq!(back.format, afm::Format::GwyddionSimpleField);
    let b = &back.channels[0];
    assert_eq!(
        (b.nx, b.ny, b.size_x, b.size_y),
        (c.nx, c.ny, c.size_x, c.size_y)
    );
    let (p, q) = (
        c.profile_set("a", 0.0, "b").unwrap(),
        b.profile_set("a", 0.0, "b").unwrap(),
    );
    assert_eq!(p.dx(), q.dx());
    for (x, y) in p.lines().flatten().zip(q.lines().flatten()) {
        assert!((x - y).abs() <= 1e-7 * x.abs().max(1e-12), "{x} vs {y}");
    }
}

#[test]
fn unknown_content_names_the_formats_tried() {
    let e = afm::read_bytes("junk.spm", b"\x01\x02 definitely not AFM data").unwrap_err();
    let msg = e.to_string();
    assert!(
        msg.starts_with("junk.spm: not a recognised AFM file")
            && msg.contains("Gwyddion Simple Field"),
        "{msg}"
    );
}

#[test]
fn inspect_json_reports_heights_in_their_own_unit() {
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_gonio"))
        .args(["inspect", "--json"])
        .arg(data_dir().join("di-3.di"))
        .output()
        .expect("run gonio");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: Value = serde_json::from_slice(&out.stdout).expect("inspect --json prints JSON");
    let keys: Vec<&String> = v.as_object().unwrap().keys().collect();
    assert_eq!(keys, ["channels", "format", "scan_angle_deg"]);
    assert_eq!(v["format"], "Bruker/DI NanoScope");
    // The header's `\Rotate Ang.: 0`.
    assert_eq!(v["scan_angle_deg"], 0.0);
    let all = expected();
    let want = &all.iter().find(|e| e["file"] == "di-3.di").unwrap()["channels"][0];
    let got = &v["channels"][0];
    assert_eq!(got.as_object().unwrap().len(), 9);
    assert_eq!(got["missing"], 0);
    for key in ["name", "unit", "nb_grid_pts"] {
        assert_eq!(got[key], want[key], "{key}");
    }
    for key in ["mean", "rms", "min", "max"] {
        close(got[key].as_f64().unwrap(), want[key].as_f64().unwrap(), key);
    }
    close(
        got["physical_sizes"][0].as_f64().unwrap(),
        10000.0,
        "size x in nm",
    );
}

#[test]
fn inspect_of_a_bad_file_fails_with_the_reason() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("cut.di");
    let bytes = std::fs::read(data_dir().join("di-3.di")).unwrap();
    std::fs::write(&path, &bytes[..100_000]).unwrap();
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_gonio"))
        .arg("inspect")
        .arg(&path)
        .output()
        .expect("run gonio");
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("cut.di: Bruker/DI NanoScope") && err.contains("runs past the end"),
        "{err}"
    );
}

/// Mutated copies of every shared file through `read_bytes`, `FUZZ_PER_FILE` per file: random
/// truncations, byte flips (half in the first 4 KiB, where headers live) and huge declared
/// sizes (a 2/4/8-byte field or a run of header digits overwritten with an extreme number).
/// The result is `Ok` or `Err`, never a panic (proptest turns a panic into a failure). A
/// truncated binary file must be an error (its declared sizes no longer fit the bytes) or,
/// when the cut only removes bytes the reader does not use (a trailing preview image), read
/// exactly as the whole file: nothing may be invented from a cut file. Fixed
/// seed, bounded cases, so CI time stays small. (Each reader's unit tests add 4000 cases on a
/// small file built to its format.)
const FUZZ_PER_FILE: u32 = 600;

#[test]
fn truncations_byte_flips_and_huge_sizes_never_panic() {
    use proptest::prelude::*;
    use proptest::test_runner::{Config, RngAlgorithm, TestRng, TestRunner};
    let text_formats = ["matrix-3.txt", "gwyddion-export-english.txt", "sdf-1.sdf"];
    let runner = |cases: u32| {
        let config = Config {
            cases,
            failure_persistence: None,
            ..Config::default()
        };
        TestRunner::new_with_rng(config, TestRng::deterministic_rng(RngAlgorithm::ChaCha))
    };
    let sane = |r: Result<afm::Scan, afm::AfmError>| match r {
        Ok(s) => s.channels.iter().all(|c| c.data.len() == c.nx * c.ny),
        Err(_) => true,
    };
    for (e, path) in available() {
        let name = e["file"].as_str().unwrap().to_string();
        let bytes = std::fs::read(path).unwrap();
        let original = afm::read_bytes(&name, &bytes).unwrap();
        let len = bytes.len();
        let is_text = text_formats.contains(&name.as_str());
        runner(FUZZ_PER_FILE / 4)
            .run(&(0..len), |cut| {
                let r = afm::read_bytes(&name, &bytes[..cut]);
                if !is_text {
                    if let Ok(s) = r {
                        prop_assert!(
                            s.channels == original.channels,
                            "{name} cut to {cut} bytes was read, differently from the whole file"
                        );
                    }
                } else if let Ok(s) = r {
                    // Text cut at a row boundary is a smaller matrix; never a different width.
                    prop_assert_eq!(s.channels[0].nx, original.channels[0].nx);
                }
                Ok(())
            })
            .unwrap_or_else(|f| panic!("{name}: {f}"));
        let header = len.min(4096);
        let flips = prop_oneof![(0..header, 1u8..=255), (0..len, 1u8..=255)];
        runner(FUZZ_PER_FILE / 2)
            .run(&proptest::collection::vec(flips, 1..8), |flips| {
                let mut b = bytes.clone();
                for (at, x) in flips {
                    b[at] ^= x;
                }
                prop_assert!(sane(afm::read_bytes(&name, &b)));
                Ok(())
            })
            .unwrap_or_else(|f| panic!("{name}: {f}"));
        let huge = [
            u64::MAX,
            0x7fff_ffff_ffff_ffff,
            0xffff_ffff,
            0x7fff_ffff,
            0x8000_0000,
            0xffff,
            0,
        ];
        let texts: [&[u8]; 5] = [
            b"99999999999999999999",
            b"4294967296",
            b"-1",
            b"0",
            b"1e308",
        ];
        runner(FUZZ_PER_FILE / 4)
            .run(&(0..header, 0..huge.len(), 0usize..4), |(at, k, width)| {
                let mut b = bytes.clone();
                if width == 3 {
                    if let Some(p) = b[at..].iter().position(u8::is_ascii_digit) {
                        let start = at + p;
                        let end = b[start..]
                            .iter()
                            .position(|c| !c.is_ascii_digit())
                            .map_or(b.len(), |q| start + q);
                        b.splice(start..end, texts[k % texts.len()].iter().copied());
                    }
                } else {
                    let n = [2usize, 4, 8][width];
                    let end = (at + n).min(len);
                    b[at..end].copy_from_slice(&huge[k].to_le_bytes()[..end - at]);
                }
                prop_assert!(sane(afm::read_bytes(&name, &b)));
                Ok(())
            })
            .unwrap_or_else(|f| panic!("{name}: {f}"));
    }
}

#[test]
fn format_comes_from_content_not_the_extension() {
    use afm::Format::*;
    let cases = [
        ("di-3.di", "scan.txt", NanoScope),
        ("matrix-3.txt", "scan.gsf", AsciiMatrix),
        ("x3p-2.x3p", "scan.bin", X3p),
        ("spot_1-1000nm.ibw", "scan.dat", IgorBinaryWave),
        ("nid-1.nid", "scan.spm", NanosurfNid),
        ("example_ps.tiff", "scan", ParkTiff),
        ("top-1.top", "scan.spm", Wsxm),
        ("sdf-1.sdf", "scan.txt", Sdf),
        ("example-2d.npy", "scan.dat", NumPy),
        ("mi-1.mi", "scan.txt", MolecularImaging),
        ("sur-2.sur", "scan.dat", DigitalSurf),
        ("bcrf-1.bcrf", "scan.dat", Bcr),
        ("opdx-3.opdx", "scan.dat", DektakOpdx),
        ("plu-1.plu", "scan.dat", SensofarPlu),
        ("sample_0.jpk", "scan.tiff", Jpk),
    ];
    let all = expected();
    for (file, disguise, format) in cases {
        let entry = all.iter().find(|e| e["file"] == file).unwrap();
        let Some(path) = sample(entry) else {
            continue;
        };
        let bytes = std::fs::read(path).unwrap();
        let scan = afm::read_bytes(disguise, &bytes).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(scan.format, format, "{file} as {disguise}");
    }
}

#[test]
fn default_height_channel_is_stated() {
    let scan = afm::open(data_dir().join("nid-1.nid")).unwrap();
    let choice = scan.choose_height_channel(None).unwrap();
    assert_eq!(choice.channel.name, "Scan forward (Z-Axis)");
    assert_eq!(
        choice.to_string(),
        "channel 1 `Scan forward (Z-Axis)` (default: topography channel)"
    );
    let summary = serde_json::to_value(choice.summary()).unwrap();
    assert_eq!(summary["reason"], "topography_name");
    assert_eq!(
        (summary["index"].as_u64(), summary["unit"].as_str()),
        (Some(1), Some("m"))
    );
    let by_name = afm::ChannelSelector::Name("scan backward (z-axissensor)".into());
    assert_eq!(
        scan.height_channel(Some(&by_name)).unwrap().name,
        "Scan backward (Z-AxisSensor)"
    );
    let phase = afm::ChannelSelector::Name("PhaseTrace".into());
    let ibw = afm::open(data_dir().join("spot_1-1000nm.ibw")).unwrap();
    let e = ibw.height_channel(Some(&phase)).unwrap_err().to_string();
    assert!(
        e.contains("`PhaseTrace` has unit `deg`, which is not a length"),
        "{e}"
    );
}

#[test]
fn a_shared_scan_becomes_one_tilt_corrected_batch() {
    let scan = afm::open(data_dir().join("di-5.di")).unwrap();
    let ch = scan.height_channel(None).unwrap();
    let input = afm::batch::BatchInput {
        label: "di-5.di".into(),
        azimuth_rad: 0.0,
        channel: ch,
    };
    let b = afm::batch::prepare("b", &[input]).unwrap();
    assert_eq!(b.stats.lines_total, 512);
    assert_eq!(b.sets[0].points(), 512);
    assert!((b.sets[0].dx() - 1.0 / 512.0).abs() < 1e-15);
    // Slow reference for the batch slope: Σ_j Σ_n (x−x̄)(z−z̄_j) / Σ_j Σ_n (x−x̄)² over the raw lines.
    let h = ch.heights_um().unwrap();
    let dx = 1.0 / 512.0;
    let (mut num, mut den) = (0.0, 0.0);
    for row in h.chunks_exact(512) {
        let zbar = row.iter().sum::<f64>() / 512.0;
        for (k, z) in row.iter().enumerate() {
            let xc = (k as f64 - 255.5) * dx;
            num += xc * (z - zbar);
            den += xc * xc;
        }
    }
    assert!(b.stats.rejected.is_empty(), "{:?}", b.stats.rejected);
    let slope = num / den;
    close(b.stats.tilt.slopes[0], slope, "batch slope");
    // RMS about line means after removing that one slope.
    let mut sq = 0.0;
    for row in h.chunks_exact(512) {
        let zbar = row.iter().sum::<f64>() / 512.0;
        for (k, z) in row.iter().enumerate() {
            let r = z - zbar - slope * (k as f64 - 255.5) * dx;
            sq += r * r;
        }
    }
    close(
        b.stats.rms_height_um,
        (sq / h.len() as f64).sqrt(),
        "rms height",
    );
}

/// A small WSxM file as WSxM writes it: the three fixed lines, the header, `short` data.
fn wsxm_file(direction: &str, data: &[i16]) -> Vec<u8> {
    let body = format!(
        "\r\n[Control]\r\n\r\n    X Amplitude: 2 nm\r\n    Y Amplitude: 1 nm\r\n\r\n\
         [General Info]\r\n\r\n    Acquisition channel: Topography\r\n    Image Data Type: short\r\n\
         \x20   Number of columns: 2\r\n    Number of rows: 2\r\n    X scanning direction: {direction}\r\n\
         \x20   Z Amplitude: 3 nm\r\n\r\n[Header end]\r\n"
    );
    let first = "WSxM file copyright UAM\r\nSxM Image file\r\nImage header size: ";
    let len = first.len() + 4 + 2 + body.len();
    let mut b = format!("{first}{len:04}\r\n{body}").into_bytes();
    for v in data {
        b.extend_from_slice(&v.to_le_bytes());
    }
    b
}

#[test]
fn a_wsxm_forward_backward_pair_opens_as_one_scan() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(
        dir.path().join("img.f.top"),
        wsxm_file("Forward", &[0, 1, 2, 3]),
    )
    .unwrap();
    std::fs::write(
        dir.path().join("img.b.top"),
        wsxm_file("Backward", &[3, 0, 0, 0]),
    )
    .unwrap();
    for name in ["img.f.top", "img.b.top"] {
        let scan = afm::open(dir.path().join(name)).unwrap();
        let names: Vec<&str> = scan.channels.iter().map(|c| c.name.as_str()).collect();
        assert_eq!(
            names,
            ["Topography (Forward)", "Topography (Backward)"],
            "{name}"
        );
        // 3 nm over the 3-count range: 1 nm per count, stored rotated by 180°.
        assert_eq!(scan.channels[0].data, [3.0, 2.0, 1.0, 0.0]);
        assert_eq!(scan.channels[1].data, [0.0, 0.0, 0.0, 3.0]);
    }
    // Alone, a file is one channel; a partner that is not WSxM is an error naming it.
    std::fs::write(
        dir.path().join("one.top"),
        wsxm_file("Forward", &[0, 1, 2, 3]),
    )
    .unwrap();
    assert_eq!(
        afm::open(dir.path().join("one.top"))
            .unwrap()
            .channels
            .len(),
        1
    );
    std::fs::write(
        dir.path().join("bad.f.top"),
        wsxm_file("Forward", &[0, 1, 2, 3]),
    )
    .unwrap();
    std::fs::write(dir.path().join("bad.b.top"), b"not a scan").unwrap();
    let e = afm::open(dir.path().join("bad.f.top"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("bad.b.top"), "{e}");
}

#[test]
fn formats_lists_every_reader_with_its_reference() {
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_gonio"))
        .args(["formats", "--json"])
        .output()
        .expect("run gonio");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: Value = serde_json::from_slice(&out.stdout).unwrap();
    let list = v.as_array().unwrap();
    assert_eq!(list.len(), afm::Format::ALL.len());
    for f in list {
        for key in ["name", "extensions", "detection", "checked_against"] {
            assert!(!f[key].is_null(), "{key} missing in {f}");
        }
    }
    // Every sample file's format is listed, and its reference names that file.
    for (e, path) in available() {
        let file = e["file"].as_str().unwrap();
        let scan = afm::open(path).unwrap();
        let info = scan.format.info();
        assert!(
            info.checked_against.contains(file) || file.starts_with("gwyddion-export"),
            "{file}: `{}` does not name it",
            info.checked_against
        );
    }
}

/// The readers added without a real sample are listed with their extensions and say so.
#[test]
fn formats_lists_the_readers_checked_on_built_files_only() {
    let infos: Vec<afm::FormatInfo> = afm::Format::ALL.iter().map(|f| f.info()).collect();
    for ext in ["mdt", "ezd", "plux", "vk4", "lext"] {
        let i = infos
            .iter()
            .find(|i| i.extensions.contains(&ext))
            .unwrap_or_else(|| panic!(".{ext} is not listed"));
        assert!(
            i.checked_against.contains("no redistributable"),
            ".{ext}: `{}` should say no real file backs it",
            i.checked_against
        );
    }
    // Not read: no reader may claim it.
    assert!(infos.iter().all(|i| !i.extensions.contains(&"datx")));
}

#[test]
fn inspect_lists_several_files_and_counts_missing_points() {
    let dir = tempfile::tempdir().unwrap();
    // A copy of a committed map with two points the instrument "could not measure".
    let scan = afm::open(data_dir().join("matrix-3.txt")).unwrap();
    let mut c = scan.channels[0].clone();
    c.data[5] = f64::NAN;
    c.data[c.nx * 7 + 1] = f64::NAN;
    let holed = dir.path().join("holed.gsf");
    afm::gsf::save(&holed, &c).unwrap();
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_gonio"))
        .args(["inspect", "--json"])
        .arg(&holed)
        .arg(data_dir().join("nid-1.nid"))
        .output()
        .expect("run gonio");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: Value = serde_json::from_slice(&out.stdout).unwrap();
    let docs = v.as_array().unwrap();
    assert_eq!(docs.len(), 2);
    assert_eq!(docs[0]["channels"][0]["missing"], 2);
    assert_eq!(docs[1]["format"], "Nanosurf NID / easyScan EZD");
    // Ours holds all eight images, SurfaceTopography keeps four.
    assert_eq!(docs[1]["channels"].as_array().unwrap().len(), 8);
    // One unreadable file among several: the others are still listed, the exit code says so.
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_gonio"))
        .arg("inspect")
        .arg(dir.path().join("missing.spm"))
        .arg(&holed)
        .output()
        .expect("run gonio");
    assert_eq!(out.status.code(), Some(2));
    let table = String::from_utf8_lossy(&out.stdout);
    assert!(table.contains("(2 missing points)"), "{table}");
    assert!(String::from_utf8_lossy(&out.stderr).contains("missing.spm"));
}

/// `gonio inspect` on the built LEXT (tests/peer/built/built.lext, Exif calibration X, Y, Z =
/// 1000000, 999000, 1010000 millionths): the height channel is chosen by its name, the sizes
/// are the calibrated ones (3 × 0.5 µm × 1.0, 2 × 0.25 µm × 0.999), and the table and stderr
/// say that Gwyddion, which ignores the calibration, would give heights 1/1.01 of these.
#[test]
fn inspect_says_where_the_lext_readers_differ() {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/peer/built/built.lext");
    let run = |json: bool| {
        let mut cmd = std::process::Command::new(env!("CARGO_BIN_EXE_gonio"));
        cmd.arg("inspect");
        if json {
            cmd.arg("--json");
        }
        let out = cmd.arg(&path).output().expect("run gonio");
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        (
            String::from_utf8(out.stdout).unwrap(),
            String::from_utf8(out.stderr).unwrap(),
        )
    };
    let (table, _) = run(false);
    assert!(table.contains(": Olympus LEXT"), "{table}");
    assert!(
        table.contains("heights: channel 0 `Height` (default: topography channel)"),
        "{table}"
    );
    assert!(
        table.contains("3 x 2 points  1.5 x 0.4995 \u{b5}m"),
        "{table}"
    );
    let note = table
        .lines()
        .find(|l| l.starts_with("note: "))
        .expect(&table);
    assert!(
        note.contains("1010000") && note.contains("0.9900990099"),
        "{note}"
    );
    let (doc, err) = run(true);
    let v: Value = serde_json::from_str(&doc).unwrap();
    assert_eq!(v["channels"][0]["name"], "Height");
    assert_eq!(v["channels"][1]["name"], "Intensity");
    // Beside the log's own WARN line (whose format is the subscriber's).
    assert!(
        err.lines()
            .any(|l| l.starts_with("warning: ") && l.contains("0.9900990099")),
        "{err}"
    );
}

/// NaN from a file never reaches the physics: a profile set refuses the line, the batch step
/// drops exactly the lines holding one. On the instrument's own missing points (sur-2.sur,
/// when available) and on a committed scan with points removed.
#[test]
fn a_map_with_missing_points_never_reaches_the_physics() {
    let mut maps = Vec::new();
    let mut di = afm::open(data_dir().join("di-3.di")).unwrap();
    let h = di.height_channel(None).unwrap().clone();
    let mut holed = h;
    for k in [3, 700, 40_000] {
        holed.data[k] = f64::NAN;
    }
    di.channels = vec![holed];
    maps.push(di);
    let all = expected();
    if let Some(path) = sample(all.iter().find(|e| e["file"] == "sur-2.sur").unwrap()) {
        maps.push(afm::open(path).unwrap());
    }
    for scan in &maps {
        let ch = scan.height_channel(None).unwrap();
        let e = ch.profile_set("m", 0.0, "b").unwrap_err().to_string();
        assert!(
            e.contains("is NaN (NaN/Inf heights are not allowed)"),
            "{e}"
        );
        let with_nan = ch
            .data
            .chunks_exact(ch.nx)
            .filter(|r| r.iter().any(|v| v.is_nan()))
            .count();
        assert!(with_nan > 0);
        let input = afm::batch::BatchInput {
            label: "m".into(),
            azimuth_rad: 0.0,
            channel: ch,
        };
        let b = afm::batch::prepare("b", &[input]).unwrap_or_else(|e| panic!("{e}"));
        let non_finite = b
            .stats
            .rejected
            .iter()
            .find(|r| r.reason == afm::batch::RejectReason::NonFinite)
            .map_or(0, |r| r.lines);
        assert_eq!(non_finite, with_nan, "{:?}", b.stats.rejected);
        for set in &b.sets {
            assert!(set.lines().flatten().all(|v| v.is_finite()));
        }
    }
}

/// The path of an EXPECTED file by name: committed, or external when available.
fn sample_named(file: &str) -> Option<PathBuf> {
    let e = expected()
        .into_iter()
        .find(|e| e["file"] == file)
        .unwrap_or_else(|| panic!("{file} is not in EXPECTED.json"));
    sample(&e)
}

/// The scan angle each real file records, in degrees. Truth: the field as the file's own
/// header text spells it (read with `strings`, or for the binary PSIA and JPK fields
/// decoded with Python's `struct` at the offsets Gwyddion's psia.c and jpk.h give), in the
/// unit its format uses (each reader's docs give the source): `spot_1-1000nm.ibw` note
/// `ScanAngle: 330` (degrees); `di-3.di`, `di-5.di` `\Rotate Ang.: 0`; `nid-1.nid`
/// `Rotation=0 °`; `example_ps.tiff` PSIA `angle` 0.0; AFMReader's `sample_0.spm`
/// `\Rotate Ang.: 1.5708` (radians, converted with 180/π as gxsm's nanoimport.C does);
/// `sample_0.jpk` tag 0x8044 `GridTheta` 1.5707963267948966 (radians); `sample_0.ibw`
/// `ScanAngle: 0`. X3P and ASCII matrices have no such field.
#[test]
fn real_files_give_their_recorded_scan_angle() {
    let cases: [(&str, Option<f64>); 10] = [
        ("spot_1-1000nm.ibw", Some(330.0)),
        ("di-3.di", Some(0.0)),
        ("di-5.di", Some(0.0)),
        ("nid-1.nid", Some(0.0)),
        ("example_ps.tiff", Some(0.0)),
        ("x3p-2.x3p", None),
        ("matrix-3.txt", None),
        // The header's own four decimals, not π/2.
        #[allow(clippy::approx_constant)]
        ("sample_0.spm", Some(1.5708 * 180.0 / std::f64::consts::PI)),
        ("sample_0.jpk", Some(90.0)),
        ("sample_0.ibw", Some(0.0)),
    ];
    for (file, want) in cases {
        let Some(path) = sample_named(file) else {
            continue;
        };
        let got = afm::open(&path)
            .unwrap_or_else(|e| panic!("{e}"))
            .scan_angle_deg;
        match (got, want) {
            (Some(g), Some(w)) => close(g, w, file),
            _ => assert_eq!(got, want, "{file}"),
        }
    }
}

/// `gonio predict` on `spot_1-1000nm.ibw` (scan angle 330°): without `@DEG` the profiles
/// run at 330° and the log and `--report` say it came from the file; with `@0` the given
/// azimuth is used and a warning names the file and both angles.
#[test]
fn predict_takes_the_files_scan_angle_and_warns_when_deg_disagrees() {
    let file = data_dir().join("spot_1-1000nm.ibw");
    let dir = tempfile::tempdir().unwrap();
    let run = |input: String| {
        let report = dir.path().join("report.json");
        let out = std::process::Command::new(env!("CARGO_BIN_EXE_gonio"))
            .args(["predict", "--theta-l", "-24.6", "--lines", "16", "--report"])
            .arg(&report)
            .arg(input)
            .output()
            .expect("run gonio");
        let stderr = String::from_utf8_lossy(&out.stderr).to_string();
        assert!(out.status.success(), "{stderr}");
        let r: Value = serde_json::from_str(&std::fs::read_to_string(&report).unwrap()).unwrap();
        (stderr, r)
    };
    let name = file.display().to_string();
    let (log, r) = run(name.clone());
    assert!(
        log.contains("azimuth 330° from the file's scan angle"),
        "{log}"
    );
    assert!(!log.contains("warning"), "{log}");
    let az = &r["batches"][0]["azimuths"][0];
    assert_eq!(
        (&az["deg"], &az["source"], &r["batches"][0]["batch"]),
        (
            &Value::from(330.0),
            &Value::from("scan_angle"),
            &Value::from("azimuth 330")
        )
    );
    let (log, r) = run(format!("{name}@0"));
    assert!(log.contains("azimuth 0° from FILE@DEG"), "{log}");
    let warning = log
        .lines()
        .find(|l| l.starts_with("warning:"))
        .unwrap_or_else(|| panic!("{log}"));
    assert!(
        warning.contains(&name) && warning.contains("0°") && warning.contains("330°"),
        "{warning}"
    );
    let az = &r["batches"][0]["azimuths"][0];
    assert_eq!(
        (&az["deg"], &az["source"]),
        (&Value::from(0.0), &Value::from("given"))
    );
    assert_eq!(az["scan_angle_deg"], 330.0);
}

/// An upload without `azimuth_deg` takes each file's recorded scan angle (330° for
/// `spot_1-1000nm.ibw`), and 0 for a file without one (`x3p-2.x3p`); a given azimuth wins.
/// Each batch records per file the azimuth used and its source, also on a later GET.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_upload_without_azimuth_takes_the_files_scan_angle() {
    use super::server::{KEY, test_config};
    use reqwest::multipart::{Form, Part};
    use std::time::Duration;
    let dir = tempfile::tempdir().unwrap();
    let srv = tokio::time::timeout(
        Duration::from_secs(60),
        gonio::api::server::start(test_config(dir.path())),
    )
    .await
    .expect("server starts")
    .unwrap();
    let base = format!("http://{}", srv.addr);
    let http = reqwest::Client::builder()
        .timeout(Duration::from_secs(120))
        .build()
        .unwrap();
    let r = http
        .post(format!("{base}/api/v1/samples"))
        .bearer_auth(KEY)
        .json(&serde_json::json!({"name": "scan angle", "material": "Al"}))
        .send()
        .await
        .unwrap();
    assert!(r.status().is_success());
    let sample = r.json::<Value>().await.unwrap()["id"].as_i64().unwrap();
    let upload = |file: &'static str, azimuth: Option<&'static str>| {
        let (http, base) = (http.clone(), base.clone());
        async move {
            let bytes = std::fs::read(data_dir().join(file)).unwrap();
            let mut form = Form::new().part("file", Part::bytes(bytes).file_name(file));
            if let Some(a) = azimuth {
                form = form.text("azimuth_deg", a);
            }
            let r = http
                .post(format!("{base}/api/v1/samples/{sample}/afm"))
                .header("x-api-key", KEY)
                .multipart(form)
                .send()
                .await
                .unwrap();
            let status = r.status();
            let v: Value = r.json().await.unwrap();
            assert_eq!(status, reqwest::StatusCode::CREATED, "{v}");
            v
        }
    };
    let from_file = upload("spot_1-1000nm.ibw", None).await;
    assert_eq!(from_file["files"][0]["azimuth_deg"], 330.0);
    assert_eq!(from_file["azimuth_deg"], 330.0);
    let az = &from_file["stats"]["azimuths"][0];
    assert_eq!(
        (&az["file"], &az["source"], &az["scan_angle_deg"]),
        (
            &Value::from("spot_1-1000nm.ibw"),
            &Value::from("scan_angle"),
            &Value::from(330.0)
        )
    );
    let given = upload("spot_1-1000nm.ibw", Some("10")).await;
    assert_eq!(given["files"][0]["azimuth_deg"], 10.0);
    let az = &given["stats"]["azimuths"][0];
    assert_eq!(
        (&az["source"], &az["scan_angle_deg"]),
        (&Value::from("given"), &Value::from(330.0))
    );
    let none = upload("x3p-2.x3p", None).await;
    assert_eq!(none["files"][0]["azimuth_deg"], 0.0);
    let az = &none["stats"]["azimuths"][0];
    assert_eq!(
        (&az["source"], &az["scan_angle_deg"]),
        (&Value::from("default"), &Value::Null)
    );
    // Stored: a GET shows the same.
    let id = from_file["id"].as_i64().unwrap();
    let back: Value = http
        .get(format!("{base}/api/v1/afm/{id}"))
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert_eq!(back["files"][0]["azimuth_deg"], 330.0);
    assert_eq!(back["stats"]["azimuths"][0]["source"], "scan_angle");
    tokio::time::timeout(Duration::from_secs(30), srv.shutdown())
        .await
        .unwrap();
}

/// The python that runs `tests/peer/surfacetopography_check.py`: `$GONIO_SURFACETOPOGRAPHY_PYTHON`
/// (a python with SurfaceTopography 1.27.1; `.ci/surfacetopography` makes one and prints its
/// path). Unset, the peer test is skipped with a message, except in CI (`GONIO_CI` set and not
/// `0`), where a missing peer is a failure.
fn surfacetopography_python() -> Option<String> {
    if let Some(p) = std::env::var("GONIO_SURFACETOPOGRAPHY_PYTHON")
        .ok()
        .filter(|p| !p.is_empty())
    {
        return Some(p);
    }
    let ci = std::env::var("GONIO_CI").is_ok_and(|v| !v.is_empty() && v != "0");
    assert!(
        !ci,
        "GONIO_CI is set but GONIO_SURFACETOPOGRAPHY_PYTHON is not: CI must run the \
         SurfaceTopography peer (`.ci/surfacetopography` prints the python to set it to)"
    );
    eprintln!(
        "skipped: set GONIO_SURFACETOPOGRAPHY_PYTHON to a python with SurfaceTopography 1.27.1 \
         (`.ci/surfacetopography` makes one) to run tests/peer/surfacetopography_check.py"
    );
    None
}

/// Every member of a zip, by name, with its uncompressed bytes.
fn zip_members(bytes: &[u8]) -> Vec<(String, Vec<u8>)> {
    let mut z = zip::ZipArchive::new(std::io::Cursor::new(bytes)).expect("a zip");
    (0..z.len())
        .map(|k| {
            let mut m = z.by_index(k).unwrap();
            let mut body = Vec::new();
            std::io::Read::read_to_end(&mut m, &mut body).unwrap();
            (m.name().unwrap().to_string(), body)
        })
        .collect()
}

/// The live SurfaceTopography peer for the formats without a redistributable real file
/// (NT-MDT, easyScan EZD, Sensofar PLUx, Keyence VK4, Olympus LEXT). `tests/peer/surfacetopography_check.py`
/// builds the files with its own code into a fresh folder and prints, per channel, what
/// SurfaceTopography reads. The files must be those of `tests/peer/built/` (which the unit
/// tests' builders reproduce byte for byte; the PLUx zip member for member, as two zip writers
/// deflate differently), and gonio, detecting the format from the content, must read each the
/// same: channel, grid, physical sizes, unit and every height, masked points included.
#[test]
fn surfacetopography_reads_the_built_files_as_gonio_does() {
    let Some(python) = surfacetopography_python() else {
        return;
    };
    let script =
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/peer/surfacetopography_check.py");
    let dir = tempfile::tempdir().unwrap();
    let out = std::process::Command::new(&python)
        .arg(&script)
        .arg(dir.path())
        .output()
        .unwrap_or_else(|e| panic!("cannot run {python}: {e}"));
    assert!(
        out.status.success(),
        "{} failed: {}",
        script.display(),
        String::from_utf8_lossy(&out.stderr)
    );
    let lines: Vec<Value> = String::from_utf8(out.stdout)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("{e}: {l}")))
        .collect();
    // File, SurfaceTopography's reader and channel name, gonio's format and channel name:
    // where SurfaceTopography names the channel generically (`Layer 0`, `Default`), gonio's
    // name is the one it gives (`Topography` for a single-layer PLUx, `Height` for VK4).
    let files = [
        ("built.mdt", "MDTReader", "Height", Format::NtMdt, "Height"),
        (
            "built.ezd",
            "EZDReader",
            "Scan forward (Topography)",
            Format::NanosurfNid,
            "Scan forward (Topography)",
        ),
        (
            "built.plux",
            "PLUXReader",
            "Layer 0",
            Format::SensofarPlux,
            "Topography",
        ),
        (
            "built.vk4",
            "VKReader",
            "Default",
            Format::KeyenceVk4,
            "Height",
        ),
        // Its Exif calibration is not 1: SurfaceTopography applies it, as gonio does.
        (
            "built.lext",
            "LEXTReader",
            "default",
            Format::OlympusLext,
            "Height",
        ),
    ];
    let built = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/peer/built");
    for (file, reader, st_name, format, name) in files {
        let path = dir.path().join(file);
        let ours = std::fs::read(&path).unwrap_or_else(|e| panic!("{file} not written: {e}"));
        let committed = std::fs::read(built.join(file)).unwrap();
        if file.ends_with(".plux") {
            assert_eq!(
                zip_members(&ours),
                zip_members(&committed),
                "{file}: members"
            );
        } else {
            assert_eq!(
                ours, committed,
                "{file}: the script's bytes differ from the builders'"
            );
        }
        let peer: Vec<&Value> = lines.iter().filter(|l| l["file"] == file).collect();
        assert_eq!(peer.len(), 1, "{file}: SurfaceTopography channels {peer:?}");
        let p = peer[0];
        assert_eq!(
            (p["reader"].as_str(), p["channel"].as_str()),
            (Some(reader), Some(st_name))
        );
        let scan = afm::open(&path).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(scan.format, format, "{file}: detected format");
        let heights: Vec<&Channel> = scan.channels.iter().filter(|c| c.is_height()).collect();
        assert_eq!(heights.len(), 1, "{file}: height channels");
        let c = heights[0];
        let what = |s: &str| format!("{file} `{}`: {s}", c.name);
        assert_eq!(c.name, name, "{file}: channel name");
        let grid = [p["nb_grid_pts"][0].as_u64(), p["nb_grid_pts"][1].as_u64()];
        assert_eq!(
            grid,
            [Some(c.nx as u64), Some(c.ny as u64)],
            "{}",
            what("grid")
        );
        let unit = p["unit"].as_str().unwrap();
        let fxy = units::length_factor(&c.xy_unit, unit)
            .unwrap_or_else(|| panic!("{}", what("lateral unit")));
        let fz = units::length_factor(&c.unit, unit).unwrap_or_else(|| panic!("{}", what("unit")));
        close(
            c.size_x * fxy,
            p["physical_sizes"][0].as_f64().unwrap(),
            &what("size x"),
        );
        close(
            c.size_y * fxy,
            p["physical_sizes"][1].as_f64().unwrap(),
            &what("size y"),
        );
        let rows = p["rows"].as_array().unwrap();
        assert_eq!(rows.len(), c.ny, "{}", what("lines"));
        for (j, row) in rows.iter().enumerate() {
            let row = row.as_array().unwrap();
            assert_eq!(row.len(), c.nx, "{}", what("points per line"));
            for (i, v) in row.iter().enumerate() {
                let got = c.at(i, j) * fz;
                match v.as_f64() {
                    // SurfaceTopography holds some of these as float32: 1e-6 relative.
                    Some(want) => assert!(
                        (got - want).abs() <= 1e-6 * want.abs().max(1e-12),
                        "{}: got {got}, SurfaceTopography {want}",
                        what(&format!("h[{i},{j}]"))
                    ),
                    None => assert!(got.is_nan(), "{}", what(&format!("h[{i},{j}] is masked"))),
                }
            }
        }
    }
    assert_eq!(
        lines.len(),
        files.len(),
        "SurfaceTopography read other channels: {lines:?}"
    );
}
