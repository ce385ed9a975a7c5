//! The full BRDF over HTTP (`"brdf"` on `POST /api/v1/predictions`): the real service on
//! 127.0.0.1:0 (router, queue, compute worker), a synthetic Gaussian sample uploaded as a GSF
//! file. The result is held to `gonio brdf` on the same file (CSV and `.npy`, 1e-9 relative),
//! to the anisotropic Beckmann series out of the plane of incidence (the library's own
//! tolerance, NRMSE ≤ 5 %) and to reciprocity; every refusal the request can meet is checked
//! to queue nothing.

use super::server::{KEY, test_config};
use gonio::afm::{self, Channel};
use gonio::api::server::{self, RunningServer};
use gonio::physics::geometry::{HalfVector, direction, dot};
use gonio::physics::{Interpolation, brdf, fresnel, synth, truth};
use num_complex::Complex64;
use reqwest::StatusCode;
use reqwest::multipart::{Form, Part};
use serde_json::{Value, json};
use std::f64::consts::{PI, TAU};
use std::path::Path;
use std::process::Command;
use std::time::Duration;
use tokio::time::timeout;

/// The surface: isotropic Gaussian, σ = 0.25 um, T = 1.5 um, 256 lines of 2048 points over
/// 40 um (the library's out-of-plane test surface).
const SIGMA_UM: f64 = 0.25;
const T_UM: f64 = 1.5;
const AL: Complex64 = Complex64::new(0.8126, 6.0481);
const AL_TEXT: &str = "0.8126+6.0481i";

fn gsf(seed: u64) -> Vec<u8> {
    let (lines, points, length) = (256, 2048, 40.0);
    let rows = synth::gaussian_profiles(SIGMA_UM, T_UM, lines, points, length, seed);
    let ch = Channel {
        name: "Height".into(),
        unit: "m".into(),
        nx: points,
        ny: lines,
        size_x: length * 1e-6,
        size_y: lines as f64 * length / points as f64 * 1e-6,
        xy_unit: "m".into(),
        data: rows.iter().flatten().map(|h| h * 1e-6).collect(),
    };
    let mut out = Vec::new();
    afm::gsf::write(&mut out, &ch).unwrap();
    out
}

struct Api {
    base: String,
    http: reqwest::Client,
}

impl Api {
    async fn get(&self, path: &str) -> reqwest::Response {
        self.http
            .get(format!("{}{path}", self.base))
            .send()
            .await
            .unwrap()
    }
    async fn json(&self, path: &str) -> Value {
        let r = self.get(path).await;
        assert_eq!(r.status(), StatusCode::OK, "GET {path}");
        r.json().await.unwrap()
    }
    async fn post(&self, path: &str, body: Value) -> (StatusCode, Value) {
        let r = self
            .http
            .post(format!("{}{path}", self.base))
            .bearer_auth(KEY)
            .json(&body)
            .send()
            .await
            .unwrap();
        let status = r.status();
        (status, r.json().await.unwrap_or(Value::Null))
    }
    async fn sample(&self, name: &str) -> i64 {
        let (s, v) = self
            .post("/api/v1/samples", json!({"name": name, "material": "Al"}))
            .await;
        assert_eq!(s, StatusCode::CREATED, "{v}");
        v["id"].as_i64().unwrap()
    }
    async fn upload(&self, sample: i64, bytes: Vec<u8>) {
        let form = Form::new()
            .text("azimuth_deg", "0")
            .text("batch", "b1")
            .part("file", Part::bytes(bytes).file_name("surface.gsf"));
        let r = self
            .http
            .post(format!("{}/api/v1/samples/{sample}/afm", self.base))
            .header("x-api-key", KEY)
            .multipart(form)
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), StatusCode::CREATED);
    }
    /// Queues a BRDF prediction; returns (prediction id, job id).
    async fn brdf(&self, body: Value) -> (i64, i64) {
        let r = self
            .http
            .post(format!("{}/api/v1/predictions", self.base))
            .bearer_auth(KEY)
            .json(&body)
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), StatusCode::ACCEPTED);
        let location = r.headers()["location"].to_str().unwrap().to_string();
        let v: Value = r.json().await.unwrap();
        let id = v["prediction"]["id"].as_i64().unwrap();
        assert_eq!(location, format!("/api/v1/predictions/{id}"));
        (id, v["job"]["id"].as_i64().unwrap())
    }
    /// Polls prediction `id` until it is no longer pending (bounded).
    async fn finished(&self, id: i64) -> Value {
        timeout(Duration::from_secs(600), async {
            loop {
                let v = self.json(&format!("/api/v1/predictions/{id}")).await;
                if v["state"] != "pending" {
                    return v;
                }
                tokio::time::sleep(Duration::from_millis(100)).await;
            }
        })
        .await
        .expect("the prediction finishes")
    }
    async fn jobs(&self) -> usize {
        self.json("/api/v1/jobs?limit=500").await["items"]
            .as_array()
            .unwrap()
            .len()
    }
}

