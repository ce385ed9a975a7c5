//! Integration tests: afm. Every shared sample file and every channel in it is compared with
//! `tests/data/afm/EXPECTED.json`, written by an independent reader (SurfaceTopography).

use gonio::afm::{self, Channel, units};
use serde_json::Value;
use std::path::PathBuf;

fn data_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/data/afm")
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

/// Compares one channel with its EXPECTED entry.
///
/// EXPECTED gives heights and sizes in one unit `U` when the channel is a height; then ours
/// are converted from the channel's unit to `U`. For other channels its unit is the pair
/// `[lateral unit, null]` and the values are as the file stores them, which for NanoScope
/// means raw counts: ours carry the file's scale to physical units (V, deg). Those are compared
/// up to one positive factor fitted from `h[0,0]`, so grid, orientation and every value still
/// have to agree.
fn check_channel(file: &str, c: &Channel, e: &Value) {
    let what = |s: &str| format!("{file} `{}`: {s}", c.name);
    assert_eq!(
        c.name,
        e["name"].as_str().unwrap(),
        "{file}: channel {} name",
        e["index"]
    );
    let grid = [
        e["nb_grid_pts"][0].as_u64().unwrap() as usize,
        e["nb_grid_pts"][1].as_u64().unwrap() as usize,
    ];
    assert_eq!([c.nx, c.ny], grid, "{}", what("grid"));
    let sizes = [
        e["physical_sizes"][0].as_f64().unwrap(),
        e["physical_sizes"][1].as_f64().unwrap(),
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
            assert!(
                pair[1].is_null() && !c.is_height(),
                "{}",
                what("non-height channel")
            );
            (
                pair[0].as_str().unwrap().to_string(),
                e["h[0,0]"].as_f64().unwrap() / c.at(0, 0),
            )
        }
        other => panic!("{}: unexpected unit {other}", what("unit")),
    };
    assert!(k > 0.0 && k.is_finite(), "{}: scale {k}", what("values"));
    let f = units::length_factor(&c.xy_unit, &size_unit)
        .unwrap_or_else(|| panic!("{}", what("lateral unit")));
    close(c.size_x * f, sizes[0], &what("physical size x"));
    close(c.size_y * f, sizes[1], &what("physical size y"));
    let s = c.stats();
    assert_eq!(s.non_finite, 0, "{}", what("non-finite values"));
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
        close(c.at(i, j) * k, e[key].as_f64().unwrap(), &what(key));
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
    let scan = afm::open(data_dir().join(file)).unwrap_or_else(|e| panic!("{e}"));
    let chans = entry["channels"].as_array().unwrap();
    let mut matched = vec![false; scan.channels.len()];
    for e in chans {
        let name = e["name"].as_str().unwrap();
        let k = scan
            .channels
            .iter()
            .position(|c| c.name == name)
            .unwrap_or_else(|| panic!("{file}: no channel `{name}`"));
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
fn every_shared_file_is_checked() {
    let tested = [
        "di-3.di",
        "di-5.di",
        "example_ps.tiff",
        "gwyddion-export-english.txt",
        "matrix-3.txt",
        "nid-1.nid",
        "spot_1-1000nm.ibw",
        "x3p-2.x3p",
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
    assert_eq!(keys, ["channels", "format"]);
    assert_eq!(v["format"], "Bruker/DI NanoScope");
    let all = expected();
    let want = &all.iter().find(|e| e["file"] == "di-3.di").unwrap()["channels"][0];
    let got = &v["channels"][0];
    assert_eq!(got.as_object().unwrap().len(), 8);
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

/// Random truncations and byte flips of every shared file through `read_bytes`: the result
/// is `Ok` or `Err`, never a panic (proptest turns a panic into a failure). A truncated
/// binary file must be an error: its declared sizes no longer fit the bytes. Fixed seed,
/// bounded cases, so CI time stays small.
#[test]
fn truncations_and_byte_flips_never_panic() {
    use proptest::prelude::*;
    use proptest::test_runner::{Config, RngAlgorithm, TestRng, TestRunner};
    let text_formats = ["matrix-3.txt", "gwyddion-export-english.txt"];
    for e in expected() {
        let name = e["file"].as_str().unwrap().to_string();
        let bytes = std::fs::read(data_dir().join(&name)).unwrap();
        let original = afm::read_bytes(&name, &bytes).unwrap();
        let len = bytes.len();
        let config = Config {
            cases: 24,
            failure_persistence: None,
            ..Config::default()
        };
        let mut runner =
            TestRunner::new_with_rng(config, TestRng::deterministic_rng(RngAlgorithm::ChaCha));
        let is_text = text_formats.contains(&name.as_str());
        runner
            .run(&(0..len), |cut| {
                let r = afm::read_bytes(&name, &bytes[..cut]);
                if !is_text {
                    prop_assert!(
                        r.is_err(),
                        "{name} cut to {cut} bytes was read as {:?}",
                        r.map(|s| s.channels.len())
                    );
                } else if let Ok(s) = r {
                    // Text cut at a row boundary is a smaller matrix; never a different width.
                    prop_assert_eq!(s.channels[0].nx, original.channels[0].nx);
                }
                Ok(())
            })
            .unwrap_or_else(|f| panic!("{name}: {f}"));
        // Flips land in the header half of the time: that is where parsers make decisions.
        let header = len.min(4096);
        let flips = prop_oneof![(0..header, 1u8..=255), (0..len, 1u8..=255)];
        runner
            .run(&proptest::collection::vec(flips, 1..8), |flips| {
                let mut b = bytes.clone();
                for (at, x) in flips {
                    b[at] ^= x;
                }
                if let Ok(s) = afm::read_bytes(&name, &b) {
                    for c in &s.channels {
                        prop_assert_eq!(c.data.len(), c.nx * c.ny);
                    }
                }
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
    ];
    for (file, disguise, format) in cases {
        let bytes = std::fs::read(data_dir().join(file)).unwrap();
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