async fn start(dir: &Path) -> (RunningServer, Api) {
    let srv = timeout(Duration::from_secs(60), server::start(test_config(dir)))
        .await
        .expect("server starts")
        .unwrap();
    let api = Api {
        base: format!("http://{}", srv.addr),
        http: reqwest::Client::builder()
            .timeout(Duration::from_secs(120))
            .build()
            .unwrap(),
    };
    (srv, api)
}

/// The values of a `.npy` array of little-endian float64 (format 1.0), with its shape.
fn npy(bytes: &[u8]) -> (Vec<usize>, Vec<f64>) {
    assert_eq!(&bytes[..8], b"\x93NUMPY\x01\x00");
    let len = u16::from_le_bytes([bytes[8], bytes[9]]) as usize;
    let header = std::str::from_utf8(&bytes[10..10 + len]).unwrap();
    assert!(header.contains("'descr': '<f8'") && header.contains("'fortran_order': False"));
    let shape = header.split("'shape': (").nth(1).unwrap();
    let shape: Vec<usize> = shape[..shape.find(')').unwrap()]
        .split(',')
        .filter(|s| !s.trim().is_empty())
        .map(|s| s.trim().parse().unwrap())
        .collect();
    let values: Vec<f64> = bytes[10 + len..]
        .chunks_exact(8)
        .map(|c| f64::from_le_bytes(c.try_into().unwrap()))
        .collect();
    assert_eq!(values.len(), shape.iter().product::<usize>());
    (shape, values)
}

fn csv_rows(text: &str) -> (String, Vec<Vec<f64>>) {
    let mut l = text.lines();
    let header = l.next().unwrap().to_string();
    let rows = l
        .map(|r| r.split(',').map(|v| v.parse().unwrap()).collect())
        .collect();
    (header, rows)
}

fn close(a: f64, b: f64, rel: f64) -> bool {
    (a - b).abs() <= rel * a.abs().max(b.abs()) + 1e-300
}

/// The BRDF of the Gaussian surface by the Beckmann series (PHYSICS.md §6), with the BRDF's
/// factor of thesis Eq. 3.29 and the half-vector Fresnel: independent of the MACF route.
fn series(tl: f64, pl: f64, tv: f64, pv: f64, wavelength: f64) -> f64 {
    let (l, v) = (
        direction(tl.to_radians(), pl.to_radians()),
        direction(tv.to_radians(), pv.to_radians()),
    );
    let h = HalfVector::new(l, v);
    let k = TAU / wavelength;
    let g = truth::roughness_g(SIGMA_UM, h.hz, wavelength);
    let u = h.frequency(k);
    let pbar = truth::gaussian_mpsd_2d_aniso(g, T_UM, T_UM, u[0], u[1]);
    let lv = dot(l, v);
    let f = fresnel::unpolarised(((1.0 + lv) / 2.0).sqrt(), AL);
    k * k * (1.0 + lv).powi(2) * f * pbar / (16.0 * PI * PI * h.hz * h.hz * l[2] * v[2])
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_brdf_over_http_is_gonio_brdf_on_the_same_file_and_follows_the_series() {
    let dir = tempfile::tempdir().unwrap();
    let bytes = gsf(30);
    let file = dir.path().join("surface.gsf");
    std::fs::write(&file, &bytes).unwrap();
    let (srv, api) = start(dir.path()).await;
    let sample = api.sample("brdf").await;
    api.upload(sample, bytes).await;

    // Out of any common plane with the normal: light at φl = 10°, views all round.
    let phi_v = [100.0, 135.0, 160.0, 180.0, 200.0, 250.0];
    let (id, _) = api
        .brdf(
            json!({"sample_id": sample, "index": AL_TEXT, "wavelength_um": 0.5,
            "brdf": {"grid": {"theta_l_deg": [20, 45], "phi_l_deg": [10],
                "theta_v_deg": {"from": 0, "to": 60, "step": 5}, "phi_v_deg": phi_v}}}),
        )
        .await;
    let p = api.finished(id).await;
    assert_eq!(p["state"], "done", "{}", p["error"]);
    let b = &p["brdf"];
    assert_eq!(b["npy_shape"], json!([2, 1, 13, 6, 1]), "{b}");
    assert_eq!(
        b["npy_axes"],
        json!(["theta_l", "phi_l", "theta_v", "phi_v", "channel"])
    );
    assert!(p["result"].is_null(), "a BRDF has no θl curves");
    let values: Vec<f64> = b["values"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect();
    // In a list the values are left out, the layout is not.
    let list = api
        .json(&format!("/api/v1/predictions?sample_id={sample}"))
        .await;
    assert!(list["items"][0]["brdf"]["values"].is_null());
    assert_eq!(list["items"][0]["brdf"]["npy_shape"], b["npy_shape"]);

    let r = api
        .get(&format!("/api/v1/predictions/{id}?format=npy"))
        .await;
    assert_eq!(r.status(), StatusCode::OK);
    assert_eq!(r.headers()["content-type"], "application/x-npy");
    let http_npy = r.bytes().await.unwrap().to_vec();
    let (shape, table) = npy(&http_npy);
    assert_eq!(shape, vec![2, 1, 13, 6, 1]);
    assert_eq!(table, values, "JSON values are the table's");
    // physics::brdf called directly on the same file, prepared as one batch, with the
    // directions built here in the table's C order (θl slowest, φv fastest, radians).
    let scan = afm::open(&file).unwrap();
    let ch = scan.height_channel(None).unwrap();
    let batch = afm::batch::prepare(
        "b1",
        &[afm::batch::BatchInput {
            label: "surface.gsf".into(),
            azimuth_rad: 0.0,
            channel: ch,
        }],
    )
    .unwrap();
    let mut pairs = Vec::new();
    for tl in [20.0f64, 45.0] {
        for tv in (0..=12).map(|i| 5.0 * i as f64) {
            for pv in phi_v {
                pairs.push(brdf::Pair {
                    theta_l: tl.to_radians(),
                    phi_l: 10f64.to_radians(),
                    theta_v: tv.to_radians(),
                    phi_v: f64::to_radians(pv),
                });
            }
        }
    }
    let direct = brdf::brdf(
        &batch.sets,
        &brdf::BrdfRequest {
            pairs,
            channels: vec![brdf::Channel {
                label: "0.5um".into(),
                wavelength: 0.5,
                index: AL,
            }],
            interpolation: Interpolation::default(),
            fresnel: brdf::FresnelAngle::Half,
        },
    )
    .unwrap();
    assert_eq!(direct.values.len(), table.len());
    for (i, (d, h)) in direct.values.iter().zip(&table).enumerate() {
        assert!(
            close(d.total, *h, 1e-9),
            "value {i}: physics::brdf {} vs HTTP {h}",
            d.total
        );
    }
    let http_csv = api
        .get(&format!(
            "/api/v1/predictions/{id}?format=csv&components=true"
        ))
        .await
        .text()
        .await
        .unwrap();

    // `gonio brdf` on the same file and directions.
    let (cli_csv, cli_npy) = (dir.path().join("cli.csv"), dir.path().join("cli.npy"));
    let out = Command::new(env!("CARGO_BIN_EXE_gonio"))
        .args([
            "brdf",
            "--theta-l",
            "20,45",
            "--phi-l",
            "10",
            "--theta-v",
            "0:60:5",
            "--phi-v",
            "100,135,160,180,200,250",
            "--wavelength",
            "0.5",
            "--index",
            AL_TEXT,
            "--components",
        ])
        .arg("--out")
        .arg(&cli_csv)
        .arg("--npy")
        .arg(&cli_npy)
        .arg(&file)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let (cli_shape, cli_table) = npy(&std::fs::read(&cli_npy).unwrap());
    assert_eq!(cli_shape, shape);
    for (i, (a, b)) in cli_table.iter().zip(&table).enumerate() {
        assert!(close(*a, *b, 1e-9), "value {i}: CLI {a} vs HTTP {b}");
    }
    let ((hc, rc), (hh, rh)) = (
        csv_rows(&std::fs::read_to_string(&cli_csv).unwrap()),
        csv_rows(&http_csv),
    );
    assert_eq!(
        hc,
        "theta_l_deg,phi_l_deg,theta_v_deg,phi_v_deg,brdf_0.5um,diffuse_0.5um,coherent_0.5um"
    );
    assert_eq!(hc, hh);
    assert_eq!(rc.len(), 156);
    assert_eq!(rc.len(), rh.len());
    for (a, b) in rc.iter().zip(&rh) {
        for (x, y) in a.iter().zip(b) {
            assert!(close(*x, *y, 1e-9), "{a:?} vs {b:?}");
        }
    }

    // Against the series: the NRMSE the library's own out-of-plane test allows.
    let want: Vec<f64> = rh
        .iter()
        .map(|r| series(r[0], r[1], r[2], r[3], 0.5))
        .collect();
    let peak = want.iter().cloned().fold(0.0, f64::max);
    let ms = table
        .iter()
        .zip(&want)
        .map(|(a, b)| (a - b).powi(2))
        .sum::<f64>()
        / want.len() as f64;
    let nrmse = ms.sqrt() / peak;
    assert!(nrmse <= 0.05, "NRMSE {nrmse} against the Beckmann series");

    // Reciprocity: a directions list of pairs and their swaps (half-vector Fresnel).
    let mut directions = Vec::new();
    for d in [
        [10.0, 0.0, 40.0, 170.0],
        [35.0, 80.0, 5.0, 300.0],
        [60.0, 200.0, 30.0, 10.0],
        [-20.0, 45.0, 50.0, 45.0],
    ] {
        directions.push(d);
        directions.push([d[2], d[3], d[0], d[1]]);
    }
    let (rid, _) = api
        .brdf(json!({"sample_id": sample, "index": AL_TEXT,
            "brdf": {"directions": directions, "wavelengths_um": [0.5, 0.6]}}))
        .await;
    let rp = api.finished(rid).await;
    assert_eq!(rp["state"], "done", "{}", rp["error"]);
    assert_eq!(rp["brdf"]["npy_shape"], json!([8, 2]));
    assert_eq!(rp["brdf"]["npy_axes"], json!(["pair", "channel"]));
    let v: Vec<f64> = rp["brdf"]["values"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect();
    assert_eq!(v.len(), 16);
    for pair in (0..8).step_by(2) {
        for c in 0..2 {
            let (a, b) = (v[pair * 2 + c], v[(pair + 1) * 2 + c]);
            assert!(
                a > 0.0 && close(a, b, 1e-12),
                "pair {pair} channel {c}: {a} vs {b}"
            );
        }
    }
    // A BRDF has no θl curve to plot or compare.
    for tail in ["plot", "compare"] {
        let r = api.get(&format!("/api/v1/predictions/{rid}/{tail}")).await;
        assert_eq!(r.status(), StatusCode::CONFLICT, "{tail}");
    }
    timeout(Duration::from_secs(30), srv.shutdown())
        .await
        .unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn brdf_requests_are_refused_before_anything_is_queued_and_a_cancel_keeps_no_table() {
    let dir = tempfile::tempdir().unwrap();
    let (srv, api) = start(dir.path()).await;
    let sample = api.sample("refusals").await;
    let empty = api.sample("no-afm").await;
    api.upload(sample, gsf(31)).await;
    let jobs_before = api.jobs().await;

    let grid = |g: Value| json!({"sample_id": sample, "brdf": {"grid": g}});
    for (body, want, field) in [
        (
            grid(json!({"theta_v_deg": {"from": 0, "to": 80, "step": 0}})),
            StatusCode::UNPROCESSABLE_ENTITY,
            "brdf.grid.theta_v_deg.step",
        ),
        (
            grid(json!({"theta_v_deg": [10, 90]})),
            StatusCode::UNPROCESSABLE_ENTITY,
            "brdf.grid.theta_v_deg[1]",
        ),
        (
            grid(json!({"theta_l_deg": [-95]})),
            StatusCode::UNPROCESSABLE_ENTITY,
            "brdf.grid.theta_l_deg[0]",
        ),
        (
            json!({"sample_id": sample, "brdf": {"directions": [[30, 0, 10, 0], [95, 0, 10, 0]]}}),
            StatusCode::UNPROCESSABLE_ENTITY,
            "brdf.directions[1].theta_l_deg",
        ),
        // 181 × 360 × 90 × 360 pairs: far above the table limit.
        (
            grid(json!({"theta_l_deg": {"from": -89, "to": 89, "step": 1},
                "phi_l_deg": {"from": 0, "to": 359, "step": 1},
                "theta_v_deg": {"from": 0, "to": 89, "step": 1},
                "phi_v_deg": {"from": 0, "to": 359, "step": 1}})),
            StatusCode::UNPROCESSABLE_ENTITY,
            "brdf.grid: BRDF grid too large",
        ),
        (
            json!({"sample_id": sample, "brdf": {"wavelengths_um": [0.5, -1]}}),
            StatusCode::UNPROCESSABLE_ENTITY,
            "brdf.wavelengths_um[1]",
        ),
        (
            json!({"sample_id": sample, "brdf": {"grid": {"phi_v_deg": ["x"]}}}),
            StatusCode::UNPROCESSABLE_ENTITY,
            "request body",
        ),
        (
            json!({"sample_id": sample, "brdf": {"directions": [[30, 0, 10, 0]], "grid": {}}}),
            StatusCode::CONFLICT,
            "not both",
        ),
        (
            json!({"sample_id": sample, "theta_l_deg": [10], "brdf": {}}),
            StatusCode::CONFLICT,
            "theta_l_deg",
        ),
        (
            json!({"sample_id": sample, "physics": {"method": "microfacet"}, "brdf": {}}),
            StatusCode::CONFLICT,
            "physics.method",
        ),
        (
            json!({"sample_id": 999_999, "brdf": {}}),
            StatusCode::NOT_FOUND,
            "sample 999999",
        ),
        (
            json!({"sample_id": empty, "brdf": {}}),
            StatusCode::CONFLICT,
            "has no AFM batches",
        ),
    ] {
        let (status, v) = api.post("/api/v1/predictions", body.clone()).await;
        assert_eq!(status, want, "{body}: {v}");
        let msg = v["error"]["message"].as_str().unwrap_or_default();
        assert!(msg.contains(field), "{body}: {msg}");
    }
    // A non-finite angle cannot be written in JSON; the nearest is a number out of range.
    let r = api
        .http
        .post(format!("{}/api/v1/predictions", api.base))
        .bearer_auth(KEY)
        .header("content-type", "application/json")
        .body(format!(
            r#"{{"sample_id": {sample}, "brdf": {{"directions": [[1e999, 0, 10, 0]]}}}}"#
        ))
        .send()
        .await
        .unwrap();
    assert!(
        r.status() == StatusCode::UNPROCESSABLE_ENTITY || r.status() == StatusCode::BAD_REQUEST,
        "{}",
        r.status()
    );
    assert_eq!(
        api.jobs().await,
        jobs_before,
        "a refused request queued a job"
    );
    let stored = api
        .json(&format!("/api/v1/predictions?sample_id={sample}"))
        .await;
    assert_eq!(
        stored["items"].as_array().unwrap().len(),
        0,
        "a refused request (the too-large table among them) stored a prediction: {stored}"
    );

    // A curve prediction has no table.
    let (s, v) = api
        .post(
            "/api/v1/predictions",
            json!({"sample_id": sample, "theta_l_deg": [-20, -10]}),
        )
        .await;
    assert_eq!(s, StatusCode::ACCEPTED, "{v}");
    let curve = v["prediction"]["id"].as_i64().unwrap();
    assert_eq!(api.finished(curve).await["state"], "done");
    let r = api
        .get(&format!("/api/v1/predictions/{curve}?format=npy"))
        .await;
    assert_eq!(r.status(), StatusCode::CONFLICT);

    // A BRDF of 60516 pairs cancelled at once (queued or running: a running one's result is
    // discarded): its job ends cancelled, the prediction failed, and no table is served.
    let (id, job) = api
        .brdf(json!({"sample_id": sample, "priority": 5, "brdf": {"grid": {
            "theta_l_deg": {"from": 0, "to": 80, "step": 2}, "phi_l_deg": [0],
            "theta_v_deg": {"from": 0, "to": 80, "step": 2}, "phi_v_deg": {"from": 0, "to": 350, "step": 10}}}}))
        .await;
    let r = api
        .get(&format!("/api/v1/predictions/{id}?format=npy"))
        .await;
    assert_eq!(
        r.status(),
        StatusCode::CONFLICT,
        "a pending BRDF has no table"
    );
    let (s, v) = api
        .post(&format!("/api/v1/jobs/{job}/cancel"), json!({}))
        .await;
    assert!(s.is_success(), "{s} {v}");
    let p = api.finished(id).await;
    assert_eq!(p["state"], "failed", "{p}");
    let j = api.json(&format!("/api/v1/jobs/{job}")).await;
    assert_eq!(j["state"], "cancelled", "{j}");
    for format in ["npy", "csv"] {
        let r = api
            .get(&format!("/api/v1/predictions/{id}?format={format}"))
            .await;
        assert_eq!(r.status(), StatusCode::CONFLICT, "{format}");
    }
    timeout(Duration::from_secs(60), srv.shutdown())
        .await
        .unwrap();
}
